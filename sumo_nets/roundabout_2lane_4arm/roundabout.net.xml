<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-25T05:53:55.356553+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="roundabout.nod.xml"/>
        <edge-files value="roundabout.edg.xml"/>
    </input>

    <output>
        <output-file value="roundabout.net.xml"/>
        <output.street-names value="false"/>
    </output>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="180.00,180.00" convBoundary="0.00,0.00,360.00,360.00" origBoundary="-180.00,-180.00,180.00,180.00" projParameter="!"/>

    <edge id=":r0_0" function="internal">
        <lane id=":r0_0_0" index="0" speed="7.01" length="8.68" shape="220.07,181.60 217.95,181.93 216.25,182.92 214.97,184.58 214.11,186.89"/>
    </edge>
    <edge id=":r0_1" function="internal">
        <lane id=":r0_1_0" index="0" speed="7.01" length="8.68" shape="214.11,173.11 214.97,175.42 216.25,177.08 217.95,178.07 220.07,178.40"/>
    </edge>
    <edge id=":r0_2" function="internal">
        <lane id=":r0_2_0" index="0" speed="10.00" length="13.87" shape="214.11,173.11 215.04,177.14 215.35,180.00 215.04,182.86 214.11,186.89"/>
        <lane id=":r0_2_1" index="1" speed="10.00" length="13.87" shape="210.85,173.27 211.76,177.21 212.07,180.00 211.76,182.79 210.85,186.73"/>
    </edge>
    <edge id=":r1_0" function="internal">
        <lane id=":r1_0_0" index="0" speed="7.01" length="8.68" shape="178.40,220.07 178.07,217.95 177.08,216.25 175.42,214.97 173.11,214.11"/>
    </edge>
    <edge id=":r1_1" function="internal">
        <lane id=":r1_1_0" index="0" speed="7.01" length="8.68" shape="186.89,214.11 184.58,214.97 182.92,216.25 181.93,217.95 181.60,220.07"/>
    </edge>
    <edge id=":r1_2" function="internal">
        <lane id=":r1_2_0" index="0" speed="10.00" length="13.87" shape="186.89,214.11 182.86,215.04 180.00,215.35 177.14,215.04 173.11,214.11"/>
        <lane id=":r1_2_1" index="1" speed="10.00" length="13.87" shape="186.73,210.85 182.79,211.76 180.00,212.07 177.21,211.76 173.27,210.85"/>
    </edge>
    <edge id=":r2_0" function="internal">
        <lane id=":r2_0_0" index="0" speed="7.01" length="8.68" shape="145.89,186.89 145.03,184.58 143.75,182.92 142.05,181.93 139.93,181.60"/>
    </edge>
    <edge id=":r2_1" function="internal">
        <lane id=":r2_1_0" index="0" speed="10.00" length="13.87" shape="145.89,186.89 144.96,182.86 144.65,180.00 144.96,177.14 145.89,173.11"/>
        <lane id=":r2_1_1" index="1" speed="10.00" length="13.87" shape="149.15,186.73 148.24,182.79 147.93,180.00 148.24,177.21 149.15,173.27"/>
    </edge>
    <edge id=":r2_3" function="internal">
        <lane id=":r2_3_0" index="0" speed="7.01" length="8.68" shape="139.93,178.40 142.05,178.07 143.75,177.08 145.03,175.42 145.89,173.11"/>
    </edge>
    <edge id=":r3_0" function="internal">
        <lane id=":r3_0_0" index="0" speed="7.01" length="8.68" shape="181.60,139.93 181.93,142.05 182.92,143.75 184.58,145.03 186.89,145.89"/>
    </edge>
    <edge id=":r3_1" function="internal">
        <lane id=":r3_1_0" index="0" speed="7.01" length="8.68" shape="173.11,145.89 175.42,145.03 177.08,143.75 178.07,142.05 178.40,139.93"/>
    </edge>
    <edge id=":r3_2" function="internal">
        <lane id=":r3_2_0" index="0" speed="10.00" length="13.87" shape="173.11,145.89 177.14,144.96 180.00,144.65 182.86,144.96 186.89,145.89"/>
        <lane id=":r3_2_1" index="1" speed="10.00" length="13.87" shape="173.27,149.15 177.21,148.24 180.00,147.93 182.79,148.24 186.73,149.15"/>
    </edge>

    <edge id="c0" from="r0" to="r1" priority="-1" shape="210.00,180.00 209.86,182.94 209.42,185.85 208.71,188.71 207.72,191.48 206.46,194.14 204.94,196.67 203.19,199.03 201.21,201.21 199.03,203.19 196.67,204.94 194.14,206.46 191.48,207.72 188.71,208.71 185.85,209.42 182.94,209.86 180.00,210.00">
        <lane id="c0_0" index="0" speed="10.00" length="38.41" shape="214.11,186.89 213.31,190.10 212.16,193.32 210.70,196.41 208.93,199.34 206.90,202.08 204.61,204.61 202.08,206.90 199.34,208.93 196.41,210.70 193.32,212.16 190.10,213.31 186.89,214.11"/>
        <lane id="c0_1" index="1" speed="10.00" length="38.41" shape="210.85,186.73 210.24,189.17 209.20,192.09 207.87,194.90 206.27,197.56 204.43,200.05 202.34,202.34 200.05,204.43 197.56,206.27 194.90,207.87 192.09,209.20 189.17,210.24 186.73,210.85"/>
    </edge>
    <edge id="c1" from="r1" to="r2" priority="-1" shape="180.00,210.00 177.06,209.86 174.15,209.42 171.29,208.71 168.52,207.72 165.86,206.46 163.33,204.94 160.97,203.19 158.79,201.21 156.81,199.03 155.06,196.67 153.54,194.14 152.28,191.48 151.29,188.71 150.58,185.85 150.14,182.94 150.00,180.00">
        <lane id="c1_0" index="0" speed="10.00" length="38.41" shape="173.11,214.11 169.90,213.31 166.68,212.16 163.59,210.70 160.66,208.93 157.92,206.90 155.39,204.61 153.10,202.08 151.07,199.34 149.30,196.41 147.84,193.32 146.69,190.10 145.89,186.89"/>
        <lane id="c1_1" index="1" speed="10.00" length="38.41" shape="173.27,210.85 170.83,210.24 167.91,209.20 165.10,207.87 162.44,206.27 159.95,204.43 157.66,202.34 155.57,200.05 153.73,197.56 152.13,194.90 150.80,192.09 149.76,189.17 149.15,186.73"/>
    </edge>
    <edge id="c2" from="r2" to="r3" priority="-1" shape="150.00,180.00 150.14,177.06 150.58,174.15 151.29,171.29 152.28,168.52 153.54,165.86 155.06,163.33 156.81,160.97 158.79,158.79 160.97,156.81 163.33,155.06 165.86,153.54 168.52,152.28 171.29,151.29 174.15,150.58 177.06,150.14 180.00,150.00">
        <lane id="c2_0" index="0" speed="10.00" length="38.41" shape="145.89,173.11 146.69,169.90 147.84,166.68 149.30,163.59 151.07,160.66 153.10,157.92 155.39,155.39 157.92,153.10 160.66,151.07 163.59,149.30 166.68,147.84 169.90,146.69 173.11,145.89"/>
        <lane id="c2_1" index="1" speed="10.00" length="38.41" shape="149.15,173.27 149.76,170.83 150.80,167.91 152.13,165.10 153.73,162.44 155.57,159.95 157.66,157.66 159.95,155.57 162.44,153.73 165.10,152.13 167.91,150.80 170.83,149.76 173.27,149.15"/>
    </edge>
    <edge id="c3" from="r3" to="r0" priority="-1" shape="180.00,150.00 182.94,150.14 185.85,150.58 188.71,151.29 191.48,152.28 194.14,153.54 196.67,155.06 199.03,156.81 201.21,158.79 203.19,160.97 204.94,163.33 206.46,165.86 207.72,168.52 208.71,171.29 209.42,174.15 209.86,177.06 210.00,180.00">
        <lane id="c3_0" index="0" speed="10.00" length="38.41" shape="186.89,145.89 190.10,146.69 193.32,147.84 196.41,149.30 199.34,151.07 202.08,153.10 204.61,155.39 206.90,157.92 208.93,160.66 210.70,163.59 212.16,166.68 213.31,169.90 214.11,173.11"/>
        <lane id="c3_1" index="1" speed="10.00" length="38.41" shape="186.73,149.15 189.17,149.76 192.09,150.80 194.90,152.13 197.56,153.73 200.05,155.57 202.34,157.66 204.43,159.95 206.27,162.44 207.87,165.10 209.20,167.91 210.24,170.83 210.85,173.27"/>
    </edge>
    <edge id="in0" from="o0" to="r0" priority="-1">
        <lane id="in0_0" index="0" speed="10.00" length="139.93" shape="360.00,181.60 220.07,181.60"/>
    </edge>
    <edge id="in1" from="o1" to="r1" priority="-1">
        <lane id="in1_0" index="0" speed="10.00" length="139.93" shape="178.40,360.00 178.40,220.07"/>
    </edge>
    <edge id="in2" from="o2" to="r2" priority="-1">
        <lane id="in2_0" index="0" speed="10.00" length="139.93" shape="0.00,178.40 139.93,178.40"/>
    </edge>
    <edge id="in3" from="o3" to="r3" priority="-1">
        <lane id="in3_0" index="0" speed="10.00" length="139.93" shape="181.60,0.00 181.60,139.93"/>
    </edge>
    <edge id="out0" from="r0" to="o0" priority="-1">
        <lane id="out0_0" index="0" speed="10.00" length="139.93" shape="220.07,178.40 360.00,178.40"/>
    </edge>
    <edge id="out1" from="r1" to="o1" priority="-1">
        <lane id="out1_0" index="0" speed="10.00" length="139.93" shape="181.60,220.07 181.60,360.00"/>
    </edge>
    <edge id="out2" from="r2" to="o2" priority="-1">
        <lane id="out2_0" index="0" speed="10.00" length="139.93" shape="139.93,181.60 0.00,181.60"/>
    </edge>
    <edge id="out3" from="r3" to="o3" priority="-1">
        <lane id="out3_0" index="0" speed="10.00" length="139.93" shape="178.40,139.93 178.40,0.00"/>
    </edge>

    <junction id="o0" type="dead_end" x="360.00" y="180.00" incLanes="out0_0" intLanes="" shape="360.00,180.00 360.00,176.80 360.00,180.00"/>
    <junction id="o1" type="dead_end" x="180.00" y="360.00" incLanes="out1_0" intLanes="" shape="180.00,360.00 183.20,360.00 180.00,360.00"/>
    <junction id="o2" type="dead_end" x="0.00" y="180.00" incLanes="out2_0" intLanes="" shape="0.00,180.00 0.00,183.20 0.00,180.00"/>
    <junction id="o3" type="dead_end" x="180.00" y="0.00" incLanes="out3_0" intLanes="" shape="180.00,0.00 176.80,0.00 180.00,0.00"/>
    <junction id="r0" type="priority" x="210.00" y="180.00" incLanes="in0_0 c3_0 c3_1" intLanes=":r0_0_0 :r0_1_0 :r0_2_0 :r0_2_1" shape="220.07,183.20 220.07,176.80 217.91,176.38 217.09,175.86 216.46,175.12 216.00,174.18 215.72,173.03 209.22,173.35 209.89,176.13 210.29,178.23 210.42,180.00 210.29,181.77 209.89,183.87 209.22,186.65 215.72,186.97 216.46,184.88 217.09,184.14 217.91,183.62 218.90,183.30">
        <request index="0" response="0100" foes="0100" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0001" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="r1" type="priority" x="180.00" y="210.00" incLanes="in1_0 c0_0 c0_1" intLanes=":r1_0_0 :r1_1_0 :r1_2_0 :r1_2_1" shape="176.80,220.07 183.20,220.07 183.62,217.91 184.14,217.09 184.88,216.46 185.82,216.00 186.97,215.72 186.65,209.22 183.87,209.89 181.77,210.29 180.00,210.42 178.23,210.29 176.13,209.89 173.35,209.22 173.03,215.72 175.12,216.46 175.86,217.09 176.38,217.91 176.70,218.90">
        <request index="0" response="0100" foes="0100" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0001" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>
    <junction id="r2" type="priority" x="150.00" y="180.00" incLanes="c1_0 c1_1 in2_0" intLanes=":r2_0_0 :r2_1_0 :r2_1_1 :r2_3_0" shape="144.28,186.97 150.78,186.65 150.11,183.87 149.71,181.77 149.58,180.00 149.71,178.23 150.11,176.13 150.78,173.35 144.28,173.03 143.54,175.12 142.91,175.86 142.09,176.38 141.10,176.70 139.93,176.80 139.93,183.20 142.09,183.62 142.91,184.14 143.54,184.88 144.00,185.82">
        <request index="0" response="0000" foes="0000" cont="0"/>
        <request index="1" response="0000" foes="1000" cont="0"/>
        <request index="2" response="0000" foes="0000" cont="0"/>
        <request index="3" response="0010" foes="0010" cont="0"/>
    </junction>
    <junction id="r3" type="priority" x="180.00" y="150.00" incLanes="in3_0 c2_0 c2_1" intLanes=":r3_0_0 :r3_1_0 :r3_2_0 :r3_2_1" shape="186.65,150.78 186.97,144.28 184.88,143.54 184.14,142.91 183.62,142.09 183.30,141.10 183.20,139.93 176.80,139.93 176.38,142.09 175.86,142.91 175.12,143.54 174.18,144.00 173.03,144.28 173.35,150.78 176.13,150.11 178.23,149.71 180.00,149.58 181.77,149.71 183.87,150.11">
        <request index="0" response="0100" foes="0100" cont="0"/>
        <request index="1" response="0000" foes="0000" cont="0"/>
        <request index="2" response="0000" foes="0001" cont="0"/>
        <request index="3" response="0000" foes="0000" cont="0"/>
    </junction>

    <connection from="c0" to="out1" fromLane="0" toLane="0" via=":r1_1_0" dir="r" state="M"/>
    <connection from="c0" to="c1" fromLane="0" toLane="0" via=":r1_2_0" dir="s" state="M"/>
    <connection from="c0" to="c1" fromLane="1" toLane="1" via=":r1_2_1" dir="s" state="M"/>
    <connection from="c1" to="out2" fromLane="0" toLane="0" via=":r2_0_0" dir="r" state="M"/>
    <connection from="c1" to="c2" fromLane="0" toLane="0" via=":r2_1_0" dir="s" state="M"/>
    <connection from="c1" to="c2" fromLane="1" toLane="1" via=":r2_1_1" dir="s" state="M"/>
    <connection from="c2" to="out3" fromLane="0" toLane="0" via=":r3_1_0" dir="r" state="M"/>
    <connection from="c2" to="c3" fromLane="0" toLane="0" via=":r3_2_0" dir="s" state="M"/>
    <connection from="c2" to="c3" fromLane="1" toLane="1" via=":r3_2_1" dir="s" state="M"/>
    <connection from="c3" to="out0" fromLane="0" toLane="0" via=":r0_1_0" dir="r" state="M"/>
    <connection from="c3" to="c0" fromLane="0" toLane="0" via=":r0_2_0" dir="s" state="M"/>
    <connection from="c3" to="c0" fromLane="1" toLane="1" via=":r0_2_1" dir="s" state="M"/>
    <connection from="in0" to="c0" fromLane="0" toLane="0" via=":r0_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in1" to="c1" fromLane="0" toLane="0" via=":r1_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in2" to="c2" fromLane="0" toLane="0" via=":r2_3_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in3" to="c3" fromLane="0" toLane="0" via=":r3_0_0" dir="r" state="m" visibility="9.00"/>

    <connection from=":r0_0" to="c0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_1" to="out0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_2" to="c0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r0_2" to="c0" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r1_0" to="c1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_1" to="out1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_2" to="c1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r1_2" to="c1" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_0" to="out2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r2_1" to="c2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r2_1" to="c2" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_3" to="c2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_0" to="c3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_1" to="out3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_2" to="c3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r3_2" to="c3" fromLane="1" toLane="1" dir="s" state="M"/>

    <roundabout nodes="r0 r1 r2 r3" edges="c0 c1 c2 c3"/>

</net>
