<nodes>
    <node id="r0" x="30.000" y="0.000" type="priority"/>
    <node id="r1" x="0.000" y="30.000" type="priority"/>
    <node id="r2" x="-30.000" y="0.000" type="priority"/>
    <node id="r3" x="-0.000" y="-30.000" type="priority"/>
    <node id="o0" x="180.000" y="0.000" type="priority"/>
    <node id="o1" x="0.000" y="180.000" type="priority"/>
    <node id="o2" x="-180.000" y="0.000" type="priority"/>
    <node id="o3" x="-0.000" y="-180.000" type="priority"/>
</nodes>
