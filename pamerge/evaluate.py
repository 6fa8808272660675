"""Held-out evaluation: greedy policies on scenario seeds never used in training, with 95% CIs.

``evaluate(specs, preset, episodes)`` runs every policy on the same seeds ``EVAL_SEED_BASE + k``
(training draws its scenario seeds below ``EVAL_SEED_BASE``) and returns a JSON-ready dict:
per-policy episode metrics and a summary (mean and 95% confidence half-width of reward, mean speed,
fuel, collisions per episode, collision-free share, arrivals, waiting time). Several checkpoints
with the same algorithm (training seeds) are pooled under one label. libsumo runs one simulation
per process, so ``workers > 1`` evaluates in subprocesses. Each policy runs in the env
:func:`pamerge.policies.make_env` builds for it (``idm-fast`` raises the IDM's desired speed).

The pieces, each written once:

* :func:`run_policies` -- the episode driver: specs x seeds in one env per process (or ``workers``
  subprocesses), rows by label; an ``on_episode`` hook (:data:`EpisodeHook`) adds fields to each row
  (:func:`pamerge.collisions.add_causes` adds the collision causes);
* :func:`build_result` -- the ``{"config", "episodes", "summary"}`` dict of those rows;
* :func:`merge_results` -- two results as one: other policies' rows added (a sweep's per-run tasks), or
  fields filled from a re-run of the same episodes (the ``criteria`` reruns);
* the shield (:mod:`pamerge.safety`): with ``preset.safety.enabled`` :func:`run_policies` runs every
  policy that sends actions shielded and adds the shield's counts to its rows (``pamerge evaluate
  --shield``);
* :func:`summarise` -- the per-label summary; its intervals come from :mod:`pamerge.stats`
  (:func:`confidence_interval` and :func:`paired_difference` are re-exported here).

Collisions (:func:`run_scored_episode`): ``collisions`` follows ``ScenarioConfig.collision_criterion``
(it ends the episode); ``collisions_overlap`` and ``collisions_mingap`` are the collisions of the first
step with a collision under each criterion the simulator measured (0 if none). By default SUMO
measures the configured criterion only (exact, :mod:`pamerge.sumo.simulator`); ``evaluate(...,
criteria=("overlap", "mingap"))`` (``pamerge evaluate --criteria overlap mingap``) runs every episode
again under each other criterion and fills its column from that run, so both columns are exact.
With ``SumoSimulator(single_criterion=False)`` SUMO reports both from one simulation by classifying
its minGap reports; that is close but not exact (an overlap can be found one step late, see
:mod:`pamerge.sumo.simulator`). With it:

* under the default ``"overlap"`` criterion, ``collisions_mingap`` is what an evaluation
  with ``collision_criterion="mingap"`` reports as ``collisions``: every minGap violation comes no
  later than the overlap it precedes, the two runs are the same up to the first one, and there the
  mingap run ends. (The random policy too: it draws each episode's actions from its scenario seed.)
* under ``"mingap"``, ``collisions_overlap`` counts only the overlaps up to the first minGap
  violation, where the episode ends: a lower bound on what an ``"overlap"`` run reports, which would
  drive on. Evaluate twice for the exact figure.

The highway-env backends detect overlaps only: their rows carry no ``collisions_mingap``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pickle
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from pamerge.checkpoint import CheckpointError, atomic_write, load_checkpoint
from pamerge.config import (
    ACCELERATIONS,
    COLLISION_CRITERIA,
    PRESETS,
    Preset,
    ScenarioConfig,
    get_preset,
)
from pamerge.env import MergeEnv
from pamerge.interrupt import signals_held, terminate_raises, worker_init
from pamerge.policies import Policy, make_env, make_policy
from pamerge.runner import run_episode
from pamerge.safety import ShieldedPolicy, shielded
from pamerge.seeds import EVAL_SEED_BASE, VALIDATION_SEED_BASE, eval_seeds
from pamerge.sim import Snapshot
from pamerge.stats import confidence_interval, paired_difference  # re-exported: notebooks use them

__all__ = [
    "PolicySpec",
    "parse_checkpoint_arg",
    "label_groups",
    "checkpoint_specs",
    "EVAL_SEED_BASE",
    "HELD_OUT",
    "check_episodes",
    "SUMMARY_METRICS",
    "EpisodeHook",
    "run_episode",
    "run_scored_episode",
    "run_policies",
    "evaluate",
    "summarise",
    "build_result",
    "merge_results",
    "confidence_interval",
    "paired_difference",
    "eval_seeds",
    "write_json",
]

SUMMARY_METRICS = (
    "reward",
    "mean_speed",
    "mean_speed_highway",
    "mean_speed_ramp",
    "fuel_g",
    "collisions",
    "collisions_overlap",
    "collisions_mingap",
    "collision_free",
    "arrivals",
    "waiting_time",
    "shield_intervention_rate",
    "shield_fallbacks",
)
"""Summarised metrics; one missing from some episode row (``collisions_mingap`` on highway-env, the
``shield_`` ones of an evaluation without the shield) is left out."""


@dataclass(frozen=True)
class PolicySpec:
    """A picklable description of a policy: ``name`` in POLICY_NAMES, a checkpoint for learned ones."""

    name: str
    checkpoint: str | None = None
    label: str | None = None

    @property
    def key(self) -> str:
        """The label results are grouped under (default: the name)."""
        return self.label or self.name

    def build(
        self,
        seed: int = 0,
        n_actions: int = len(ACCELERATIONS),
        scenario: ScenarioConfig | None = None,
    ) -> Policy:
        """The policy object (``scenario``: the one it is evaluated on, for ``idm-blind``)."""
        return make_policy(self.name, self.checkpoint, seed, n_actions, scenario)


def parse_checkpoint_arg(arg: str) -> tuple[str | None, str]:
    """``--checkpoint [LABEL=]PATH`` as ``(label or None, path)``.

    A path that exists is taken whole, ``=`` and all; otherwise the label ends at the first ``=`` (a
    label holds none, a path may: ``seeds=runs/lr=1e-3/policy.pt``). Neither existing is a
    :class:`~pamerge.checkpoint.CheckpointError` naming both readings.
    """
    if "=" not in arg or Path(arg).exists():
        return None, arg
    label, _, path = arg.partition("=")
    if not label.strip() or not path:
        raise ValueError(
            f"--checkpoint = {arg!r} is invalid: give PATH or LABEL=PATH (a non-empty label)"
        )
    if not Path(path).exists():
        raise CheckpointError(
            f"--checkpoint = {arg!r}: no such file, neither {arg} nor {path} (with label {label!r})"
        )
    return label, path


def label_groups(groups: Sequence[Sequence[str]]) -> list[str]:
    """The arguments of repeated ``--checkpoint`` options as one list, each ``LABEL=`` carried to the
    unlabelled paths after it in the same option: ``--checkpoint final=a/policy.pt b/policy.pt``
    labels both ``final`` (a label ends with its option; the next label takes over from there)."""
    flat: list[str] = []
    for group in groups:
        label = None
        for arg in group:
            own, path = parse_checkpoint_arg(arg)
            label = own or label
            flat.append(arg if own or label is None else f"{label}={path}")
    return flat


def checkpoint_specs(
    args: Sequence[str], out: Path | str | None = None
) -> tuple[list[PolicySpec], Preset | None]:
    """The specs of ``pamerge evaluate --checkpoint ARG ...`` (:func:`parse_checkpoint_arg`; the
    options' labels carried by :func:`label_groups`) and the preset of the first checkpoint (None for
    no ``args``); every checkpoint is loaded and checked.

    Refused with one line: ``out`` (the result file) being one of the checkpoints, which it would
    overwrite, and one label pooling checkpoints of different presets (their episodes would be
    averaged as if they were training seeds of one configuration).
    """
    specs: list[PolicySpec] = []
    presets: dict[str, list[tuple[str, dict]]] = {}  # label -> [(path, preset dict)]
    first: Preset | None = None
    for arg in args:
        label, path = parse_checkpoint_arg(arg)
        if (
            out is not None
            and Path(out).exists()
            and Path(path).exists()
            and os.path.samefile(out, path)
        ):
            raise ValueError(
                f"--out = {str(out)!r} is the checkpoint {path} given to evaluate: writing the "
                f"result would overwrite it; give another file, e.g. evaluation.json"
            )
        data = load_checkpoint(path)
        spec = PolicySpec(data["algo"], path, label)
        specs.append(spec)
        preset = Preset.from_dict(data["preset"])
        first = first or preset
        presets.setdefault(spec.key, []).append((path, preset.to_dict()))
    for key, found in presets.items():
        other = next((f for f in found if f[1] != found[0][1]), None)
        if other is not None:
            (p0, d0), (p1, d1) = found[0], other
            raise ValueError(
                f"--checkpoint: label {key!r} would pool checkpoints of different presets "
                f"({d0['name']!r}: {p0}; {d1['name']!r}: {p1}); give each its own label "
                f"(LABEL=PATH) or evaluate them separately"
            )
    return specs, first


class _FirstCollisions:
    """A snapshot hook: the collisions of the first step with one, under each criterion (None: none yet)."""

    def __init__(self) -> None:
        self.first: dict[str, int | None] = {"overlap": None, "mingap": None}
        self.measured = {"overlap": True, "mingap": True}

    def __call__(self, snap: Snapshot) -> None:
        for name, n in (("overlap", snap.n_overlap), ("mingap", snap.n_mingap)):
            if n < 0:
                self.measured[name] = False
            elif n > 0 and self.first[name] is None:
                self.first[name] = n


def run_scored_episode(env: MergeEnv, policy: Policy, seed: int) -> dict[str, float]:
    """:func:`pamerge.runner.run_episode`'s metrics plus ``collisions_overlap`` and ``collisions_mingap``
    (see the module docstring; a criterion the backend does not measure is left out)."""
    counter = _FirstCollisions()
    env.snapshot_hooks.append(counter)
    try:
        row = run_episode(env, policy, seed)
    finally:
        env.snapshot_hooks.remove(counter)
    for name, n in counter.first.items():
        if counter.measured[name]:
            row[f"collisions_{name}"] = n or 0
    return row


EpisodeHook = Callable[[MergeEnv, PolicySpec, dict[str, Any]], None]
"""``on_episode(env, spec, row)``: called after every episode of :func:`run_policies`, with ``env`` still at
the episode's last step; it adds fields to the episode ``row`` in place (e.g.
:func:`pamerge.collisions.add_causes`). With ``workers > 1`` it runs in the worker processes, so it must
be picklable: a module-level function, not a lambda or closure."""


HELD_OUT = VALIDATION_SEED_BASE - EVAL_SEED_BASE
"""How many held-out scenarios there are (seeds ``EVAL_SEED_BASE + k``, below the validation seeds)."""


def check_episodes(episodes: object, name: str = "episodes", minimum: int = 1) -> int:
    """``episodes`` (how many held-out scenarios to evaluate on) as an int, or ``ValueError`` naming
    ``name``: an integer in ``[minimum, HELD_OUT]``. Commands that train first check it before."""
    if (
        isinstance(episodes, bool)
        or not isinstance(episodes, int)
        or not minimum <= episodes <= HELD_OUT
    ):
        raise ValueError(
            f"{name} = {episodes!r} is invalid: must be an integer in [{minimum}, {HELD_OUT:,}] "
            f"(held-out scenarios)"
        )
    return episodes


def _check_preset(preset: object) -> Preset:
    """``preset`` as a :class:`~pamerge.config.Preset`: a Preset or a preset name."""
    if isinstance(preset, str):
        return get_preset(preset)
    if not isinstance(preset, Preset):
        raise ValueError(
            f"preset = {preset!r:.60} is invalid: give a Preset or a preset name, one of "
            f"{sorted(PRESETS)}"
        )
    return preset


def _check_workers(workers: object) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(
            f"workers = {workers!r} is invalid: must be an integer >= 1 (subprocesses)"
        )
    return workers


def _run_chunk(
    args: tuple[list[PolicySpec], dict, str, list[int], bool, EpisodeHook | None],
) -> dict[str, list[dict]]:
    """One process's share of :func:`run_policies`: every spec on ``seeds``, in one env at a time."""
    specs, preset_dict, backend, seeds, progress, on_episode = args
    if mp.parent_process() is not None:
        torch.set_num_threads(1)  # one thread per worker process: no oversubscription of the cores
    preset = Preset.from_dict(preset_dict)
    out: dict[str, list[dict]] = {}
    env: MergeEnv | None = None
    try:
        total = len(specs) * len(seeds)
        with tqdm(total=total, disable=not progress, desc="evaluate") as bar:
            for spec in specs:
                policy = spec.build(
                    seed=0, n_actions=preset.scenario.n_actions, scenario=preset.scenario
                )
                scenario = policy.scenario(preset.scenario)
                if preset.safety.enabled:  # IDM (the simulator drives) comes back unchanged
                    policy = shielded(policy, scenario, preset.safety)
                shielding = isinstance(policy, ShieldedPolicy)
                if env is None or (env.controller, env.scenario) != (policy.controller, scenario):
                    if env is not None:
                        env.close()  # libsumo: one simulation per process
                        env = None
                    env = make_env(policy, preset.scenario, preset.reward, backend)
                start_episode = getattr(
                    policy, "start_episode", None
                )  # the random policy's; a shielded one's
                for s in seeds:
                    if start_episode is not None:
                        start_episode(s)
                    row = run_scored_episode(env, policy, s)
                    row["source"] = spec.checkpoint or spec.name  # which checkpoint (training seed)
                    if shielding:
                        row.update(policy.stats.as_dict())  # shield_interventions, ... this episode
                    if on_episode is not None:
                        on_episode(env, spec, row)
                    out.setdefault(spec.key, []).append(row)
                    bar.update()
    finally:
        if env is not None:
            env.close()
    return out


def _chunk_in_worker(conn: Any, job: tuple) -> None:
    """A worker process of :func:`_map_in_workers`: :func:`_run_chunk` of ``job``, its result (or the
    exception it raised) sent back through ``conn``."""
    worker_init()
    try:
        message: tuple = ("ok", _run_chunk(job))
    except Exception as exc:  # a SIGTERM (Terminated, a SystemExit) ends the worker quietly instead
        message = ("error", exc)
    try:
        conn.send(message)
    except Exception as exc:  # an exception that does not pickle: its text goes instead
        conn.send(("error", RuntimeError(f"{type(message[1]).__name__}: {message[1]} ({exc})")))
    conn.close()


def _stop_workers(procs: list, grace_s: float = 10.0) -> None:
    """SIGTERM each live worker (it closes its env and exits, :func:`pamerge.interrupt.worker_init`),
    wait up to ``grace_s`` for all of them, then SIGKILL any that is left."""
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.join(max(0.0, deadline - time.monotonic()))
    for proc in procs:
        if proc.is_alive():
            proc.kill()
            proc.join()


def _map_in_workers(jobs: list[tuple]) -> list[dict[str, list[dict]]]:
    """:func:`_run_chunk` of each job, each in its own spawned worker process, results in job order.

    A worker's exception is raised here; a worker that dies without a result is a ``RuntimeError``
    naming its exit code. On any exception or signal here (Ctrl-C, SIGTERM through
    :func:`pamerge.interrupt.terminate_raises`, which :func:`run_policies` holds) the workers are
    stopped at once rather than waited for (:func:`_stop_workers`: they exit through their ``finally``
    blocks, so their SUMO folders go too), and a second Ctrl-C cannot interrupt the stopping
    (:func:`pamerge.interrupt.signals_held`). The processes are managed by hand, not by a
    ``multiprocessing.Pool``, whose ``terminate`` can hang when a signal arrives mid-map.
    """
    ctx = mp.get_context("spawn")
    procs: list = []
    try:
        pending = {}
        for k, job in enumerate(jobs):
            receive, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_chunk_in_worker, args=(send, job), daemon=True)
            procs.append(proc)
            proc.start()
            send.close()  # the worker holds the only writing end: its death reads as EOF here
            pending[receive] = k
        parts: list = [None] * len(jobs)
        while pending:
            for conn in wait(list(pending)):
                k = pending.pop(conn)
                try:
                    status, value = conn.recv()
                except EOFError:
                    procs[k].join(5.0)
                    raise RuntimeError(
                        f"evaluation worker {k} stopped without a result "
                        f"(exit code {procs[k].exitcode})"
                    ) from None
                finally:
                    conn.close()
                if status == "error":
                    raise value
                parts[k] = value
        for proc in procs:
            proc.join()
        return parts
    except BaseException:
        with signals_held():
            _stop_workers(procs)
        raise


def run_policies(
    specs: Sequence[PolicySpec],
    preset: Preset,
    seeds: Sequence[int],
    *,
    backend: str = "sumo",
    workers: int = 1,
    on_episode: EpisodeHook | None = None,
    progress: bool = True,
) -> dict[str, list[dict]]:
    """Every spec on every scenario seed: ``{label: episode rows}``, each label's rows sorted by seed.

    The one episode driver of evaluation (:func:`evaluate`, :func:`pamerge.collisions.classify_rows` and
    the sweep's evaluation tasks run through it). A row is :func:`run_scored_episode`'s metrics, its
    ``source`` (the checkpoint, or the name of a policy without one) and what ``on_episode`` (see
    :data:`EpisodeHook`) adds. Each spec's policy is built once per process (``seed=0``) and runs the
    seeds in order; a policy with a ``start_episode(scenario_seed)`` method (the random one) is given
    each episode's scenario seed first, so every row depends on its scenario alone and the result is
    the same for any ``workers``. libsumo runs one simulation per process, so a process holds one env
    at a time, rebuilt only when the controller or scenario changes between specs, and ``workers > 1``
    splits the seeds between that many spawned subprocesses (worker ``k`` runs ``seeds[k::workers]``).
    Rows of specs sharing a label (several checkpoints of one algorithm) stay in spec order within a
    seed. Ctrl-C or SIGTERM stops every worker and closes every env (:mod:`pamerge.interrupt`).

    With ``preset.safety.enabled`` every policy that sends actions runs under the shield
    (:func:`pamerge.safety.shielded` with ``preset.safety``; IDM, which the simulator drives, runs as it
    is) and its rows gain the episode's shield counts (:meth:`ShieldStats.as_dict
    <pamerge.safety.ShieldStats.as_dict>`: ``shield_intervention_rate``, ``shield_fallbacks``, ...).
    """
    workers = _check_workers(workers)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("run_policies needs at least one scenario seed; got none")
    for spec in specs:  # fail early, in this process, on a bad name or checkpoint
        spec.build(scenario=preset.scenario)
    jobs = [
        (list(specs), preset.to_dict(), backend, seeds[k::workers], progress and k == 0, on_episode)
        for k in range(workers)
    ]
    jobs = [j for j in jobs if j[3]]
    if len(jobs) > 1:
        try:
            pickle.dumps(on_episode)
        except Exception as err:  # pickle raises several types (PicklingError, AttributeError, ...)
            raise ValueError(
                f"on_episode = {on_episode!r} cannot be sent to worker processes (workers = "
                f"{workers}): use a module-level function, or workers = 1 ({err})"
            ) from None
    # SIGTERM, also outside the CLI: the envs are closed, the workers stopped, and the exit is 143.
    with terminate_raises():
        parts = [_run_chunk(jobs[0])] if len(jobs) == 1 else _map_in_workers(jobs)
    merged: dict[str, list[dict]] = {}
    for part in parts:
        for key, rows in part.items():
            merged.setdefault(key, []).extend(rows)
    for rows in merged.values():
        rows.sort(key=lambda r: r["seed"])  # stable: spec order within a seed
    return merged


def summarise(episodes: dict[str, list[dict]]) -> dict[str, dict[str, dict[str, float]]]:
    """``{label: {metric: {"mean", "ci95", "n", "episodes", "sources"}}}``.

    The unit is the scenario: when a label pools several checkpoints (training seeds), their episodes
    on the same scenario seed are averaged first, so ``n`` is the number of scenarios and the 95% CI
    is not narrowed by repeating a scenario once per checkpoint.
    """
    summary = {}
    for key, rows in episodes.items():
        by_seed: dict[int, list[dict]] = {}
        for r in rows:
            by_seed.setdefault(int(r["seed"]), []).append(r)
        sources = len({r.get("source") for r in rows})
        summary[key] = {}
        for m in SUMMARY_METRICS:
            if any(m not in r for r in rows):
                continue
            per_scenario = [float(np.mean([r[m] for r in group])) for group in by_seed.values()]
            mean, half = confidence_interval(per_scenario)
            summary[key][m] = {
                "mean": mean,
                "ci95": half,
                "n": len(per_scenario),
                "episodes": len(rows),
                "sources": sources,
            }
    return summary


def build_result(
    specs: Sequence[PolicySpec],
    preset: Preset,
    backend: str,
    seeds: Sequence[int],
    episodes: dict[str, list[dict]],
    *,
    criteria: Sequence[str] = (),
) -> dict[str, Any]:
    """The evaluation result (what :func:`evaluate` returns and ``pamerge evaluate`` writes) of
    ``episodes`` ``{label: rows}`` from :func:`run_policies`:
    ``{"config": {"preset", "backend", "seeds": [first, last], "policies", "criteria"}, "episodes",
    "summary"}`` (``summary``: :func:`summarise` of the episodes; ``criteria``: the collision criteria
    reported exactly, see :func:`evaluate`)."""
    seeds = list(seeds)
    return {
        "config": {
            "preset": preset.to_dict(),
            "backend": backend,
            "seeds": [seeds[0], seeds[-1]],
            "policies": [asdict(s) for s in specs],
            "criteria": list(dict.fromkeys(criteria)),
        },
        "episodes": episodes,
        "summary": summarise(episodes),
    }


def _row_key(label: str, row: Mapping[str, Any]) -> tuple[str, str, int]:
    """An episode row's identity in a result: (label, source, scenario seed)."""
    return label, str(row.get("source")), int(row["seed"])


def merge_results(
    first: Mapping[str, Any],
    second: Mapping[str, Any],
    *,
    columns: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """One evaluation result from two on the same scenarios (same ``backend`` and ``seeds``); the
    summary is rebuilt, other blocks (e.g. ``"causes"``) are left out: rebuild them from the rows.

    Without ``columns``, the two hold other episodes (other policies, e.g. a sweep's runs and its
    baselines, each evaluated in its own task; they must also share ``preset`` and ``criteria``): the
    second's policies follow the first's, its rows join their label's, each label's rows sorted by seed
    (stable: the first's before the second's within a scenario). A row (label, source, seed) in both is
    an error.

    With ``columns`` ``{field of the second: field to fill in the first}``, the two hold the same
    episodes run again (e.g. under another collision criterion: ``{"collisions":
    "collisions_mingap"}``, see :func:`evaluate`; the presets may differ): each of the first's rows gains
    those fields from the second's row of the same (label, source, seed); the rest is the first's.
    Neither input is changed.
    """
    a, b = first["config"], second["config"]
    for field in ("backend", "seeds") if columns else ("backend", "seeds", "preset", "criteria"):
        if a.get(field) != b.get(field):
            shown = "" if field == "preset" else f" ({a.get(field)!r} and {b.get(field)!r})"
            raise ValueError(
                f"merge_results: the two results differ in their {field}{shown}; only results "
                f"evaluated alike can be merged"
            )
    if columns:
        found = {_row_key(label, r): r for label, rows in second["episodes"].items() for r in rows}
        episodes: dict[str, list[dict]] = {}
        for label, rows in first["episodes"].items():
            episodes[label] = []
            for r in rows:
                other = found.get(_row_key(label, r))
                if other is None:
                    raise ValueError(
                        f"merge_results: {label!r} seed {r['seed']} of {r.get('source')} is not in "
                        f"the second result; columns= needs the same episodes in both"
                    )
                episodes[label].append({**r, **{new: other[old] for old, new in columns.items()}})
        mine = {_row_key(label, r) for label, rows in first["episodes"].items() for r in rows}
        extra = sorted(set(found) - mine)
        if extra:
            raise ValueError(
                f"merge_results: the second result holds episodes the first does not (e.g. "
                f"{extra[0]}); columns= needs the same episodes in both"
            )
        config = dict(a)
    else:
        episodes = {label: list(rows) for label, rows in first["episodes"].items()}
        seen = {_row_key(label, r) for label, rows in episodes.items() for r in rows}
        for label, rows in second["episodes"].items():
            for r in rows:
                if _row_key(label, r) in seen:
                    raise ValueError(
                        f"merge_results: both results hold {label!r} seed {r['seed']} of "
                        f"{r.get('source')}; merge results of other policies, or pass columns= to "
                        f"add fields from a re-run"
                    )
            episodes.setdefault(label, []).extend(rows)
        for rows in episodes.values():
            rows.sort(key=lambda r: r["seed"])
        config = {**a, "policies": [*a["policies"], *b["policies"]]}
    return {"config": config, "episodes": episodes, "summary": summarise(episodes)}


def evaluate(
    specs: Sequence[PolicySpec],
    preset: Preset,
    episodes: int,
    *,
    backend: str = "sumo",
    workers: int = 1,
    progress: bool = True,
    criteria: Sequence[str] = (),
    on_episode: EpisodeHook | None = None,
) -> dict[str, Any]:
    """Evaluate ``specs`` on ``episodes`` held-out seeds; returns ``{"config", "episodes", "summary"}``
    (:func:`build_result`).

    ``criteria``: collision criteria (:data:`pamerge.config.COLLISION_CRITERIA`) to report exactly as
    ``collisions_<criterion>``. The episodes run under the preset's ``collision_criterion``; each other
    criterion named runs them all again under it (SUMO only; twice the time) and its ``collisions``
    fill that column, row by row (:func:`merge_results` with ``columns``). The other metrics stay the
    preset criterion's (the random policy's rerun draws the same actions: they come from the scenario
    seed). ``on_episode`` (:data:`EpisodeHook`) adds fields to the rows of the preset
    criterion's run, not to the reruns.
    """
    check_episodes(episodes)
    _check_workers(workers)
    preset = _check_preset(preset)
    for i, spec in enumerate(specs):
        if not isinstance(spec, PolicySpec):
            raise ValueError(
                f"specs[{i}] = {spec!r:.60} is invalid: give PolicySpec objects, e.g. "
                f"PolicySpec('idm') or PolicySpec('pa-qmix', 'runs/x/policy.pt')"
            )
    if isinstance(criteria, str):
        criteria = (criteria,)
    for c in criteria:
        if c not in COLLISION_CRITERIA:
            raise ValueError(
                f"criteria: {c!r} is not a collision criterion; choose from {list(COLLISION_CRITERIA)}"
            )
    others = [c for c in dict.fromkeys(criteria) if c != preset.scenario.collision_criterion]
    if others and backend != "sumo":
        raise ValueError(
            f"criteria {others} need backend 'sumo': highway-env detects overlaps only "
            f"(backend = {backend!r})"
        )
    seeds = eval_seeds(episodes)
    run = dict(backend=backend, workers=workers, progress=progress)
    rows = run_policies(specs, preset, seeds, on_episode=on_episode, **run)
    result = build_result(specs, preset, backend, seeds, rows, criteria=criteria)
    for c in others:
        again = replace(preset, scenario=replace(preset.scenario, collision_criterion=c))
        rerun = build_result(specs, again, backend, seeds, run_policies(specs, again, seeds, **run))
        result = merge_results(result, rerun, columns={"collisions": f"collisions_{c}"})
    return result


def write_json(result: dict[str, Any], path: Path | str) -> None:
    """Write an evaluation result atomically."""
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(result, indent=1)))
