<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-25T08:08:56.697557+00:00 by Eclipse SUMO netconvert 1.28.0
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
        <lane id=":r0_0_0" index="0" speed="7.36" length="8.77" shape="219.62,184.80 217.57,185.13 215.83,186.11 214.42,187.74 213.33,190.03"/>
        <lane id=":r0_0_1" index="1" speed="9.04" length="13.57" shape="219.62,181.60 216.52,182.12 213.88,183.66 211.71,186.24 210.00,189.85"/>
    </edge>
    <edge id=":r0_2" function="internal">
        <lane id=":r0_2_0" index="0" speed="7.36" length="8.77" shape="213.33,169.97 214.42,172.26 215.83,173.89 217.57,174.87 219.62,175.20"/>
        <lane id=":r0_2_1" index="1" speed="8.18" length="11.00" shape="213.33,169.97 214.84,173.66 216.40,176.29 217.99,177.87 219.62,178.40"/>
    </edge>
    <edge id=":r0_4" function="internal">
        <lane id=":r0_4_0" index="0" speed="10.00" length="20.56" shape="213.33,169.97 215.21,175.76 215.84,180.00 215.21,184.24 213.33,190.03"/>
        <lane id=":r0_4_1" index="1" speed="10.00" length="20.56" shape="210.00,170.15 211.87,175.84 212.49,180.00 211.87,184.16 210.00,189.85"/>
    </edge>
    <edge id=":r1_0" function="internal">
        <lane id=":r1_0_0" index="0" speed="7.36" length="8.77" shape="175.20,219.62 174.87,217.57 173.89,215.83 172.26,214.42 169.97,213.33"/>
        <lane id=":r1_0_1" index="1" speed="9.04" length="13.57" shape="178.40,219.62 177.88,216.52 176.34,213.88 173.76,211.71 170.15,210.00"/>
    </edge>
    <edge id=":r1_2" function="internal">
        <lane id=":r1_2_0" index="0" speed="7.36" length="8.77" shape="190.03,213.33 187.74,214.42 186.11,215.83 185.13,217.57 184.80,219.62"/>
        <lane id=":r1_2_1" index="1" speed="8.18" length="11.00" shape="190.03,213.33 186.34,214.84 183.71,216.40 182.13,217.99 181.60,219.62"/>
    </edge>
    <edge id=":r1_4" function="internal">
        <lane id=":r1_4_0" index="0" speed="10.00" length="20.56" shape="190.03,213.33 184.24,215.21 180.00,215.84 175.76,215.21 169.97,213.33"/>
        <lane id=":r1_4_1" index="1" speed="10.00" length="20.56" shape="189.85,210.00 184.16,211.87 180.00,212.49 175.84,211.87 170.15,210.00"/>
    </edge>
    <edge id=":r2_0" function="internal">
        <lane id=":r2_0_0" index="0" speed="7.36" length="8.77" shape="146.67,190.03 145.58,187.74 144.17,186.11 142.43,185.13 140.38,184.80"/>
        <lane id=":r2_0_1" index="1" speed="8.18" length="11.00" shape="146.67,190.03 145.16,186.34 143.60,183.71 142.01,182.13 140.38,181.60"/>
    </edge>
    <edge id=":r2_2" function="internal">
        <lane id=":r2_2_0" index="0" speed="10.00" length="20.56" shape="146.67,190.03 144.79,184.24 144.16,180.00 144.79,175.76 146.67,169.97"/>
        <lane id=":r2_2_1" index="1" speed="10.00" length="20.56" shape="150.00,189.85 148.13,184.16 147.51,180.00 148.13,175.84 150.00,170.15"/>
    </edge>
    <edge id=":r2_4" function="internal">
        <lane id=":r2_4_0" index="0" speed="7.36" length="8.77" shape="140.38,175.20 142.43,174.87 144.17,173.89 145.58,172.26 146.67,169.97"/>
        <lane id=":r2_4_1" index="1" speed="9.04" length="13.57" shape="140.38,178.40 143.48,177.88 146.12,176.34 148.29,173.76 150.00,170.15"/>
    </edge>
    <edge id=":r3_0" function="internal">
        <lane id=":r3_0_0" index="0" speed="7.36" length="8.77" shape="184.80,140.38 185.13,142.43 186.11,144.17 187.74,145.58 190.03,146.67"/>
        <lane id=":r3_0_1" index="1" speed="9.04" length="13.57" shape="181.60,140.38 182.12,143.48 183.66,146.12 186.24,148.29 189.85,150.00"/>
    </edge>
    <edge id=":r3_2" function="internal">
        <lane id=":r3_2_0" index="0" speed="7.36" length="8.77" shape="169.97,146.67 172.26,145.58 173.89,144.17 174.87,142.43 175.20,140.38"/>
        <lane id=":r3_2_1" index="1" speed="8.18" length="11.00" shape="169.97,146.67 173.66,145.16 176.29,143.60 177.87,142.01 178.40,140.38"/>
    </edge>
    <edge id=":r3_4" function="internal">
        <lane id=":r3_4_0" index="0" speed="10.00" length="20.56" shape="169.97,146.67 175.76,144.79 180.00,144.16 184.24,144.79 190.03,146.67"/>
        <lane id=":r3_4_1" index="1" speed="10.00" length="20.56" shape="170.15,150.00 175.84,148.13 180.00,147.51 184.16,148.13 189.85,150.00"/>
    </edge>

    <edge id="c0" from="r0" to="r1" priority="-1" shape="210.00,180.00 209.86,182.94 209.42,185.85 208.71,188.71 207.72,191.48 206.46,194.14 204.94,196.67 203.19,199.03 201.21,201.21 199.03,203.19 196.67,204.94 194.14,206.46 191.48,207.72 188.71,208.71 185.85,209.42 182.94,209.86 180.00,210.00">
        <lane id="c0_0" index="0" speed="10.00" length="31.95" shape="213.33,190.03 212.16,193.32 210.70,196.41 208.93,199.34 206.90,202.08 204.61,204.61 202.08,206.90 199.34,208.93 196.41,210.70 193.32,212.16 190.03,213.33"/>
        <lane id="c0_1" index="1" speed="10.00" length="31.95" shape="210.00,189.85 209.20,192.09 207.87,194.90 206.27,197.56 204.43,200.05 202.34,202.34 200.05,204.43 197.56,206.27 194.90,207.87 192.09,209.20 189.85,210.00"/>
    </edge>
    <edge id="c1" from="r1" to="r2" priority="-1" shape="180.00,210.00 177.06,209.86 174.15,209.42 171.29,208.71 168.52,207.72 165.86,206.46 163.33,204.94 160.97,203.19 158.79,201.21 156.81,199.03 155.06,196.67 153.54,194.14 152.28,191.48 151.29,188.71 150.58,185.85 150.14,182.94 150.00,180.00">
        <lane id="c1_0" index="0" speed="10.00" length="31.95" shape="169.97,213.33 166.68,212.16 163.59,210.70 160.66,208.93 157.92,206.90 155.39,204.61 153.10,202.08 151.07,199.34 149.30,196.41 147.84,193.32 146.67,190.03"/>
        <lane id="c1_1" index="1" speed="10.00" length="31.95" shape="170.15,210.00 167.91,209.20 165.10,207.87 162.44,206.27 159.95,204.43 157.66,202.34 155.57,200.05 153.73,197.56 152.13,194.90 150.80,192.09 150.00,189.85"/>
    </edge>
    <edge id="c2" from="r2" to="r3" priority="-1" shape="150.00,180.00 150.14,177.06 150.58,174.15 151.29,171.29 152.28,168.52 153.54,165.86 155.06,163.33 156.81,160.97 158.79,158.79 160.97,156.81 163.33,155.06 165.86,153.54 168.52,152.28 171.29,151.29 174.15,150.58 177.06,150.14 180.00,150.00">
        <lane id="c2_0" index="0" speed="10.00" length="31.95" shape="146.67,169.97 147.84,166.68 149.30,163.59 151.07,160.66 153.10,157.92 155.39,155.39 157.92,153.10 160.66,151.07 163.59,149.30 166.68,147.84 169.97,146.67"/>
        <lane id="c2_1" index="1" speed="10.00" length="31.95" shape="150.00,170.15 150.80,167.91 152.13,165.10 153.73,162.44 155.57,159.95 157.66,157.66 159.95,155.57 162.44,153.73 165.10,152.13 167.91,150.80 170.15,150.00"/>
    </edge>
    <edge id="c3" from="r3" to="r0" priority="-1" shape="180.00,150.00 182.94,150.14 185.85,150.58 188.71,151.29 191.48,152.28 194.14,153.54 196.67,155.06 199.03,156.81 201.21,158.79 203.19,160.97 204.94,163.33 206.46,165.86 207.72,168.52 208.71,171.29 209.42,174.15 209.86,177.06 210.00,180.00">
        <lane id="c3_0" index="0" speed="10.00" length="31.95" shape="190.03,146.67 193.32,147.84 196.41,149.30 199.34,151.07 202.08,153.10 204.61,155.39 206.90,157.92 208.93,160.66 210.70,163.59 212.16,166.68 213.33,169.97"/>
        <lane id="c3_1" index="1" speed="10.00" length="31.95" shape="189.85,150.00 192.09,150.80 194.90,152.13 197.56,153.73 200.05,155.57 202.34,157.66 204.43,159.95 206.27,162.44 207.87,165.10 209.20,167.91 210.00,170.15"/>
    </edge>
    <edge id="in0" from="o0" to="r0" priority="-1">
        <lane id="in0_0" index="0" speed="10.00" length="140.38" shape="360.00,184.80 219.62,184.80"/>
        <lane id="in0_1" index="1" speed="10.00" length="140.38" shape="360.00,181.60 219.62,181.60"/>
    </edge>
    <edge id="in1" from="o1" to="r1" priority="-1">
        <lane id="in1_0" index="0" speed="10.00" length="140.38" shape="175.20,360.00 175.20,219.62"/>
        <lane id="in1_1" index="1" speed="10.00" length="140.38" shape="178.40,360.00 178.40,219.62"/>
    </edge>
    <edge id="in2" from="o2" to="r2" priority="-1">
        <lane id="in2_0" index="0" speed="10.00" length="140.38" shape="0.00,175.20 140.38,175.20"/>
        <lane id="in2_1" index="1" speed="10.00" length="140.38" shape="0.00,178.40 140.38,178.40"/>
    </edge>
    <edge id="in3" from="o3" to="r3" priority="-1">
        <lane id="in3_0" index="0" speed="10.00" length="140.38" shape="184.80,0.00 184.80,140.38"/>
        <lane id="in3_1" index="1" speed="10.00" length="140.38" shape="181.60,0.00 181.60,140.38"/>
    </edge>
    <edge id="out0" from="r0" to="o0" priority="-1">
        <lane id="out0_0" index="0" speed="10.00" length="140.38" shape="219.62,175.20 360.00,175.20"/>
        <lane id="out0_1" index="1" speed="10.00" length="140.38" shape="219.62,178.40 360.00,178.40"/>
    </edge>
    <edge id="out1" from="r1" to="o1" priority="-1">
        <lane id="out1_0" index="0" speed="10.00" length="140.38" shape="184.80,219.62 184.80,360.00"/>
        <lane id="out1_1" index="1" speed="10.00" length="140.38" shape="181.60,219.62 181.60,360.00"/>
    </edge>
    <edge id="out2" from="r2" to="o2" priority="-1">
        <lane id="out2_0" index="0" speed="10.00" length="140.38" shape="140.38,184.80 0.00,184.80"/>
        <lane id="out2_1" index="1" speed="10.00" length="140.38" shape="140.38,181.60 0.00,181.60"/>
    </edge>
    <edge id="out3" from="r3" to="o3" priority="-1">
        <lane id="out3_0" index="0" speed="10.00" length="140.38" shape="175.20,140.38 175.20,0.00"/>
        <lane id="out3_1" index="1" speed="10.00" length="140.38" shape="178.40,140.38 178.40,0.00"/>
    </edge>

    <junction id="o0" type="dead_end" x="360.00" y="180.00" incLanes="out0_0 out0_1" intLanes="" shape="360.00,180.00 360.00,173.60 360.00,180.00"/>
    <junction id="o1" type="dead_end" x="180.00" y="360.00" incLanes="out1_0 out1_1" intLanes="" shape="180.00,360.00 186.40,360.00 180.00,360.00"/>
    <junction id="o2" type="dead_end" x="0.00" y="180.00" incLanes="out2_0 out2_1" intLanes="" shape="0.00,180.00 0.00,186.40 0.00,180.00"/>
    <junction id="o3" type="dead_end" x="180.00" y="0.00" incLanes="out3_0 out3_1" intLanes="" shape="180.00,0.00 173.60,0.00 180.00,0.00"/>
    <junction id="r0" type="priority" x="210.00" y="180.00" incLanes="in0_0 in0_1 c3_0 c3_1" intLanes=":r0_0_0 :r0_0_1 :r0_2_0 :r0_2_1 :r0_4_0 :r0_4_1" shape="219.62,186.40 219.62,173.60 217.44,173.19 216.58,172.67 215.88,171.95 215.34,171.02 214.96,169.89 208.34,170.24 209.70,174.24 210.52,177.34 210.80,180.00 210.52,182.66 209.70,185.76 208.34,189.76 214.96,190.11 215.88,188.05 216.58,187.33 217.44,186.81 218.45,186.50">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>
    <junction id="r1" type="priority" x="180.00" y="210.00" incLanes="in1_0 in1_1 c0_0 c0_1" intLanes=":r1_0_0 :r1_0_1 :r1_2_0 :r1_2_1 :r1_4_0 :r1_4_1" shape="173.60,219.62 186.40,219.62 186.81,217.44 187.33,216.58 188.05,215.88 188.98,215.34 190.11,214.96 189.76,208.34 185.76,209.70 182.66,210.52 180.00,210.80 177.34,210.52 174.24,209.70 170.24,208.34 169.89,214.96 171.95,215.88 172.67,216.58 173.19,217.44 173.50,218.45">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>
    <junction id="r2" type="priority" x="150.00" y="180.00" incLanes="c1_0 c1_1 in2_0 in2_1" intLanes=":r2_0_0 :r2_0_1 :r2_2_0 :r2_2_1 :r2_4_0 :r2_4_1" shape="145.04,190.11 151.66,189.76 150.30,185.76 149.48,182.66 149.20,180.00 149.48,177.34 150.30,174.24 151.66,170.24 145.04,169.89 144.12,171.95 143.42,172.67 142.56,173.19 141.55,173.50 140.38,173.60 140.38,186.40 142.56,186.81 143.42,187.33 144.12,188.05 144.66,188.98">
        <request index="0" response="000000" foes="000000" cont="0"/>
        <request index="1" response="000000" foes="000000" cont="0"/>
        <request index="2" response="000000" foes="110000" cont="0"/>
        <request index="3" response="000000" foes="100000" cont="0"/>
        <request index="4" response="000100" foes="000100" cont="0"/>
        <request index="5" response="001100" foes="001100" cont="0"/>
    </junction>
    <junction id="r3" type="priority" x="180.00" y="150.00" incLanes="in3_0 in3_1 c2_0 c2_1" intLanes=":r3_0_0 :r3_0_1 :r3_2_0 :r3_2_1 :r3_4_0 :r3_4_1" shape="189.76,151.66 190.11,145.04 188.05,144.12 187.33,143.42 186.81,142.56 186.50,141.55 186.40,140.38 173.60,140.38 173.19,142.56 172.67,143.42 171.95,144.12 171.02,144.66 169.89,145.04 170.24,151.66 174.24,150.30 177.34,149.48 180.00,149.20 182.66,149.48 185.76,150.30">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>

    <connection from="c0" to="out1" fromLane="0" toLane="0" via=":r1_2_0" dir="r" state="M"/>
    <connection from="c0" to="out1" fromLane="0" toLane="1" via=":r1_2_1" dir="r" state="M"/>
    <connection from="c0" to="c1" fromLane="0" toLane="0" via=":r1_4_0" dir="s" state="M"/>
    <connection from="c0" to="c1" fromLane="1" toLane="1" via=":r1_4_1" dir="s" state="M"/>
    <connection from="c1" to="out2" fromLane="0" toLane="0" via=":r2_0_0" dir="r" state="M"/>
    <connection from="c1" to="out2" fromLane="0" toLane="1" via=":r2_0_1" dir="r" state="M"/>
    <connection from="c1" to="c2" fromLane="0" toLane="0" via=":r2_2_0" dir="s" state="M"/>
    <connection from="c1" to="c2" fromLane="1" toLane="1" via=":r2_2_1" dir="s" state="M"/>
    <connection from="c2" to="out3" fromLane="0" toLane="0" via=":r3_2_0" dir="r" state="M"/>
    <connection from="c2" to="out3" fromLane="0" toLane="1" via=":r3_2_1" dir="r" state="M"/>
    <connection from="c2" to="c3" fromLane="0" toLane="0" via=":r3_4_0" dir="s" state="M"/>
    <connection from="c2" to="c3" fromLane="1" toLane="1" via=":r3_4_1" dir="s" state="M"/>
    <connection from="c3" to="out0" fromLane="0" toLane="0" via=":r0_2_0" dir="r" state="M"/>
    <connection from="c3" to="out0" fromLane="0" toLane="1" via=":r0_2_1" dir="r" state="M"/>
    <connection from="c3" to="c0" fromLane="0" toLane="0" via=":r0_4_0" dir="s" state="M"/>
    <connection from="c3" to="c0" fromLane="1" toLane="1" via=":r0_4_1" dir="s" state="M"/>
    <connection from="in0" to="c0" fromLane="0" toLane="0" via=":r0_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in0" to="c0" fromLane="1" toLane="1" via=":r0_0_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in1" to="c1" fromLane="0" toLane="0" via=":r1_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in1" to="c1" fromLane="1" toLane="1" via=":r1_0_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in2" to="c2" fromLane="0" toLane="0" via=":r2_4_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in2" to="c2" fromLane="1" toLane="1" via=":r2_4_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in3" to="c3" fromLane="0" toLane="0" via=":r3_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in3" to="c3" fromLane="1" toLane="1" via=":r3_0_1" dir="r" state="m" visibility="9.00"/>

    <connection from=":r0_0" to="c0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_0" to="c0" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r0_2" to="out0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_2" to="out0" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r0_4" to="c0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r0_4" to="c0" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r1_0" to="c1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_0" to="c1" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r1_2" to="out1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_2" to="out1" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r1_4" to="c1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r1_4" to="c1" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_0" to="out2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r2_0" to="out2" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r2_2" to="c2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r2_2" to="c2" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_4" to="c2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r2_4" to="c2" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_0" to="c3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_0" to="c3" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_2" to="out3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_2" to="out3" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_4" to="c3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r3_4" to="c3" fromLane="1" toLane="1" dir="s" state="M"/>

    <roundabout nodes="r0 r1 r2 r3" edges="c0 c1 c2 c3"/>

</net>
