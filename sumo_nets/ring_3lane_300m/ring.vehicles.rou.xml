<routes>
    <vehicle id="agent_16" type="agent" route="loop_e0" depart="0" departLane="2" departPos="1.53" departSpeed="0"/>
    <vehicle id="agent_11" type="agent" route="loop_e0" depart="0" departLane="0" departPos="2.49" departSpeed="0"/>
    <vehicle id="agent_19" type="agent" route="loop_e0" depart="0" departLane="2" departPos="12.99" departSpeed="0"/>
    <vehicle id="agent_0" type="agent" route="loop_e0" depart="0" departLane="2" departPos="57.67" departSpeed="0"/>
    <vehicle id="agent_20" type="agent" route="loop_e0" depart="0" departLane="0" departPos="63.16" departSpeed="0"/>
    <vehicle id="agent_4" type="agent" route="loop_e0" depart="0" departLane="2" departPos="71.64" departSpeed="0"/>
    <vehicle id="agent_17" type="agent" route="loop_e0" depart="0" departLane="1" departPos="73.90" departSpeed="0"/>
    <vehicle id="agent_18" type="agent" route="loop_e1" depart="0" departLane="1" departPos="18.12" departSpeed="0"/>
    <vehicle id="agent_5" type="agent" route="loop_e1" depart="0" departLane="2" departPos="35.92" departSpeed="0"/>
    <vehicle id="agent_6" type="agent" route="loop_e1" depart="0" departLane="2" departPos="47.05" departSpeed="0"/>
    <vehicle id="agent_7" type="agent" route="loop_e2" depart="0" departLane="2" departPos="1.35" departSpeed="0"/>
    <vehicle id="agent_1" type="agent" route="loop_e2" depart="0" departLane="0" departPos="31.69" departSpeed="0"/>
    <vehicle id="agent_2" type="agent" route="loop_e2" depart="0" departLane="1" departPos="44.89" departSpeed="0"/>
    <vehicle id="agent_8" type="agent" route="loop_e2" depart="0" departLane="1" departPos="57.25" departSpeed="0"/>
    <vehicle id="agent_12" type="agent" route="loop_e2" depart="0" departLane="1" departPos="70.53" departSpeed="0"/>
    <vehicle id="agent_9" type="agent" route="loop_e2" depart="0" departLane="2" departPos="71.57" departSpeed="0"/>
    <vehicle id="agent_3" type="agent" route="loop_e3" depart="0" departLane="0" departPos="11.77" departSpeed="0"/>
    <vehicle id="agent_10" type="agent" route="loop_e3" depart="0" departLane="2" departPos="40.30" departSpeed="0"/>
    <vehicle id="agent_14" type="agent" route="loop_e3" depart="0" departLane="1" departPos="55.43" departSpeed="0"/>
    <vehicle id="agent_13" type="agent" route="loop_e3" depart="0" departLane="2" departPos="58.59" departSpeed="0"/>
    <vehicle id="agent_15" type="agent" route="loop_e3" depart="0" departLane="1" departPos="69.41" departSpeed="0"/>
</routes>
