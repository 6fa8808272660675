"""The ``pamerge`` command line: ``train``, ``evaluate``, ``record``, ``sweep``, ``demo``, ``bench``.

``pamerge train --set SECTION.FIELD=VALUE`` (repeatable) changes one field of the preset
(:meth:`Preset.with_overrides <pamerge.config.Preset.with_overrides>`), e.g.
``--set model.history_features=relative``; the run's ``config.json`` and checkpoints hold the changed
preset, so ``evaluate``, ``record`` and ``load_policy`` rebuild that network. A ``--resume`` is checked
by :func:`pamerge.train.train` itself.

Names typed on the command line (presets, algorithms, policies, backends) are resolved here or in the
one function each module offers for it. Every bad value, unreadable checkpoint or unwritable ``--out``
ends with one line ``pamerge: error: ...`` and exit status 2, not a traceback (``--debug`` shows it);
outputs are checked before any simulation runs.
"""

from __future__ import annotations

import argparse
import json
import runpy
import sys
import time
import zipfile
from collections.abc import Sequence
from pathlib import Path

from pamerge.algorithms import ALGOS
from pamerge.config import (
    BACKENDS,
    COLLISION_CRITERIA,
    PRESET_SECTIONS,
    PRESETS,
    Preset,
    get_preset,
)
from pamerge.shipped import candidates, shipped_dir

__all__ = ["main", "build_parser", "error_line", "apply_overrides", "OVERRIDE_SECTIONS"]

BENCHMARKS = {
    "env": "env_throughput.py",
    "network": "network_throughput.py",
    "backends": "backend_throughput.py",
    "training": "training_throughput.py",
    "exact": "exact_speedups.py",
    "record": "record_overhead.py",
}
BENCH_DIR = shipped_dir(
    "benchmarks"
)  # beside pamerge/ in a checkout, <prefix>/share/pamerge/ when installed


OVERRIDE_SECTIONS = PRESET_SECTIONS
"""The parts of a :class:`~pamerge.config.Preset` that ``--set SECTION.FIELD=VALUE`` can change (kept
here for one release: :data:`pamerge.config.PRESET_SECTIONS`)."""


def apply_overrides(preset: Preset, overrides: Sequence[str]) -> Preset:
    """:meth:`Preset.with_overrides <pamerge.config.Preset.with_overrides>` (kept for one release)."""
    return preset.with_overrides(overrides)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used for ``--help`` in the README)."""
    p = argparse.ArgumentParser(
        prog="pamerge", description="Partial-attention QMIX for safe highway merging."
    )
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    # --debug also after the command (pamerge train --debug ...); SUPPRESS keeps the top level's value otherwise.
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show the full traceback"
    )
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", parents=[debug], help="train PA-QMIX or VQMIX")
    t.add_argument("--preset", choices=sorted(PRESETS), default="small")
    t.add_argument("--algo", choices=ALGOS, default="pa-qmix")
    t.add_argument("--backend", choices=BACKENDS, default="sumo")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, required=True, help="run folder")
    t.add_argument("--episodes", type=int, default=None, help="override the preset's episode count")
    t.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last checkpoint"
    )
    t.add_argument("--no-progress", action="store_true")
    t.add_argument(
        "--parallel",
        action="store_true",
        help="act in this process and learn in a second one (both cores; the fixed schedule of "
        "pamerge.parallel: another run than the sequential one, as reproducible)",
    )
    t.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="change one preset field, e.g. model.history_features=relative (repeatable; sections: "
        + ", ".join(OVERRIDE_SECTIONS)
        + ")",
    )

    e = sub.add_parser(
        "evaluate", parents=[debug], help="evaluate policies on held-out scenario seeds"
    )
    e.add_argument(
        "--checkpoint",
        action="extend",
        nargs="+",
        default=[],
        metavar="[LABEL=]PATH",
        help="policy.pt/checkpoint.pt files (several, or repeated); results are grouped by LABEL, "
        "by default the algorithm, so training seeds of one algorithm are pooled",
    )
    e.add_argument(
        "--policy",
        nargs="+",
        default=[],
        help="baselines to add: idm (SUMO's stock IDM, yields at the merge), idm-blind (IDM from the "
        "front vehicle only, through the agents' interface: can crash), idm-fast (stock IDM "
        "with desired speed v_max), random",
    )
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="scenario to evaluate on (default: the first checkpoint's, else small)",
    )
    e.add_argument(
        "--criteria",
        nargs="+",
        choices=COLLISION_CRITERIA,
        default=[],
        help="also report collisions_<criterion> exactly for these collision criteria: each one "
        "other than the preset's (overlap) runs the episodes again (sumo only), e.g. "
        "--criteria overlap mingap",
    )
    e.add_argument("--backend", choices=BACKENDS, default="sumo")
    e.add_argument(
        "--workers", type=int, default=1, help="subprocesses (libsumo runs one simulation each)"
    )
    e.add_argument("--out", type=Path, required=True, help="JSON file")
    e.add_argument(
        "--causes",
        action="store_true",
        help="also classify every collision (pamerge.collisions); combines with --workers, --criteria",
    )

    r = sub.add_parser("record", parents=[debug], help="record one episode into a rerun .rrd file")
    r.add_argument("--checkpoint", type=Path, default=None)
    r.add_argument("--policy", choices=("checkpoint", "idm", "random"), default="checkpoint")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--preset", choices=sorted(PRESETS), default=None)
    r.add_argument("--backend", choices=BACKENDS, default="sumo")
    r.add_argument(
        "--out", type=Path, required=True, help="the .rrd file (open it with: rerun F.rrd)"
    )
    r.add_argument(
        "--focus",
        default=None,
        metavar="AGENT",
        help="agent the viewer layout shows first, e.g. veh03 (default: a ramp agent with neighbours)",
    )
    r.add_argument(
        "--compare",
        action="store_true",
        help="also record IDM on the same seed, in the same file (roads one above the other)",
    )

    w = sub.add_parser(
        "sweep",
        parents=[debug],
        help="train (algo, seed) runs as Ray tasks, evaluate them, summarise over seeds",
    )
    w.add_argument(
        "--algo", default="pa-qmix,vqmix", help="comma-separated algorithms (default pa-qmix,vqmix)"
    )
    w.add_argument(
        "--seeds", default="0-9", help="training seeds: 0-9 (range, ends included), 0,2,5 or 0-3,7"
    )
    w.add_argument("--preset", choices=sorted(PRESETS), default="small")
    w.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="change one field of the preset for every run, as in train (repeatable)",
    )
    w.add_argument("--backend", choices=BACKENDS, default="sumo")
    w.add_argument(
        "--out",
        type=Path,
        required=True,
        help="sweep folder: <algo>/seed<k>/ runs, evaluation, summary",
    )
    w.add_argument(
        "--address", default=None, help="an existing Ray cluster (default: start a local Ray)"
    )
    w.add_argument(
        "--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)"
    )
    w.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="training episodes per run (default: the preset's)",
    )
    w.add_argument(
        "--eval-episodes",
        type=int,
        default=100,
        help="held-out scenarios per run and baseline (0: skip)",
    )
    w.add_argument(
        "--baselines",
        default="idm,random",
        help="comma-separated baselines to evaluate beside the runs",
    )
    w.add_argument(
        "--checkpoint-kind",
        choices=("final", "best"),
        default="final",
        help="evaluate each run's policy.pt (final, default) or best.pt (best validation check)",
    )

    d = sub.add_parser(
        "demo", parents=[debug], help="train PA-QMIX and VQMIX, evaluate against IDM, write figures"
    )
    d.add_argument("--out", type=Path, default=Path("runs/demo"))
    d.add_argument("--preset", choices=sorted(PRESETS), default="small")
    d.add_argument(
        "--episodes", type=int, default=None, help="training episodes (default: the preset's)"
    )
    d.add_argument("--eval-episodes", type=int, default=50)
    d.add_argument("--seed", type=int, default=0)

    b = sub.add_parser("bench", parents=[debug], help="run a benchmark from benchmarks/")
    b.add_argument("which", choices=sorted(BENCHMARKS), nargs="?", default="env")
    b.add_argument("args", nargs=argparse.REMAINDER)
    return p


def _train(a: argparse.Namespace) -> None:
    from pamerge.train import train

    preset = get_preset(a.preset).with_overrides(a.overrides)  # train() checks a --resume
    out = train(
        preset,
        a.algo,
        a.seed,
        a.out,
        backend=a.backend,
        resume=a.resume,
        episodes=a.episodes,
        progress=not a.no_progress,
        parallel=a.parallel,
    )
    print(f"run written to {out} (metrics.csv, checkpoint.pt, policy.pt)")


def _evaluate(a: argparse.Namespace) -> None:
    from pamerge.checkpoint import check_writable_file, load_checkpoint
    from pamerge.config import Preset
    from pamerge.evaluate import PolicySpec, evaluate, write_json
    from pamerge.plots import summary_table

    check_writable_file(a.out, "--out")  # before any episode runs
    specs = []
    preset = get_preset(a.preset) if a.preset else None
    for arg in a.checkpoint:
        label, _, ck = arg.rpartition("=") if "=" in arg else ("", "", arg)
        data = load_checkpoint(ck)
        specs.append(PolicySpec(data["algo"], ck, label or None))
        preset = preset or Preset.from_dict(data["preset"])
    for name in a.policy:
        if name in ALGOS:
            raise ValueError(
                f"policy {name!r} comes from a checkpoint: pass --checkpoint PATH instead"
            )
        specs.append(PolicySpec(name))
    if not specs:
        raise ValueError(
            "nothing to evaluate: give --checkpoint PATH and/or --policy idm idm-blind idm-fast random"
        )
    run = evaluate
    if a.causes:
        from pamerge.collisions import evaluate_with_causes as run  # evaluate's result, plus causes
    result = run(
        specs,
        preset or get_preset("small"),
        a.episodes,
        backend=a.backend,
        workers=a.workers,
        criteria=a.criteria,
    )
    write_json(result, a.out)
    print(summary_table(result))
    if a.causes:
        print("collision causes:", json.dumps(result["causes"]))
    print(f"written to {a.out}")


def _record(a: argparse.Namespace) -> None:
    """``pamerge record``: one policy's episode, or IDM beside a checkpoint's policy (``--compare``)."""
    from pamerge.checkpoint import load_checkpoint
    from pamerge.config import Preset
    from pamerge.env import MergeEnv
    from pamerge.policies import load_policy, make_policy
    from pamerge.record import check_output, record_comparison, record_episode
    from pamerge.seeds import check_seed

    seed, out = check_seed(a.seed), check_output(a.out)
    preset = get_preset(a.preset) if a.preset else None
    if a.policy == "checkpoint":
        if a.checkpoint is None:
            raise ValueError(
                "--policy checkpoint needs --checkpoint PATH (or choose --policy idm or random)"
            )
        learned = load_policy(a.checkpoint)
        preset = preset or learned.preset
        if a.compare:
            for s in record_comparison(
                learned, seed, out, scenario=preset.scenario, backend=a.backend, focus_agent=a.focus
            ):
                print(s.describe())
            return
        policy = learned
    else:
        if a.compare:
            raise ValueError(
                "--compare records IDM beside a learned policy: use --policy checkpoint --checkpoint C"
            )
        if (
            preset is None and a.checkpoint is not None
        ):  # the checkpoint's scenario, for comparable seeds
            preset = Preset.from_dict(load_checkpoint(a.checkpoint)["preset"])
        preset = preset or get_preset("small")
        policy = make_policy(a.policy, seed=seed, n_actions=preset.scenario.n_actions)
    env = MergeEnv(
        preset.scenario, preset.reward, backend=a.backend, controller=policy.controller, seed=seed
    )
    try:
        print(record_episode(policy, env, seed, out, focus_agent=a.focus).describe())
    finally:
        env.close()


def _sweep(a: argparse.Namespace) -> None:
    from pamerge.sweep import parse_seeds, summary_markdown, sweep

    if a.num_cpus is not None and a.num_cpus < 1:
        raise ValueError(f"--num-cpus = {a.num_cpus} is invalid: must be >= 1")
    if a.address and a.num_cpus is not None:
        raise ValueError(
            "--num-cpus sizes a local Ray; it cannot be combined with --address (the cluster has its own)"
        )
    preset = get_preset(a.preset).with_overrides(a.overrides)
    result = sweep(
        preset,
        a.algo.split(","),
        parse_seeds(a.seeds),
        a.out,
        address=a.address,
        num_cpus=a.num_cpus,
        backend=a.backend,
        episodes=a.episodes,
        eval_episodes=a.eval_episodes,
        baselines=[b for b in a.baselines.split(",") if b],
        checkpoint=a.checkpoint_kind,
    )
    if result["summary"] is not None:
        print(summary_markdown(result["summary"]))
        print(f"[sweep] written to {a.out}: evaluation.json, summary.json, summary.md, seeds.png")


def _demo(a: argparse.Namespace) -> None:
    from pamerge.checkpoint import check_writable_dir
    from pamerge.evaluate import PolicySpec, evaluate, write_json
    from pamerge.plots import evaluation_comparison, summary_table, training_curves
    from pamerge.train import train

    preset, out = get_preset(a.preset), check_writable_dir(a.out, "--out")
    t0 = time.perf_counter()
    runs = {}
    for algo in ALGOS:
        run = out / f"{algo}-seed{a.seed}"
        resume = (run / "checkpoint.pt").exists()
        print(
            f"[demo] training {algo} ({a.preset} preset, seed {a.seed}){' - resuming' if resume else ''}"
        )
        train(preset, algo, a.seed, run, resume=resume, episodes=a.episodes)
        runs[algo] = [run]
    training_curves(runs, out / "training_curves")
    specs = [
        PolicySpec("pa-qmix", str(runs["pa-qmix"][0] / "policy.pt")),
        PolicySpec("vqmix", str(runs["vqmix"][0] / "policy.pt")),
        PolicySpec("idm"),
        PolicySpec("random"),
    ]
    print(f"[demo] evaluating on {a.eval_episodes} held-out seeds")
    result = evaluate(specs, preset, a.eval_episodes, workers=2)
    write_json(result, out / "evaluation.json")
    evaluation_comparison(result, out=out / "evaluation")
    table = summary_table(result)
    (out / "summary.md").write_text(
        f"# pamerge demo ({a.preset} preset, training seed {a.seed}, "
        f"{a.eval_episodes} held-out episodes)\n\n{table}\n"
    )
    print(table)
    print(_demo_among_shipped(result, a.preset, a.seed))
    print(f"[demo] done in {time.perf_counter() - t0:.0f} s; figures and summary.md in {out}")


def _demo_among_shipped(result: dict, preset: str, seed: int) -> str:
    """Where the demo's training seed falls among the shipped seeds (their ``policy.pt``, on the same
    held-out scenarios): a demo run is one more draw from the seed distribution, exact only on the CPU
    type that made the shipped runs."""
    from pamerge.pretrained import load_evaluation
    from pamerge.stats import place_among, shipped_seed_values

    try:
        shipped = load_evaluation(preset)
    except (ValueError, OSError):
        return f"[demo] no shipped {preset!r} results to compare this seed with"
    lines = [
        f"[demo] this run (training seed {seed}) among the shipped {preset!r} training seeds, collisions per "
        f"episode of policy.pt on the same held-out scenarios:"
    ]
    for algo in ALGOS:
        rows = result["episodes"].get(algo, [])
        if not rows:
            continue
        scenarios = [int(r["seed"]) for r in rows]
        others = shipped_seed_values(shipped, f"{algo}-final", "collisions", scenarios)
        mine = float(sum(float(r["collisions"]) for r in rows) / len(rows))
        where = (
            place_among(mine, list(others.values()))
            if others
            else f"{mine:.3g} (no shipped seeds on these scenarios)"
        )
        lines.append(f"  {algo:<8} {where}")
    return "\n".join(lines)


def _bench(a: argparse.Namespace) -> None:
    path = BENCH_DIR / BENCHMARKS[a.which]
    if not path.exists():
        raise FileNotFoundError(
            f"benchmark {path} not found; looked in "
            f"{', '.join(str(p) for p in candidates('benchmarks'))} (set PAMERGE_DATA to a "
            f"folder holding benchmarks/)"
        )
    sys.argv = [str(path), *a.args]
    runpy.run_path(str(path), run_name="__main__")


def error_line(err: BaseException) -> str:
    """One line saying what went wrong: an OSError names its file and reason, others their message."""
    if isinstance(err, OSError) and err.strerror:
        where = " -> ".join(str(f) for f in (err.filename, err.filename2) if f is not None)
        return f"{where}: {err.strerror}" if where else err.strerror
    text = " ".join(str(err).split()) or type(err).__name__
    return text


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pamerge`` console script; returns the exit status."""
    from pamerge.checkpoint import CheckpointError
    from pamerge.qmix import TrainingDiverged

    a = build_parser().parse_args(argv)
    handlers = {
        "train": _train,
        "evaluate": _evaluate,
        "record": _record,
        "sweep": _sweep,
        "demo": _demo,
        "bench": _bench,
    }
    try:
        handlers[a.command](a)
    except TrainingDiverged as err:
        if a.debug:
            raise
        print(f"pamerge: training stopped: {err}", file=sys.stderr)
        return 1
    except (ValueError, CheckpointError, OSError, zipfile.BadZipFile, RuntimeError) as err:
        if a.debug:
            raise
        print(f"pamerge: error: {error_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = (
            "run the same sweep again: finished runs are skipped, the others resumed"
            if a.command == "sweep"
            else "a training run can continue with --resume"
        )
        print(f"pamerge: interrupted; {again}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
