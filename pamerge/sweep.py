"""Seed sweeps on Ray: ``pamerge sweep --algo pa-qmix,vqmix --seeds 0-9 --preset small --out DIR``.

Each (algorithm, training seed) is one Ray task (``num_cpus=1``; 2 for a run with ``parallel`` or
``envs`` > 1, ``pamerge sweep --parallel --envs 4``) that calls :func:`pamerge.train.train`
into ``DIR/<algo>/seed<k>/``, on a local Ray started here (``ray.init(num_cpus=...)``) or on an existing
cluster (``address``; every node needs pamerge installed and ``DIR`` on a shared file system). A task
runs in a fresh worker process (``max_calls=1``): libsumo holds one simulation per process, and a fresh
process makes the run the same as ``pamerge train`` of the same (preset, algo, seed) started by hand.

Runs are resumable: a folder whose ``policy.pt`` exists (with the same configuration and episode count)
is skipped, one with only a ``checkpoint.pt`` (a killed task) is resumed with ``train(resume=True)``, and
a folder written with another configuration is an error, not silently overwritten. Then every run is
evaluated on the same held-out scenarios (one Ray task per checkpoint or baseline, through
:func:`pamerge.evaluate.evaluate`) into ``DIR/evaluation.json``, summarised over seeds
(:func:`pamerge.stats.seed_summary`) into ``DIR/summary.json`` and ``DIR/summary.md``, and drawn as the
per-seed strip plot ``DIR/seeds.png``.

Ray is an optional dependency: ``pip install 'pamerge[sweep]'``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pamerge.algorithms import ALGOS
from pamerge.checkpoint import check_writable_dir, load_checkpoint
from pamerge.config import Preset
from pamerge.interrupt import keep_handlers, signals_held
from pamerge.run_folder import CHECKPOINT, PARALLEL, POLICY, SEQUENTIAL, RunConfig, read_config
from pamerge.seeds import check_seed

__all__ = [
    "RunSpec",
    "CHECKPOINT_KINDS",
    "MAX_SEEDS",
    "parse_seeds",
    "parse_names",
    "run_config",
    "run_state",
    "import_ray",
    "sweep",
    "summary_markdown",
]

MAX_SEEDS = 10_000
"""Most training seeds one sweep takes (each is a run: more is a typo, not a plan)."""

CHECKPOINT_KINDS = {"final": "policy.pt", "best": "best.pt"}
"""Which file of a run the evaluation uses: ``final`` (default, as the shipped evaluation) or ``best``."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of a sweep: ``algo`` with training seed ``seed`` in ``folder``."""

    algo: str
    seed: int
    folder: Path

    @property
    def name(self) -> str:
        """``algo/seed<k>``, as in progress lines and error messages."""
        return f"{self.algo}/seed{self.seed}"


def parse_seeds(text: str) -> list[int]:
    """``"0-9"`` (inclusive range), ``"0,2,5"`` or a mix (``"0-3,7"``) -> sorted unique seeds; ``ValueError``
    naming the bad part otherwise."""
    parts: list[tuple[int, int]] = []  # (low, high), ends included
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo_s, hi_s = part.split("-", 1)
                lo, hi = int(lo_s), int(hi_s)
                if hi < lo:
                    raise ValueError
            else:
                lo = hi = int(part)
        except ValueError:
            raise ValueError(
                f"--seeds = {text!r} is invalid at {part!r}: give seeds like 0-9 (a range, ends "
                f"included), 0,2,5 or 0-3,7"
            ) from None
        check_seed(lo, "--seeds value")
        check_seed(hi, "--seeds value")
        parts.append((lo, hi))
    count = sum(hi - lo + 1 for lo, hi in parts)  # before building; overlaps count twice
    if count > MAX_SEEDS:
        raise ValueError(
            f"--seeds = {text!r} is invalid: {count:,} seeds, each a training run; a sweep takes at "
            f"most {MAX_SEEDS:,}"
        )
    return sorted({s for lo, hi in parts for s in range(lo, hi + 1)})


def parse_names(text: str | Sequence[str], allowed: Sequence[str], what: str) -> list[str]:
    """Comma-separated names (or a list) -> the list, each checked against ``allowed``."""
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ValueError(f"{what} = {bad[0]!r} is invalid: choose from {list(allowed)}")
    return names


def run_config(
    preset: Preset, algo: str, seed: int, backend: str, parallel: bool = False, envs: int = 1
) -> RunConfig:
    """The run configuration that :func:`pamerge.train.train` records for this run (``config.json``):
    its schedule included (``parallel``: two processes; ``envs``: K envs in lockstep)."""
    return RunConfig(preset, algo, seed, backend, PARALLEL if parallel else SEQUENTIAL, envs)


def run_state(run: RunSpec, config: RunConfig, episodes: int) -> str:
    """``"done"`` (policy.pt of ``episodes`` episodes), ``"resume"`` (a checkpoint.pt), or ``"new"``.

    A folder written with another configuration (:meth:`RunConfig.differences
    <pamerge.run_folder.RunConfig.differences>`, the rule ``train --resume`` applies) or episode count
    raises ``ValueError`` saying what differs.
    """
    try:
        found = read_config(run.folder)
    except ValueError as err:
        raise ValueError(f"{err}; move the folder away or choose another --out") from None
    if found is None:
        if (run.folder / CHECKPOINT).exists() or (run.folder / POLICY).exists():
            raise ValueError(
                f"{run.folder} holds a run without config.json; move it away or choose another --out"
            )
        return "new"
    diffs = config.differences(found)
    if diffs:
        shown = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, a, b in diffs[:3]) + (
            " ..." if len(diffs) > 3 else ""
        )
        raise ValueError(
            f"{run.folder} was trained with another configuration ({shown}); use the same "
            f"--preset/--backend/--parallel/--envs as before, or another --out"
        )
    policy = run.folder / POLICY
    if policy.exists():
        done = int(load_checkpoint(policy).get("episodes", -1))
        if done != episodes:
            raise ValueError(
                f"{run.folder} holds a finished run of {done} episodes, the sweep asks for {episodes}; "
                f"use the same --episodes as before, or another --out"
            )
        return "done"
    if (run.folder / CHECKPOINT).exists():
        done = int(load_checkpoint(run.folder / CHECKPOINT)["episode"])
        if done > episodes:
            raise ValueError(
                f"{run.folder} has already trained {done} episodes, the sweep asks for {episodes}"
            )
        return "resume"
    return "new"


def import_ray() -> Any:
    """The ``ray`` module, or a ``RuntimeError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "pamerge sweep needs Ray, which is not installed: pip install 'pamerge[sweep]'"
        ) from None
    return ray


CANCEL_WAIT = 20.0
"""Seconds an interrupted sweep waits for its cancelled tasks to stop before it shuts Ray down."""
ADDRESS_TIMEOUT = 10.0
"""Seconds to wait for a Ray cluster's head to accept a connection (``--address``)."""


def _check_address(address: str, timeout: float = ADDRESS_TIMEOUT) -> None:
    """A ``RuntimeError`` naming ``address`` unless something accepts a TCP connection there within
    ``timeout`` s: ``ray.init`` retries an address nobody answers at for ever. ``auto`` and ``local``
    (Ray finds or starts the cluster itself) are left to Ray."""
    if address in ("auto", "local"):
        return
    where = address.removeprefix("ray://")
    host, _, port = where.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(
            f"--address = {address!r} is invalid: give the head node's HOST:PORT (ray start --head "
            f"prints it), ray://HOST:PORT, or auto"
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        why = f"no answer within {timeout:g} s" if isinstance(err, TimeoutError) else err.strerror
        raise RuntimeError(
            f"--address = {address!r}: no Ray cluster answers there ({why or err}); start one with "
            f"`ray start --head`, or leave --address out for a local Ray"
        ) from None


# -- what runs on a Ray worker ---------------------------------------------------------------------------


def _train_task(
    preset_dict: dict,
    algo: str,
    seed: int,
    folder: str,
    backend: str,
    episodes: int,
    parallel: bool = False,
    envs: int = 1,
) -> dict[str, Any]:
    """Train one run in this (fresh) worker process; returns timing and the thread settings it ran with.

    Whether to resume is decided here, from the folder, not by the driver: Ray retries a task whose
    worker died, and the retry must continue from the checkpoint the dead worker left.
    """
    import torch

    from pamerge.interrupt import redeliver_swallowed
    from pamerge.train import train

    redeliver_swallowed()
    t0 = time.perf_counter()
    resume = (Path(folder) / "checkpoint.pt").exists()
    train(
        Preset.from_dict(preset_dict),
        algo,
        seed,
        folder,
        backend=backend,
        resume=resume,
        episodes=episodes,
        progress=False,
        parallel=parallel,
        envs=envs,
    )
    env = {
        k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "ATEN_CPU_CAPABILITY")
    }
    return {
        "seconds": time.perf_counter() - t0,
        "pid": os.getpid(),
        "resumed": resume,
        "env": env,
        "torch_threads_after": torch.get_num_threads(),
    }


def _evaluate_task(spec: Any, preset_dict: dict, episodes: int, backend: str) -> dict[str, Any]:
    """Evaluate one policy spec on the held-out scenarios; returns its evaluation result."""
    import torch

    from pamerge.evaluate import evaluate
    from pamerge.interrupt import redeliver_swallowed

    redeliver_swallowed()
    torch.set_num_threads(1)  # as training: one thread, the same numbers on every worker
    return evaluate(
        [spec], Preset.from_dict(preset_dict), episodes, backend=backend, progress=False
    )


def _drain(
    ray: Any,
    pending: dict[Any, str],
    what: str,
    progress: bool,
    report: Callable[[str], None],
    show: Callable[[str], str] = str,
) -> tuple[dict[str, Any], dict[str, BaseException]]:
    """Wait for every task in ``pending`` ({ref: name}); a line per finished task, results and failures by name."""
    done: dict[str, Any] = {}
    failed: dict[str, BaseException] = {}
    total, t0 = len(pending), time.perf_counter()
    refs = list(pending)
    try:
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            name = pending[ready[0]]
            try:
                done[name] = ray.get(ready[0])
                status = "ok"
            except Exception as err:
                failed[name] = getattr(err, "cause", None) or err
                status = f"FAILED ({type(failed[name]).__name__}: {str(failed[name]).splitlines()[0][:160]})"
            if progress:
                report(
                    f"[sweep] {what} {len(done) + len(failed)}/{total} done ({time.perf_counter() - t0:.0f} s): "
                    f"{show(name)} {status}"
                )
    except BaseException:  # Ctrl-C, SIGTERM: the running tasks stop through their finally blocks
        with signals_held():  # (their SUMO folders go) before ray.shutdown ends their processes
            for ref in refs:
                ray.cancel(ref)
            ray.wait(refs, num_returns=len(refs), timeout=CANCEL_WAIT)
        raise
    return done, failed


def sweep(
    preset: Preset,
    algos: Sequence[str],
    seeds: Sequence[int],
    out: Path | str,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    backend: str = "sumo",
    episodes: int | None = None,
    eval_episodes: int = 100,
    baselines: Sequence[str] = ("idm", "random"),
    checkpoint: str = "final",
    parallel: bool = False,
    envs: int = 1,
    progress: bool = True,
    report: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train every (algo, seed) as a Ray task, evaluate all runs and baselines, summarise over seeds.

    Args:
        preset: the configuration every run trains with.
        algos, seeds: the grid; runs go to ``out/<algo>/seed<k>/``.
        address: an existing Ray cluster (``ray.init(address=...)``); None starts a local Ray with
            ``num_cpus`` CPUs (default: all). A Ray already initialised in this process is used as it is.
        episodes: training episodes per run (default the preset's).
        eval_episodes: held-out scenarios (seeds >= 10⁹) every run and baseline is evaluated on; 0 skips
            the evaluation and summary.
        baselines: policies without training added to the evaluation (``idm``, ``random``, ...).
        checkpoint: ``final`` (``policy.pt``, default) or ``best`` (``best.pt``, best validation check).
        parallel, envs: each run's schedule, as ``pamerge train --parallel --envs K``
            (:mod:`pamerge.parallel`, :mod:`pamerge.vector`); a run on either asks Ray for 2 CPUs (at
            most the cluster's), so a 2-core machine trains one such run at a time.
        progress: print a line per finished task (``report``).

    Returns ``{"runs": {name: status}, "train": {name: task info}, "evaluation": result or None,
    "summary": seed summary or None}``; writes ``evaluation.json``, ``summary.json``, ``summary.md`` and
    ``seeds.png`` in ``out``. A failed training task raises ``RuntimeError`` naming every failed run,
    after the others have finished.
    """
    from pamerge.evaluate import PolicySpec, check_episodes, write_json
    from pamerge.policies import POLICY_NAMES

    algos = parse_names(algos, ALGOS, "--algo")
    if not algos:
        raise ValueError(f"--algo is empty: choose from {list(ALGOS)}")
    seeds = [check_seed(s, "--seeds value") for s in seeds]
    if not seeds:
        raise ValueError("--seeds is empty: give seeds like 0-9 or 0,2,5")
    baselines = parse_names(baselines, [p for p in POLICY_NAMES if p not in ALGOS], "--baselines")
    if checkpoint not in CHECKPOINT_KINDS:
        raise ValueError(
            f"--checkpoint-kind = {checkpoint!r} is invalid: choose from {list(CHECKPOINT_KINDS)}"
        )
    check_episodes(eval_episodes, "--eval-episodes", minimum=0)  # before any training, not after
    from pamerge.vector import check_envs

    envs = check_envs(envs)
    total = episodes if episodes is not None else preset.train.episodes
    if total < 1:
        raise ValueError(f"--episodes = {total} is invalid: must be >= 1")
    out = check_writable_dir(
        Path(out).resolve(), "--out"
    )  # absolute: workers may run in another folder
    runs = [RunSpec(a, s, out / a / f"seed{s}") for a in algos for s in seeds]
    states = {
        r.name: run_state(r, run_config(preset, r.algo, r.seed, backend, parallel, envs), total)
        for r in runs
    }  # fail early

    ray = import_ray()
    if eval_episodes == 0 and all(v == "done" for v in states.values()):
        if progress:
            report(
                f"[sweep] all {len(runs)} runs in {out} are finished; nothing to train or evaluate"
            )
        return {"runs": states, "train": {}, "evaluation": None, "summary": None}
    started_here = not ray.is_initialized()
    try:  # from here on an interrupted or failed sweep shuts down the Ray it started
        if started_here:
            t0 = time.perf_counter()
            # ray.init makes SIGTERM sys.exit(15): keep the CLI's handler (exit status 143)
            with keep_handlers():
                if address:
                    _check_address(address)
                    ray.init(address=address, log_to_driver=True)
                else:
                    ray.init(
                        num_cpus=num_cpus or os.cpu_count() or 1,
                        include_dashboard=False,
                        object_store_memory=128 * 2**20,
                    )  # the tasks pass paths and small dicts, not arrays
            if progress:
                report(
                    f"[sweep] Ray {'at ' + address if address else 'started locally'} in "
                    f"{time.perf_counter() - t0:.1f} s: {ray.cluster_resources().get('CPU', 0):.0f} CPUs"
                )
        # A two-process or K-env run keeps two cores busy: ask for two (never more than Ray has).
        cpus = (
            min(2, max(1, int(ray.cluster_resources().get("CPU", 1))))
            if parallel or envs > 1
            else 1
        )
        train_remote = ray.remote(num_cpus=cpus, max_calls=1)(_train_task)
        todo = {
            train_remote.remote(
                preset.to_dict(), r.algo, r.seed, str(r.folder), backend, total, parallel, envs
            ): r.name
            for r in runs
            if states[r.name] != "done"
        }
        if progress:
            counts = {k: sum(v == k for v in states.values()) for k in ("new", "resume", "done")}
            report(
                f"[sweep] {len(runs)} runs ({preset.name} preset, {total} episodes each): {counts['new']} to "
                f"train, {counts['resume']} to resume, {counts['done']} finished (skipped)"
            )
        trained, failed = _drain(ray, todo, "training", progress, report)
        if failed:
            lines = "; ".join(
                f"{n}: {type(e).__name__}: {str(e).splitlines()[0][:200]}"
                for n, e in failed.items()
            )
            raise RuntimeError(
                f"{len(failed)} of {len(todo)} training runs failed ({lines}); the others are in {out}; "
                f"run the same sweep again to resume the failed ones"
            )
        result: dict[str, Any] = {
            "runs": states,
            "train": trained,
            "evaluation": None,
            "summary": None,
        }
        if eval_episodes == 0:
            return result

        # -- evaluation: every run and baseline on the same held-out scenarios, one task each ------------
        specs = [PolicySpec(r.algo, str(r.folder / CHECKPOINT_KINDS[checkpoint])) for r in runs]
        missing = [s.checkpoint for s in specs if not Path(str(s.checkpoint)).exists()]
        if missing:
            raise ValueError(
                f"{len(missing)} runs have no {CHECKPOINT_KINDS[checkpoint]} (e.g. {missing[0]}); a run "
                f"writes best.pt only when its preset validates (validation_episodes > 0): use "
                f"--checkpoint-kind final"
            )
        specs += [PolicySpec(b) for b in baselines]
        eval_remote = ray.remote(num_cpus=1)(
            _evaluate_task
        )  # self-contained: a worker may run several
        todo = {
            eval_remote.remote(spec, preset.to_dict(), eval_episodes, backend): spec.checkpoint
            or spec.name
            for spec in specs
        }  # keyed by the absolute checkpoint path: _evaluation looks results up by it
        parts, failed = _drain(
            ray,
            todo,
            "evaluation",
            progress,
            report,
            show=lambda n: os.path.relpath(n, out) if os.path.isabs(n) else n,
        )
        if failed:
            lines = "; ".join(
                f"{n}: {type(e).__name__}: {str(e).splitlines()[0][:200]}"
                for n, e in failed.items()
            )
            raise RuntimeError(f"{len(failed)} evaluation tasks failed ({lines})")
    finally:
        if started_here:
            ray.shutdown()
    evaluation = _evaluation(parts, specs, out)
    write_json(evaluation, out / "evaluation.json")
    result.update(evaluation=evaluation, summary=_summarise(evaluation, out, algos, checkpoint))
    return result


def _evaluation(
    parts: dict[str, dict[str, Any]], specs: Sequence[Any], out: Path
) -> dict[str, Any]:
    """One evaluation result from the per-spec task results (:func:`pamerge.evaluate.merge_results`, in
    spec order); checkpoints and sources are written relative to ``out`` (``pa-qmix/seed0/policy.pt``), so
    the folder can move."""
    from pamerge.evaluate import merge_results

    results = []
    for spec in specs:  # spec order: labels and rows in a fixed order
        part = parts[spec.checkpoint or spec.name]
        if spec.checkpoint:
            rel = os.path.relpath(spec.checkpoint, out)
            part = {
                **part,
                "config": {
                    **part["config"],
                    "policies": [{**p, "checkpoint": rel} for p in part["config"]["policies"]],
                },
                "episodes": {
                    label: [{**r, "source": rel} for r in rows]
                    for label, rows in part["episodes"].items()
                },
            }
        results.append(part)
    return functools.reduce(merge_results, results)


def _summarise(
    evaluation: dict[str, Any], out: Path, algos: Sequence[str], checkpoint: str
) -> dict[str, Any]:
    """Seed-level summary -> summary.json, summary.md (printed by the CLI) and the strip plot seeds.png."""
    from pamerge.checkpoint import atomic_write
    from pamerge.plots import seed_strip
    from pamerge.stats import seed_summary

    pairs = [(a, b) for i, a in enumerate(algos) for b in algos[i + 1 :]]
    summary = seed_summary(evaluation, compare_pairs=pairs)
    summary["checkpoint"] = CHECKPOINT_KINDS[checkpoint]
    atomic_write(out / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))
    atomic_write(out / "summary.md", lambda tmp: tmp.write_text(summary_markdown(summary) + "\n"))
    import matplotlib.pyplot as plt

    fig = seed_strip(evaluation, summary, out=out / "seeds")
    plt.close(fig)
    return summary


def _seed_names(per_seed: dict[str, float]) -> list[str]:
    """``pa-qmix/seed3/policy.pt`` -> ``seed3`` (the run folder's name); other sources as they are."""
    return [
        Path(src).parent.name if Path(src).suffix == ".pt" and Path(src).parent.name else src
        for src in per_seed
    ]


def _fmt(x: float, digits: int) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def summary_markdown(
    summary: dict[str, Any],
    metrics: Sequence[str] = ("collisions", "collision_free", "mean_speed", "reward"),
) -> str:
    """The seed-level table (mean ± 95% t half-width over seeds; one-run baselines: mean and scenario
    bootstrap interval) and each test as a Markdown text."""
    head = "| policy | seeds | scenarios/seed | " + " | ".join(metrics) + " |"
    lines = [head, "|" + " --- |" * (len(metrics) + 3)]
    for label, s in summary["labels"].items():
        if s["seeds"] > 1:
            cells = [f"{_fmt(s[m]['mean'], 3)} ± {_fmt(s[m]['ci95'], 3)}" for m in metrics]
        else:
            cells = [
                f"{_fmt(s[m]['mean'], 3)} [{_fmt(s[m]['boot_low'], 3)}, {_fmt(s[m]['boot_high'], 3)}]"
                for m in metrics
            ]
        lines.append(f"| {label} | {s['seeds']} | {s['scenarios']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Learned policies: mean ± 95% t half-width over training seeds (scenarios averaged within a seed "
        f"first; evaluated file: {summary.get('checkpoint', 'policy.pt')}). Single-run baselines: mean "
        "[95% bootstrap interval over scenarios].",
    ]
    per_seed = [
        f"- {label} {m} per seed ({', '.join(_seed_names(s[m]['per_seed']))}): "
        + ", ".join(f"{v:.3f}" for v in s[m]["per_seed"].values())
        for label, s in summary["labels"].items()
        if s["seeds"] > 1
        for m in dict.fromkeys((metrics[0], *(k for k in ("mean_speed",) if k in metrics)))
    ]
    lines += [""] + per_seed if per_seed else []
    for name, tests in summary["tests"].items():
        lines += ["", f"**{name}** (over seed means; diff = first - second):", ""]
        for m in metrics:
            t = tests[m]
            kind = "exact" if t["perm_exact"] else "Monte Carlo"
            lines.append(
                f"- {m}: diff {_fmt(t['diff'], 3)} [95% CI {_fmt(t['diff_low'], 3)}, "
                f"{_fmt(t['diff_high'], 3)}], Hedges' g {_fmt(t['hedges_g'], 2)}; Welch t = "
                f"{_fmt(t['welch_t'], 2)} (df {_fmt(t['welch_df'], 1)}), p = {_fmt(t['welch_p'], 4)}; "
                f"permutation p = {_fmt(t['perm_p'], 4)} ({kind}, {t['labellings']} labellings)"
            )
    return "\n".join(lines)
