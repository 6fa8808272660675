"""Replay memory: compact storage that gives back exactly what the environment produced."""

import numpy as np
import pytest

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.policies import RandomPolicy
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout
from pamerge.scenario import VehicleSpec


def _fill(env: MergeEnv, buf: ReplayBuffer, episodes: int, seed: int = 0):
    """Random-policy episodes into ``buf``; returns [(record index, obs, alive, actions, reward, done)]."""
    policy = RandomPolicy(seed, env.scenario.n_actions)
    seen = []
    for ep in range(episodes):
        j = -1
        for step in rollout(env, policy, 100 + ep):
            if j < 0:
                j = buf.add(ep, step.state)
            acts = np.maximum(step.actions, 0)
            buf.set_outcome(j, acts, step.next.reward, step.next.terminated)
            seen.append(
                (
                    j,
                    step.state.obs.copy(),
                    step.state.alive.copy(),
                    acts,
                    step.next.reward,
                    step.next.terminated,
                )
            )
            j = buf.add(ep, step.next)
        seen.append((j, step.next.obs.copy(), step.next.alive.copy(), None, None, None))
    return seen


@pytest.fixture(scope="module")
def env():
    e = MergeEnv(ScenarioConfig(n_vehicles=5, depart_max=15.0, max_steps=150), seed=0)
    yield e
    e.close()


def test_round_trip_equals_env_observations(env):
    buf = ReplayBuffer(10_000, env.scenario.n_vehicles, env.scenario.window)
    seen = _fill(env, buf, episodes=3)
    idx = np.array([s[0] for s in seen])
    rebuilt = buf.observations(idx)
    expected = np.stack([s[1] for s in seen])
    np.testing.assert_array_equal(rebuilt, expected)
    np.testing.assert_array_equal(buf.alive[idx], np.stack([s[2] for s in seen]))
    for j, _, _, acts, r, done in seen:
        if acts is not None:
            np.testing.assert_array_equal(buf.actions[j], acts)
            assert buf.reward[j] == pytest.approx(r, rel=1e-6)
            assert buf.done[j] == done


def test_sample_pairs_consecutive_records_of_one_episode(env):
    buf = ReplayBuffer(10_000, env.scenario.n_vehicles, env.scenario.window)
    seen = _fill(env, buf, episodes=2)
    by_index = {s[0]: s for s in seen}
    batch = buf.sample(64, np.random.default_rng(1))
    # Every sampled obs must be some env observation whose successor is the sampled next_obs.
    pairs = {
        (by_index[j][1].tobytes(), by_index[j + 1][1].tobytes())
        for j in by_index
        if j + 1 in by_index and by_index[j][3] is not None
    }
    for b in range(64):
        assert (batch.obs[b].tobytes(), batch.next_obs[b].tobytes()) in pairs
    assert buf.n_transitions == sum(1 for s in seen if s[3] is not None)


def test_ring_wraps_without_mixing_episodes(env):
    buf = ReplayBuffer(120, env.scenario.n_vehicles, env.scenario.window)
    seen = _fill(env, buf, episodes=3)
    alive_records = [s for s in seen[-100:]]
    idx = np.array([s[0] for s in alive_records])
    np.testing.assert_array_equal(
        buf.observations(idx)[10:], np.stack([s[1] for s in alive_records])[10:]
    )
    assert buf.size == 120


def test_save_load_round_trip(env, tmp_path):
    buf = ReplayBuffer(1_000, env.scenario.n_vehicles, env.scenario.window)
    _fill(env, buf, episodes=1)
    with open(tmp_path / "r.npz", "wb") as fh:
        buf.save(fh)
    back = ReplayBuffer.load(tmp_path / "r.npz")
    idx = np.arange(buf.size)
    np.testing.assert_array_equal(back.observations(idx), buf.observations(idx))
    assert (back.pos, back.size, back.n_transitions) == (buf.pos, buf.size, buf.n_transitions)


def test_paper_capacity_fits_in_1_5_gb():
    sc = PRESETS["paper"].scenario
    buf = ReplayBuffer(1_000, sc.n_vehicles, sc.window)
    per = buf.bytes_per_transition()
    assert per * PRESETS["paper"].train.buffer_size < 1.5e9
    assert per < 400  # about 330 B at N = 16


def test_empty_sample_is_a_clear_error():
    with pytest.raises(ValueError, match="no complete transition"):
        ReplayBuffer(10, 2, 9).sample(4, np.random.default_rng(0))


def test_slots_of_200_vehicles_do_not_wrap():
    """N = 200 needs slot numbers up to 199: stored as int16, read back unchanged (int8 would wrap
    150 to -106). Slots 150-152 drive (150 ahead of 151 on lane 0, 152 on the ramp); the rest depart
    after the episode ends."""
    sc = ScenarioConfig(n_vehicles=200, depart_max=5.0, max_steps=60)
    buf = ReplayBuffer(100, sc.n_vehicles, sc.window, sc.n_actions)
    assert buf.nbr.dtype == np.int16 and buf.actions.dtype == np.int8
    early = {150: ("HW", 0.0), 151: ("HW", 1.5), 152: ("M", 0.0)}
    vehicles = [
        VehicleSpec(
            i, early.get(i, ("HW", 0))[0], 0, early.get(i, ("", 100.0))[1], 10.0, sc.vehicle_length
        )
        for i in range(sc.n_vehicles)
    ]
    env = MergeEnv(sc, seed=0)
    try:
        j, seen = -1, []
        for step in rollout(env, RandomPolicy(0, sc.n_actions), 7, options={"vehicles": vehicles}):
            if j < 0:
                j = buf.add(0, step.state)
            buf.set_outcome(j, np.maximum(step.actions, 0), step.next.reward, step.next.terminated)
            seen.append((j, step.state.obs.copy()))
            j = buf.add(0, step.next)
    finally:
        env.close()
    idx = np.array([k for k, _ in seen])
    assert buf.nbr[idx, 151, 0].max() == 150  # veh151 followed veh150: a slot past int8's range
    np.testing.assert_array_equal(buf.observations(idx), np.stack([o for _, o in seen]))


def test_extend_with_an_episodes_records_is_adding_them_one_by_one():
    sc = PRESETS["tiny"].scenario
    one, blocks = (
        ReplayBuffer(300, sc.n_vehicles, sc.window),
        ReplayBuffer(300, sc.n_vehicles, sc.window),
    )
    env = MergeEnv(sc, seed=0)
    try:
        for ep in range(3):  # 3 episodes into a ring of 300: it wraps
            local, j, k = ReplayBuffer(sc.max_steps + 2, sc.n_vehicles, sc.window), -1, -1
            for step in rollout(env, RandomPolicy(ep), ep):
                j = one.add_step(ep, step, j)
                k = local.add_step(ep, step, k)
            blocks.extend(local.records())
    finally:
        env.close()
    assert (one.pos, one.size, one.n_transitions) == (blocks.pos, blocks.size, blocks.n_transitions)
    for name in ReplayBuffer.FIELDS:
        assert np.array_equal(getattr(one, name), getattr(blocks, name)), name
    idx = np.arange(one.size)
    assert np.array_equal(one.observations(idx), blocks.observations(idx))


@pytest.mark.parametrize("n_agents, n_actions", [(3, 9), (16, 9), (200, 9), (4, 300)])
def test_record_bytes_is_what_a_buffer_allocates(n_agents, n_actions):
    buf = ReplayBuffer(10, n_agents, 4, n_actions)
    assert ReplayBuffer.record_bytes(n_agents, n_actions) == buf.bytes_per_transition()
