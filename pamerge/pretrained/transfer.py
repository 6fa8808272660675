"""The SUMO <-> highway-native transfer table of ``small/cross_simulator.json`` (notebook 08), as shipped::

    python -m pamerge.pretrained.transfer pamerge/pretrained/small/cross_simulator.json 30 --workers 2

Every shipped ``small`` policy on the first N held-out scenarios in both simulators, each collision
classified by :mod:`pamerge.collisions`: PA-QMIX and VQMIX (``best.pt`` of all ten training seeds), the
three PA-QMIX runs trained in highway-native (``small/pa-qmix-highway-native/``, ``policy.pt``) and the
IDM baselines. The SUMO episodes of the labels in ``small/evaluation.json`` are that evaluation's first N
scenarios (the same episodes: evaluation is deterministic), and only the ones with a collision run again,
to classify it (:func:`pamerge.collisions.classify_rows`, which checks each re-run collides as recorded);
everything else runs here. ``idm_100``: highway-env's IDM on 100 held-out scenarios. The file's other
blocks are kept as they are.

``--shield`` writes the ``transfer_shielded`` block instead (the other blocks kept)::

    python -m pamerge.pretrained.transfer pamerge/pretrained/small/cross_simulator.json 10 --shield

the same shipped PA-QMIX and VQMIX ``best.pt`` (all ten seeds), ``idm-blind`` and ``random`` under the
safety shield (:mod:`pamerge.safety`) on the first N held-out scenarios in both simulators. The SUMO
rows are the first N scenarios of ``small/shielded/shipped_under_shield.json`` (the same episodes:
evaluation is deterministic); the highway-native ones run here.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

from pamerge.collisions import count_causes, evaluate_with_causes, transfer_table
from pamerge.config import PRESETS
from pamerge.evaluate import summarise
from pamerge.pretrained import PRETRAINED_DIR, load_evaluation, run_dirs

SMALL = PRESETS["small"]
SHIELDED = replace(SMALL, safety=replace(SMALL.safety, enabled=True))
"""The small preset with the shield on (what ``pamerge evaluate --shield`` runs)."""
BASELINES = ("idm", "idm-blind", "idm-fast")
SHIELDED_LABELS = ("pa-qmix", "vqmix", "idm-blind", "random")
UNDER_SHIELD = PRETRAINED_DIR / "small" / "shielded" / "shipped_under_shield.json"
NATIVE_TRAINED = "pa-qmix-highway-native"
ROOT = PRETRAINED_DIR.parent.parent  # the repository (or the install prefix holding pamerge/)


def _checkpoints(label: str) -> list[str]:
    """Repository-relative checkpoint paths of a shipped label (``best.pt`` where the runs have one)."""
    out = []
    for d in run_dirs(label):
        f = d / "best.pt" if (d / "best.pt").exists() else d / "policy.pt"
        out.append(str(f.relative_to(ROOT)))
    return out


def _specs(label: str) -> list[Any]:
    from pamerge.evaluate import PolicySpec

    if label in BASELINES or label == "random":
        return [PolicySpec(label)]
    algo = "pa-qmix" if label.startswith("pa-qmix") else label
    return [PolicySpec(algo, ck, label=label) for ck in _checkpoints(label)]


def _evaluate(task: tuple) -> tuple[str, str, list[dict]]:
    """One (backend, label) evaluation with causes, in a fresh process (libsumo: one simulation each);
    a fourth element ``"shield"`` runs it under the shield."""
    import torch

    torch.set_num_threads(1)
    os.chdir(
        ROOT
    )  # checkpoints and the rows' "source" are repository-relative, as in evaluation.json
    backend, label, n = task[:3]
    preset = SHIELDED if task[3:] == ("shield",) else SMALL
    result = evaluate_with_causes(_specs(label), preset, n, backend=backend, progress=False)
    return backend, label, result["episodes"][label]


def _classify(task: tuple[str, int]) -> tuple[str, str, list[dict]]:
    """The SUMO rows of ``label`` from the shipped evaluation, causes added by re-running collisions."""
    import torch

    from pamerge.collisions import classify_rows
    from pamerge.evaluate import PolicySpec

    torch.set_num_threads(1)
    os.chdir(ROOT)
    label, n = task
    shipped = load_evaluation()
    first = shipped["config"]["seeds"][0]
    rows = [r for r in shipped["episodes"][label] if r["seed"] < first + n]

    def spec_of(row: dict) -> PolicySpec:
        return PolicySpec(label, row["source"] if label not in BASELINES else None)

    return "sumo", label, classify_rows(rows, SMALL, "sumo", spec_of)


def _cached(task: tuple, cache: Path) -> Path:
    """Where ``task``'s finished evaluation is kept in ``cache``."""
    return cache / ("-".join(map(str, task)) + ".json")


def _run(job: tuple[tuple, Path | None]) -> tuple[str, str, list[dict]]:
    task, cache = job
    done = _cached(task, cache) if cache else None
    if done is not None and done.exists():  # finished by an earlier, interrupted run
        backend, label, rows = json.loads(done.read_text())
        return backend, label, rows
    out = _classify(task[1:]) if task[0] == "classify" else _evaluate(task[1:])  # type: ignore[arg-type]
    if done is not None:
        done.write_text(json.dumps(out))
    return out


def build(
    n: int, workers: int, cache: Path | None = None, idm_episodes: int = 100
) -> dict[str, Any]:
    """The ``"transfer"`` block for the first ``n`` held-out scenarios (``cache``: a folder keeping each
    finished evaluation, so that an interrupted run resumes; ``idm_episodes``: scenarios of ``idm_100``)."""
    labels = ("pa-qmix", "vqmix", NATIVE_TRAINED, *BASELINES)
    tasks: list[tuple] = [("evaluate", "highway-native", label, n) for label in labels]
    tasks += [("classify", label, n) for label in labels if label != NATIVE_TRAINED]
    tasks += [
        ("evaluate", "sumo", NATIVE_TRAINED, n),
        ("evaluate", "highway-native", "idm", idm_episodes),
    ]
    rows: dict[str, dict[str, list[dict]]] = {"sumo": {}, "highway-native": {}}
    idm_100: list[dict] = []
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    jobs = [(t, cache) for t in tasks]
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, maxtasksperchild=1) as pool:
        for task, (backend, label, r) in zip(tasks, pool.map(_run, jobs, chunksize=1)):
            if task == tasks[-1]:  # highway-env's IDM on more scenarios
                idm_100 = r
            else:
                rows[backend][label] = r
    for backend in rows:  # one label order in both backends
        rows[backend] = {label: rows[backend][label] for label in labels}
    block = transfer_table(rows)
    block["note"] = (
        "the same held-out scenarios in both simulators; collisions classified by pamerge.collisions; "
        "made by python -m pamerge.pretrained.transfer; see README.md beside this file"
    )
    block["checkpoints"] = {
        label: _checkpoints(label) for label in labels if label not in BASELINES
    }
    block["idm_100"] = {
        "seeds": [idm_100[0]["seed"], idm_100[-1]["seed"]],
        "summary": summarise({"idm": idm_100})["idm"],
        "causes": count_causes(idm_100),
    }
    return block


def build_shielded(n: int, workers: int, cache: Path | None = None) -> dict[str, Any]:
    """The ``"transfer_shielded"`` block for the first ``n`` held-out scenarios: SUMO rows from
    ``small/shielded/shipped_under_shield.json``, highway-native rows evaluated here (``cache``: as in
    :func:`build`)."""
    tasks = [("evaluate", "highway-native", label, n, "shield") for label in SHIELDED_LABELS]
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    done = [t for t in tasks if cache is not None and _cached(t, cache).exists()]
    jobs = [(t, cache) for t in tasks if t not in done]
    native = {label: r for _, label, r in (_run((t, cache)) for t in done)}  # read back only
    if jobs:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=1) as pool:
            native.update({label: r for _, label, r in pool.map(_run, jobs, chunksize=1)})
    shipped = json.loads(UNDER_SHIELD.read_text())
    first = shipped["config"]["seeds"][0]
    sumo = {
        label: [r for r in shipped["episodes"][label] if r["seed"] < first + n]
        for label in SHIELDED_LABELS
    }
    rows = {"sumo": sumo, "highway-native": {label: native[label] for label in SHIELDED_LABELS}}
    block = transfer_table(rows)
    block["note"] = (
        "under the safety shield (pamerge.safety); the same held-out scenarios in both simulators; "
        "sumo: the first n scenarios of small/shielded/shipped_under_shield.json; made by python -m "
        "pamerge.pretrained.transfer --shield; see README.md beside this file"
    )
    block["checkpoints"] = {label: _checkpoints(label) for label in ("pa-qmix", "vqmix")}
    return block


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "out", type=Path, help="cross_simulator.json to update (its other blocks are kept)"
    )
    p.add_argument("n", type=int, help="held-out scenarios per policy and simulator")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cache", type=Path, help="keep each finished evaluation here; a rerun resumes")
    p.add_argument(
        "--idm-episodes", type=int, default=100, help="scenarios of highway-env's IDM alone"
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="write the transfer_shielded block (the shipped policies under the shield) instead",
    )
    a = p.parse_args(argv)
    data = json.loads(a.out.read_text()) if a.out.exists() else {}
    if a.shield:
        data["transfer_shielded"] = build_shielded(a.n, a.workers, a.cache)
        a.out.write_text(json.dumps(data, indent=1) + "\n")
        print(f"written to {a.out}")
        return
    block = build(a.n, a.workers, a.cache, a.idm_episodes)
    data["note"] = (
        "sumo, highway: the mirror port against SUMO (previous small preset, 50 held-out scenarios); "
        "transfer (and highway-native, its native column): SUMO <-> highway-native; see README.md beside this file"
    )
    data["transfer"] = block
    data["highway-native"] = block["highway-native"]
    data.setdefault("trained_in", {})[NATIVE_TRAINED] = "highway-native"
    a.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"written to {a.out}")


if __name__ == "__main__":
    main()
