"""The ``pamerge`` command line: train, resume, demo, and one-line errors for bad input."""

import csv

import pytest

from pamerge.cli import main


@pytest.mark.slow
def test_train_cli_then_resume_to_more_episodes(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--seed",
                "4",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "2",
                "--seed",
                "4",
                "--out",
                str(out),
                "--no-progress",
                "--resume",
            ]
        )
        == 0
    )
    with open(out / "metrics.csv") as fh:
        assert [r["episode"] for r in csv.DictReader(fh)] == ["0", "1"]
    assert main(["train", "--preset", "tiny", "--out", str(out)]) == 2  # refuses to overwrite a run
    assert "--resume" in capsys.readouterr().err


def test_bad_values_end_with_a_one_line_error(tmp_path, capsys):
    assert main(["train", "--preset", "tiny", "--seed", "-3", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pamerge: error: seed = -3") and err.count("\n") == 1
    assert main(["train", "--preset", "tiny", "--episodes", "0", "--out", str(tmp_path / "y")]) == 2
    assert "episodes = 0" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_writes_figures_and_summary(tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(
            [
                "demo",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--eval-episodes",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    for name in (
        "training_curves.png",
        "training_curves.svg",
        "evaluation.png",
        "evaluation.svg",
        "evaluation.json",
        "summary.md",
    ):
        assert (out / name).exists(), name
    summary = (out / "summary.md").read_text()
    for policy in ("pa-qmix", "vqmix", "idm", "random"):
        assert f"| {policy} | 2 |" in summary


@pytest.mark.slow
def test_evaluate_groups_checkpoints_by_label(tmp_path):
    import json

    run = tmp_path / "run"
    assert (
        main(["train", "--preset", "tiny", "--episodes", "1", "--out", str(run), "--no-progress"])
        == 0
    )
    out = tmp_path / "res.json"
    assert (
        main(
            [
                "evaluate",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--out",
                str(out),
                "--checkpoint",
                str(run / "policy.pt"),
                f"mine={run / 'policy.pt'}",
            ]
        )
        == 0
    )
    assert sorted(json.loads(out.read_text())["summary"]) == ["mine", "pa-qmix"]


def test_demo_places_its_seed_among_the_shipped_seeds():
    from pamerge.demo import among_shipped
    from pamerge.pretrained import load_evaluation
    from pamerge.seeds import eval_seeds

    shipped = load_evaluation()
    seeds = eval_seeds(10)
    # a demo run that collided in 2 of the 10 scenarios: 0.2 per episode, set among the shipped
    # seeds' policy.pt on the same 10 scenarios
    rows = [{"seed": s, "collisions": int(k < 2)} for k, s in enumerate(seeds)]
    text = among_shipped({"episodes": {"pa-qmix": rows}}, "small", 0)
    n = len({r["source"] for r in shipped["episodes"]["pa-qmix-final"]})
    assert "pa-qmix" in text and f"lowest of {n + 1}" in text and "0.2:" in text
    assert "no shipped 'nowhere' results" in among_shipped({"episodes": {}}, "nowhere", 0)


def test_set_overrides_reach_every_section_of_a_preset():
    # Preset.with_overrides finds the sections from the dataclass, so a section added later (here a
    # made-up one on a subclass) is settable without touching the command line.
    from dataclasses import dataclass, field

    from pamerge.cli import apply_overrides
    from pamerge.config import PRESET_SECTIONS, Preset, get_preset

    @dataclass(frozen=True)
    class Limits:
        headway: float = 1.0

    @dataclass(frozen=True)
    class WithLimits(Preset):
        limits: Limits = field(default_factory=Limits)

    p = WithLimits(name="x").with_overrides(["limits.headway=2.5", "train.lr=0.1"])
    assert isinstance(p, WithLimits) and p.limits.headway == 2.5 and p.train.lr == 0.1
    assert p.name == "x+limits.headway=2.5+train.lr=0.1"
    with pytest.raises(ValueError, match=r"unknown section 'limit'; choose one of \[.*'limits'\]"):
        WithLimits(name="x").with_overrides(["limit.headway=2"])
    assert {"scenario", "reward", "model", "train"} <= set(PRESET_SECTIONS)
    tiny = get_preset("tiny")
    assert apply_overrides(tiny, ["model.d_model=8"]) == tiny.with_overrides(["model.d_model=8"])
