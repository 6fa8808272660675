<?xml version="1.0" encoding="UTF-8"?>
<!-- Demo traffic for opening the merge in sumo-gui: `sumo-gui -c merge.sumocfg`.

     The two vTypes and the two routes are copied verbatim from
     pamerge.sumo.vehicle_types_xml(ScenarioConfig()), the file pamerge loads with -a for every episode
     (tests/test_sumo_net.py checks they stay identical):
       pamerge_agent  driven by pamerge through TraCI/libsumo (speed set every step, safety checks off);
       pamerge_idm    SUMO's IDM with the desired speed v_desired = 15 m/s: the paper's baseline.
     pamerge itself never reads this file: it schedules the vehicles of each episode through TraCI.

     The flows below use pamerge_idm_gui, the IDM type with lane changes switched off (pamerge forbids
     them through TraCI, which a plain sumocfg cannot do). They mirror Table II on average: 16 vehicles
     in the first 100 s, half on route M, the highway ones split over both lanes, departing at the mean
     initial speeds (8.5 m/s on the highway, 6 m/s on the merge road). -->
<routes>
    <vType id="pamerge_agent" length="5.0" width="1.8" speedFactor="1" speedDev="0" sigma="0" minGap="2.5" accel="6" decel="6" emergencyDecel="9" tau="1" maxSpeed="30.0" color="0,0.6,1"/>
    <vType id="pamerge_idm" length="5.0" width="1.8" speedFactor="1" speedDev="0" sigma="0" carFollowModel="IDM" delta="4" minGap="2.5" accel="2.6" decel="4.5" emergencyDecel="9" tau="1" maxSpeed="15.0" color="1,0.8,0"/>
    <route id="HW" edges="hw_in hw_out"/>
    <route id="M" edges="ramp hw_out"/>

    <vType id="pamerge_idm_gui" length="5.0" width="1.8" minGap="2.5" speedFactor="1" speedDev="0" sigma="0" carFollowModel="IDM" accel="2.6" decel="4.5" tau="1.0" maxSpeed="15.0" color="1,0.8,0" lcStrategic="-1" lcCooperative="0" lcSpeedGain="0" lcKeepRight="0"/>
    <flow id="hw_lane0" type="pamerge_idm_gui" route="HW" begin="0" end="100" number="4" departLane="0" departPos="0" departSpeed="8.5" color="0.2,0.4,1"/>
    <flow id="merge" type="pamerge_idm_gui" route="M" begin="3" end="100" number="8" departLane="0" departPos="0" departSpeed="6" color="1,0.4,0.1"/>
    <flow id="hw_lane1" type="pamerge_idm_gui" route="HW" begin="12.5" end="100" number="4" departLane="1" departPos="0" departSpeed="8.5" color="0.2,0.4,1"/>
</routes>
