<nodes>
    <node id="n0" x="47.746" y="0.000" type="priority"/>
    <node id="n1" x="0.000" y="47.746" type="priority"/>
    <node id="n2" x="-47.746" y="0.000" type="priority"/>
    <node id="n3" x="-0.000" y="-47.746" type="priority"/>
</nodes>
