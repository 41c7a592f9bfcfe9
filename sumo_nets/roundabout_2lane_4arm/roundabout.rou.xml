<routes>
    <vType id="background" length="5.0" minGap="2.5" accel="1.5" decel="4.5" emergencyDecel="9.0" tau="1.0" sigma="0.2" maxSpeed="10.0" speedFactor="1.0" speedDev="0.0" carFollowModel="IDM" laneChangeModel="LC2013" color="0.6,0.6,0.6"/>
    <flow id="f0_1" type="background" begin="0" end="3600" from="in0" to="out1" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f0_2" type="background" begin="0" end="3600" from="in0" to="out2" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f0_3" type="background" begin="0" end="3600" from="in0" to="out3" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f1_0" type="background" begin="0" end="3600" from="in1" to="out0" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f1_2" type="background" begin="0" end="3600" from="in1" to="out2" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f1_3" type="background" begin="0" end="3600" from="in1" to="out3" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f2_0" type="background" begin="0" end="3600" from="in2" to="out0" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f2_1" type="background" begin="0" end="3600" from="in2" to="out1" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f2_3" type="background" begin="0" end="3600" from="in2" to="out3" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f3_0" type="background" begin="0" end="3600" from="in3" to="out0" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f3_1" type="background" begin="0" end="3600" from="in3" to="out1" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
    <flow id="f3_2" type="background" begin="0" end="3600" from="in3" to="out2" period="exp(0.0277778)" departLane="best" departSpeed="max"/>
</routes>
