"""The shipped paper replication (``pamerge/pretrained/paper/replication/``): complete, on one set of
held-out scenarios, trained with today's ``paper`` preset, and its ``replication.json`` what
:mod:`pamerge.pretrained.replication` computes from the shipped files."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import pytest

from pamerge.config import PRESETS, Preset
from pamerge.pretrained import PRETRAINED_DIR, load_evaluation, run_dirs
from pamerge.pretrained.replication import ALGOS, candidate, replication

FOLDER = PRETRAINED_DIR / "paper" / "replication"
FILES = {"policy.pt", "best.pt", "metrics.csv", "validation.csv", "config.json"}


def test_five_runs_per_algorithm_with_the_paper_preset() -> None:
    for algo in ALGOS:
        runs = run_dirs(algo, preset="paper/replication")
        assert [r.name for r in runs] == [f"seed{s}" for s in range(5)]
        for run in runs:
            assert {p.name for p in run.iterdir()} == FILES, run  # no replay, no checkpoint.pt
            config = json.loads((run / "config.json").read_text())
            preset = Preset.from_dict(config["preset"])
            assert (config["algo"], config["seed"]) == (algo, int(run.name[4:]))
            # the runs were trained with what the paper preset is now (its name aside)
            assert dataclasses.replace(preset, name="paper") == PRESETS["paper"], run


def test_evaluations_share_the_held_out_scenarios() -> None:
    evaluation = load_evaluation("paper/replication")
    table1 = json.loads((FOLDER / "table1.json").read_text())
    assert evaluation["config"]["seeds"] == table1["config"]["seeds"] == [10**9, 10**9 + 99]
    for algo in ALGOS:
        for label, kind in ((algo, "best.pt"), (f"{algo}-final", "policy.pt")):
            rows = evaluation["episodes"][label]
            sources = sorted({r["source"] for r in rows})
            assert sources == [
                f"pamerge/pretrained/paper/replication/{algo}/seed{s}/{kind}" for s in range(5)
            ]
            assert len(rows) == 500 and len({(r["source"], r["seed"]) for r in rows}) == 500
    for baseline in ("idm", "idm-blind", "idm-fast", "random"):
        assert len(evaluation["episodes"][baseline]) == 100
    for label, rows in table1["episodes"].items():
        assert "-table1" in label and len(rows) % 100 == 0, label
        for r in rows:  # the Table I runs: trained with the constant learning rate
            config = PRETRAINED_DIR.parent.parent / r["source"]
            config = json.loads((config.parent / "config.json").read_text())
            assert config["preset"]["train"]["lr_decay_to"] == 1.0, r["source"]


def _close(a: Any, b: Any, where: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            _close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        same = (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12)
        assert same, where
    else:
        assert a == b, where


def test_replication_json_is_recomputed_from_the_shipped_files() -> None:
    shipped = json.loads((FOLDER / "replication.json").read_text())
    _close(json.loads(json.dumps(replication(FOLDER))), shipped)
    assert set(shipped["runs"]) == {f"{a}/seed{s}" for a in ALGOS for s in range(5)}


def test_validation20_trains_the_same_runs_again_with_20_validation_scenarios() -> None:
    v20 = FOLDER / "validation20"
    runs = sorted(v20.glob("*/seed*"))
    assert runs, "no run in validation20/"
    evaluation = json.loads((v20 / "evaluation.json").read_text())
    assert evaluation["config"]["seeds"] == [10**9, 10**9 + 99]
    for run in runs:
        # no policy.pt: the final weights are the first run's
        assert {p.name for p in run.iterdir()} == FILES - {"policy.pt"}, run
        config = json.loads((run / "config.json").read_text())
        first = json.loads((FOLDER / run.parent.name / run.name / "config.json").read_text())
        assert config["preset"]["train"]["validation_episodes"] == 20
        assert first["preset"]["train"]["validation_episodes"] == 5
        config["preset"]["train"]["validation_episodes"] = 5
        config["preset"]["name"] = first["preset"]["name"]
        assert config == first, run  # nothing else differs
        rows = evaluation["episodes"][f"{run.parent.name}-val20"]
        mine = [
            r
            for r in rows
            if r["source"].endswith(f"validation20/{run.parent.name}/{run.name}/best.pt")
        ]
        assert len(mine) == 100, run
    shipped = json.loads((FOLDER / "replication.json").read_text())["validation20"]
    assert all(r["same_training"] for r in shipped["runs"].values())
    assert set(shipped["runs"]) == {f"{r.parent.name}/{r.name}" for r in runs}


CANDIDATES = PRETRAINED_DIR / "paper" / "candidates"
# what each shipped candidate changes against the replication, by name: a new candidate must say it here
CHANGES = {
    "collision1000": {"reward.collision": 1000.0, "train.validation_episodes": 20},
    "huber": {"train.td_loss": "huber"},
    "target500": {"train.target_update_updates": 500, "train.validation_episodes": 20},
}


@pytest.mark.parametrize("name", sorted(p.name for p in CANDIDATES.iterdir() if p.is_dir()))
def test_a_candidate_changes_what_it_names_on_three_seeds_or_more(name: str) -> None:
    folder = CANDIDATES / name
    runs = sorted(folder.glob("*/seed*"))
    assert len(runs) >= 3, "a candidate is measured on three seeds or more"
    evaluation = json.loads((folder / "evaluation.json").read_text())
    assert evaluation["config"]["seeds"] == [10**9, 10**9 + 99]
    for run in runs:
        assert {p.name for p in run.iterdir()} == FILES, run
        for label, kind in (
            (f"{run.parent.name}-{name}", "best.pt"),
            (f"{run.parent.name}-{name}-final", "policy.pt"),
        ):
            rows = [
                r
                for r in evaluation["episodes"][label]
                if r["source"].endswith(f"{name}/{run.parent.name}/{run.name}/{kind}")
            ]
            assert len(rows) == 100, (run, label)
    record = candidate(folder)
    assert record["changes"] == CHANGES[name]
    assert set(record["runs"]) == {f"{r.parent.name}/{r.name}" for r in runs}
    for r in record["runs"].values():  # shares of updates, from the runs' own metrics.csv
        assert 0.0 <= r["last_200_clipped"] <= 1.0 and 0.0 <= r["baseline_last_200_clipped"] <= 1.0
    labels = record["summary"]["labels"]
    for pair, test in record["summary"]["tests"].items():
        theirs = pair.split(" vs ")[1]
        assert test["collisions"]["n_a"] == len(runs), pair
        assert test["collisions"]["n_b"] == labels[theirs]["collisions"]["n"], pair
    assert {"pa-qmix", "pa-qmix-final"} <= {p.split(" vs ")[1] for p in record["summary"]["tests"]}


def test_a_candidate_needs_the_replications_scenarios(tmp_path) -> None:
    evaluation = json.loads((CANDIDATES / "huber" / "evaluation.json").read_text())
    evaluation["config"]["seeds"] = [10**9, 10**9 + 49]
    (tmp_path / "evaluation.json").write_text(json.dumps(evaluation))
    with pytest.raises(ValueError, match="other scenarios"):
        candidate(tmp_path, FOLDER)


def test_replication_needs_the_same_scenarios(tmp_path) -> None:
    for name in ("evaluation.json", "table1.json"):
        (tmp_path / name).write_text((FOLDER / name).read_text())
    table1 = json.loads((tmp_path / "table1.json").read_text())
    table1["config"]["seeds"] = [10**9, 10**9 + 49]
    (tmp_path / "table1.json").write_text(json.dumps(table1))
    with pytest.raises(ValueError, match="other scenarios"):
        replication(tmp_path)
