"""Tests of pamerge.observation: who each vehicle looks at, and the layout of S_i(t).

The neighbour rules are checked on hand-made snapshots with known positions (merge point s = 200), the
layout on a hand-filled history, and both once more on a real SUMO run of hand-built vehicles.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pamerge.config import ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.observation import NONE, KinematicHistory, information_states, neighbours
from pamerge.scenario import VehicleSpec
from pamerge.sim import ROAD_HIGHWAY as HW
from pamerge.sim import ROAD_RAMP as RAMP
from pamerge.sim import Snapshot

MERGE = 200.0


def _traffic(make_snapshot: Callable[..., Snapshot], *vehicles: tuple[float, int, int]) -> Snapshot:
    """A snapshot of vehicles given as (s, road, lane); x = s and y = 0, which neighbours() ignores."""
    s, road, lane = zip(*vehicles)
    return make_snapshot(len(vehicles), s=s, x=s, road=road, lane=lane)


def _names(slots: np.ndarray, labels: str) -> str:
    return "".join(labels[k] if k != NONE else "-" for k in slots)


# -- neighbours(): exact cases ---------------------------------------------------------------------
def test_paper_figure_1(make_snapshot: Callable[..., Snapshot]) -> None:
    """Fig. 1: E's front is C and opposite B; B's front C, opposite E; A's front B, opposite E; C, D none."""
    labels = "ABCDEF"
    snap = _traffic(
        make_snapshot,
        (170.0, RAMP, 0),  # A: on the merge road behind B
        (185.0, RAMP, 0),  # B: merging, nothing ahead of it on the merge road
        (230.0, HW, 0),  # C: already past the merge point, lane 0
        (190.0, HW, 1),  # D: alone in lane 1
        (180.0, HW, 0),  # E: lane 0, approaching the merge
        (150.0, HW, 0),
    )  # F: lane 0, behind E
    front, opposite = neighbours(snap, MERGE)
    assert _names(front, labels) == "BC--CE"
    assert _names(opposite, labels) == "EE--BA"


def test_ramp_vehicle_and_lane0_vehicle_are_each_others_opposite(
    make_snapshot: Callable[..., Snapshot],
) -> None:
    snap = _traffic(make_snapshot, (150.0, RAMP, 0), (140.0, HW, 0))
    front, opposite = neighbours(snap, MERGE)
    assert list(opposite) == [1, 0]
    assert list(front) == [
        NONE,
        NONE,
    ]  # the ramp vehicle is ahead in s but not on the lane-0 vehicle's road


def test_lane1_has_no_opposite_and_looks_only_along_lane1(
    make_snapshot: Callable[..., Snapshot],
) -> None:
    snap = _traffic(make_snapshot, (160.0, HW, 1), (180.0, HW, 1), (170.0, HW, 0), (165.0, RAMP, 0))
    front, opposite = neighbours(snap, MERGE)
    assert front[0] == 1 and front[1] == NONE
    assert opposite[0] == NONE and opposite[1] == NONE
    assert opposite[2] == 3 and opposite[3] == 2  # lane 1 never takes part in the merge


def test_front_through_the_merge_point(make_snapshot: Callable[..., Snapshot]) -> None:
    # 0: ramp, empty ahead on the ramp -> front is the last vehicle past the merge (1, not 2).
    # 3: lane 0 before the merge -> the same vehicle 1.
    snap = _traffic(make_snapshot, (190.0, RAMP, 0), (210.0, HW, 0), (260.0, HW, 0), (120.0, HW, 0))
    front, opposite = neighbours(snap, MERGE)
    assert list(front) == [1, 2, NONE, 1]
    assert list(opposite) == [3, NONE, NONE, 0]


def test_ramp_vehicle_ahead_on_the_ramp_comes_first(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = _traffic(make_snapshot, (150.0, RAMP, 0), (180.0, RAMP, 0), (205.0, HW, 0))
    front, _ = neighbours(snap, MERGE)
    assert list(front) == [1, 2, NONE]


def test_merged_ramp_vehicle_is_the_front_of_lane0_and_has_no_opposite(
    make_snapshot: Callable[..., Snapshot],
) -> None:
    # Vehicle 0 came from the ramp and is exactly at the merge point: it counts as merged.
    snap = _traffic(make_snapshot, (MERGE, HW, 0), (195.0, HW, 0), (199.0, RAMP, 0))
    front, opposite = neighbours(snap, MERGE)
    assert front[1] == 0 and front[2] == 0
    assert opposite[0] == NONE and list(opposite[1:]) == [2, 1]


def test_ties_go_to_the_lowest_slot(make_snapshot: Callable[..., Snapshot]) -> None:
    # Ramp vehicle 2 at 150 m; lane-0 vehicles 3 and 1 are both 5 m from it (one ahead, one behind).
    snap = _traffic(make_snapshot, (100.0, HW, 1), (145.0, HW, 0), (150.0, RAMP, 0), (155.0, HW, 0))
    _, opposite = neighbours(snap, MERGE)
    assert opposite[2] == 1
    # Two vehicles at the same distance ahead (overlapping, i.e. crashed): the lower slot is the front.
    snap = _traffic(make_snapshot, (100.0, HW, 0), (130.0, HW, 0), (130.0, HW, 0))
    front, _ = neighbours(snap, MERGE)
    assert front[0] == 1


def test_absent_vehicles_are_nobodys_neighbour(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = _traffic(make_snapshot, (150.0, RAMP, 0), (149.0, HW, 0), (140.0, HW, 0), (145.0, HW, 0))
    snap.present[1] = False
    front, opposite = neighbours(snap, MERGE)
    assert front[1] == NONE and opposite[1] == NONE
    assert opposite[0] == 3 and front[2] == 3 and front[3] == NONE
    empty = Snapshot.empty(3)
    assert (np.concatenate(neighbours(empty, MERGE)) == NONE).all()


# -- information_states(): layout ------------------------------------------------------------------
def _kin(slot: int, t: int) -> np.ndarray:
    """A distinct, recognisable (x, y, v, a) for slot ``slot`` at step ``t``."""
    return np.array([100.0 * slot + t, slot + 0.5, 10.0 + 0.1 * t, -0.01 * t])


def _filled_history(
    make_snapshot: Callable[..., Snapshot], window: int, steps: int, appears: dict[int, int]
) -> tuple[KinematicHistory, Snapshot]:
    """Push ``steps`` snapshots of 3 slots; slot k is present from step ``appears.get(k, 0)`` on."""
    hist = KinematicHistory(3, window)
    snap = make_snapshot(3)
    for t in range(steps):
        kin = np.stack([_kin(k, t) for k in range(3)])
        snap = make_snapshot(
            3,
            present=[t >= appears.get(k, 0) for k in range(3)],
            x=kin[:, 0],
            y=kin[:, 1],
            v=kin[:, 2],
            a=kin[:, 3],
        )
        hist.push(snap)
    return hist, snap


def test_information_state_layout_w9(make_snapshot: Callable[..., Snapshot]) -> None:
    w, steps = 9, 15
    hist, snap = _filled_history(
        make_snapshot, w, steps, appears={2: steps - 4}
    )  # slot 2 exists 4 steps
    front, opposite = np.array([1, NONE, 0]), np.array([2, NONE, NONE])
    obs = information_states(hist.data, front, opposite)
    assert obs.shape == (3, 84) and obs.dtype == np.float32

    t_now = steps - 1
    own, f_rows, o_rows = obs[0, :4], obs[0, 4:44].reshape(w + 1, 4), obs[0, 44:].reshape(w + 1, 4)
    np.testing.assert_allclose(own, _kin(0, t_now), rtol=1e-6)
    # F_0 = slot 1's own last w+1 states, oldest row first (row-major: obs[4:8] is t - w).
    np.testing.assert_allclose(f_rows, [_kin(1, t) for t in range(t_now - w, t_now + 1)], rtol=1e-6)
    np.testing.assert_allclose(obs[0, 4:8], _kin(1, t_now - w), rtol=1e-6)
    np.testing.assert_allclose(
        obs[0, 40:44], obs[1, :4]
    )  # newest F row = the front's own state now
    # O_0 = slot 2, which exists only for the last 4 steps: the 6 older rows are zeros.
    assert (o_rows[:6] == 0).all()
    np.testing.assert_allclose(
        o_rows[6:], [_kin(2, t) for t in range(t_now - 3, t_now + 1)], rtol=1e-6
    )
    # No front and no opposite: zeros after the own state.
    assert (obs[1, 4:] == 0).all() and (obs[2, 44:] == 0).all()


def test_information_state_small_window_and_absent_rows(
    make_snapshot: Callable[..., Snapshot],
) -> None:
    hist, snap = _filled_history(
        make_snapshot, 0, 3, appears={1: 99}
    )  # slot 1 never in the network
    obs = information_states(hist.data, np.array([2, NONE, NONE]), np.array([NONE, NONE, 1]))
    assert obs.shape == (3, 12)
    np.testing.assert_allclose(obs[0], np.r_[_kin(0, 2), _kin(2, 2), np.zeros(4)], rtol=1e-6)
    assert (obs[1] == 0).all()  # an absent slot's whole state is zero


def test_kinematic_history_rolls_and_zeros_absent(make_snapshot: Callable[..., Snapshot]) -> None:
    hist = KinematicHistory(2, window=2)
    for t in range(4):
        hist.push(make_snapshot(2, present=[True, t < 2], x=[t, 10 + t], v=[1.0, 2.0]))
    assert hist.data.shape == (2, 3, 4)
    assert list(hist.data[0, :, 0]) == [1.0, 2.0, 3.0]  # oldest -> newest
    assert list(hist.data[1, :, 0]) == [11.0, 0.0, 0.0]  # gone after step 1
    hist.reset()
    assert (hist.data == 0).all()


def test_history_gathers_the_information_states_of_its_windows(
    make_snapshot: Callable[..., Snapshot],
) -> None:
    """KinematicHistory.information_states (the env's per-step gather) is information_states of its
    windows, bit for bit, whatever the neighbours (none included)."""
    hist, _ = _filled_history(make_snapshot, 9, 15, appears={2: 11})
    for front, opposite in (
        ([1, NONE, 0], [2, NONE, NONE]),
        ([NONE] * 3, [NONE] * 3),
        ([2, 0, 1],) * 2,
    ):
        f, o = np.array(front), np.array(opposite)
        got, want = hist.information_states(f, o), information_states(hist.data, f, o)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


# -- the same rules in a real SUMO run ---------------------------------------------------------------
def test_neighbours_and_history_in_sumo(spec: Callable[..., VehicleSpec]) -> None:
    """Lane-0 vehicle veh00, ramp vehicle veh01, lane-1 veh02 and veh03 behind veh00, all at 10 m/s.

    The ramp starts 100 m ahead of the highway start, so veh01 reaches the merge point (t = 10 s)
    when veh00 is at x = 100: then it becomes veh00's front and nobody has an opposite any more.
    """
    cfg = ScenarioConfig(n_vehicles=4, depart_max=10.0, max_steps=400)
    env = MergeEnv(cfg)
    vehicles = [spec(0, "HW", 0), spec(1, "M", 0), spec(2, "HW", 1), spec(3, "HW", 0, depart=2.0)]
    try:
        _, infos = env.reset(seed=0, options={"vehicles": vehicles})
        own0, own1, before, after, checked = [], [], 0, 0, 0
        while env.t < 130:
            _, _, _, _, infos = env.step({a: 4 for a in env.agents})  # 4: 0 m/s^2, keep the speed
            own0.append(env.last_state.obs[0, :4].copy())
            own1.append(env.last_state.obs[1, :4].copy())
            links = {
                a: (env.agent_name(i["front"]), env.agent_name(i["opposite"]))
                for a, i in infos.items()
            }
            assert links["veh02"] == (None, None)
            if env.last_state.snapshot.s[1] < cfg.merge_position:
                before += 1
                assert links["veh00"] == (None, "veh01") and links["veh01"] == (None, "veh00")
                if "veh03" in links:
                    assert links["veh03"] == ("veh00", "veh01")
                    checked += 1
                    # veh03's F block is veh00's own last 10 states (zeros before veh00 existed).
                    hist = np.zeros((10, 4), np.float32)
                    rows = np.array(own0[-10:])
                    hist[10 - len(rows) :] = rows
                    np.testing.assert_array_equal(env.last_state.obs[3, 4:44].reshape(10, 4), hist)
                    # veh00's O block is veh01's own last 10 states.
                    np.testing.assert_array_equal(
                        env.last_state.obs[0, 44:].reshape(10, 4)[-len(own1[-10:]) :],
                        np.array(own1[-10:]),
                    )
            else:
                after += 1
                assert links["veh00"] == ("veh01", None) and links["veh01"] == (None, None)
                assert links["veh03"] == ("veh00", None)
        assert before > 50 and after > 10 and checked > 50
        assert env.state().shape == (4 * 84,)
        np.testing.assert_array_equal(env.state().reshape(4, 84), env.last_state.obs)
    finally:
        env.close()
