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
* ``against_table1``: the seed-level summary of the Table I runs and the tests decay vs constant;
* ``validation20`` (when the folder has ``validation20/``): the same runs trained again with validation
  on 20 fixed scenarios instead of 5 (``--set train.validation_episodes=20``; validating draws nothing
  from the run's generator, so training is the same, which is checked: ``same_training``, every
  ``metrics.csv`` column both runs logged, but the wall time, equal). Per run
  :func:`pamerge.validation.settled` on both validation sets and the episode of each ``best.pt``; the
  count settled; and, from ``validation20/evaluation.json`` (label ``<algo>-val20``: the ``best.pt``
  chosen on 20 scenarios, on the same held-out scenarios), the seed-level summary with
  ``final_within_best`` for those seeds (``within`` is ``None`` for a single seed: no interval).

A candidate change to the preset (``paper/candidates/<name>/``: runs ``<algo>/seed<S>/`` and their
held-out ``evaluation.json``, labels ``<algo>-<name>`` for ``best.pt`` and ``<algo>-<name>-final``) is read
against the replication by :func:`candidate`::

    python -m pamerge.pretrained.replication pamerge/pretrained/paper/candidates/huber

Nothing is run: it is arithmetic on the shipped files, so the test suite recomputes it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pamerge.run_folder import RunConfig, read_config, read_csv, read_metrics
from pamerge.stats import seed_interval, seed_means, seed_summary
from pamerge.validation import better, settled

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


def best_episode(folder: Path) -> int:
    """The episode of the check that ``best.pt`` keeps, found again from ``validation.csv`` under
    :data:`pamerge.validation.BEST_RULE` (the run's ``v_min`` from its ``config.json``)."""
    v_min = RunConfig.from_json(read_config(folder)).preset.scenario.v_min
    best = None
    for row in read_csv(folder / "validation.csv"):
        if better(row, best, v_min):
            best = row
    if best is None:
        raise ValueError(f"{folder / 'validation.csv'} has no check")
    return int(best["episode"])


def _same_training(a: Path, b: Path) -> bool:
    """Whether two runs' ``metrics.csv`` agree in every column both have but the wall time (a run made
    before a column was added to the log lacks it: ``q_tot_max``)."""
    ma, mb = read_metrics(a), read_metrics(b)
    keys = (set(ma) & set(mb)) - {"wall_time"}
    return len(ma["episode"]) == len(mb["episode"]) and all(
        np.array_equal(ma[k], mb[k], equal_nan=True) for k in keys
    )


def _same_scenarios(a: Path, b: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Two evaluation results, read from ``a`` and ``b``, that ran the same held-out scenarios
    (``ValueError`` naming both files and their scenarios otherwise)."""
    ra, rb = (json.loads(path.read_text()) for path in (a, b))
    if ra["config"]["seeds"] != rb["config"]["seeds"]:
        raise ValueError(
            f"{a} and {b} ran other scenarios ({ra['config']['seeds']} and {rb['config']['seeds']}); "
            "compare runs on the same held-out scenarios"
        )
    return ra, rb


def validation20(folder: Path) -> dict[str, Any]:
    """The ``validation20`` section of ``replication.json`` (see the module docstring)."""
    v20 = folder / "validation20"
    runs = {}
    for algo in ALGOS:
        for run in sorted((v20 / algo).glob("seed*")):
            first = folder / algo / run.name
            episodes = len(read_metrics(run)["episode"])
            runs[f"{algo}/{run.name}"] = {
                "same_training": _same_training(run, first),
                "settled_5": settled(read_csv(first / "validation.csv"), episodes),
                "settled_20": settled(read_csv(run / "validation.csv"), episodes),
                "best_episode_5": best_episode(first),
                "best_episode_20": best_episode(run),
            }
    v_eval, evaluation = _same_scenarios(v20 / "evaluation.json", folder / "evaluation.json")
    summary = seed_summary(v_eval, metrics=METRICS, compare_pairs=())
    within = {}
    for algo in ALGOS:
        label = f"{algo}-val20"
        if label not in summary["labels"]:
            continue
        best = summary["labels"][label]["collisions"]
        # the final policies of the same runs (the same weights: the training is the same)
        seeds = {Path(s).parent.name for s in best["per_seed"]}
        finals = [
            mean
            for name, mean in seed_means(
                evaluation["episodes"][f"{algo}-final"], "collisions"
            ).items()
            if Path(name).parent.name in seeds
        ]
        final = seed_interval(finals)
        within[algo] = {
            "seeds": sorted(seeds),
            "best_mean": best["mean"],
            "best_low": best["low"],
            "best_high": best["high"],
            "final_mean": final["mean"],
            # one seed has no interval: no verdict
            "within": bool(best["low"] <= final["mean"] <= best["high"]) if best["n"] > 1 else None,
        }
    return {
        "runs": runs,
        "settled_5": {
            a: sum(r["settled_5"]["settled"] for k, r in runs.items() if k.startswith(f"{a}/"))
            for a in ALGOS
        },
        "settled_20": {
            a: sum(r["settled_20"]["settled"] for k, r in runs.items() if k.startswith(f"{a}/"))
            for a in ALGOS
        },
        "summary": {"labels": summary["labels"], "method": summary["method"]},
        "final_within_best": within,
    }


def replication(folder: Path | str) -> dict[str, Any]:
    """``replication.json`` of a folder laid out as ``paper/replication/`` (see the module docstring)."""
    folder = Path(folder)
    evaluation, table1 = _same_scenarios(folder / "evaluation.json", folder / "table1.json")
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
    record = {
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
    if (folder / "validation20").is_dir():
        record["validation20"] = validation20(folder)
    return record


def _changes(config: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """``{"section.field": value}`` for each preset setting in which ``config`` differs from ``base``
    (two runs' ``config.json``; the preset's name and anything outside the preset must agree)."""
    a, b = dict(config), dict(base)
    pa, pb = dict(a.pop("preset")), dict(b.pop("preset"))
    pa.pop("name"), pb.pop("name")
    if a != b or set(pa) != set(pb):
        raise ValueError(f"the runs differ outside their preset: {a} and {b}")
    return {
        f"{section}.{key}": value
        for section in pa
        for key, value in pa[section].items()
        if pb[section].get(key) != value
    }


def candidate(folder: Path | str, replication_folder: Path | str | None = None) -> dict[str, Any]:
    """A candidate change at the paper preset against the replication (``replication_folder``, by
    default ``paper/replication/`` beside ``paper/candidates/``): ``folder`` holds runs
    ``<algo>/seed<S>/`` and ``evaluation.json`` on the replication's held-out scenarios, labels
    ``<algo>-<name>`` (``best.pt``) and ``<algo>-<name>-final`` (``policy.pt``), ``name`` the folder's.

    * ``changes``: the preset settings the candidate's runs change against the replication's run of the
      same seed (the same in every run, else ``ValueError``);
    * ``runs``: per run, :func:`pamerge.validation.settled` on its own checks and on the replication
      run's checks with as many validation scenarios (the ``validation20/`` run where the candidate
      validated on 20; ``None`` where the replication has no such run), and over the last 200 training
      episodes of both the collisions per episode (``last_200_collisions``) and the share of updates
      whose gradient norm was clipped (``last_200_clipped``; ``baseline_`` before either: the same
      seed's replication run);
    * ``settled``: how many runs settle, the candidate's and the same seeds' in the replication;
    * ``summary``: :func:`pamerge.stats.seed_summary` of the candidate's two labels beside the
      replication's (all its seeds), with the tests candidate − replication per checkpoint kind; where
      the candidate validated on 20 scenarios, also its ``best.pt`` against the ``best.pt`` the
      ``validation20/`` runs chose on 20 (label ``<algo>-val20``).
    """
    folder = Path(folder)
    name = folder.name
    reference = (
        Path(replication_folder)
        if replication_folder is not None
        else folder.parent.parent / "replication"
    )
    evaluation, base_eval = _same_scenarios(
        folder / "evaluation.json", reference / "evaluation.json"
    )
    changes: dict[str, Any] | None = None
    runs: dict[str, Any] = {}
    algos = [a for a in ALGOS if (folder / a).is_dir()]
    for algo in algos:
        for run in sorted((folder / algo).glob("seed*")):
            config = read_config(run)
            these = _changes(config, read_config(reference / algo / run.name))
            if changes is None:
                changes = these
            elif these != changes:
                raise ValueError(f"{run} changes {these}, the candidate's other runs {changes}")
            n_validation = config["preset"]["train"]["validation_episodes"]
            base = next(
                (
                    b
                    for b in (
                        reference / algo / run.name,
                        reference / "validation20" / algo / run.name,
                    )
                    if (b / "config.json").is_file()
                    and read_config(b)["preset"]["train"]["validation_episodes"] == n_validation
                ),
                None,
            )
            ours, theirs = read_metrics(run), read_metrics(reference / algo / run.name)
            episodes = len(ours["episode"])
            runs[f"{algo}/{run.name}"] = {
                "settled": settled(read_csv(run / "validation.csv"), episodes),
                "baseline_settled": None
                if base is None
                else settled(read_csv(base / "validation.csv"), episodes),
                "validation_episodes": n_validation,
                **{
                    f"{who}last_200_{column}": float(np.nanmean(table[column][-200:]))
                    for who, table in (("", ours), ("baseline_", theirs))
                    for column in ("collisions", "clipped")
                },
            }
    if not runs:
        raise ValueError(f"{folder} has no run (<algo>/seed<S>/)")
    episodes = {**base_eval["episodes"], **evaluation["episodes"]}
    pairs = [(f"{algo}-{name}{kind}", f"{algo}{kind}") for algo in algos for kind in ("", "-final")]
    v20 = reference / "validation20" / "evaluation.json"
    if v20.is_file() and {r["validation_episodes"] for r in runs.values()} == {20}:
        # best.pt chosen on as many validation scenarios: the replication's seeds run again on 20
        episodes.update(json.loads(v20.read_text())["episodes"])
        pairs += [
            (f"{algo}-{name}", f"{algo}-val20") for algo in algos if f"{algo}-val20" in episodes
        ]
    keep = {label for pair in pairs for label in pair}
    both = {"episodes": {k: v for k, v in episodes.items() if k in keep}}  # no baselines' bootstrap
    summary = seed_summary(both, metrics=METRICS, compare_pairs=pairs)
    return {
        "changes": changes,
        "runs": runs,
        "settled": {
            who: {
                a: sum(
                    bool(r[key] and r[key]["settled"])
                    for k, r in runs.items()
                    if k.startswith(f"{a}/")
                )
                for a in algos
            }
            for who, key in (("candidate", "settled"), ("baseline", "baseline_settled"))
        },
        "summary": summary,
    }


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    folder = Path(argv[0])
    if folder.parent.name == "candidates":
        record = candidate(folder)
        print(f"{folder.name}: changes {record['changes']}; settled {record['settled']}")
        for pair, test in record["summary"]["tests"].items():
            c = test["collisions"]
            print(
                f"  {pair}: held-out collisions {c['diff']:+.3f} [{c['diff_low']:+.3f}, "
                f"{c['diff_high']:+.3f}], permutation p {c['perm_p']:.2f}"
            )
        return 0
    record = replication(folder)
    (folder / "replication.json").write_text(json.dumps(record, indent=1) + "\n")
    within = {a: w["within"] for a, w in record["final_within_best"].items()}
    print(
        f"written {folder / 'replication.json'}: settled {record['settled']}, final within best.pt's "
        f"interval {within}"
    )
    if "validation20" in record:
        v20 = record["validation20"]
        print(f"validation on 20 scenarios: settled {v20['settled_20']} (on 5: {v20['settled_5']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
