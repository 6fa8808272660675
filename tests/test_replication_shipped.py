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
from pamerge.pretrained.replication import ALGOS, replication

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


def test_replication_needs_the_same_scenarios(tmp_path) -> None:
    for name in ("evaluation.json", "table1.json"):
        (tmp_path / name).write_text((FOLDER / name).read_text())
    table1 = json.loads((tmp_path / "table1.json").read_text())
    table1["config"]["seeds"] = [10**9, 10**9 + 49]
    (tmp_path / "table1.json").write_text(json.dumps(table1))
    with pytest.raises(ValueError, match="other scenarios"):
        replication(tmp_path)
