"""The encoder's input-representation options: defaults are the paper's, each option does what
its docstring says, and ``pamerge train --set`` carries them into a run that loads back."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from pamerge.analysis import EXPERIMENT_EVAL_METRICS, experiment_markdown, experiment_table
from pamerge.cli import apply_overrides, main
from pamerge.config import ModelConfig, get_preset
from pamerge.nn import (
    AgentQNetwork,
    PartialAttentionEncoder,
    relative_histories,
    split_information_state,
)
from pamerge.nn.attention import WINDOW_STD_FLOOR, sinusoidal_table, window_normalise
from pamerge.policies import load_policy
from pamerge.pretrained import policy_path

WINDOW = 9
T = WINDOW + 1
MODEL = ModelConfig(d_model=16, n_heads=2, ffn_hidden=32, q_hidden=32)

# Q-values of the shipped small seed-0 policies on the input of _reference_obs(), computed with the
# encoder as it was before these options existed (commit 6276bcd; the policies of the ten-seed study's
# `small` preset, shipped after it): the defaults must reproduce them.
REFERENCE_Q = {
    "pa-qmix": [
        [-0.09179, -0.03015, -0.11019, -0.11409, -0.17663, 0.103, 0.53448, 0.12109, 0.04885],
        [-0.14515, 0.04396, -0.11249, -0.13742, -0.20567, 0.0947, 0.51444, 0.09889, -0.05999],
        [0.3132, 0.30576, 0.3419, 0.41765, 0.32679, 0.57995, 0.74929, 0.79308, 0.60406],
    ],
    "vqmix": [
        [-0.77069, 0.29621, 0.25879, 0.43967, -0.03306, 0.01109, 0.63354, 0.19142, 0.16302],
        [-0.7752, 0.28781, 0.29601, 0.47332, 0.14036, 0.1254, 0.64813, 0.22969, 0.2285],
        [-0.35412, 0.09098, 0.60373, 0.62307, 0.6358, 0.27193, 0.70237, 0.26808, -0.005],
    ],
}


def _reference_obs() -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    rows = torch.rand(3, 21, 4, generator=g) * torch.tensor(
        [400.0, 6.0, 15.0, 4.0]
    )  # (B, 1 + 2T, F)
    rows[2, 11:] = 0  # the third agent has no opposite vehicle
    return rows.flatten(-2)  # (B, 84)


def _hist(b: int = 5, seed: int = 0) -> torch.Tensor:
    """Scaled-unit histories ``(B, T, 4)`` that move like vehicles: x grows, v and a vary a little."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(T, dtype=torch.float32)[None, :]
    x = torch.rand(b, 1, generator=g) * 3 + 0.01 * steps * (5 + 10 * torch.rand(b, 1, generator=g))
    y = torch.zeros(b, T)
    v = 1.0 + 0.05 * torch.randn(b, T, generator=g)
    a = 0.2 * torch.randn(b, T, generator=g)
    return torch.stack([x, y, v, a], dim=-1)


def test_defaults_are_the_papers() -> None:
    m = ModelConfig()
    assert (m.history_features, m.history_norm, m.positional_encoding) == ("absolute", "row", False)
    enc = PartialAttentionEncoder(WINDOW, 16, 2, 32)
    assert enc.input_norm is not None and enc.window_stats is None and enc.position is None
    assert [k.split(".")[0] for k in enc.state_dict()] == (
        ["alpha"]
        + ["input_norm"] * 2
        + ["embed"] * 2
        + ["mha"] * 8
        + ["ffn"] * 4
        + ["output_norm"] * 2
    )


@pytest.mark.parametrize("algo", ["pa-qmix", "vqmix"])
def test_shipped_policies_load_and_give_the_same_q_values(algo: str) -> None:
    policy = load_policy(policy_path(algo, seed=0))
    assert (
        policy.preset.model.history_features == "absolute"
        and not policy.preset.model.positional_encoding
    )
    with torch.no_grad():
        q = policy.agent(_reference_obs())
    torch.testing.assert_close(q, torch.tensor(REFERENCE_Q[algo]), atol=2e-5, rtol=0)


def test_default_encoder_is_the_paper_forward_written_out() -> None:
    torch.manual_seed(3)
    enc = PartialAttentionEncoder(WINDOW, 16, 2, 32)
    hist = _hist()
    with torch.no_grad():
        e, attn = enc(hist)
        x = enc.embed(
            torch.nn.functional.layer_norm(hist, (4,), enc.input_norm.weight, enc.input_norm.bias)
        )
        z, a = enc.mha(x)
        pooled = torch.einsum("btd,t->bd", z, enc.alpha)
        want = enc.output_norm(pooled + enc.ffn(pooled))
    torch.testing.assert_close(e, want)
    torch.testing.assert_close(attn, a)


def test_default_networks_draw_the_same_initial_weights_as_before() -> None:
    # The optional modules are created after the paper's ones, so a seed gives the paper's network.
    torch.manual_seed(0)
    default = AgentQNetwork(MODEL, WINDOW)
    torch.manual_seed(0)
    with_pe = AgentQNetwork(
        ModelConfig(d_model=16, n_heads=2, ffn_hidden=32, q_hidden=32, positional_encoding=True),
        WINDOW,
    )
    shared = {k: v for k, v in with_pe.state_dict().items() if "position" not in k}
    assert set(shared) == set(default.state_dict())
    front_keys = [k for k in shared if k.startswith("front.")]
    for k in front_keys:
        torch.testing.assert_close(shared[k], default.state_dict()[k])


def test_relative_histories_subtract_the_ego_state_and_keep_absent_rows_zero() -> None:
    own = torch.tensor([[2.0, 0.0, 1.0, 0.2]])
    hist = _hist(1)
    hist[0, :3] = 0.0  # the neighbour appeared three steps ago
    rel = relative_histories(own, hist)
    assert rel.shape == hist.shape
    assert torch.equal(rel[0, :3], torch.zeros(3, 4))
    torch.testing.assert_close(rel[0, 3:], hist[0, 3:] - own[0])


def test_relative_features_make_the_encoders_blind_to_where_the_pair_is() -> None:
    # Shifting the ego and its neighbours by the same dx changes absolute rows, not relative ones.
    relative = ModelConfig(
        d_model=16, n_heads=2, ffn_hidden=32, q_hidden=32, history_features="relative"
    )
    torch.manual_seed(0)
    nets = {"absolute": AgentQNetwork(MODEL, WINDOW), "relative": AgentQNetwork(relative, WINDOW)}
    nets["relative"].load_state_dict(
        nets["absolute"].state_dict()
    )  # same weights: only the input differs
    obs = _reference_obs()[:2]  # both agents have both neighbours (no all-zero rows)
    shifted = obs.unflatten(-1, (-1, 4)).clone()
    shifted[..., 0] += 37.0  # m, every row's x
    shifted = shifted.flatten(-2)
    with torch.no_grad():
        for name, net in nets.items():
            same = torch.allclose(net.embed(obs)[:, 4:], net.embed(shifted)[:, 4:], atol=1e-5)
            assert same == (name == "relative"), name
        own, front, _ = split_information_state(nets["relative"].scale(obs), WINDOW)
        e_rel, _ = nets["relative"].front(relative_histories(own, front))
        torch.testing.assert_close(nets["relative"].embed(obs)[:, 4 : 4 + 16], e_rel)


def test_window_normalise_standardises_each_feature_over_time_and_is_invertible() -> None:
    hist = _hist()
    rows, stats = window_normalise(hist)
    assert rows.shape == hist.shape and stats.shape == (5, 8)
    torch.testing.assert_close(rows.mean(1), torch.zeros(5, 4), atol=1e-5, rtol=0)
    assert torch.equal(rows[..., 1], torch.zeros(5, T))  # y constant over the window: 0, not noise
    mean, std = stats[:, :4], stats[:, 4:]
    torch.testing.assert_close(
        rows * torch.sqrt(std[:, None] ** 2 + WINDOW_STD_FLOOR**2) + mean[:, None], hist
    )
    # Steady driving (v = 10 m/s, a = 0): x moves 1 m a step, 0.01 in scaled units. Row LayerNorm
    # leaves the ten steps nearly equal; window norm spreads them over about +-1.6.
    steady = torch.stack(
        [2.0 + 0.01 * torch.arange(T), torch.zeros(T), torch.ones(T), torch.zeros(T)], -1
    )[None]
    row_ln = torch.nn.functional.layer_norm(steady, (4,))
    assert row_ln.std(1).max() < 0.02 and window_normalise(steady)[0][..., 0].std(1) > 0.9
    zero_rows, zero_stats = window_normalise(torch.zeros(2, T, 4))
    assert not zero_rows.any() and not zero_stats.any()


def test_window_norm_changes_the_encoder_modules() -> None:
    enc = PartialAttentionEncoder(WINDOW, 16, 2, 32, history_norm="window")
    assert enc.input_norm is None and enc.window_stats is not None
    assert enc.window_stats.in_features == 8 and enc.window_stats.out_features == 16
    e, attn = enc(_hist())
    assert e.shape == (5, 16) and attn.shape == (5, 2, T, T)


@pytest.mark.parametrize("pe", [False, True])
def test_positional_encoding_breaks_permutation_equivariance(pe: bool) -> None:
    torch.manual_seed(1)
    enc = PartialAttentionEncoder(WINDOW, 16, 2, 32, positional_encoding=pe)
    assert enc.positional_encoding is pe and (enc.position is not None) is pe
    if pe:
        torch.testing.assert_close(enc.position.detach(), sinusoidal_table(T, 16))
        assert enc.position.requires_grad
    hist = _hist()
    perm = torch.randperm(T)
    with torch.no_grad():
        _, a = enc(hist)
        _, a_perm = enc(hist[:, perm])
    equivariant = torch.allclose(a_perm, a[:, :, perm][:, :, :, perm], atol=1e-6)
    assert equivariant is (not pe)


def test_sinusoidal_table_shape_and_range() -> None:
    table = sinusoidal_table(T, 16)
    assert table.shape == (T, 16) and table.abs().max() <= 1.0
    assert torch.equal(table[0, 0::2], torch.zeros(8)) and torch.equal(
        table[0, 1::2], torch.ones(8)
    )
    assert sinusoidal_table(4, 5).shape == (4, 5)  # odd widths work


def test_bad_option_values_name_what_is_allowed() -> None:
    with pytest.raises(
        ValueError,
        match=r"history_features = 'gap' is invalid: choose one of \['absolute', 'relative'\]",
    ):
        ModelConfig(history_features="gap")
    with pytest.raises(
        ValueError, match=r"history_norm = 'batch' is invalid: choose one of \['row', 'window'\]"
    ):
        ModelConfig(history_norm="batch")
    with pytest.raises(
        ValueError, match="positional_encoding = 1 is invalid: must be True or False"
    ):
        ModelConfig(positional_encoding=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="history_norm = 'layer' is invalid"):
        PartialAttentionEncoder(WINDOW, 16, 2, 32, history_norm="layer")


def test_apply_overrides_parses_by_field_type() -> None:
    base = get_preset("tiny")
    p = apply_overrides(
        base,
        [
            "model.history_features=relative",
            "model.positional_encoding=true",
            "train.lr=0.001",
            "train.episodes=5",
            "model.feature_scale=0.1,0.1,0.1,0.1",
        ],
    )
    assert p.model.history_features == "relative" and p.model.positional_encoding is True
    assert (
        p.train.lr == 0.001
        and p.train.episodes == 5
        and p.model.feature_scale == (0.1, 0.1, 0.1, 0.1)
    )
    assert p.model.d_model == base.model.d_model and p.scenario == base.scenario
    assert p.name.startswith("tiny+model.history_features=relative+")
    assert apply_overrides(base, []) is base


@pytest.mark.parametrize(
    "item, message",
    [
        ("model", "expected SECTION.FIELD=VALUE"),
        (
            "mdl.d_model=8",
            "unknown section 'mdl'; choose one of ['scenario', 'reward', 'model', 'train', 'safety']",
        ),
        ("model.width=8", "ModelConfig has no field 'width'; its fields: ['d_model'"),
        ("model.d_model=wide", "--set model.d_model='wide' is invalid: expected an integer"),
        ("model.positional_encoding=maybe", "expected true or false"),
        ("train.lr=fast", "expected a number"),
        ("model.feature_scale=a,b", "expected comma-separated numbers"),
        (
            "model.history_norm=batch",
            "history_norm = 'batch' is invalid: choose one of ['row', 'window']",
        ),
    ],
)
def test_bad_set_values_end_with_a_one_line_error(
    tmp_path, capsys, item: str, message: str
) -> None:
    with pytest.raises(ValueError, match=None) as err:
        apply_overrides(get_preset("tiny"), [item])
    assert message in str(err.value)
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--set",
                item,
                "--out",
                str(tmp_path / "r"),
                "--no-progress",
            ]
        )
        == 2
    )
    out = capsys.readouterr().err
    assert out.startswith("pamerge: error: ") and message in out and out.count("\n") == 1
    assert not (tmp_path / "r").exists()  # nothing ran


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """Two 1-episode tiny runs (the paper's encoder and all three options) and a 1-episode evaluation."""
    root = tmp_path_factory.mktemp("runs")
    paper, changed = root / "paper-seed0", root / "changed-seed3"
    assert (
        main(["train", "--preset", "tiny", "--episodes", "1", "--out", str(paper), "--no-progress"])
        == 0
    )
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--seed",
                "3",
                "--out",
                str(changed),
                "--no-progress",
                "--set",
                "model.history_features=relative",
                "--set",
                "model.history_norm=window",
                "--set",
                "model.positional_encoding=true",
            ]
        )
        == 0
    )
    evaluation = root / "evaluation.json"
    assert (
        main(
            [
                "evaluate",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--out",
                str(evaluation),
                "--checkpoint",
                f"paper={paper / 'policy.pt'}",
                f"changed={changed / 'policy.pt'}",
            ]
        )
        == 0
    )
    return {"paper": paper, "changed": changed, "evaluation": evaluation}


@pytest.mark.slow
def test_a_run_trained_with_set_reloads_as_the_changed_network(runs) -> None:
    out = runs["changed"]
    config = json.loads((out / "config.json").read_text())
    model = config["preset"]["model"]
    assert (model["history_features"], model["history_norm"], model["positional_encoding"]) == (
        "relative",
        "window",
        True,
    )
    policy = load_policy(out / "policy.pt")
    agent = policy.agent
    assert agent.history_features == "relative" and agent.front.history_norm == "window"
    assert agent.front.positional_encoding and agent.opposite.positional_encoding
    paper = AgentQNetwork(get_preset("tiny").model, policy.preset.scenario.window)
    with pytest.raises(RuntimeError):  # the weights do not fit the paper's network
        paper.load_state_dict(agent.state_dict())


def test_resume_without_the_same_set_options_names_them(runs, capsys) -> None:
    out = runs["changed"]
    before = (out / "metrics.csv").read_text()
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--seed",
                "3",
                "--episodes",
                "2",
                "--out",
                str(out),
                "--resume",
                "--no-progress",
                "--set",
                "model.history_norm=window",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("pamerge: error: --resume: the run in ") and err.count("\n") == 1
    assert "--set model.history_features=relative --set model.positional_encoding=True" in err
    assert "history_norm" not in err  # that one was given
    assert (out / "metrics.csv").read_text() == before  # nothing ran


def test_experiment_table_reads_late_entropies_and_held_out_episodes(runs) -> None:
    table = experiment_table(
        {"absolute/row": [runs["paper"]], "relative/window+pe": [str(runs["changed"])]},
        runs["evaluation"],
    )
    assert table["last_fraction"] == 0.2 and table["eval_metrics"] == list(EXPERIMENT_EVAL_METRICS)
    paper, changed = table["variants"]["absolute/row"], table["variants"]["relative/window+pe"]
    assert paper["model"] == {
        "history_features": "absolute",
        "history_norm": "row",
        "positional_encoding": False,
    }
    assert changed["model"] == {
        "history_features": "relative",
        "history_norm": "window",
        "positional_encoding": True,
    }
    assert paper["algo"] == "pa-qmix" and list(changed["seeds"]) == ["3"]
    with open(runs["changed"] / "metrics.csv", newline="") as fh:
        last = list(csv.DictReader(fh))[-1]  # one episode: the last 20% is that episode
    row = changed["seeds"]["3"]
    assert row["episodes"] == row["late_episodes"] == 1
    for enc in ("front", "opposite"):
        want = float(last[f"attention_entropy_{enc}"])
        assert row[f"attention_entropy_{enc}"] == (
            None if math.isnan(want) else pytest.approx(want)
        )
    held_out = json.loads(runs["evaluation"].read_text())["episodes"]["changed"]
    assert row["eval_episodes"] == 1 and row["collisions"] == held_out[0]["collisions"]
    assert row["mean_speed"] == pytest.approx(held_out[0]["mean_speed"])
    assert changed["mean"]["mean_speed"] == pytest.approx(row["mean_speed"])
    json.dumps(table, allow_nan=False)  # strict JSON: NaN became None
    text = experiment_markdown(table)
    assert text.splitlines()[0].startswith(
        "| variant | algo | seeds | entropy front | entropy opposite | collisions"
    )
    assert "| relative/window+pe | pa-qmix | 1 |" in text
    no_eval = experiment_table({"absolute/row": [runs["paper"]]})
    assert (
        no_eval["eval_metrics"] == []
        and "collisions" not in no_eval["variants"]["absolute/row"]["seeds"]["0"]
    )


def test_experiment_table_errors_name_the_problem(runs, tmp_path) -> None:
    with pytest.raises(ValueError, match="has no config.json"):
        experiment_table({"x": [tmp_path]})
    with pytest.raises(ValueError, match="mixes runs of different configurations"):
        experiment_table({"x": [runs["paper"], runs["changed"]]})
    with pytest.raises(ValueError, match="two runs with training seed 0"):
        experiment_table({"x": [runs["paper"], runs["paper"]]})
    with pytest.raises(ValueError, match="give a list of run folders"):
        experiment_table({"x": runs["paper"]})
    with pytest.raises(ValueError, match="last_fraction = 0 is invalid"):
        experiment_table({"x": [runs["paper"]]}, last_fraction=0)
    old = tmp_path / "old"  # a run from before the entropy columns existed
    old.mkdir()
    (old / "config.json").write_text((runs["paper"] / "config.json").read_text())
    (old / "metrics.csv").write_text("episode,reward\n0,1.0\n")
    with pytest.raises(ValueError, match="no attention_entropy_front column"):
        experiment_table({"x": [old]})


def test_window_normalise_exercise_checker() -> None:
    from pamerge.exercises import NOT_DONE, solutions
    from pamerge.exercises.attention_analysis import check_window_normalise

    def answer(mean_dim=1, unbiased=False, floor_inside=True, square=True, centre=True):
        def fn(hist, floor):
            mean = hist.mean(mean_dim, keepdim=True)
            var = hist.var(mean_dim, unbiased=unbiased, keepdim=True)
            f = floor**2 if square else floor
            den = torch.sqrt(var + f) if floor_inside else var.sqrt() + floor
            return ((hist - mean) if centre else hist) / den

        return fn

    def stub(hist, floor):
        raise NotImplementedError

    assert check_window_normalise(solutions.window_normalise).passed
    assert check_window_normalise(answer()).passed
    for fn, words in (
        (stub, NOT_DONE),
        (answer(mean_dim=-1), "row LayerNorm"),
        (answer(unbiased=True), "unbiased"),
        (answer(floor_inside=False), "inside the square root"),
        (answer(square=False), "without squaring"),
        (answer(centre=False), "mean is not subtracted"),
        (
            lambda h, f: (h - h.mean(1, keepdim=True)) / h.std(1, unbiased=False, keepdim=True),
            "NaN",
        ),
        (lambda h, f: h.mean(1), "keepdim"),
    ):
        fb = check_window_normalise(fn)
        assert not fb.passed and words in str(fb) and "Hint: " in str(fb), (words, str(fb))
    from pamerge.exercises._feedback import CALLED_LIBRARY
    from pamerge.nn import window_normalise as library

    fb = check_window_normalise(lambda h, f: library(h, f)[0])
    assert not fb.passed and CALLED_LIBRARY in str(fb) and "window_normalise" in str(fb)
