"""The training diagnostics end to end: metrics.csv's diagnostic columns in both schedules, the settling
options reaching the learning process, snapshots, and ``pamerge diagnose`` (pamerge.diagnose)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pamerge.checkpoint import load_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS
from pamerge.diagnose import diagnose, noise_summary, replay_values
from pamerge.run_folder import (
    DIAGNOSTIC_COLUMNS,
    METRICS_COLUMNS,
    read_config,
    read_metrics,
    read_validation,
    snapshot_name,
    snapshots,
)
from pamerge.train import train


def _preset(**train):
    tiny = PRESETS["tiny"]
    return dataclasses.replace(tiny, train=dataclasses.replace(tiny.train, **train))


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Tiny runs with a snapshot after every episode, in both schedules."""
    base = tmp_path_factory.mktemp("diag")
    preset = _preset(snapshot_every=1)
    return {
        schedule: train(
            preset, "pa-qmix", 0, base / schedule, progress=False, parallel=schedule == "parallel"
        )
        for schedule in ("sequential", "parallel")
    }


@pytest.mark.parametrize("schedule", ["sequential", "parallel"])
def test_metrics_gain_the_diagnostics_after_the_existing_columns(runs, schedule):
    rows = _rows(runs[schedule])
    assert list(rows[0]) == list(METRICS_COLUMNS)
    for r in rows:
        if int(r["updates"]) == 0:
            assert all(r[k] == "nan" for k in DIAGNOSTIC_COLUMNS if k != "lr")
            continue
        assert float(r["lr"]) == PRESETS["tiny"].train.lr
        assert float(r["td_error"]) > 0 and float(r["grad_norm"]) > 0
        assert 0.0 <= float(r["clipped"]) <= 1.0
        assert 0.0 <= float(r["replay_age"]) <= int(r["episode"])
        assert math.isfinite(float(r["q_tot"])) and math.isfinite(float(r["q_target"]))
        # The TD error is at least |mean(y) - mean(Q_tot)| (mean |d| >= |mean d|).
        assert float(r["td_error"]) >= abs(float(r["q_target"]) - float(r["q_tot"])) - 1e-9
        # Each batch's largest |Q_tot| is at least its mean's size, so their means keep that order.
        assert float(r["q_tot_max"]) >= abs(float(r["q_tot"])) - 1e-9
    assert sum(float(r["replay_age"]) > 0 for r in rows if r["replay_age"] != "nan")


@pytest.mark.parametrize("schedule", ["sequential", "parallel"])
def test_snapshots_are_policy_files_of_the_weights_after_each_episode(runs, schedule):
    run = runs[schedule]
    found = snapshots(run)
    assert [ep for ep, _ in found] == [1, 2, 3]
    assert found[0][1] == run / "snapshots" / snapshot_name(1) == run / "snapshots" / "ep0001.pt"
    last, final = load_checkpoint(found[-1][1]), load_checkpoint(run / "policy.pt")
    assert last["kind"] == "snapshot" and last["episodes"] == 3
    assert set(last) == set(final)  # the payload of policy.pt
    for net in ("agent", "mixer"):  # the last snapshot is the final policy
        for k, v in final[net].items():
            assert torch.equal(last[net][k], v)
    assert not torch.equal(
        load_checkpoint(found[0][1])["agent"]["q_head.0.weight"], final["agent"]["q_head.0.weight"]
    )


def test_snapshots_are_off_by_default_and_leave_the_run_unchanged(runs, tmp_path):
    plain = train(PRESETS["tiny"], "pa-qmix", 0, tmp_path / "plain", progress=False)
    assert snapshots(plain) == [] and not (plain / "snapshots").exists()
    strip = {"wall_time"}
    a = [{k: v for k, v in r.items() if k not in strip} for r in _rows(plain)]
    b = [{k: v for k, v in r.items() if k not in strip} for r in _rows(runs["sequential"])]
    assert a == b


def test_the_settling_options_reach_the_learning_process(tmp_path):
    """--parallel's learner is built from the preset: a Huber loss and a refresh counted in updates
    change its losses, and config.json records them."""
    kwargs = dict(progress=False, parallel=True, episodes=2)
    plain = train(PRESETS["tiny"], "pa-qmix", 0, tmp_path / "plain", **kwargs)
    huber = train(_preset(td_loss="huber", huber_delta=0.1), "pa-qmix", 0, tmp_path / "h", **kwargs)
    refresh = train(_preset(target_update_updates=2), "pa-qmix", 0, tmp_path / "r", **kwargs)
    loss = {
        name: [r["loss"] for r in _rows(run)]
        for name, run in (("plain", plain), ("huber", huber), ("refresh", refresh))
    }
    assert loss["plain"] != loss["refresh"] and loss["plain"] != loss["huber"]
    assert (
        loss["plain"][0]
        == _rows(train(PRESETS["tiny"], "pa-qmix", 0, tmp_path / "p2", **kwargs))[0]["loss"]
    )
    tc = read_config(huber)["preset"]["train"]
    assert (tc["td_loss"], tc["huber_delta"]) == ("huber", 0.1)
    assert read_config(refresh)["preset"]["train"]["target_update_updates"] == 2


def test_noise_summary_compares_checks_with_snapshots():
    validation = {
        "episode": np.array([5.0, 10.0, 15.0, 20.0]),
        "scenarios": np.array([5.0] * 4),
        "collisions": np.array([0.0, 0.6, 0.0, 0.4]),
    }
    held_out = [
        {"episode": 10, "scenarios": 50, "collisions": 0.2, "collisions_sd": 0.4},
        {"episode": 20, "scenarios": 50, "collisions": 0.2, "collisions_sd": 0.4},
        {"episode": 30, "scenarios": 50, "collisions": 0.2, "collisions_sd": 0.4},  # no check
    ]
    s = noise_summary(validation, held_out)
    assert s["checks"] == 2 and s["validation_scenarios"] == 5 and s["held_out_scenarios"] == 50
    assert s["noise_sd"] == pytest.approx(0.4 / math.sqrt(5))
    assert s["held_out_sd"] == 0.0
    assert s["validation_sd"] == pytest.approx(np.std([0.6, 0.4], ddof=1))
    assert s["outside_band"] == 1  # 0.6 is 0.4 from 0.2, beyond 1.96 * 0.179; 0.4 is within
    late = noise_summary(validation, held_out, after=10)  # the check after episode 20 only
    assert late["checks"] == 1 and late["validation_mean"] == pytest.approx(0.4)
    assert noise_summary(None, held_out)["checks"] == 0
    assert noise_summary(validation, [])["checks"] == 0


def test_diagnose_evaluates_the_snapshots_and_draws_the_figure(runs, tmp_path, capsys):
    run = runs["sequential"]
    out = tmp_path / "fig" / "d.png"
    assert main(["diagnose", str(run), "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "after     3 episodes: held-out collisions" in printed and str(out) in printed
    assert out.stat().st_size > 10_000 and out.with_suffix(".svg").exists()
    record = json.loads(out.with_suffix(".json").read_text())
    assert [h["episode"] for h in record["held_out"]] == [1, 2, 3]
    assert all(h["scenarios"] == 2 for h in record["held_out"])
    assert record["noise"]["collisions"]["checks"] == 3  # tiny validates after every episode
    assert record["diagnostics"] == list(DIAGNOSTIC_COLUMNS)
    assert record["replay_values"]["samples"] == 8192 and "replayed transitions" in printed
    # The snapshots' held-out rows are pamerge evaluate's numbers for those files.
    from pamerge.evaluate import PolicySpec, run_policies
    from pamerge.seeds import eval_seeds

    rows = run_policies(
        [PolicySpec("pa-qmix", str(snapshots(run)[-1][1]))],
        PRESETS["tiny"],
        eval_seeds(2),
        progress=False,
    )["pa-qmix"]
    assert record["held_out"][-1]["collisions"] == pytest.approx(
        np.mean([r["collisions"] for r in rows])
    )


def test_replay_values_put_q_tot_against_the_return_bound(runs, tmp_path):
    """The last learner on its own replay: a sane run stays inside the bound on a tiny run; scaling
    the utility network's output layer up makes its values leave it; no checkpoint, no answer."""
    import shutil

    v = replay_values(runs["sequential"], 512)
    low, high = v["bound"]
    assert low < 0 < high and v["episodes"] == PRESETS["tiny"].train.episodes
    assert sum(b["n"] for b in v["by_age"]) == 512 and 0 <= v["outside"] <= 1
    assert 0 < v["top1_mse_share"] <= 1 and v["q_max"] >= abs(v["q_median"])
    assert v == replay_values(runs["sequential"], 512)  # seeded
    blown = tmp_path / "blown"
    shutil.copytree(runs["sequential"], blown)
    ck = torch.load(blown / "checkpoint.pt", weights_only=False)
    head = [k for k in ck["learner"]["agent"] if k.startswith("q_head") and k.endswith("weight")][
        -1
    ]
    ck["learner"]["agent"][head] *= 1e4
    torch.save(ck, blown / "checkpoint.pt")
    w = replay_values(blown, 512)
    assert w["outside"] > 0.5 and w["q_max"] > 10 * high
    (blown / "checkpoint.pt").unlink()
    assert replay_values(blown) is None


def test_diagnose_an_older_run_without_diagnostics_or_snapshots(runs, tmp_path):
    """A run folder of an older pamerge (no diagnostic columns, no snapshots): the figure says so."""
    import shutil

    OLD_COLUMNS = [c for c in METRICS_COLUMNS if c not in DIAGNOSTIC_COLUMNS]
    old = tmp_path / "old"
    shutil.copytree(runs["sequential"], old)
    shutil.rmtree(old / "snapshots")
    rows = _rows(old)
    with open(old / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=OLD_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    record = diagnose(old, episodes=2, progress=False)
    assert record["held_out"] == [] and record["diagnostics"] == []
    assert (old / "diagnosis.png").exists()
    assert "lr" not in read_metrics(old)


@pytest.mark.parametrize(
    "argv, match",
    [
        (lambda tmp: ["diagnose", str(tmp)], "is invalid: not a training run folder"),
        (lambda tmp: ["diagnose", str(tmp), "--out", str(tmp / "x.pdf")], "must end in .png"),
    ],
)
def test_diagnose_bad_input_is_one_line(argv, match, tmp_path, capsys, runs):
    folder = runs["sequential"] if "--out" in argv(tmp_path) else tmp_path
    args = argv(tmp_path)
    args[1] = str(folder)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pamerge: error:") and match in err and "\n" not in err


def test_a_larger_validation_set_is_fixed_and_extends_the_smaller(tmp_path):
    from pamerge.seeds import validation_seeds

    assert validation_seeds(20)[:5] == validation_seeds(5)  # 20 scenarios: the 5 and 15 more
    preset = _preset(validation_episodes=20)
    run = train(preset, "pa-qmix", 0, tmp_path / "run", episodes=1, progress=False)
    assert read_validation(run)["scenarios"].tolist() == [20.0]
