"""The array-level step and the one episode loop: ``MergeEnv.step_slots``, ``SlotState``, ``runner``.

Real SUMO (libsumo): the slot-array step must be exactly the PettingZoo step, the episode end is the
env's decision (terminated for a collision or an empty road, truncated at the time limit), and the
runner drives every kind of policy through the same loop.
"""

from __future__ import annotations

import numpy as np
import pytest

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.observation import information_states
from pamerge.policies import IDMPolicy, RandomPolicy
from pamerge.reward import TERMS
from pamerge.runner import rollout, run_episode
from pamerge.scenario import VehicleSpec

TINY = PRESETS["tiny"].scenario
KEEP, FULL_THROTTLE = 4, 8


@pytest.fixture(scope="module")
def env():
    e = MergeEnv(TINY, seed=0)
    yield e
    e.close()


def test_rollout_is_the_pettingzoo_episode_step_for_step(env):
    """The runner over step_slots gives the same observations, rewards and ends as PettingZoo's step."""
    seed = 5
    steps = list(rollout(env, RandomPolicy(11), seed))
    env.reset(seed=seed)
    rng = np.random.default_rng(11)
    for k, step in enumerate(steps):
        assert list(step.state.agents) == env.agents
        np.testing.assert_array_equal(
            step.state.obs[step.state.slots],
            np.stack([env.last_state.obs[env.slot(a)] for a in env.agents]),
        )
        draws = rng.integers(0, 9, size=len(env.agents))  # RandomPolicy's draws, in agents order
        obs, rewards, terminated, truncated, infos = env.step(dict(zip(env.agents, draws.tolist())))
        nxt = step.next
        assert set(rewards.values()) == {nxt.reward} and nxt.reward == pytest.approx(
            sum(nxt.terms.values())
        )
        assert list(nxt.terms) == list(TERMS)
        for a, o in obs.items():
            np.testing.assert_array_equal(o, nxt.obs[env.slot(a)])
        assert nxt.done == (not env.agents) == (k == len(steps) - 1)
        assert (nxt.collisions > 0) == any(
            terminated[a] for a in terminated if not nxt.arrived[env.slot(a)]
        )
    metrics = env.episode_metrics()
    assert metrics["reward"] == pytest.approx(sum(s.next.reward for s in steps))


def test_run_episode_metrics_and_on_step(env):
    seen = []
    m = run_episode(env, RandomPolicy(2), 9, on_step=seen.append)
    assert m["seed"] == 9 and m["collision_free"] == float(m["collisions"] == 0)
    assert m["reward"] == pytest.approx(sum(s.next.reward for s in seen)) and seen[-1].next.done


def _vehicles(cfg: ScenarioConfig, **speeds: float) -> list[VehicleSpec]:
    """Slot 0 on lane 0 at t = 0; slot 1 behind it 3 s later; slot k on lane 1 (out of the way)."""
    return [
        VehicleSpec(0, "HW", 0, 0.0, speeds.get("v0", 5.0), cfg.vehicle_length),
        VehicleSpec(1, "HW", 0, 3.0, speeds.get("v1", 10.0), cfg.vehicle_length),
        *[
            VehicleSpec(k, "HW", 1, 2.0 * k, 10.0, cfg.vehicle_length)
            for k in range(2, cfg.n_vehicles)
        ],
    ]


class _Fixed:
    """Every agent takes ``action``; with ``stop_leader`` slot 0 brakes hard once slot 1 is on the road."""

    controller = "rl"

    def __init__(self, action: int, stop_leader: bool = False) -> None:
        self.action, self.stop_leader = action, stop_leader

    def act(self, state):
        out = np.where(state.acting, self.action, -1)
        if self.stop_leader and state.acting[1]:
            out[0] = 0 if state.acting[0] else -1
        return out


def test_a_collision_terminates_without_bootstrap(env):
    steps = list(
        rollout(
            env, _Fixed(FULL_THROTTLE, stop_leader=True), 0, options={"vehicles": _vehicles(TINY)}
        )
    )
    last = steps[-1].next
    assert last.collisions > 0 and last.terminated and not last.truncated and last.done
    assert last.agents == () and not last.acting.any()
    assert all(not s.next.done for s in steps[:-1])


def test_the_time_limit_truncates(env):
    cfg = ScenarioConfig(n_vehicles=4, depart_max=6.0, max_steps=60)
    short = MergeEnv(cfg, seed=0)
    try:
        steps = list(rollout(short, _Fixed(KEEP), 0, options={"vehicles": _vehicles(cfg)}))
    finally:
        short.close()
    last = steps[-1].next
    assert last.t == 60 and last.truncated and not last.terminated and last.collisions == 0
    assert (
        last.alive.any()
    )  # the final state a truncated episode bootstraps from still has vehicles


def test_everyone_arriving_terminates():
    cfg = ScenarioConfig(n_vehicles=2, depart_max=1.0, max_steps=1000)
    fast = MergeEnv(cfg, seed=0)
    vehicles = [
        VehicleSpec(0, "HW", 0, 0.0, 25.0, cfg.vehicle_length),
        VehicleSpec(1, "HW", 1, 0.0, 25.0, cfg.vehicle_length),
    ]
    try:
        steps = list(rollout(fast, _Fixed(KEEP), 0, options={"vehicles": vehicles}))
    finally:
        fast.close()
    last = steps[-1].next
    assert last.terminated and not last.truncated and last.collisions == 0 and last.t < 1000
    assert sum(s.next.arrived.sum() for s in steps) == 2


def test_idm_policy_runs_through_the_same_loop():
    idm = MergeEnv(TINY, controller="idm", seed=0)
    try:
        steps = list(rollout(idm, IDMPolicy(), 3))
        assert steps and all(s.actions is None for s in steps) and steps[-1].next.done
        with pytest.raises(ValueError, match="needs MergeEnv"):
            next(rollout(idm, RandomPolicy(0), 3))
    finally:
        idm.close()


@pytest.mark.parametrize(
    "actions, message",
    [
        (np.zeros(3, np.int64), r"\(4,\) integer array"),
        (np.zeros(4), r"\(4,\) integer array"),  # floats are not action indices
        (np.full(4, 9), r"each must be -1 \(none\) or in \[0, 9\)"),
        (np.full(4, -2), r"each must be -1"),
        ([[0, 0, 0, 0]], r"\(4,\) integer array"),
    ],
)
def test_step_slots_refuses_bad_arrays(env, actions, message):
    env.reset(seed=1)
    with pytest.raises(ValueError, match=message):
        env.step_slots(actions)


def test_idm_step_slots_takes_no_actions():
    idm = MergeEnv(TINY, controller="idm", seed=0)
    try:
        idm.reset(seed=1)
        with pytest.raises(ValueError, match="drives every vehicle itself"):
            idm.step_slots(np.zeros(4, np.int64))
        assert idm.step_slots(np.full(4, -1)).t == idm.t and idm.step_slots(None).t == idm.t
    finally:
        idm.close()


def test_information_states_batched_equals_one_by_one():
    rng = np.random.default_rng(0)
    kin = rng.normal(size=(3, 2, 5, 4, 4))  # (B1, B2, N, T, F)
    front = rng.integers(-1, 5, size=(3, 2, 5))
    opposite = rng.integers(-1, 5, size=(3, 2, 5))
    batched = information_states(kin, front, opposite)
    assert batched.shape == (3, 2, 5, 4 + 8 * 4) and batched.dtype == np.float32
    for i in range(3):
        for j in range(2):
            one = information_states(kin[i, j], front[i, j], opposite[i, j])
            np.testing.assert_array_equal(batched[i, j], one)
            np.testing.assert_array_equal(one[:, :4], kin[i, j, :, -1].astype(np.float32))
            for n in range(5):
                want = (
                    kin[i, j, front[i, j, n]].reshape(-1) if front[i, j, n] >= 0 else np.zeros(16)
                )
                np.testing.assert_array_equal(one[n, 4:20], want.astype(np.float32))


def test_merge_env_accepts_a_ready_simulator():
    from pamerge.env import make_simulator

    sim = make_simulator(TINY, "highway")
    env = MergeEnv(simulator=sim, backend="highway")
    try:
        assert env.scenario is TINY and env.sim is sim
        steps = list(rollout(env, RandomPolicy(1), 4))
        assert steps and steps[-1].next.done and set(env.lane_shapes()) == set(sim.lane_shapes())
    finally:
        env.close()
    with pytest.raises(ValueError, match="simulator.cfg differs"):
        MergeEnv(ScenarioConfig(n_vehicles=3), simulator=make_simulator(TINY, "highway"))


def test_a_step_carries_what_the_policy_decided(env):
    """The runner hands the policy's Decision on: a learned policy's actions, Q-values and attention
    are those of its network on the state's information states; a bare array is Decision(actions)."""
    import torch

    from pamerge.decision import Decision
    from pamerge.nn import AgentQNetwork
    from pamerge.policies import QMIXPolicy

    preset = PRESETS["tiny"]
    torch.manual_seed(0)
    net = AgentQNetwork(preset.model, TINY.window, TINY.n_actions)
    policy = QMIXPolicy(net, "pa-qmix", preset)
    steps = list(rollout(env, policy, 2))
    assert steps
    for step in steps[:5]:
        d = step.decision
        q = net(torch.from_numpy(step.state.obs)).detach().numpy()  # (N, A): the eager forward
        np.testing.assert_array_equal(d.q, q)
        np.testing.assert_array_equal(d.actions, np.where(step.state.acting, q.argmax(-1), -1))
        assert d.actions.dtype == np.int64 and step.actions is d.actions
        for enc in ("front", "opposite"):
            np.testing.assert_array_equal(d.attention[enc], net.last_attention[enc].numpy())
            assert d.attention[enc].shape == (TINY.n_vehicles, preset.model.n_heads, 10, 10)
    assert all(s.decision.q is None for s in rollout(env, RandomPolicy(0), 2))
    # What a student writes: act() returning the (N,) array, read as Decision(actions).
    plain = list(rollout(env, _Fixed(KEEP), 2))
    assert plain and all(isinstance(s.decision, Decision) for s in plain)
    assert all(s.decision.q is None and s.decision.attention is None for s in plain)
    assert all(s.actions.dtype == np.int64 for s in plain)
    assert Decision.of(None).actions is None and Decision.of(d) is d
