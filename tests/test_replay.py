"""Replay memory: compact storage that gives back exactly what the environment produced."""

import numpy as np
import pytest

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.replay import ReplayBuffer


def _fill(env: MergeEnv, buf: ReplayBuffer, episodes: int, seed: int = 0):
    """Random-policy episodes into ``buf``; returns [(record index, obs, alive, actions, reward, done)]."""
    rng = np.random.default_rng(seed)
    seen = []
    for ep in range(episodes):
        env.reset(seed=100 + ep)
        j = buf.add_record(ep, env.t, env.history.data[:, -1], env.front, env.opposite, env.alive)
        while env.agents:
            obs, alive = env.obs_array.copy(), env.alive.copy()
            acts = np.where(alive, rng.integers(0, 9, size=len(alive)), 0)
            _, rew, *_ = env.step(env.actions_from_slots(acts))
            r = next(iter(rew.values()))
            done = env.snapshot.n_collisions > 0 or (not env.agents and env.t < env.scenario.max_steps)
            buf.set_outcome(j, acts, r, done)
            seen.append((j, obs, alive, acts, r, done))
            j = buf.add_record(ep, env.t, env.history.data[:, -1], env.front, env.opposite, env.alive)
        seen.append((j, env.obs_array.copy(), env.alive.copy(), None, None, None))
    return seen


@pytest.fixture(scope="module")
def env():
    e = MergeEnv(ScenarioConfig(n_vehicles=5, depart_max=20.0, max_steps=150), seed=0)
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
    pairs = {(by_index[j][1].tobytes(), by_index[j + 1][1].tobytes()) for j in by_index if j + 1 in by_index
             and by_index[j][3] is not None}
    for b in range(64):
        assert (batch.obs[b].tobytes(), batch.next_obs[b].tobytes()) in pairs
    assert buf.n_transitions == sum(1 for s in seen if s[3] is not None)


def test_ring_wraps_without_mixing_episodes(env):
    buf = ReplayBuffer(120, env.scenario.n_vehicles, env.scenario.window)
    seen = _fill(env, buf, episodes=3)
    alive_records = [s for s in seen[-100:]]
    idx = np.array([s[0] for s in alive_records])
    np.testing.assert_array_equal(buf.observations(idx)[10:], np.stack([s[1] for s in alive_records])[10:])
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
