"""Tests of pamerge.env.MergeEnv on real SUMO (libsumo, one simulation at a time, and TraCI).

The agent lifecycle, exact accelerations, a forced crash, the IDM baseline,
determinism across runs and across libsumo/TraCI, and the checks on bad actions.
"""

from __future__ import annotations

import gc
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv, episode_end, info_terms
from pamerge.metrics import METRIC_NAMES
from pamerge.reward import TERMS
from pamerge.scenario import VehicleSpec

TINY = PRESETS["tiny"].scenario
KEEP, PLUS_ONE, HARD_BRAKE, FULL_THROTTLE = (
    4,
    5,
    0,
    8,
)  # indices into (-6, -3, -2, -1, 0, 1, 2, 3, 6)


def _run(
    env: MergeEnv, seed: int, policy_seed: int = 0, options: dict | None = None
) -> dict[str, Any]:
    """One episode with seeded random actions; everything the env returned, stacked."""
    rng = np.random.default_rng(policy_seed)
    obs, _ = env.reset(seed=seed, options=options)
    out: dict[str, list] = {
        "obs": [env.last_state.obs.copy()],
        "reward": [],
        "agents": [list(env.agents)],
        "links": [],
    }
    while env.agents:
        _, rewards, _, _, infos = env.step({a: int(rng.integers(0, 9)) for a in env.agents})
        out["obs"].append(env.last_state.obs.copy())
        out["reward"].append(sorted(rewards.items()))
        out["agents"].append(list(env.agents))
        out["links"].append(
            sorted(
                (a, env.agent_name(i["front"]), env.agent_name(i["opposite"]))
                for a, i in infos.items()
            )
        )
    return {**out, "obs": np.array(out["obs"]), "t": env.t, "metrics": env.episode_metrics()}


# -- API (PettingZoo's own test suites: tests/test_pettingzoo_api.py) ------------------------------
def test_spaces_and_state() -> None:
    env = MergeEnv(TINY)
    try:
        assert env.possible_agents == ["veh00", "veh01", "veh02", "veh03"]
        assert env.observation_space("veh00").shape == (84,) and env.action_space("veh02").n == 9
        obs, infos = env.reset(seed=1)
        assert env.agents and set(obs) == set(infos) == set(env.agents)
        assert env.t > 0  # fast-forwarded to the first departure
        for a in env.agents:
            assert obs[a].shape == (84,) and obs[a].dtype == np.float32
            assert set(infos[a]) == {
                "slot",
                "front",
                "opposite",
                "alive",
                *(f"r_{t}" for t in TERMS),
            }
            assert all(isinstance(v, (int, float)) for v in infos[a].values())  # numbers only
        state = env.state()
        assert state.shape == (4 * 84,)
        for i, a in enumerate(env.possible_agents):
            block = state[84 * i : 84 * (i + 1)]
            np.testing.assert_array_equal(block, obs[a] if a in obs else np.zeros(84, np.float32))
    finally:
        env.close()


def test_step_before_reset_and_bad_reset_options(spec: Callable[..., VehicleSpec]) -> None:
    env = MergeEnv(TINY)
    try:
        with pytest.raises(RuntimeError, match="call reset"):
            env.step({})
        with pytest.raises(ValueError, match="one VehicleSpec per slot 0..3"):
            env.reset(seed=0, options={"vehicles": [spec(0), spec(1)]})
        with pytest.raises(ValueError, match="route must be"):
            env.reset(seed=0, options={"vehicles": [spec(0), spec(1, "M", 1), spec(2), spec(3)]})
        with pytest.raises(ValueError, match="speed in"):
            env.reset(
                seed=0, options={"vehicles": [spec(0), spec(1), spec(2), spec(3, speed=31.0)]}
            )
        with pytest.warns(UserWarning, match="reset options \\['vehicle'\\] are unknown"):
            env.reset(seed=0, options={"vehicle": []})
    finally:
        env.close()


@pytest.mark.parametrize(
    "action, match",
    [
        (9, "action 9 for veh"),
        (-1, "action -1 for veh"),
        (2.0, "action 2.0"),
        (True, "action True"),
        ("3", "action '3'"),
        (np.array([3]), "action array"),
    ],
)
def test_bad_action_is_rejected(action: object, match: str) -> None:
    env = MergeEnv(TINY)
    try:
        env.reset(seed=0)
        agent = env.agents[0]
        with pytest.raises(ValueError, match=match):
            env.step({agent: action})
        with pytest.raises(ValueError, match="unknown agent 'veh99'"):
            env.step({"veh99": 0})
        env.step({agent: np.int64(3)})  # numpy integers are fine
        env.step({agent: np.array(3)})
    finally:
        env.close()


# -- lifecycle -------------------------------------------------------------------------------------
def test_agents_appear_at_departure_and_leave_on_arrival(spec: Callable[..., VehicleSpec]) -> None:
    """veh00 drives 400 m at 20 m/s and arrives first; veh01 departs at 3 s on lane 1 and arrives later."""
    env = MergeEnv(ScenarioConfig(n_vehicles=2, max_steps=1000))
    try:
        _, _ = env.reset(
            seed=0,
            options={"vehicles": [spec(0, speed=20.0), spec(1, lane=1, depart=3.0, speed=15.0)]},
        )
        assert env.agents == ["veh00"]
        arrivals = {}
        while env.agents:
            before = list(env.agents)
            _, rewards, term, trunc, infos = env.step({a: KEEP for a in env.agents})
            assert set(rewards) == set(term) == set(trunc) == set(infos) >= set(before)
            for a in term:
                if term[a]:
                    arrivals[a] = env.t
                    assert a not in env.agents and not trunc[a]
                    assert infos[a]["r_goal"] == 1.0
        assert env.last_state.snapshot.time == pytest.approx(env.t * 0.1)
        # 400 m at 20 m/s from t = 0, and at 15 m/s from t = 3 s (insertion a step or two late is fine).
        assert arrivals["veh00"] == pytest.approx(200, abs=3) and arrivals[
            "veh01"
        ] == pytest.approx(30 + 267, abs=3)
        metrics = env.episode_metrics()
        assert metrics["arrivals"] == 2 and metrics["r_goal"] == 2.0 and metrics["collisions"] == 0
    finally:
        env.close()


def test_arrival_followed_by_an_empty_network(spec: Callable[..., VehicleSpec]) -> None:
    """veh00 arrives at t = 20 s and veh01 departs at 30 s: the env fast-forwards over the empty 10 s
    in the same step() call, and veh00 must still be reported terminated (and gone from agents)."""
    env = MergeEnv(ScenarioConfig(n_vehicles=2, max_steps=1000))
    try:
        env.reset(
            seed=0,
            options={"vehicles": [spec(0, speed=20.0), spec(1, lane=1, depart=30.0, speed=20.0)]},
        )
        gap = None
        while env.agents:
            t0 = env.t
            _, _, term, trunc, infos = env.step({a: KEEP for a in env.agents})
            if env.t - t0 > 1:
                gap = (env.t - t0, term, list(env.agents), infos["veh00"]["r_goal"])
        assert gap is not None
        steps, term, agents, goal = gap
        assert (
            steps > 90
            and term == {"veh00": True, "veh01": False}
            and agents == ["veh01"]
            and goal == 1.0
        )
        assert env.episode_metrics()["arrivals"] == 2
    finally:
        env.close()


def test_truncation_at_max_steps() -> None:
    env = MergeEnv(TINY)  # 200 steps: nobody can drive 400 m yet
    try:
        env.reset(seed=4)
        term = trunc = {}
        while env.agents:
            _, _, term, trunc, _ = env.step({a: KEEP for a in env.agents})
        assert env.t == TINY.max_steps
        assert trunc and all(trunc.values()) and not any(term.values())
    finally:
        env.close()


# -- the episode-end rule -------------------------------------------------------------------------
def test_episode_end_rule() -> None:
    """Collision: everyone terminated; arrival: that agent terminated; time limit: truncated unless
    terminated; everyone gone before the limit: terminated."""
    arrived = np.array([True, False, False])

    def ends(collided: bool, at_limit: bool, nobody_left: bool, left: Any = False) -> tuple:
        term, trunc = episode_end(collided, at_limit, nobody_left, left)
        return np.asarray(term).tolist(), np.asarray(trunc).tolist()

    # Nothing happened: nobody is done; an arrival ends only that agent.
    assert ends(False, False, False) == (False, False)
    assert ends(False, False, False, arrived) == ([True, False, False], [False] * 3)
    # A collision ends the episode for everyone, also at the time limit (terminated beats truncated).
    assert ends(True, False, True) == (True, False)
    assert ends(True, False, True, arrived) == ([True] * 3, [False] * 3)
    assert ends(True, True, True, arrived) == ([True] * 3, [False] * 3)
    # The time limit truncates whoever is not terminated: an agent arriving in the last step is not.
    assert ends(False, True, True) == (False, True)
    assert ends(False, True, True, arrived) == ([True, False, False], [False, True, True])
    # Everyone gone (arrived, nobody still to come) before the limit: the episode terminates.
    assert ends(False, False, True) == (True, False)
    assert ends(False, False, True, np.ones(3, bool)) == ([True] * 3, [False] * 3)
    # Shapes: one flag per slot for an (N,) array, one flag for the episode.
    term, trunc = episode_end(False, True, True, np.zeros(5, bool))
    assert term.shape == trunc.shape == (5,) and term.dtype == trunc.dtype == bool
    assert np.ndim(episode_end(False, False, False)[0]) == 0


@pytest.mark.parametrize("pad_absent", [False, True])
def test_every_step_follows_the_end_rule(pad_absent: bool) -> None:
    """Random episodes on the highway-env mirror (collisions, arrivals, the time limit): the SlotState
    and the per-agent dicts agree with the rule and with each other, and every agent ends exactly once."""
    cfg = ScenarioConfig(n_vehicles=4, depart_max=6.0, max_steps=260)
    env = MergeEnv(cfg, backend="highway", pad_absent=pad_absent)
    seen = set()
    try:
        for seed in range(6):
            rng = np.random.default_rng(seed)
            env.reset(seed=seed)
            done: set[str] = set()
            while env.agents:
                before = set(env.agents)
                _, _, term, trunc, _ = env.step({a: int(rng.integers(0, 9)) for a in env.agents})
                st = env.last_state
                over, collided, at_limit = not env.agents, st.collisions > 0, st.t >= cfg.max_steps
                assert st.done == over and not (st.terminated and st.truncated)
                assert st.terminated == (collided or (over and not at_limit))
                assert st.truncated == (over and at_limit and not collided)
                for a in set(term) - done:
                    arrived = bool(st.arrived[env.slot(a)])
                    if a in before or not pad_absent:
                        assert term[a] == (collided or arrived)
                        assert trunc[a] == (at_limit and not term[a])
                    assert not (term[a] and trunc[a])
                    if term[a] or trunc[a]:
                        done.add(a)
                        assert a not in env.agents
                if over:  # every agent of the episode has ended (every possible agent when padded)
                    ended = set(env.possible_agents) if pad_absent else set(term)
                    assert done >= ended
                    seen.add("collision" if collided else "limit" if at_limit else "all gone")
    finally:
        env.close()
    assert {"collision", "limit"} <= seen  # the seeds reach both ends


# -- dynamics --------------------------------------------------------------------------------------
def test_accelerations_are_applied_exactly(spec: Callable[..., VehicleSpec]) -> None:
    env = MergeEnv(ScenarioConfig(n_vehicles=2, depart_max=10.0, max_steps=500))
    try:
        env.reset(seed=0, options={"vehicles": [spec(0, speed=10.0), spec(1, lane=1, speed=0.5)]})
        v0 = env.last_state.snapshot.v.copy()
        for k in range(1, 31):
            env.step({"veh00": PLUS_ONE, "veh01": HARD_BRAKE})
            assert env.last_state.snapshot.v[0] == pytest.approx(
                v0[0] + 0.1 * k, abs=1e-6
            )  # +1 m/s^2 for k steps
            assert env.last_state.snapshot.a[0] == pytest.approx(1.0, abs=1e-6)
            assert env.last_state.obs[0, 2:4] == pytest.approx([v0[0] + 0.1 * k, 1.0], abs=1e-5)
            # -6 m/s^2 from 0.5 m/s: clipped to -5 m/s^2 for one step, then 0; never below 0 m/s.
            assert env.last_state.snapshot.v[1] == 0.0 and env.last_state.snapshot.a[
                1
            ] == pytest.approx(-5.0 if k == 1 else 0.0)
        # Commanded speeds are capped at v_max: +6 m/s^2 from 29.5 m/s gives exactly 30 m/s.
        env.reset(seed=0, options={"vehicles": [spec(0, speed=29.5), spec(1, lane=1)]})
        env.step({"veh00": FULL_THROTTLE})
        assert env.last_state.snapshot.v[0] == pytest.approx(30.0, abs=1e-9)
    finally:
        env.close()


def test_forced_rear_end_collision_ends_the_episode(spec: Callable[..., VehicleSpec]) -> None:
    """A slow leader brakes hard (index 0) while a fast follower in its lane floors it (index 8)."""
    env = MergeEnv(ScenarioConfig(n_vehicles=2, max_steps=1000))
    try:
        env.reset(
            seed=0, options={"vehicles": [spec(0, speed=5.0), spec(1, depart=3.0, speed=10.0)]}
        )
        term: dict[str, bool] = {}
        for _ in range(300):
            both = len(env.agents) == 2
            actions = (
                {"veh00": HARD_BRAKE, "veh01": FULL_THROTTLE}
                if both
                else {a: KEEP for a in env.agents}
            )
            _, rewards, term, trunc, infos = env.step(actions)
            if not env.agents:
                break
        n = env.last_state.snapshot.n_collisions
        assert n == 1 and env.last_state.snapshot.collided.all()
        assert env.agents == [] and set(term) == {"veh00", "veh01"}
        assert all(term.values()) and not any(trunc.values())
        for a in term:
            assert infos[a]["r_collision"] == -40.0 * n
            assert rewards[a] == pytest.approx(sum(info_terms(infos[a]).values()))
        assert (
            env.episode_metrics()["collisions"] == 1
            and env.episode_metrics()["r_collision"] == -40.0
        )
        assert env.t < 300
    finally:
        env.close()


def test_collision_inside_the_merge_junction_is_detected(spec: Callable[..., VehicleSpec]) -> None:
    """A lane-0 vehicle and a merge-road vehicle reach the merge point together (both 20 m/s)."""
    env = MergeEnv(ScenarioConfig(n_vehicles=2, depart_max=10.0, max_steps=400))
    try:
        env.reset(
            seed=0,
            options={"vehicles": [spec(0, speed=20.0), spec(1, "M", depart=5.0, speed=20.0)]},
        )
        while env.agents:
            _, _, term, _, infos = env.step({a: KEEP for a in env.agents})
        assert env.last_state.snapshot.n_collisions == 1 and all(term.values())
        assert infos["veh00"]["r_collision"] == -40.0
        assert (
            env.last_state.snapshot.s < env.scenario.merge_position
        ).all()  # inside the junction, before the merge point
        assert env.t < 120
    finally:
        env.close()


def test_second_libsumo_simulation_takes_over_with_a_clear_error() -> None:
    first, second = MergeEnv(TINY), MergeEnv(TINY)
    try:
        first.reset(seed=0)
        second.reset(seed=0)  # libsumo runs one simulation per process: this closes the first
        second.step({a: KEEP for a in second.agents})
        with pytest.raises(RuntimeError, match="another libsumo simulation started"):
            first.step({a: KEEP for a in first.agents})
        first.reset(seed=0)  # ... and the first can take it back
        first.step({a: KEEP for a in first.agents})
    finally:
        first.close()
        second.close()


# -- the IDM baseline ------------------------------------------------------------------------------
def test_idm_baseline_runs_a_full_episode() -> None:
    """PettingZoo's API test sends an action for every agent, which IDM refuses: the same checks by hand."""
    env = MergeEnv(TINY, controller="idm")
    try:
        env.reset(seed=2)
        with pytest.raises(ValueError, match="controller='idm' drives every vehicle"):
            env.step({env.agents[0]: KEEP})
        env.reset(seed=2)
        seen, finished = set(env.agents), set()
        while env.agents:
            before = set(env.agents)
            obs, rewards, term, trunc, infos = env.step({})
            assert set(obs) == set(rewards) == set(term) == set(trunc) == set(infos) >= before
            assert not finished & set(env.agents)  # nobody comes back
            finished |= {a for a in term if term[a] or trunc[a]}
            seen |= set(env.agents)
        assert finished == seen == set(env.possible_agents)
        m = env.episode_metrics()
        assert list(m) == list(METRIC_NAMES)
        assert m["reward"] == pytest.approx(sum(m[k] for k in METRIC_NAMES if k.startswith("r_")))
        assert (
            0 < m["mean_speed_ramp"] <= TINY.v_desired + 1e-6
            and 0 < m["mean_speed_highway"] <= TINY.v_desired + 1e-6
        )
        assert m["fuel_g"] > 0 and m["waiting_time"] >= 0 and m["steps"] > 0
        assert m["r_collision"] == -40.0 * m["collisions"] and 0 <= m["arrivals"] <= 4
    finally:
        env.close()


def test_idm_vehicles_reach_the_end() -> None:
    """Long enough for every IDM vehicle to drive 400 m: arrivals and goal rewards are counted."""
    env = MergeEnv(ScenarioConfig(n_vehicles=4, depart_max=10.0, max_steps=800), controller="idm")
    try:
        env.reset(seed=2)
        while env.agents:
            env.step({})
        m = env.episode_metrics()
        assert m["collisions"] == 0 and m["arrivals"] == 4 and m["r_goal"] == 4.0
        assert m["mean_speed"] > 8.0  # IDM accelerates from the initial speeds towards 15 m/s
    finally:
        env.close()


# -- determinism -----------------------------------------------------------------------------------
def test_same_seed_same_episode_other_seed_other_episode() -> None:
    env = MergeEnv(TINY)
    try:
        a, b, c = _run(env, seed=11), _run(env, seed=11), _run(env, seed=12)
    finally:
        env.close()
    other = MergeEnv(TINY)  # a fresh env (and a fresh SUMO) gives the same episode too
    try:
        d = _run(other, seed=11)
    finally:
        other.close()
    for run in (b, d):
        np.testing.assert_array_equal(run["obs"], a["obs"])
        assert (
            run["reward"] == a["reward"]
            and run["links"] == a["links"]
            and run["metrics"] == a["metrics"]
        )
    assert c["obs"].shape != a["obs"].shape or not np.array_equal(c["obs"], a["obs"])


def test_libsumo_and_traci_give_identical_episodes() -> None:
    runs = []
    for connection in (
        "libsumo",
        "traci",
    ):  # one after the other: libsumo runs one simulation at a time
        env = MergeEnv(TINY, connection=connection)
        try:
            runs.append(_run(env, seed=5, policy_seed=1))
        finally:
            env.close()
    lib, tra = runs
    np.testing.assert_array_equal(lib["obs"], tra["obs"])
    assert (
        lib["reward"] == tra["reward"]
        and lib["links"] == tra["links"]
        and lib["agents"] == tra["agents"]
    )
    assert lib["metrics"] == tra["metrics"]


# -- the end of an episode, atomic resets, numeric infos, close() --------------------------------------
@pytest.fixture(scope="module")
def tiny_env() -> MergeEnv:
    """One SUMO env of the tiny scenario for the tests below (a test's own env may take libsumo over:
    each starts with a reset, which restarts it)."""
    e = MergeEnv(TINY)
    yield e
    e.close()


def test_step_after_the_end_raises_and_counts_nothing(tiny_env: MergeEnv) -> None:
    tiny_env.reset(seed=4)
    while tiny_env.agents:
        tiny_env.step({a: KEEP for a in tiny_env.agents})
    t, metrics = tiny_env.t, tiny_env.episode_metrics()
    for _ in range(3):
        with pytest.raises(RuntimeError, match=r"^episode over: call reset\(\)$"):
            tiny_env.step({})
        with pytest.raises(RuntimeError, match=r"^episode over: call reset\(\)$"):
            tiny_env.step_slots(np.full(TINY.n_vehicles, KEEP))
    assert tiny_env.t == t <= TINY.max_steps and tiny_env.episode_metrics() == metrics
    tiny_env.reset(seed=4)  # and reset() starts a new one
    tiny_env.step({a: KEEP for a in tiny_env.agents})


def test_reset_that_is_already_over_warns(spec: Callable) -> None:
    """max_steps (2 s) ends before the only vehicle departs (5 s): said at reset, and step() refuses."""
    e = MergeEnv(ScenarioConfig(n_vehicles=1, depart_max=2.0, max_steps=20))
    try:
        with pytest.warns(
            RuntimeWarning, match=r"episode is over at reset\(\).*first departure at 5 s"
        ):
            e.reset(seed=0, options={"vehicles": [spec(0, depart=5.0)]})
        assert e.agents == [] and e.t == 20
        with pytest.raises(RuntimeError, match="episode over"):
            e.step({})
    finally:
        e.close()


def test_a_refused_reset_does_not_advance_the_seed_sequence() -> None:
    a, b = MergeEnv(TINY, seed=5, backend="highway"), MergeEnv(TINY, seed=5, backend="highway")
    try:
        with pytest.raises(ValueError):
            a.reset(options={"vehicles": "junk"})
        a.reset()
        b.reset()
        assert a.episode_seed == b.episode_seed
    finally:
        a.close()
        b.close()


# -- infos, names, state -------------------------------------------------------------------------------
def test_infos_are_numbers_and_names_come_from_a_method(tiny_env: MergeEnv) -> None:
    _, infos = tiny_env.reset(seed=1)
    for _ in range(60):
        _, _, _, _, infos = tiny_env.step({a: KEEP for a in tiny_env.agents})
    for a, info in infos.items():
        assert set(info) == {"slot", "front", "opposite", "alive", *(f"r_{t}" for t in TERMS)}
        assert all(isinstance(v, (int, float)) for v in info.values())
        assert tiny_env.agent_name(info["slot"]) == a
        assert tiny_env.neighbour_names(a) == (
            tiny_env.agent_name(info["front"]),
            tiny_env.agent_name(info["opposite"]),
        )
    assert tiny_env.agent_name(-1) is None
    assert any(info["front"] >= 0 or info["opposite"] >= 0 for info in infos.values())
    assert tiny_env.state_space.contains(tiny_env.state())


# -- close() -------------------------------------------------------------------------------------------
def test_close_removes_the_sumo_folder_now_without_a_resource_warning() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        e = MergeEnv(TINY)
        folder = Path(e.sim._tmp.name)
        e.reset(seed=0)
        e.close()
        assert not folder.exists()
        e.reset(seed=0)  # a closed env can start again (a fresh folder) ...
        e.step({a: KEEP for a in e.agents})
        e.close()
        e.close()  # ... and closing twice is fine
        del e
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)]
