"""The paper's experiment over training seeds, as shipped in ``paper/replication/replication.json``::

    python -m pamerge.pretrained.replication pamerge/pretrained/paper/replication

reads the folder's runs (``<algo>/seed<S>/``), its held-out evaluation (``evaluation.json``: ``best.pt``
under the algorithm's name, the final ``policy.pt`` as ``<algo>-final``, the baselines) and the runs
trained with Table I's constant learning rate on the same scenarios (``table1.json``, labels
``<algo>-table1`` and ``<algo>-table1-final``), and writes ``replication.json``:

* ``runs``: per run, :func:`pamerge.validation.settled` on its ``validation.csv`` and its training curve
  averaged over stretches of episodes (:data:`STRETCHES`);
* ``summary``: :func:`pamerge.stats.seed_summary` of the evaluation, PA-QMIX against VQMIX for each
  checkpoint kind;
* ``final_within_best``: per algorithm, whether the final policies' mean held-out collisions lie inside
  the seed-level 95% interval of the ``best.pt`` mean (the result no longer depends on where training
  stopped);
* ``against_table1``: the seed-level summary of the Table I runs and the tests decay vs constant.

Nothing is run: it is arithmetic on the shipped files, so the test suite recomputes it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pamerge.run_folder import read_csv, read_metrics
from pamerge.stats import seed_summary
from pamerge.validation import settled

ALGOS = ("pa-qmix", "vqmix")
METRICS = (
    "collisions",
    "collision_free",
    "mean_speed",
    "reward",
    "fuel_g",
    "arrivals",
    "waiting_time",
)
STRETCHES = ((0, 50), (50, 150), (150, 300), (300, 500), (500, 1000))
CURVE_METRICS = ("collisions", "mean_speed", "reward", "fuel_g")


def run_record(folder: Path) -> dict[str, Any]:
    """One run: the settling rule on its validation checks, its training curve by stretch, its wall time."""
    m = read_metrics(folder)
    episodes = len(m["episode"])
    return {
        "settled": settled(read_csv(folder / "validation.csv"), episodes),
        "stretches": {
            f"{a}-{b}": {k: float(np.mean(m[k][a:b])) for k in CURVE_METRICS}
            for a, b in STRETCHES
            if a < episodes
        },
        "last_200": {k: float(np.mean(m[k][-200:])) for k in CURVE_METRICS},
        "wall_min": float(m["wall_time"][-1]) / 60.0,
    }


def replication(folder: Path | str) -> dict[str, Any]:
    """``replication.json`` of a folder laid out as ``paper/replication/`` (see the module docstring)."""
    folder = Path(folder)
    evaluation = json.loads((folder / "evaluation.json").read_text())
    table1 = json.loads((folder / "table1.json").read_text())
    if evaluation["config"]["seeds"] != table1["config"]["seeds"]:
        raise ValueError(
            f"evaluation.json and table1.json ran other scenarios ({evaluation['config']['seeds']} and "
            f"{table1['config']['seeds']}); compare runs on the same held-out scenarios"
        )
    runs = {
        f"{algo}/{run.name}": run_record(run)
        for algo in ALGOS
        for run in sorted((folder / algo).glob("seed*"))
    }
    pairs = (("pa-qmix", "vqmix"), ("pa-qmix-final", "vqmix-final"))
    summary = seed_summary(evaluation, metrics=METRICS, compare_pairs=pairs)
    within = {}
    for algo in ALGOS:
        best, final = (summary["labels"][k]["collisions"] for k in (algo, f"{algo}-final"))
        within[algo] = {
            "best_mean": best["mean"],
            "best_low": best["low"],
            "best_high": best["high"],
            "final_mean": final["mean"],
            "within": bool(best["low"] <= final["mean"] <= best["high"]),
        }
    both = {"episodes": {**evaluation["episodes"], **table1["episodes"]}}
    t_pairs = [
        (f"{algo}{kind}", f"{algo}-table1{kind}")
        for algo in ALGOS
        for kind in ("-final", "")
        if len({r["source"] for r in table1["episodes"].get(f"{algo}-table1{kind}", [])}) > 1
    ]  # a test needs two runs on each side
    against = seed_summary(
        both, metrics=("collisions", "mean_speed", "reward"), compare_pairs=t_pairs
    )
    return {
        "runs": runs,
        "settled": {
            algo: sum(r["settled"]["settled"] for k, r in runs.items() if k.startswith(f"{algo}/"))
            for algo in ALGOS
        },
        "final_within_best": within,
        "summary": summary,
        "against_table1": {
            "labels": {k: v for k, v in against["labels"].items() if "-table1" in k},
            "tests": against["tests"],
        },
    }


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    folder = Path(argv[0])
    record = replication(folder)
    (folder / "replication.json").write_text(json.dumps(record, indent=1) + "\n")
    within = {a: w["within"] for a, w in record["final_within_best"].items()}
    print(
        f"written {folder / 'replication.json'}: settled {record['settled']}, final within best.pt's "
        f"interval {within}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
