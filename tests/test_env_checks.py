"""What a user hands ``MergeEnv`` (pamerge.env_checks): every bad value is refused with a one-line
``ValueError`` naming it, before the env changes any state, and the running episode goes on; valid
inputs of any integer type are taken. A reset whose simulator fails to start leaves the env as it was.

Bad inputs are tables, one row per case: calls on a running env, and constructions.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pytest

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.highway import HighwaySimulator
from pamerge.scenario import VehicleSpec
from pamerge.sim import Snapshot

TINY = PRESETS["tiny"].scenario
KEEP = 4  # 0 m/s^2


@pytest.fixture(scope="module")
def env() -> MergeEnv:
    """One SUMO env for the table rows (libsumo runs one simulation per process)."""
    e = MergeEnv(TINY)
    yield e
    e.close()


# -- calls on a running env: one row per bad input -----------------------------------------------------
def _step(actions: Any) -> Callable[[MergeEnv], Any]:
    return lambda e: e.step(actions)


def _act(value: Any) -> Callable[[MergeEnv], Any]:
    return lambda e: e.step({e.agents[0]: value})


def _vehicles(**changed: Any) -> list[VehicleSpec]:
    """TINY's 4 hand-built vehicles, slot 1 with the ``changed`` fields (any type: the checks' input)."""
    specs = [VehicleSpec(i, "HW", 0, float(2 * i), 10.0, 5.0) for i in range(TINY.n_vehicles)]
    fields = {**specs[1].__dict__, **changed}
    specs[1] = VehicleSpec(**fields)
    return specs


def _reset_with(**changed: Any) -> Callable[[MergeEnv], Any]:
    return lambda e: e.reset(seed=9, options={"vehicles": _vehicles(**changed)})


ENV_CASES = [
    # (id, call on a freshly reset env, error, message it must contain)
    ("0-d float array 4.7", _act(np.array(4.7)), ValueError, "action array(4.7) for veh"),
    ("0-d float array -0.5", _act(np.array(-0.5)), ValueError, "action array(-0.5) for veh"),
    ("0-d float array 2.0", _act(np.array(2.0)), ValueError, "must be an integer in [0, 9)"),
    ("0-d bool array", _act(np.array(True)), ValueError, "action array(True) for veh"),
    ("numpy bool", _act(np.bool_(True)), ValueError, "must be an integer in [0, 9)"),
    ("numpy float", _act(np.float32(3.0)), ValueError, "must be an integer in [0, 9)"),
    (
        "actions a list",
        _step([4, 4]),
        ValueError,
        "actions must be a dict {agent: action index}, got list [4, 4]",
    ),
    (
        "actions None",
        _step(None),
        ValueError,
        "actions must be a dict {agent: action index}, got NoneType None",
    ),
    (
        "actions an int",
        _step(4),
        ValueError,
        "actions must be a dict {agent: action index}, got int 4",
    ),
    (
        "step_slots unsigned out of range",
        lambda e: e.step_slots(np.full(TINY.n_vehicles, 9, np.uint8)),
        ValueError,
        "each must be -1 (none) or in [0, 9)",
    ),
    (
        "reset options a string",
        lambda e: e.reset(seed=0, options="vehicles"),
        ValueError,
        "options = 'vehicles' is invalid: must be None or a dict",
    ),
    (
        "reset vehicles junk",
        lambda e: e.reset(seed=9, options={"vehicles": "junk"}),
        ValueError,
        "options['vehicles'] = 'junk' is invalid: must be a list of pamerge.scenario.VehicleSpec",
    ),
    (
        "reset vehicles an int",
        lambda e: e.reset(seed=9, options={"vehicles": 5}),
        ValueError,
        "options['vehicles'] = 5 is invalid",
    ),
    # A vehicle SUMO would refuse half-way through its start (TraCIException), or one that sorts badly.
    ("vehicle depart inf", _reset_with(depart=float("inf")), ValueError, "depart = inf is invalid"),
    ("vehicle depart NaN", _reset_with(depart=float("nan")), ValueError, "depart = nan is invalid"),
    ("vehicle depart a string", _reset_with(depart="1"), ValueError, "depart = '1' is invalid"),
    ("vehicle lane 1.5", _reset_with(lane=1.5), ValueError, "lane = 1.5 is invalid: must be an"),
    ("vehicle lane True", _reset_with(lane=True), ValueError, "lane = True is invalid"),
    ("vehicle slot '0'", _reset_with(slot="1"), ValueError, "slot = '1' is invalid"),
    ("vehicle speed inf", _reset_with(speed=float("inf")), ValueError, "speed = inf is invalid"),
    ("vehicle length None", _reset_with(length=None), ValueError, "length = None is invalid"),
    (
        "reset seed -1",
        lambda e: e.reset(seed=-1),
        ValueError,
        "seed = -1 is invalid: must be an integer",
    ),
    ("reset seed 1.5", lambda e: e.reset(seed=1.5), ValueError, "seed = 1.5 is invalid"),
    (
        "agent_name out of range",
        lambda e: e.agent_name(4),
        ValueError,
        "slot = 4 is invalid: must be an integer in [-1, 4)",
    ),
    (
        "neighbour_names unknown",
        lambda e: e.neighbour_names("car1"),
        ValueError,
        "unknown agent 'car1'",
    ),
    ("slot of an unknown agent", lambda e: e.slot("x"), ValueError, "unknown agent 'x'; agents"),
    ("slot of a list", lambda e: e.slot(["veh00"]), ValueError, "unknown agent ['veh00']"),
]


@pytest.mark.parametrize(
    "call, error, match", [c[1:] for c in ENV_CASES], ids=[c[0] for c in ENV_CASES]
)
def test_bad_env_input_is_refused_and_changes_nothing(
    env: MergeEnv, call: Callable, error: type, match: str
) -> None:
    env.reset(seed=3)
    before = (
        env.episode_seed,
        env.t,
        list(env.agents),
        env.last_state.obs.copy(),
        env.episode_metrics(),
    )
    last = env.last_state
    with pytest.raises(error) as info:
        call(env)
    assert match in str(info.value) and "\n" not in str(info.value)
    assert env.last_state is last
    assert (env.episode_seed, env.t, list(env.agents)) == before[:3]  # nothing moved, nothing reset
    np.testing.assert_array_equal(env.last_state.obs, before[3])
    assert env.episode_metrics() == before[4]
    env.step({a: KEEP for a in env.agents})  # and the episode goes on


@pytest.mark.parametrize(
    "dtype", [np.uint8, np.uint16, np.uint32, np.uint64, np.int8, np.int16, np.int32, np.int64]
)
def test_step_slots_takes_every_integer_dtype(env: MergeEnv, dtype: type) -> None:
    """Valid actions of any integer type are applied (unsigned ones were refused with an
    OverflowError), and give the step the same int64 actions give."""
    actions = np.full(TINY.n_vehicles, KEEP, dtype)
    env.reset(seed=3)
    mine = env.step_slots(actions)
    env.reset(seed=3)
    same = env.step_slots(np.full(TINY.n_vehicles, KEEP, np.int64))
    assert mine.t == same.t and mine.reward == same.reward
    np.testing.assert_array_equal(mine.obs, same.obs)


# -- a simulator that fails in start -------------------------------------------------------------------
class FailingStart:
    """A real highway-env simulator whose ``start`` fails while ``fail`` is set, after loading the
    episode (as SUMO fails after ``libsumo.start`` on a vehicle it refuses)."""

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg, self.inner, self.fail = cfg, HighwaySimulator(cfg), False

    def start(self, vehicles: Sequence[VehicleSpec], seed: int, controlled: bool) -> Snapshot:
        snap = self.inner.start(vehicles, seed, controlled)
        if self.fail:
            raise RuntimeError("the simulator refused the episode")
        return snap

    def step(self, accelerations: Mapping[int, float]) -> Snapshot:
        return self.inner.step(accelerations)

    def lane_shapes(self) -> dict[str, np.ndarray]:
        return self.inner.lane_shapes()

    def close(self) -> None:
        self.inner.close()


@pytest.mark.parametrize("seeded", [True, False], ids=["reset(seed=4)", "reset()"])
def test_a_failed_simulator_start_leaves_the_env_as_it_was(seeded: bool) -> None:
    sim = FailingStart(TINY)
    env = MergeEnv(TINY, simulator=sim, backend="highway", seed=5)
    twin = MergeEnv(TINY, backend="highway", seed=5)  # the same env, whose resets never fail
    try:
        for e in (env, twin):
            e.reset(seed=3)
            for _ in range(5):
                e.step({a: KEEP for a in e.agents})
        before = (env.episode_seed, list(env.agents), env.t, env.vehicles, env.episode_metrics())
        last, stream = env.last_state, env.stream_seed
        sim.fail = True
        with pytest.raises(RuntimeError, match="the simulator refused the episode"):
            env.reset(seed=4) if seeded else env.reset()
        after = (env.episode_seed, list(env.agents), env.t, env.vehicles, env.episode_metrics())
        assert after == before and env.last_state is last and env.stream_seed == stream
        with pytest.raises(RuntimeError, match=r"the last reset\(\) failed \(RuntimeError: the "):
            env.step({a: KEEP for a in env.agents})  # its simulation is stopped: said, not stepped
        sim.fail = False
        env.reset()  # the stream was not advanced by the failed reset
        twin.reset()
        assert env.episode_seed == twin.episode_seed
        env.step({a: KEEP for a in env.agents})
    finally:
        env.close()
        twin.close()


# -- constructions: one row per bad input --------------------------------------------------------------
BUILD_CASES = [
    (
        "a Preset as scenario",
        lambda: MergeEnv(PRESETS["tiny"]),
        "scenario = Preset is invalid: must be a pamerge.config.ScenarioConfig or None; a Preset holds both",
    ),
    (
        "a ScenarioConfig as reward",
        lambda: MergeEnv(TINY, ScenarioConfig()),
        "reward = ScenarioConfig is invalid: must be a pamerge.config.RewardWeights",
    ),
    (
        "seed -1",
        lambda: MergeEnv(TINY, seed=-1),
        "seed = -1 is invalid: must be an integer in [0, 2**64)",
    ),
    (
        "seed 1.5",
        lambda: MergeEnv(TINY, seed=1.5),
        "seed = 1.5 is invalid: must be an integer in [0, 2**64)",
    ),
    ("seed True", lambda: MergeEnv(TINY, seed=True), "seed = True is invalid"),
    (
        "pad_absent not a bool",
        lambda: MergeEnv(TINY, pad_absent="yes"),
        "pad_absent = 'yes' is invalid",
    ),
    (
        "a simulator without the protocol's methods",
        lambda: MergeEnv(TINY, simulator=object()),
        "a pamerge.sim.Simulator has the methods start, step, lane_shapes, close; it lacks start, "
        "step, lane_shapes, close",
    ),
    (
        "a simulator without close",
        lambda: MergeEnv(TINY, simulator=type("NoClose", (), {"start": id, "step": id})()),
        "it lacks lane_shapes, close",
    ),
]


@pytest.mark.parametrize(
    "build, match", [c[1:] for c in BUILD_CASES], ids=[c[0] for c in BUILD_CASES]
)
def test_bad_construction_is_refused_with_the_value_named(build: Callable, match: str) -> None:
    with pytest.raises(ValueError) as info:
        build()
    assert match in str(info.value)
