"""The ``pamerge`` command line: ``train``, ``evaluate``, ``record``, ``sweep``, ``demo``, ``diagnose``,
``bench``.

It parses the arguments and calls the library; the work and its checks live there (e.g. ``--resume``
is checked by :func:`pamerge.train.train`, ``--set SECTION.FIELD=VALUE`` applied by
:meth:`Preset.with_overrides <pamerge.config.Preset.with_overrides>`). The run's ``config.json`` and
checkpoints hold a changed preset, so ``evaluate``, ``record`` and ``load_policy`` rebuild that network.

Every bad value, unreadable checkpoint or unwritable ``--out`` ends with one line
``pamerge: error: ...`` and exit status 2, not a traceback (``--debug`` shows it); outputs are checked
before any simulation runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path

from pamerge.algorithms import ALGOS
from pamerge.bench import BENCH_DIR, BENCHMARKS
from pamerge.config import (
    BACKENDS,
    COLLISION_CRITERIA,
    PRESET_SECTIONS,
    PRESETS,
    Preset,
    get_preset,
)

__all__ = [
    "main",
    "build_parser",
    "error_line",
    "apply_overrides",
    "OVERRIDE_SECTIONS",
    "BENCH_DIR",
]

# Kept for one release under their former names here (BENCH_DIR: the Makefile's check-install prints
# it): OVERRIDE_SECTIONS is pamerge.config.PRESET_SECTIONS, BENCH_DIR pamerge.bench's.
OVERRIDE_SECTIONS = PRESET_SECTIONS
"""The parts of a :class:`~pamerge.config.Preset` that ``--set SECTION.FIELD=VALUE`` can change."""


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
    t.add_argument("--out", type=_path, required=True, help="run folder")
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
        "--envs",
        type=int,
        default=1,
        metavar="K",
        help="act K episodes at a time in K env processes with one batched network forward per step "
        "(the block schedule of pamerge.vector; K > 1 is another run, resumed only with the same K; "
        "with --parallel the fast path)",
    )
    _add_shield(t, "train")
    sections = ", ".join(PRESET_SECTIONS)
    _add_set(
        t,
        "change one preset field, e.g. model.history_features=relative (repeatable; sections: "
        f"{sections})",
    )

    e = sub.add_parser(
        "evaluate", parents=[debug], help="evaluate policies on held-out scenario seeds"
    )
    e.add_argument(
        "--checkpoint",
        action="append",
        nargs="+",
        default=[],
        metavar="[LABEL=]PATH",
        help="policy.pt/checkpoint.pt files (several, or repeated); results are grouped by LABEL, "
        "by default the algorithm, so training seeds of one algorithm are pooled (one label, one "
        "preset); a LABEL= also labels the unlabelled paths after it in the same --checkpoint; a "
        "path that exists is read whole, '=' and all",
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
    e.add_argument("--out", type=_path, required=True, help="JSON file")
    e.add_argument(
        "--causes",
        action="store_true",
        help="also classify every collision (pamerge.collisions); combines with --workers, --criteria",
    )
    _add_shield(e, "run every policy that sends actions")

    r = sub.add_parser("record", parents=[debug], help="record one episode into a rerun .rrd file")
    r.add_argument("--checkpoint", type=Path, default=None)
    r.add_argument(
        "--policy",
        choices=("checkpoint", "idm", "idm-fast", "idm-blind", "random"),
        default="checkpoint",
    )
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--preset", choices=sorted(PRESETS), default=None)
    r.add_argument("--backend", choices=BACKENDS, default="sumo")
    r.add_argument(
        "--out", type=_path, required=True, help="the .rrd file (open it with: rerun F.rrd)"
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
    _add_shield(r, "drive the recorded policy")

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
    _add_set(w, "change one field of the preset for every run, as in train (repeatable)")
    w.add_argument("--backend", choices=BACKENDS, default="sumo")
    w.add_argument(
        "--out",
        type=_path,
        required=True,
        help="sweep folder: <algo>/seed<k>/ runs, evaluation, summary",
    )
    w.add_argument(
        "--parallel",
        action="store_true",
        help="train each run with train --parallel (2 CPUs per run)",
    )
    w.add_argument(
        "--envs",
        type=int,
        default=1,
        metavar="K",
        help="train each run with train --envs K (K envs in lockstep; 2 CPUs per run when K > 1)",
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
    d.add_argument("--out", type=_path, default=Path("runs/demo"))
    d.add_argument("--preset", choices=sorted(PRESETS), default="small")
    d.add_argument(
        "--episodes", type=int, default=None, help="training episodes (default: the preset's)"
    )
    d.add_argument("--eval-episodes", type=int, default=50)
    d.add_argument("--seed", type=int, default=0)

    g = sub.add_parser(
        "diagnose",
        parents=[debug],
        help="a run's learner diagnostics, and its snapshots evaluated on held-out scenarios",
    )
    g.add_argument(
        "run", type=Path, metavar="RUN", help="a training run folder (pamerge train --out)"
    )
    g.add_argument(
        "--episodes", type=int, default=50, help="held-out scenarios per snapshot (default 50)"
    )
    g.add_argument(
        "--workers", type=int, default=1, help="subprocesses (libsumo runs one simulation each)"
    )
    g.add_argument(
        "--out",
        type=_path,
        default=None,
        help="the figure, a .png (default RUN/diagnosis.png); an .svg and a .json of the numbers "
        "are written beside it",
    )
    g.add_argument("--no-progress", action="store_true")

    b = sub.add_parser("bench", parents=[debug], help="run a benchmark from benchmarks/")
    b.add_argument("which", choices=sorted(BENCHMARKS), nargs="?", default="env")
    b.add_argument("args", nargs=argparse.REMAINDER)
    return p


def _path(text: str) -> Path:
    """An ``--out`` path; an empty one (which ``Path`` reads as the current folder) is refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is invalid: give a file or folder name")
    return Path(text)


def _add_set(parser: argparse.ArgumentParser, help: str) -> None:
    """``--set SECTION.FIELD=VALUE``, repeatable, collected in ``overrides``."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help=help,
    )


def _add_shield(parser: argparse.ArgumentParser, what: str) -> None:
    """``--shield``: the safety shield of :mod:`pamerge.safety` (the preset's ``safety`` section, on)."""
    parser.add_argument(
        "--shield",
        action="store_true",
        help=f"{what} under the safety shield (pamerge.safety: unsafe accelerations replaced by safe "
        "ones, from each agent's own information state); the preset's safety section, enabled",
    )


def _with_shield(preset: Preset, on: bool) -> Preset:
    """``preset`` with its ``safety`` section switched on or off (the other safety fields kept)."""
    return dataclasses.replace(preset, safety=dataclasses.replace(preset.safety, enabled=on))


def _train(a: argparse.Namespace) -> None:
    from pamerge.train import train

    preset = get_preset(a.preset).with_overrides(a.overrides)
    if a.shield:  # off: the preset's own (--set safety.enabled=true also turns it on)
        preset = _with_shield(preset, True)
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
        envs=a.envs,
    )
    print(f"run written to {out} (metrics.csv, checkpoint.pt, policy.pt)")


def _evaluate(a: argparse.Namespace) -> None:
    from pamerge.checkpoint import check_writable_file
    from pamerge.evaluate import PolicySpec, checkpoint_specs, evaluate, label_groups, write_json
    from pamerge.plots import summary_table

    check_writable_file(a.out, "--out")  # before any episode runs
    specs, first = checkpoint_specs(label_groups(a.checkpoint), out=a.out)
    preset = get_preset(a.preset) if a.preset else first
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
    # The shield is what --shield says, also for a policy trained with it (its preset has it on).
    result = run(
        specs,
        _with_shield(preset or get_preset("small"), a.shield),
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
    from pamerge.policies import env_for, resolve_policy
    from pamerge.record import check_output, record_comparison, record_episode
    from pamerge.seeds import check_seed

    seed, out = check_seed(a.seed), check_output(a.out)
    if a.compare and a.policy != "checkpoint":
        raise ValueError(
            "--compare records IDM beside a learned policy: use --policy checkpoint --checkpoint C"
        )
    preset = get_preset(a.preset) if a.preset else None
    policy, preset = resolve_policy(a.policy, a.checkpoint, preset, seed)
    safety = _with_shield(preset, True).safety if a.shield else None
    if a.compare:
        for s in record_comparison(
            policy,
            seed,
            out,
            scenario=preset.scenario,
            backend=a.backend,
            focus_agent=a.focus,
            shield=safety,
        ):
            print(s.describe())
        return
    if safety is not None:
        from pamerge.safety import shielded

        policy = shielded(policy, policy.scenario(preset.scenario), safety)
    env = env_for(policy, preset.scenario, preset.reward, a.backend, seed=seed)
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
    result = sweep(
        get_preset(a.preset).with_overrides(a.overrides),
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
        parallel=a.parallel,
        envs=a.envs,
    )
    if result["summary"] is not None:
        print(summary_markdown(result["summary"]))
        print(f"[sweep] written to {a.out}: evaluation.json, summary.json, summary.md, seeds.png")


def _diagnose(a: argparse.Namespace) -> None:
    """``pamerge diagnose``: the figure and numbers of :func:`pamerge.diagnose.diagnose`."""
    from pamerge.diagnose import diagnose

    record = diagnose(
        a.run, episodes=a.episodes, workers=a.workers, out=a.out, progress=not a.no_progress
    )
    if not record["held_out"]:
        print(
            f"{a.run} has no snapshots (train with --set train.snapshot_every=N): diagnostics only"
        )
    for h in record["held_out"]:
        print(
            f"after {h['episode']:>5} episodes: held-out collisions {h['collisions']:.3f} "
            f"± {h['collisions_ci']:.3f}, collision-free {h['collision_free']:.0%}, "
            f"speed {h['mean_speed']:.2f} m/s"
        )
    for key, when in (("noise", "all"), ("noise_second_half", "second half")):
        n = record[key]["collisions"]
        if n["checks"]:
            print(
                f"collisions, {when} ({n['checks']} checks): validation SD {n['validation_sd']:.3f} "
                f"({n['validation_scenarios']} scenarios), held-out SD {n['held_out_sd']:.3f} "
                f"({n['held_out_scenarios']} scenarios), SD a {n['validation_scenarios']}-scenario "
                f"check has by chance {n['noise_sd']:.3f}; {n['outside_band']} of {n['checks']} "
                f"checks outside its 95% band"
            )
    v = record["replay_values"]
    if v is not None:
        low, high = v["bound"]
        print(
            f"Q_tot on {v['samples']} replayed transitions (the last checkpoint): median "
            f"{v['q_median']:.2f}, largest |Q_tot| {v['q_max']:.1f}; {v['outside']:.2%} outside what a "
            f"discounted return can be [{low:.1f}, {high:.1f}]; the largest 1% of TD errors give "
            f"{v['top1_mse_share']:.0%} of the squared error"
        )
        for b in v["by_age"]:
            a0, a1 = b["ages"]
            ages = f"{a0}-{a1 - 1}" if a1 is not None else f"{a0}+"
            print(
                f"  transitions {ages} episodes old: {b['n']}, {b['outside']:.2%} outside, "
                f"mean |TD error| {b['td_abs']:.3f}, largest |Q_tot| {b['q_max']:.1f}"
            )
    print(f"written to {record['figure']} (.svg, .json beside it)")


def _demo(a: argparse.Namespace) -> None:
    from pamerge.demo import demo

    demo(a.out, a.preset, episodes=a.episodes, eval_episodes=a.eval_episodes, seed=a.seed)


def _bench(a: argparse.Namespace) -> int:
    from pamerge.bench import run_benchmark

    return run_benchmark(a.which, a.args)


def error_line(err: BaseException) -> str:
    """One line saying what went wrong: an OSError names its file and reason, others their message."""
    if isinstance(err, OSError) and err.strerror:
        where = " -> ".join(str(f) for f in (err.filename, err.filename2) if f is not None)
        return f"{where}: {err.strerror}" if where else err.strerror
    return " ".join(str(err).split()) or type(err).__name__


def _stopped(a: argparse.Namespace) -> str:
    """What an interrupted command left, and how to go on."""
    return {
        "train": "a training run can continue with --resume",
        "sweep": "run the same sweep again: finished runs are skipped, the others resumed",
        "demo": "run the same demo again: its training runs resume from their checkpoints",
        "evaluate": f"nothing written to {getattr(a, 'out', None)} (written only once every episode has run)",
        "record": f"nothing written to {getattr(a, 'out', None)}",
    }.get(a.command, "stopped")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pamerge`` console script; returns the exit status (130 after Ctrl-C, 143
    after SIGTERM: :mod:`pamerge.interrupt`)."""
    from pamerge.analysis import AttentionDiverged
    from pamerge.checkpoint import CheckpointError
    from pamerge.interrupt import SIGINT_STATUS, SIGTERM_STATUS, sigterm_seen, terminate_raises
    from pamerge.qmix import TrainingDiverged

    a = build_parser().parse_args(argv)
    handlers = {
        "train": _train,
        "evaluate": _evaluate,
        "record": _record,
        "sweep": _sweep,
        "demo": _demo,
        "diagnose": _diagnose,
        "bench": _bench,
    }
    try:
        with terminate_raises():
            status = int(handlers[a.command](a) or 0)
    except BaseException as err:
        # SIGTERM whatever exception a library made of the signal (Ray: SystemExit(1))
        term = sigterm_seen()
        if term or isinstance(err, KeyboardInterrupt):
            what = "terminated (SIGTERM)" if term else "interrupted"
            print(f"pamerge: {what}; {_stopped(a)}", file=sys.stderr)
            return SIGTERM_STATUS if term else SIGINT_STATUS
        if a.debug or not isinstance(err, Exception):
            raise
        if isinstance(err, (TrainingDiverged, AttentionDiverged)):
            print(f"pamerge: training stopped: {err}", file=sys.stderr)
            return 1
        if isinstance(
            err, (ValueError, CheckpointError, OSError, zipfile.BadZipFile, RuntimeError)
        ):
            print(f"pamerge: error: {error_line(err)}", file=sys.stderr)
            return 2
        raise
    return status


if __name__ == "__main__":
    raise SystemExit(main())
