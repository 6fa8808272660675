<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-12T23:11:25.469642+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="sumo_nets/merge/merge.nod.xml"/>
        <edge-files value="sumo_nets/merge/merge.edg.xml"/>
        <connection-files value="sumo_nets/merge/merge.con.xml"/>
    </input>

    <output>
        <output-file value="sumo_nets/merge/merge.net.xml"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

    <report>
        <no-warnings value="true"/>
    </report>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,-23.25,400.00,4.80" origBoundary="0.00,-23.25,400.00,4.80" projParameter="!"/>

    <edge id=":merge_0" function="internal">
        <lane id=":merge_0_0" index="0" speed="30.00" length="20.36" width="3.20" shape="180.19,-4.18 183.91,-2.98 188.15,-1.61 193.36,-0.47 200.00,-0.00"/>
    </edge>
    <edge id=":merge_1" function="internal">
        <lane id=":merge_1_0" index="0" speed="30.00" length="20.36" width="3.20" shape="179.64,-0.00 200.00,-0.00"/>
        <lane id=":merge_1_1" index="1" speed="30.00" length="20.36" width="3.20" shape="179.64,3.20 200.00,3.20"/>
    </edge>

    <edge id="hw_in" from="hw_start" to="merge" priority="2">
        <lane id="hw_in_0" index="0" speed="30.00" length="179.64" width="3.20" shape="-0.00,-0.00 179.64,-0.00"/>
        <lane id="hw_in_1" index="1" speed="30.00" length="179.64" width="3.20" shape="-0.00,3.20 179.64,3.20"/>
    </edge>
    <edge id="hw_out" from="merge" to="hw_end" priority="2">
        <lane id="hw_out_0" index="0" speed="30.00" length="200.00" width="3.20" shape="200.00,-0.00 400.00,-0.00"/>
        <lane id="hw_out_1" index="1" speed="30.00" length="200.00" width="3.20" shape="200.00,3.20 400.00,3.20"/>
    </edge>
    <edge id="ramp" from="ramp_start" to="merge" priority="1">
        <lane id="ramp_0" index="0" speed="30.00" length="79.65" width="3.20" shape="103.25,-24.80 180.19,-4.18"/>
    </edge>

    <junction id="hw_end" type="dead_end" x="400.00" y="4.80" incLanes="hw_out_0 hw_out_1" intLanes="" shape="400.00,-1.60 400.00,4.80"/>
    <junction id="hw_start" type="dead_end" x="0.00" y="4.80" incLanes="" intLanes="" shape="-0.00,4.80 -0.00,-1.60"/>
    <junction id="merge" type="priority" x="207.52" y="4.80" incLanes="ramp_0 hw_in_0 hw_in_1" intLanes=":merge_0_0 :merge_1_0 :merge_1_1" shape="200.00,4.80 200.00,-1.60 195.78,-1.73 192.69,-2.10 190.17,-2.70 187.68,-3.52 184.67,-4.53 180.60,-5.73 179.77,-2.64 179.64,-1.60 179.64,4.80">
        <request index="0" response="110" foes="110" cont="0"/>
        <request index="1" response="000" foes="001" cont="0"/>
        <request index="2" response="000" foes="001" cont="0"/>
    </junction>
    <junction id="ramp_start" type="dead_end" x="102.84" y="-23.25" incLanes="" intLanes="" shape="102.84,-23.25 103.67,-26.34"/>

    <connection from="hw_in" to="hw_out" fromLane="0" toLane="0" via=":merge_1_0" dir="s" state="M"/>
    <connection from="hw_in" to="hw_out" fromLane="1" toLane="1" via=":merge_1_1" dir="s" state="M"/>
    <connection from="ramp" to="hw_out" fromLane="0" toLane="0" via=":merge_0_0" dir="s" state="m"/>

    <connection from=":merge_0" to="hw_out" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":merge_1" to="hw_out" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":merge_1" to="hw_out" fromLane="1" toLane="1" dir="s" state="M"/>

</net>
