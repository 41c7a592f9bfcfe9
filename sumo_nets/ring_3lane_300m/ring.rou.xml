<routes>
    <vType id="agent" length="5.0" minGap="2.5" accel="1.0" decel="4.5" emergencyDecel="9.0" tau="1.0" sigma="0.0" maxSpeed="10.0" speedFactor="1.0" speedDev="0.0" carFollowModel="Krauss" laneChangeModel="LC2013" color="1,0.2,0.2"/>
    <vType id="background" length="5.0" minGap="2.5" accel="1.5" decel="4.5" emergencyDecel="9.0" tau="1.0" sigma="0.2" maxSpeed="10.0" speedFactor="1.0" speedDev="0.0" carFollowModel="IDM" laneChangeModel="LC2013" color="0.6,0.6,0.6"/>
    <route id="loop_e0" edges="e0 e1 e2 e3" repeat="1000"/>
    <route id="loop_e1" edges="e1 e2 e3 e0" repeat="1000"/>
    <route id="loop_e2" edges="e2 e3 e0 e1" repeat="1000"/>
    <route id="loop_e3" edges="e3 e0 e1 e2" repeat="1000"/>
</routes>
