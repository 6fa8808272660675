"""Seeds a vectorising user cannot get wrong: distinct default streams, any seed in [0, 2**64),
unseeded draws always training scenarios; and ``MergeEnv(preset=...)``."""

from __future__ import annotations

import numpy as np
import pytest

from pamerge.config import PRESETS, RewardWeights
from pamerge.env import MergeEnv
from pamerge.scenario import sample_vehicles
from pamerge.seeds import (
    EVAL_SEED_BASE,
    SIM_SEED_LIMIT,
    TRAIN_SEED_LIMIT,
    VALIDATION_SEED_BASE,
    check_seed,
    eval_seeds,
    seed_stream,
    sim_seed,
    stream_seed,
    validation_seeds,
)

TINY = PRESETS["tiny"].scenario


def _seeds(env: MergeEnv, resets: int) -> list[int]:
    out = []
    for _ in range(resets):
        env.reset()
        out.append(env.episode_seed)
    return out


def test_envs_built_alike_draw_different_scenarios_and_the_stream_seed_replays_them() -> None:
    a, b = MergeEnv(TINY, backend="highway"), MergeEnv(TINY, backend="highway")
    try:
        sa, sb = _seeds(a, 3), _seeds(b, 3)
        assert set(sa).isdisjoint(sb)
        c = MergeEnv(TINY, backend="highway", seed=a.stream_seed)
        assert _seeds(c, 3) == sa
        c.close()
    finally:
        a.close()
        b.close()


def test_unseeded_draws_are_training_scenarios() -> None:
    for seed in (0, 1, 2**31, 2**32 - 1, 2**64 - 1):
        draws = [stream_seed(rng) for rng in [seed_stream(seed)] for _ in range(20_000)]
        assert max(draws) < TRAIN_SEED_LIMIT <= EVAL_SEED_BASE
        assert len(set(draws)) > 19_000  # a stream, not a constant
    env = MergeEnv(TINY, backend="highway", seed=2841183792)
    try:
        assert all(s < TRAIN_SEED_LIMIT for s in _seeds(env, 5))
    finally:
        env.close()


def test_a_seeded_reset_restarts_the_stream_and_a_refused_one_does_not() -> None:
    a, b = MergeEnv(TINY, backend="highway", seed=0), MergeEnv(TINY, backend="highway", seed=5)
    try:
        a.reset(seed=5)  # gymnasium's rule: the resets after reset(seed=5) follow seed 5's stream
        assert a.stream_seed == 5 and _seeds(a, 2) == _seeds(b, 2)
        a.reseed(7)  # the same without playing an episode
        ref = MergeEnv(TINY, backend="highway", seed=7)
        with pytest.raises(
            ValueError, match=r"seed = -1 is invalid: must be an integer in \[0, 2\*\*64\)"
        ):
            a.reset(seed=-1)
        with pytest.raises(ValueError, match="seed = 2.5 is invalid"):
            a.reseed(2.5)  # type: ignore[arg-type]
        assert _seeds(a, 2) == _seeds(ref, 2)
        ref.close()
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("seed", [2**31, 2841183792, 2**32 - 1, 2**63, 2**64 - 1, np.uint64(2**40)])
def test_seeds_from_2_31_on_are_accepted(seed: int) -> None:
    assert check_seed(seed) == int(seed)
    assert 0 <= sim_seed(int(seed)) < SIM_SEED_LIMIT and sim_seed(int(seed)) == sim_seed(int(seed))


@pytest.mark.parametrize("seed", [-1, 2**64, 1.0, True, np.bool_(True), "3", None])
def test_other_seeds_are_refused(seed: object) -> None:
    with pytest.raises(
        ValueError, match=r"seed = .* is invalid: must be an integer in \[0, 2\*\*64\)"
    ):
        check_seed(seed)


def test_scenario_seeds_below_2_31_reach_the_simulator_unchanged() -> None:
    for s in [0, 1, TRAIN_SEED_LIMIT - 1, *eval_seeds(3), *validation_seeds(3), SIM_SEED_LIMIT - 1]:
        assert sim_seed(s) == s
    assert VALIDATION_SEED_BASE + len(validation_seeds(147_483_648)) - 1 < SIM_SEED_LIMIT


def test_sumo_plays_a_seed_of_2_32_and_the_scenario_comes_from_the_full_seed() -> None:
    """TorchRL's chain hands out such seeds; SUMO's --seed gets the hashed one."""
    env = MergeEnv(TINY, seed=2**32 + 5)
    try:
        env.reset(seed=2**32 + 5)
        assert env.episode_seed == 2**32 + 5
        assert env.vehicles == sample_vehicles(TINY, np.random.default_rng(2**32 + 5))
        assert env.vehicles != sample_vehicles(TINY, np.random.default_rng(sim_seed(2**32 + 5)))
        env.step({a: 4 for a in env.agents})
        env.reset(seed=EVAL_SEED_BASE + 1)  # an explicit evaluation seed plays as before
        assert env.vehicles == sample_vehicles(TINY, np.random.default_rng(EVAL_SEED_BASE + 1))
    finally:
        env.close()


# -- MergeEnv(preset=...) -------------------------------------------------------------------------
def test_a_preset_gives_the_scenario_and_the_reward() -> None:
    for preset in ("small", PRESETS["tiny"]):
        env = MergeEnv(preset=preset, backend="highway")
        p = PRESETS[preset] if isinstance(preset, str) else preset
        assert env.scenario == p.scenario and env.weights == p.reward
        env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            {"preset": "huge"},
            r"preset = 'huge' is invalid: must be one of \['paper', 'paper-table1', 'small', 'tiny'\]",
        ),
        ({"preset": 3}, "preset = 3 is invalid"),
        ({"preset": "tiny", "scenario": TINY}, "preset and scenario are both given"),
        ({"preset": "tiny", "reward": RewardWeights()}, "preset and reward are both given"),
    ],
)
def test_bad_preset_arguments_are_one_line_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        MergeEnv(backend="highway", **kwargs)
    assert "\n" not in str(err.value)
