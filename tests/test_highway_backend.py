"""Tests of the highway-env backend (pamerge.highway) on real highway-env, beside real SUMO (libsumo).

Protocol conformance, the path coordinate on hand-built situations, departures and IDM car following
identical to SUMO, exact accelerations, a forced crash, arrivals, determinism, the fuel model against
libsumo, the driving rules on hand-made arrays, and MergeEnv on top (PettingZoo's API test, neighbours).
"""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable

import numpy as np
import pytest

from pamerge.config import ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.highway import HighwaySimulator, fuel_mg_per_s
from pamerge.highway.traffic_rules import (
    AGENT,
    IDM,
    NONE,
    MergeRules,
    insertion_ok,
    leaders,
    merge_permission,
    time_to_cover,
)
from pamerge.scenario import VehicleSpec, sample_vehicles
from pamerge.sim import ROAD_HIGHWAY, ROAD_RAMP, Snapshot
from pamerge.sumo import SumoSimulator, vehicle_types_xml

CFG = ScenarioConfig(n_vehicles=4)
KEEP = 4  # index of 0 m/s^2 in ScenarioConfig.accelerations
Spec = Callable[..., VehicleSpec]


def _drive(sim: object, steps: int, accel: float | None = 0.0) -> list[Snapshot]:
    """``steps`` steps; every present vehicle gets ``accel`` (None: an empty mapping, IDM)."""
    out, snap = [], sim._last  # type: ignore[attr-defined]
    for _ in range(steps):
        cmd = {} if accel is None else {int(i): accel for i in np.flatnonzero(snap.present)}
        snap = sim.step(cmd)  # type: ignore[attr-defined]
        out.append(snap)
    return out


def _first_seen(snaps: list[Snapshot]) -> dict[int, tuple[float, float]]:
    """slot -> (time of first appearance, s; speed then, m/s)."""
    seen: dict[int, tuple[float, float]] = {}
    for snap in snaps:
        for i in np.flatnonzero(snap.present):
            seen.setdefault(int(i), (round(snap.time, 3), float(snap.v[i])))
    return seen


def _assert_same_departures(a: list[Snapshot], b: list[Snapshot]) -> None:
    """Same vehicles at the same steps with the same speeds (SumoSimulator hands SUMO 4 decimals)."""
    fa, fb = _first_seen(a), _first_seen(b)
    assert sorted(fa) == sorted(fb)
    assert {k: t for k, (t, _) in fa.items()} == {k: t for k, (t, _) in fb.items()}
    np.testing.assert_allclose(
        [fb[k][1] for k in sorted(fb)], [fa[k][1] for k in sorted(fa)], atol=5e-5
    )


# -- boundary and protocol -------------------------------------------------------------------------
def test_two_ports_one_base_class_and_the_old_paths() -> None:
    from pamerge.highway import HighwayEnvPort, NativeHighwaySimulator, drawing, road, simulator
    from pamerge.highway.base import render_road
    from pamerge.highway.mirror import HighwaySimulator as Mirror
    from pamerge.highway.mirror_road import MergeRoad
    from pamerge.sim import Drawable

    assert HighwaySimulator is Mirror and issubclass(NativeHighwaySimulator, HighwayEnvPort)
    for port in (HighwaySimulator(CFG), NativeHighwaySimulator(CFG)):
        assert isinstance(port, HighwayEnvPort) and isinstance(port, Drawable)
    # The old module paths, kept for one release.
    assert simulator.HighwaySimulator is HighwaySimulator and road.MergeRoad is MergeRoad
    assert drawing.RoadDrawing is HighwayEnvPort and drawing.render_road is render_road


def test_import_does_not_load_highway_env() -> None:
    code = (
        "import sys, pamerge.highway; print('highway_env' in sys.modules, 'pygame' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.split() == ["False", "False"]


def test_protocol_lifecycle_and_shapes(spec: Spec) -> None:
    sim = HighwaySimulator(CFG)
    vehicles = [spec(0), spec(1, "M"), spec(2, "HW", 1, 0.5), spec(3, "HW", 0, 50.0)]
    snap = sim.start(vehicles, seed=0, controlled=True)
    assert snap.time == 0.0 and not snap.present.any()
    snaps = _drive(sim, 20)
    last = snaps[-1]
    assert math.isclose(last.time, 2.0)
    for name in (
        "present",
        "x",
        "y",
        "v",
        "a",
        "s",
        "road",
        "lane",
        "angle",
        "fuel",
        "arrived",
        "collided",
    ):
        assert getattr(last, name).shape == (4,), name
    assert (
        last.present.dtype == bool
        and last.road.dtype == np.int64
        and isinstance(last.n_collisions, int)
    )
    assert last.present.tolist() == [True, True, True, False]
    assert (last.fuel[:3] > 0).all() and last.fuel[3] == 0.0
    with pytest.raises(ValueError, match="not in the network"):
        sim.step({3: 1.0})
    sim.close()
    sim.close()  # safe twice
    with pytest.raises(RuntimeError, match="start"):
        sim.step({})
    assert not sim.start(vehicles, seed=0, controlled=True).present.any()  # restart
    assert _drive(sim, 1)[0].present[0]


def test_lane_shapes_have_sumo_geometry() -> None:
    shapes = HighwaySimulator(CFG).lane_shapes()  # works before start
    assert set(shapes) == {"hw_0", "hw_1", "ramp_0"}
    np.testing.assert_allclose(shapes["hw_0"][[0, -1]], [[0, 0], [400, 0]])
    np.testing.assert_allclose(shapes["hw_1"][[0, -1]], [[0, 3.2], [400, 3.2]])
    ramp = shapes["ramp_0"]
    np.testing.assert_allclose(ramp[-1], [200, 0])  # joins lane 0 at the merge point
    d = ramp[-1] - ramp[0]
    assert math.isclose(np.hypot(*d), 100.0) and math.isclose(
        math.degrees(math.atan2(d[1], d[0])), 15.0
    )
    assert ramp[0, 1] < 0  # comes in from below


def test_render_one_frame_headless(monkeypatch: pytest.MonkeyPatch, spec: Spec) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    sim = HighwaySimulator(CFG)
    sim.start(
        [spec(0), spec(1, "M"), spec(2, "HW", 1), spec(3, "HW", 0, 3.0)], seed=0, controlled=True
    )
    _drive(sim, 30)
    img = sim.render(width=400, height=80, scaling=2.0)
    assert img.shape == (80, 400, 3) and img.dtype == np.uint8 and img.std() > 0


# -- path coordinate, road, lane -------------------------------------------------------------------
def test_hand_built_situation_s_road_lane(spec: Spec) -> None:
    cfg = ScenarioConfig(n_vehicles=4)
    vehicles = [
        spec(0, "M", speed=25.0),  # will be past the merge
        spec(1, "M", depart=1.0),  # still on the merge road
        spec(2, "HW", 0),  # lane 0, before the merge
        spec(3, "HW", 1),
    ]  # lane 1
    sim = HighwaySimulator(cfg)
    sim.start(vehicles, seed=0, controlled=True)
    snap = _drive(sim, 80)[-1]  # t = 8 s
    assert snap.present.all()
    np.testing.assert_allclose(
        snap.s, [100 + 25 * 7.9, 100 + 10 * 6.9, 10 * 7.9, 10 * 7.9], atol=1e-9
    )
    assert snap.road.tolist() == [ROAD_HIGHWAY, ROAD_RAMP, ROAD_HIGHWAY, ROAD_HIGHWAY]
    assert snap.lane.tolist() == [0, 0, 0, 1]
    # On the highway s = x; on the merge road s = merge_position - (distance still to the merge point).
    np.testing.assert_allclose(snap.x[[0, 2, 3]], snap.s[[0, 2, 3]])
    np.testing.assert_allclose(snap.y[[0, 2, 3]], [0.0, 0.0, 3.2], atol=1e-12)
    to_merge = math.hypot(200 - snap.x[1], 0 - snap.y[1])
    assert math.isclose(200 - to_merge, snap.s[1]) and snap.y[1] < 0
    np.testing.assert_allclose(snap.angle, [0.0, 15.0, 0.0, 0.0], atol=1e-9)


def test_merge_env_neighbours_on_hand_built_situation(spec: Spec) -> None:
    cfg = ScenarioConfig(n_vehicles=4, depart_max=10.0, max_steps=200)
    vehicles = [
        spec(0, "M", speed=25.0),
        spec(1, "M", depart=1.0),
        spec(2, "HW", 0),
        spec(3, "HW", 1),
    ]
    env = MergeEnv(cfg, backend="highway")
    try:
        env.reset(seed=0, options={"vehicles": vehicles})
        frames = []  # (N, 4) newest kinematics after each step
        while env.t < 80:
            _, _, _, _, infos = env.step({a: KEEP for a in env.agents})
            frames.append(env.last_state.frame)
        links = {
            a: (env.agent_name(i["front"]), env.agent_name(i["opposite"])) for a, i in infos.items()
        }
        assert links == {
            "veh00": (None, None),  # past the merge, nobody ahead
            "veh01": ("veh00", "veh02"),  # merge road: ahead through the merge; lane 0
            "veh02": ("veh00", "veh01"),  # lane 0: the merged vehicle ahead; merge road
            "veh03": (None, None),
        }  # lane 1: alone, no opposite
        obs = env.last_state.obs[1]  # S_1 = [own, F (veh00's history), O (veh02's)]
        w1 = cfg.window + 1
        snap = env.last_state.snapshot
        np.testing.assert_allclose(obs[:4], [snap.x[1], snap.y[1], 10.0, 0.0], rtol=1e-6)
        np.testing.assert_allclose(
            obs[4:8], frames[-w1][0], rtol=1e-6
        )  # oldest row of F: w steps ago
        np.testing.assert_allclose(obs[4 + 4 * w1 : 8 + 4 * w1], frames[-w1][2], rtol=1e-6)
    finally:
        env.close()


# -- agreement with SUMO ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 3, 7])
def test_departures_and_kinematics_match_sumo(seed: int) -> None:
    cfg = ScenarioConfig(n_vehicles=16, depart_max=30.0)
    vehicles = sample_vehicles(cfg, np.random.default_rng(seed))
    runs = []
    for sim in (SumoSimulator(cfg), HighwaySimulator(cfg)):
        sim.start(vehicles, seed=seed, controlled=True)
        runs.append(_drive(sim, 350))  # constant speeds: queues at the starts, crashes later
        sim.close()
    sumo, hw = runs
    _assert_same_departures(sumo, hw)  # who departs when, with what speed
    for a, b in zip(sumo, hw):
        assert (a.present == b.present).all() and (a.lane == b.lane).all()
        at_merge = np.abs(a.s - 200.0) < 0.02  # s differs by the 0.01 m below
        assert ((a.road == b.road) | at_merge).all()
        np.testing.assert_allclose(
            b.v, a.v, atol=1e-4
        )  # departure speeds rounded for SUMO (see above)
        np.testing.assert_allclose(b.fuel, a.fuel, atol=0.01)
        np.testing.assert_allclose(
            b.s, a.s, atol=0.015
        )  # and SUMO's merge road is 100.01 m (netconvert)


def test_idm_car_following_matches_sumo(spec: Spec) -> None:
    vehicles = [
        spec(0, "HW", 0, 0.0, 7.0),
        spec(1, "HW", 0, 0.55, 10.0),
        spec(2, "HW", 1, 0.3, 9.0),
        spec(3, "HW", 1, 1.0, 10.0),
    ]
    runs = []
    for sim in (SumoSimulator(CFG), HighwaySimulator(CFG)):
        sim.start(vehicles, seed=0, controlled=False)
        runs.append(_drive(sim, 320, accel=None))
        sim.close()
    _assert_same_departures(*runs)  # IDM's insertion check delays veh01 to 1.9 s
    assert _first_seen(runs[1])[1][0] == 1.9
    for a, b in zip(*runs):
        assert (a.present == b.present).all() and (a.arrived == b.arrived).all()
        np.testing.assert_allclose(b.v, a.v, atol=1e-6)
        np.testing.assert_allclose(b.s, a.s, atol=1e-6)


def test_driver_parameters_match_sumo_vtypes() -> None:
    root = ET.fromstring(vehicle_types_xml(CFG).split("?>", 1)[1])
    types = {t.get("id"): t.attrib for t in root.iter("vType")}
    for params, vtype in ((IDM, types["pamerge_idm"]), (AGENT, types["pamerge_agent"])):
        assert float(vtype["accel"]) == params.accel and float(vtype["decel"]) == params.decel
        assert (
            float(vtype["minGap"]) == params.min_gap and float(vtype.get("tau", 1.0)) == params.tau
        )
    assert types["pamerge_idm"]["carFollowModel"] == "IDM"
    assert float(types["pamerge_idm"]["maxSpeed"]) == CFG.v_desired


def test_fuel_model_matches_sumo() -> None:
    """fuel_mg_per_s against libsumo's getFuelConsumption on a random speed/acceleration profile."""
    cfg = ScenarioConfig(n_vehicles=1)
    sim = SumoSimulator(cfg)
    rng = np.random.default_rng(1)
    vs, accs, fuel = [], [], []
    for _ in range(3):
        snap = sim.start([VehicleSpec(0, "HW", 0, 0.0, 5.0, 5.0)], seed=0, controlled=True)
        snap = sim.step({})
        for _ in range(
            300
        ):  # the discrete actions, small decelerations near the coasting limit, idling
            a = (
                rng.choice([-6, -3, -1, -0.3, -0.15, -0.05, 0.0, 1, 3, 6])
                if rng.random() < 0.7
                else rng.uniform(-1, 1)
            )
            snap = sim.step({0: float(np.clip(a, -snap.v[0] / 0.1, (25 - snap.v[0]) / 0.1))})
            if not snap.present[0]:
                break
            vs.append(snap.v[0]), accs.append(snap.a[0]), fuel.append(snap.fuel[0])
    sim.close()
    fuel = np.array(fuel)
    assert (
        len(fuel) > 600 and (fuel == 0).sum() > 50 and (fuel > 0).sum() > 300
    )  # both regimes covered
    np.testing.assert_allclose(fuel_mg_per_s(vs, accs), fuel, atol=1e-6)
    assert fuel_mg_per_s(0.0, 0.0) == pytest.approx(493.1)  # idling
    assert (
        fuel_mg_per_s(np.array([10.0, 10.0]), np.array([0.0, -6.0])).tolist()[1] == 0.0
    )  # braking


# -- motion, collisions, arrivals ------------------------------------------------------------------
def test_accelerations_applied_exactly(spec: Spec) -> None:
    sim = HighwaySimulator(CFG)
    sim.start(
        [
            spec(0, speed=5.0),
            spec(1, "M", speed=5.0),
            spec(2, "HW", 1, 50.0),
            spec(3, "HW", 0, 50.0),
        ],
        seed=0,
        controlled=True,
    )
    first = _drive(sim, 1)[0]
    snaps = _drive(sim, 10, accel=2.0)
    v = np.array([s.v[:2] for s in snaps])
    np.testing.assert_allclose(v, 5.0 + 0.2 * np.arange(1, 11)[:, None].repeat(2, axis=1))
    np.testing.assert_allclose([s.a[:2] for s in snaps], 2.0)
    # Ballistic position update: s(t) = s0 + v0 t + a t^2 / 2 exactly at the steps.
    np.testing.assert_allclose(snaps[-1].s[:2] - first.s[:2], 5.0 * 1.0 + 2.0 * 1.0**2 / 2)
    braking = _drive(sim, 3, accel=-6.0)  # 7 m/s -> 6.4 -> ... never below 0
    stop = _drive(sim, 20, accel=-6.0)[-1]
    assert stop.v[0] == 0.0 and stop.v[1] == 0.0 and braking[0].a[0] == pytest.approx(-6.0)
    assert stop.fuel[0] == pytest.approx(fuel_mg_per_s(0.0, 0.0))


def test_forced_rear_end_collision(spec: Spec) -> None:
    """A fast vehicle behind a stopped one, both controlled, constant accelerations."""
    sim = HighwaySimulator(ScenarioConfig(n_vehicles=2))
    sim.start([spec(0, speed=10.0), spec(1, depart=3.0, speed=10.0)], seed=0, controlled=True)
    snaps = _drive(sim, 20)
    for _ in range(100):  # veh00 brakes to a stop near x = 27 m,
        snaps.append(
            sim.step({int(i): -6.0 if i == 0 else 0.0 for i in np.flatnonzero(snaps[-1].present)})
        )
    snaps = [s for s in snaps if s.present[1]]  # veh01 drives on at 10 m/s
    hits = [s for s in snaps if s.n_collisions]
    assert hits and hits[0].n_collisions >= 1 and hits[0].collided.tolist() == [True, True]
    before = snaps[snaps.index(hits[0]) - 1]
    assert before.s[1] <= before.s[0] - 5.0 < hits[0].s[1]  # the first overlap is detected at once
    assert all(v.crashed for v in sim._road.road.vehicles)  # highway-env's own flag


def test_collision_in_the_merge_junction(spec: Spec) -> None:
    """A merge-road vehicle and a lane-0 vehicle reaching the merge point together collide."""
    sim = HighwaySimulator(ScenarioConfig(n_vehicles=2))
    sim.start([spec(0, "M", speed=10.0), spec(1, "HW", 0, speed=20.0)], seed=0, controlled=True)
    snaps = _drive(sim, 120)
    hit = next(s for s in snaps if s.n_collisions)
    assert hit.collided.all() and abs(hit.s[0] - hit.s[1]) < 5.0 and 190 < hit.s.mean() < 206


def test_arrival_at_end_of_highway(spec: Spec) -> None:
    sim = HighwaySimulator(ScenarioConfig(n_vehicles=2))
    sim.start([spec(0, speed=10.0), spec(1, "M", speed=10.0)], seed=0, controlled=True)
    snaps = _drive(sim, 420)
    k0 = next(k for k, s in enumerate(snaps) if s.arrived[0])
    k1 = next(k for k, s in enumerate(snaps) if s.arrived[1])
    assert math.isclose(snaps[k0].time, 40.1) and math.isclose(snaps[k1].time, 30.1)  # as in SUMO
    assert snaps[k0 - 1].present[0] and snaps[k0 - 1].s[0] == pytest.approx(399.0)
    assert not snaps[k0].present[0] and snaps[k0].v[0] == 0.0 and snaps[k0 + 1].arrived.sum() == 0
    assert not sim._road.road.vehicles


def test_deterministic(spec: Spec) -> None:
    cfg = ScenarioConfig(n_vehicles=8, depart_max=15.0)
    vehicles = sample_vehicles(cfg, np.random.default_rng(4))
    runs = []
    for _ in range(2):
        sim = HighwaySimulator(cfg)
        sim.start(vehicles, seed=4, controlled=False)
        runs.append(np.array([[s.x, s.y, s.v, s.a, s.fuel] for s in _drive(sim, 300, accel=None)]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_idm_baseline_merges_without_collisions() -> None:
    cfg = ScenarioConfig(n_vehicles=16, depart_max=60.0)
    sim = HighwaySimulator(cfg)
    sim.start(sample_vehicles(cfg, np.random.default_rng(5)), seed=5, controlled=False)
    snaps = _drive(sim, 1300, accel=None)
    assert sum(s.n_collisions for s in snaps) == 0
    assert sum(int(s.arrived.sum()) for s in snaps) == 16
    ramp_v = np.concatenate([s.v[s.present & (s.road == ROAD_RAMP)] for s in snaps])
    assert (
        ramp_v.min() < 5.0 < ramp_v.max() <= cfg.v_desired
    )  # merge-road vehicles slow at the stop line
    with pytest.raises(ValueError, match="empty mapping"):
        sim.step({0: 1.0})


# -- driving rules on hand-made arrays --------------------------------------------------------------
def test_leaders_follow_paths_through_the_merge() -> None:
    rules = MergeRules.for_config(CFG)
    #          ramp   ramp(prio) lane0   lane0(zone) lane0 past  lane1
    s = np.array([150.0, 190.0, 120.0, 193.0, 230.0, 150.0])
    lane = np.array([0, 0, 0, 0, 0, 1])
    ramp = np.array([True, True, False, False, False, False])
    prio = np.array([False, True, False, False, False, False])
    lead, gap = leaders(s, np.full(6, 5.0), np.ones(6, bool), lane, ramp, prio, rules.zone_s)
    # ramp at 150 follows the ramp vehicle at 190; that one the lane-0 vehicle inside the zone (193);
    # lane 0 at 120 follows the merging vehicle holding the right of way (190); lane 1 has nobody.
    assert lead.tolist() == [1, 3, 1, 4, NONE, NONE]
    assert gap[0] == pytest.approx(35.0) and math.isinf(gap[5])
    prio[1] = False  # without the right of way lane 0 ignores it
    lead, _ = leaders(s, np.full(6, 5.0), np.ones(6, bool), lane, ramp, prio, rules.zone_s)
    assert lead[2] == 3


def test_merge_permission_gap_acceptance() -> None:
    rules = MergeRules.for_config(CFG)
    assert 190 < rules.stop_s < 193  # 6.8 m conflict zone + 1 m for 1.8 m wide cars at 15°
    s = np.array([rules.stop_s, 130.0])  # waiting merge-road vehicle; lane-0 vehicle upstream
    args = dict(
        length=np.full(2, 5.0),
        present=np.ones(2, bool),
        lane=np.zeros(2, int),
        ramp=np.array([True, False]),
        accel=IDM.accel,
    )
    # The waiting vehicle needs ~3.1 s to clear the merge point, plus the 1 s time gap.
    far = merge_permission(rules, s, np.array([0.0, 10.0]), **args)  # lane 0 arrives in ~5.0 s: go
    near = merge_permission(
        rules, s, np.array([0.0, 20.0]), **args
    )  # arrives in ~4.7 s (15 m/s): go
    close = merge_permission(rules, s + [0, 20], np.array([0.0, 10.0]), **args)  # in ~3.7 s: wait
    assert (
        far.tolist() == [True, False]
        and near.tolist() == [True, False]
        and close.tolist() == [False, False]
    )
    ahead = merge_permission(
        rules, np.array([rules.stop_s, rules.stop_s + 6.0]), np.zeros(2), **args
    )
    assert not ahead[0]  # a lane-0 vehicle just ahead leaves no room
    upstream = merge_permission(rules, np.array([150.0, 100.0]), np.array([10.0, 10.0]), **args)
    assert not upstream.any()  # too far from the stop line to judge
    t = time_to_cover(np.array([10.0, 100.0]), np.array([0.0, 15.0]), 2.0, 15.0)
    np.testing.assert_allclose(t, [math.sqrt(10.0), 100 / 15])


def test_insertion_rules_match_sumo_examples() -> None:
    # libsumo: a 10 m/s agent behind a 7 m/s agent enters once the gap reaches 17.4 m, not at 16.7 m.
    assert insertion_ok(AGENT, "krauss", 10.0, 17.4, 7.0, AGENT.decel)
    assert not insertion_ok(AGENT, "krauss", 10.0, 16.7, 7.0, AGENT.decel)
    # libsumo, IDM: 10 m/s behind 11.015 m/s enters at an 11.38 m gap, not at about 10.3 m.
    assert insertion_ok(IDM, "idm", 10.0, 11.38, 11.015, IDM.decel)
    assert not insertion_ok(IDM, "idm", 10.0, 10.3, 10.9, IDM.decel)
    assert insertion_ok(AGENT, "krauss", 30.0, math.inf, 0.0, AGENT.decel)
    assert not insertion_ok(AGENT, "krauss", 0.0, 2.0, 0.0, AGENT.decel)  # inside minGap
    with pytest.raises(ValueError, match="krauss"):
        insertion_ok(IDM, "wiedemann", 1.0, 10.0, 1.0, 1.0)


# -- MergeEnv on the highway backend ---------------------------------------------------------------
def test_merge_env_idm_baseline_on_highway() -> None:
    env = MergeEnv(
        ScenarioConfig(n_vehicles=6, depart_max=10.0, max_steps=400),
        backend="highway",
        controller="idm",
    )
    try:
        env.reset(seed=2)
        while env.agents:
            env.step({})
        m = env.episode_metrics()
        assert (
            m["collisions"] == 0
            and m["arrivals"] >= 5
            and 5.0 < m["mean_speed"] <= 15.0
            and m["fuel_g"] > 0
        )
    finally:
        env.close()
