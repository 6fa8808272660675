"""Attention focus metrics: hand-built weights with known answers, and a real tiny episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pamerge import analysis
from pamerge.analysis import (
    EpisodeAttention,
    attention_metrics,
    episode_attention_entropy,
    grouped_metrics,
    neighbour_masks,
    newest_weight,
    oldest_weight,
    received_weight,
    relative_entropy,
    situation_labels,
    weight_spread,
)
from pamerge.config import PRESETS
from pamerge.env import MergeEnv
from pamerge.nn import AgentQNetwork
from pamerge.observation import NONE
from pamerge.policies import QMIXPolicy
from pamerge.record import trace_episode

T, H = 10, 2
TINY = PRESETS["tiny"]


def uniform(*lead: int) -> np.ndarray:
    return np.full((*lead, H, T, T), 1.0 / T)


def one_hot(key: int, *lead: int) -> np.ndarray:
    a = np.zeros((*lead, H, T, T))
    a[..., key] = 1.0
    return a


def test_uniform_weights_have_entropy_one_and_give_every_step_one_over_t():
    a = uniform(3)
    assert relative_entropy(a).shape == (3, H) and np.allclose(relative_entropy(a), 1.0)
    assert np.allclose(received_weight(a), 1 / T) and received_weight(a).shape == (3, H, T)
    assert np.allclose(newest_weight(a), 0.1) and np.allclose(oldest_weight(a), 0.1)
    assert np.allclose(weight_spread(a), 0.0)


def test_one_hot_weights_have_entropy_zero_and_put_everything_on_their_step():
    newest, oldest = one_hot(T - 1, 4), one_hot(0, 4)
    assert np.allclose(relative_entropy(newest), 0.0)
    assert np.allclose(newest_weight(newest), 1.0) and np.allclose(oldest_weight(newest), 0.0)
    assert np.allclose(oldest_weight(oldest), 1.0) and np.allclose(newest_weight(oldest), 0.0)
    # half the decisions on the newest step, half on the oldest: each is 0.5 (TV) from the mean
    both = np.concatenate([newest, oldest])
    assert np.allclose(weight_spread(both), 0.5)


def test_known_rows_give_their_closed_form_entropy_per_head():
    a = uniform()
    a[0] = 0.0
    a[0, :, :2] = 0.5  # head 0: two steps at 1/2 each -> log 2 / log T
    got = relative_entropy(a)
    assert np.allclose(got, [np.log(2) / np.log(T), 1.0])
    # the received weight averages over queries: query 0 on the oldest, the other queries uniform
    b = uniform()
    b[1, 0] = one_hot(0)[0, 0]
    assert np.isclose(oldest_weight(b)[1], (1.0 + (T - 1) / T) / T) and np.isclose(
        oldest_weight(b)[0], 1 / T
    )


def test_metrics_bundle_per_head_figures_and_nan_without_decisions():
    m = attention_metrics(np.concatenate([one_hot(T - 1, 2), uniform(2)]))
    assert m.decisions == 4 and m.steps == T
    assert (
        np.allclose(m.entropy, 0.5)
        and np.allclose(m.newest, (1 + 0.1) / 2)
        and np.allclose(m.oldest, 0.05)
    )
    assert "4 decisions" in m.describe()
    empty = attention_metrics(np.zeros((0, H, T, T)))
    assert (
        empty.decisions == 0
        and np.isnan(empty.entropy).all()
        and empty.describe() == "no decisions"
    )


def test_torch_tensors_are_accepted():
    assert np.allclose(relative_entropy(torch.full((H, T, T), 1 / T)), 1.0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.ones((T, T)), r"\(10, 10\) are invalid"),
        (np.ones((H, T, T - 1)), "as many queries as keys"),
        (np.ones((H, 1, 1)), "T >= 2"),
        (-uniform(), ">= 0"),
    ],
)
def test_bad_weights_are_refused_with_their_shape_or_values(bad, message):
    with pytest.raises(ValueError, match=message):
        relative_entropy(bad)


def test_episode_entropy_averages_only_over_agents_that_had_the_neighbour():
    n = 3
    att = {"front": np.concatenate([one_hot(0, 1), uniform(2)]), "opposite": uniform(n)}
    masks = {"front": np.array([True, False, False]), "opposite": np.zeros(n, bool)}
    acc = EpisodeAttention()
    acc.add(att, masks)
    acc.add(None, masks)  # VQMIX: nothing to add
    got = acc.result()
    assert got["attention_entropy_front"] == pytest.approx(0.0) and np.isnan(
        got["attention_entropy_opposite"]
    )
    masks2 = {"front": np.array([False, True, False]), "opposite": np.array([True, True, True])}
    acc.add(att, masks2)  # decision 2: a uniform front row -> mean of 0 and 1
    assert acc.result() == {
        "attention_entropy_front": pytest.approx(0.5),
        "attention_entropy_opposite": pytest.approx(1.0),
    }
    same = episode_attention_entropy(
        [att, None, att],
        [masks["front"], masks["front"], masks2["front"]],
        [masks["opposite"], masks["opposite"], masks2["opposite"]],
    )
    assert same == acc.result()
    with pytest.raises(ValueError, match=r"front mask has shape \(2,\)"):
        acc.add(att, {"front": np.ones(2, bool), "opposite": np.ones(n, bool)})


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_attention_in_an_episode_is_divergence_not_bad_input(value):
    """A network whose weights went NaN in an update gives NaN attention: training must report it as
    divergence (exit 1, "training stopped"), not as invalid input (exit 2)."""
    att = {"front": uniform(2), "opposite": uniform(2)}
    att["opposite"][1, 0, 3, 4] = value
    masks = {"front": np.ones(2, bool), "opposite": np.zeros(2, bool)}
    with pytest.raises(analysis.AttentionDiverged, match="opposite encoder's attention weights"):
        EpisodeAttention().add({k: torch.from_numpy(v) for k, v in att.items()}, masks)
    assert not issubclass(analysis.AttentionDiverged, ValueError)


@pytest.mark.slow
def test_a_diverging_pa_qmix_run_says_training_stopped(tmp_path, capsys):
    from pamerge.cli import main

    argv = ["train", "--preset", "tiny", "--set", "train.lr=20", "--out", str(tmp_path / "run")]
    assert main([*argv, "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("pamerge: training stopped: ") and "diverged" in err, err


@pytest.fixture(scope="module")
def tiny_trace():
    """A real tiny SUMO episode of a fresh PA-QMIX network, with its per-step attention and masks."""
    torch.manual_seed(0)
    agent = AgentQNetwork(TINY.model, TINY.scenario.window, TINY.scenario.n_actions)
    policy = QMIXPolicy(agent, "pa-qmix", TINY)
    env = MergeEnv(TINY.scenario, TINY.reward)
    try:
        trace = trace_episode(policy, env, 3)
    finally:
        env.close()
    return trace


def test_a_real_episode_gives_entropies_in_range_and_groups_by_situation(tiny_trace):
    tr = tiny_trace
    k = tr.steps
    labels = situation_labels(tr)
    assert labels.shape == (k, len(tr.names)) and set(labels[tr.alive[:k]]) <= set(
        analysis.SITUATIONS
    )
    assert (labels[~tr.alive[:k]] == "").all()
    groups = grouped_metrics(tr)
    assert groups and set(groups) <= set(analysis.SITUATIONS)
    for label, per_enc in groups.items():
        for enc, m in per_enc.items():
            if m.decisions:
                assert ((m.entropy > 0) & (m.entropy <= 1 + 1e-9)).all(), (label, enc)
                assert np.all((m.spread >= 0) & (m.spread <= 1))
    # free-driving decisions have no opposite vehicle: no opposite figures there
    if "free" in groups:
        assert groups["free"]["opposite"].decisions == 0
    # grouped by agent, the decisions add up to those that had a front vehicle
    by_agent = grouped_metrics(
        tr, np.where(tr.alive[:k], np.broadcast_to(tr.names, labels.shape), "")
    )
    front_decisions = int((tr.alive[:k] & (tr.front[:k] != NONE)).sum())
    assert sum(g["front"].decisions for g in by_agent.values()) == front_decisions > 0
    with pytest.raises(ValueError, match="labels of shape"):
        grouped_metrics(tr, labels[:-1])


def test_episode_summary_matches_the_trace_metrics(tiny_trace):
    """The per-episode numbers the training log gets equal the grouped figures over all decisions."""
    tr = tiny_trace
    k = tr.steps
    per_step = [{enc: tr.attention[enc][s] for enc in analysis.ENCODERS} for s in range(k)]
    front = [tr.alive[s] & (tr.front[s] != NONE) for s in range(k)]
    opposite = [tr.alive[s] & (tr.opposite[s] != NONE) for s in range(k)]
    got = episode_attention_entropy(per_step, front, opposite)
    everything = grouped_metrics(tr, np.where(tr.alive[:k], "all", ""))["all"]
    for enc in analysis.ENCODERS:
        expect = everything[enc].entropy.mean() if everything[enc].decisions else np.nan
        assert got[f"attention_entropy_{enc}"] == pytest.approx(expect, nan_ok=True)


def test_neighbour_masks_come_from_the_transition():
    env = MergeEnv(TINY.scenario, TINY.reward)
    try:
        env.reset(seed=3)
        state = env.last_state
        for _ in range(400):
            if state.done or (state.front[state.acting] != NONE).any():
                break
            state = env.step_slots(np.where(state.acting, 4, -1))
        masks = neighbour_masks(state)
        assert np.array_equal(masks["front"], state.acting & (state.front != NONE))
        assert np.array_equal(masks["opposite"], state.acting & (state.opposite != NONE))
    finally:
        env.close()


def test_the_shipped_attention_experiments_hold_three_small_seeds_per_option():
    """attention_experiments.json is rebuilt from the shipped runs by experiment_table, seed for seed."""
    import json

    from pamerge.analysis import experiment_table
    from pamerge.pretrained import PRETRAINED_DIR

    shipped = json.loads((PRETRAINED_DIR / "small" / "attention_experiments.json").read_text())
    variants = shipped["variants"]
    assert set(variants) == {"absolute/row", "relative/row", "absolute/window", "absolute/row+pe"}
    for name, v in variants.items():
        assert len(v["seeds"]) >= 3 and v["algo"] == "pa-qmix", name
        for row in v["seeds"].values():
            assert row["eval_episodes"] == shipped["held_out"]["scenarios"] == 100
            assert (PRETRAINED_DIR / row["run"] / "config.json").is_file()
    runs = {
        name: [PRETRAINED_DIR / r["run"] for r in v["seeds"].values()]
        for name, v in variants.items()
    }
    again = experiment_table(runs)  # the entropies again, from the shipped metrics.csv
    for name, v in again["variants"].items():
        assert (
            v["preset"].startswith("small") and v["model"] == variants[name]["model"]
        )  # small, or small+<--set>
        for seed, row in v["seeds"].items():
            for col in ("attention_entropy_front", "attention_entropy_opposite"):
                assert row[col] == pytest.approx(variants[name]["seeds"][seed][col])
