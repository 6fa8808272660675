"""The run folder: the one place that knows what a training run writes, and how it is read back.

A run folder (``pamerge train --out DIR``) holds

==========================  ==========================================================================
file                        what
==========================  ==========================================================================
``config.json``             the run configuration (:class:`RunConfig`: preset, algo, seed, backend and,
                            for a two-process run, ``"schedule": "parallel"``), written at the start
``metrics.csv``             one row per training episode (:data:`METRICS_COLUMNS`)
``validation.csv``          one row per validation check (:data:`VALIDATION_COLUMNS`)
``checkpoint.pt``           the latest resumable state (:func:`checkpoint_payload`) ...
``replay-e<k>.npz``         ... and the replay memory it names, both written atomically
``best.pt``                 the policy of the best validation check so far (:func:`policy_payload`)
``policy.pt``               the final policy, written at the end
``snapshots/ep<NNNN>.pt``   with ``train.snapshot_every``: the greedy policy after episode NNNN
                            (:func:`snapshot_name`; the same payload as ``policy.pt``)
``.lock``                   the pid, host and start of the training writing the folder, while it runs
==========================  ==========================================================================

Policies (``best.pt``, ``policy.pt``) hold weights only, for evaluation and recording; the file format
(tags, checks, atomic writes) is :mod:`pamerge.checkpoint`'s. Reading the CSVs and the configuration
needs no torch (:mod:`pamerge.plots` and :mod:`pamerge.analysis` read run folders without it).
Training (:mod:`pamerge.train`, :mod:`pamerge.parallel`), resume, the command line and the sweep
(:mod:`pamerge.sweep`) all compare configurations with :meth:`RunConfig.differences`, so a run is
"the same run" by one rule.
"""

from __future__ import annotations

import csv
import json
import os
import socket
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from pamerge.checkpoint import CheckpointError, atomic_write, load_checkpoint, save_checkpoint
from pamerge.config import Preset
from pamerge.metrics import METRIC_NAMES

if TYPE_CHECKING:
    from torch import nn

    from pamerge.replay import ReplayBuffer

__all__ = [
    "CONFIG",
    "METRICS",
    "VALIDATION",
    "CHECKPOINT",
    "BEST",
    "POLICY",
    "LOCK",
    "FolderInUse",
    "locked",
    "SEQUENTIAL",
    "PARALLEL",
    "SCHEDULES",
    "METRICS_COLUMNS",
    "SHIELD_COLUMNS",
    "DIAGNOSTIC_COLUMNS",
    "SNAPSHOTS",
    "snapshot_name",
    "snapshots",
    "VALIDATION_COLUMNS",
    "Difference",
    "RunConfig",
    "Resumed",
    "atomic_write",
    "replay_name",
    "read_config",
    "write_config",
    "read_csv",
    "write_csv",
    "read_table",
    "read_metrics",
    "read_validation",
    "write_metrics",
    "write_validation",
    "episode_row",
    "with_updates",
    "policy_payload",
    "checkpoint_payload",
    "save_replay",
    "load_replay",
    "write_checkpoint",
    "resume_from",
    "RescheduledWarning",
]

CONFIG, METRICS, VALIDATION = "config.json", "metrics.csv", "validation.csv"
CHECKPOINT, BEST, POLICY = "checkpoint.pt", "best.pt", "policy.pt"
LOCK = ".lock"
"""Held while a training writes the folder (:func:`locked`)."""

SEQUENTIAL, PARALLEL = "sequential", "parallel"
SCHEDULES = (SEQUENTIAL, PARALLEL)
"""Training schedules: one process (:mod:`pamerge.train`) or acting and learning in two
(:mod:`pamerge.parallel`). ``config.json`` records ``"schedule"`` only for the second."""

DIAGNOSTIC_COLUMNS = (
    "lr",
    "td_error",
    "q_tot",
    "q_target",
    "q_tot_max",
    "grad_norm",
    "clipped",
    "replay_age",
)
"""The learner's diagnostics of each episode's updates (:meth:`QMixLearner.take_stats
<pamerge.qmix.QMixLearner.take_stats>`), the last of :data:`METRICS_COLUMNS` in ``metrics.csv``: ``lr`` = the
learning rate of the episode's updates; means over the updates of ``td_error`` = ``|y - Q_tot(s, a)|``
(the TD error in loss units: rewards x ``reward_scale``), ``q_tot`` = the online ``Q_tot(s, a)`` of the
sampled transitions, ``q_target`` = their TD target ``y`` (``q_tot`` far from ``q_target``, or both
growing without bound, is a value estimate running away), ``q_tot_max`` = the largest ``|Q_tot(s, a)|`` of
each update's batch (a few transitions whose value runs away, far beyond what a discounted return can
be, ``max |r| reward_scale / (1 - γ)``, while the mean stays sane), ``grad_norm`` = the gradient norm before
clipping, ``clipped`` = the share of updates whose gradient was clipped (``train.grad_clip``),
``replay_age`` = the sampled transitions' age in episodes. NaN for an episode without updates; empty in
the rows of a run folder written before pamerge logged them (read back as NaN)."""

METRICS_COLUMNS = (
    "episode",
    "episode_seed",
    *METRIC_NAMES,
    "attention_entropy_front",
    "attention_entropy_opposite",
    "epsilon",
    "loss",
    "updates",
    "wall_time",
    *DIAGNOSTIC_COLUMNS,
)
"""Columns of ``metrics.csv``; the attention entropies (1 = uniform, see :mod:`pamerge.analysis`) are NaN
for VQMIX and for an encoder no decision of the episode used; ``wall_time`` in s since the run began; the
learner's diagnostics (:data:`DIAGNOSTIC_COLUMNS`) last."""

SHIELD_COLUMNS = ("shield_intervention_rate", "shield_fallbacks")
"""The columns ``metrics.csv`` gains in a run trained with the safety shield (``pamerge train --shield``):
the share of the episode's agent decisions whose greedy action the shield ruled out, and the decisions
with no safe action (:class:`pamerge.safety.ShieldStats`)."""

VALIDATION_COLUMNS = (
    "episode",
    "scenarios",
    "reward",
    "collisions",
    "collision_free",
    "mean_speed",
    "mean_speed_ramp",
    "fuel_g",
    "arrivals",
    "waiting_time",
    "seconds",
)
"""Columns of ``validation.csv``: ``episode`` = training episodes done; the metrics are means over the
validation scenarios; ``seconds`` = wall time of the check."""


SNAPSHOTS = "snapshots"
"""The folder of a run's snapshots (``train.snapshot_every``)."""


def snapshot_name(episode: int) -> str:
    """The snapshot file of the greedy policy after ``episode`` episodes, inside :data:`SNAPSHOTS`."""
    return f"ep{episode:04d}.pt"


def snapshots(folder: Path | str) -> list[tuple[int, Path]]:
    """A run folder's snapshots as ``(episodes done, path)``, by episode (``[]`` for none)."""
    found = []
    for path in (Path(folder) / SNAPSHOTS).glob("ep*.pt"):
        digits = path.stem[2:]
        if digits.isdigit():
            found.append((int(digits), path))
    return sorted(found)


def replay_name(episode: int) -> str:
    """The replay file a checkpoint taken before episode ``episode`` (0-based) names."""
    return f"replay-e{episode}.npz"


# -- the run configuration -------------------------------------------------------------------------
class Difference(NamedTuple):
    """One leaf where a recorded configuration differs from another."""

    key: str
    """Dotted key, e.g. ``preset.model.d_model`` or ``seed``."""
    recorded: Any
    """The value in the folder (``absent`` if it has none)."""
    now: Any
    """The value asked for now."""


class _Absent:
    def __repr__(self) -> str:
        return "absent"


_ABSENT = _Absent()


@dataclass(frozen=True)
class RunConfig:
    """What makes a training run the run it is: ``config.json``, and the ``config`` of its checkpoint."""

    preset: Preset
    algo: str
    seed: int
    backend: str
    schedule: str = SEQUENTIAL
    """:data:`SEQUENTIAL` or :data:`PARALLEL`."""
    envs: int = 1
    """Environments acted in lockstep (``--envs K``, :mod:`pamerge.vector`); ``config.json`` records
    ``"envs"`` only when it is not 1 (K > 1 is another schedule)."""

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"schedule = {self.schedule!r} is invalid: choose one of {list(SCHEDULES)}"
            )
        if isinstance(self.envs, bool) or not isinstance(self.envs, int) or self.envs < 1:
            raise ValueError(f"envs = {self.envs!r:.40} is invalid: must be an integer >= 1")

    def to_json(self) -> dict[str, Any]:
        """The record as written (``config.json``, and ``checkpoint.pt``'s ``config``)."""
        record: dict[str, Any] = {
            "preset": self.preset.to_dict(),
            "algo": self.algo,
            "seed": self.seed,
            "backend": self.backend,
        }
        if self.schedule != SEQUENTIAL:
            record["schedule"] = self.schedule
        if self.envs != 1:
            record["envs"] = self.envs
        return record

    @classmethod
    def from_json(cls, record: Mapping[str, Any]) -> RunConfig:
        """Inverse of :meth:`to_json`; an incomplete or unreadable record raises ``ValueError``."""
        try:
            return cls(
                Preset.from_dict(record["preset"]),
                str(record["algo"]),
                int(record["seed"]),
                str(record["backend"]),
                str(record.get("schedule", SEQUENTIAL)),
                int(record.get("envs", 1)),
            )
        except (KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"not a run configuration ({type(err).__name__}: {err})") from None

    def differences(self, recorded: Any) -> list[Difference]:
        """Every leaf where ``recorded`` (a ``config.json`` or a checkpoint's ``config``) differs from this.

        Presets compare as :class:`~pamerge.config.Preset` objects, so a field added to the configs after
        the folder was written (read back at its default) is no difference, and a run started by an older
        pamerge is still the same run; a missing ``schedule`` is the sequential one.
        """
        return _leaf_differences(_normalised(recorded), _normalised(self.to_json()))

    def resume_problem(self, recorded: Any, folder: Path | str) -> str | None:
        """Why the run in ``folder``, recorded as ``recorded``, cannot continue as this configuration
        (one line naming the options that would rebuild it), or None if it can."""
        diffs = self.differences(recorded)
        if not diffs:
            return None
        fields = [d for d in diffs if d.key.count(".") >= 2 and d.key.startswith("preset.")]
        if fields and _readable_preset(recorded):
            base = self.preset.name.split("+")[0]
            options = " ".join(
                f"--set {d.key[len('preset.') :]}={_cli_value(d.recorded)}" for d in fields
            )
            return (
                f"--resume: the run in {folder} was trained with a different {base!r} preset; "
                f"resume with the same options: {options}"
            )
        if any(d.key == "envs" for d in diffs):
            was = next(d.recorded for d in diffs if d.key == "envs")
            return f"--resume: the run in {folder} was trained with --envs {was}; resume it with --envs {was}"
        if any(d.key == "schedule" for d in diffs):
            was = "with" if self.schedule == SEQUENTIAL else "without"
            return f"--resume: the run in {folder} was trained {was} --parallel; resume it {was} --parallel"
        shown = ", ".join(f"{d.key}: {d.recorded!r} there, {d.now!r} now" for d in diffs[:3])
        return (
            f"{Path(folder) / CHECKPOINT} was written by a different run configuration ({shown}); "
            f"resume with the same preset, algo, seed and backend"
        )


def _readable_preset(record: Any) -> bool:
    """Whether ``record["preset"]`` rebuilds a :class:`~pamerge.config.Preset` (then ``--set`` can too)."""
    try:
        Preset.from_dict(record["preset"])
    except (KeyError, TypeError, ValueError, AttributeError):
        return False
    return True


def _cli_value(value: Any) -> str:
    """A recorded field value as ``--set`` takes it (lists comma-separated)."""
    return ",".join(map(str, value)) if isinstance(value, list) else str(value)


def _normalised(record: Any) -> Any:
    """``record`` as JSON, with a readable preset rebuilt (defaults filled in) and the schedule named."""
    record = json.loads(json.dumps(record))  # tuples -> lists, as in the file
    if not isinstance(record, dict):
        return record
    record.setdefault("schedule", SEQUENTIAL)
    record.setdefault("envs", 1)
    if _readable_preset(record):
        record["preset"] = json.loads(json.dumps(Preset.from_dict(record["preset"]).to_dict()))
    # else: not a readable preset, and the leaves say what does not match
    return record


def _leaf_differences(a: Any, b: Any, path: str = "") -> list[Difference]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            d
            for k in sorted(set(a) | set(b), key=str)
            for d in _leaf_differences(
                a.get(k, _ABSENT), b.get(k, _ABSENT), f"{path}.{k}" if path else str(k)
            )
        ]
    return [] if a == b else [Difference(path, a, b)]


def read_config(folder: Path | str) -> dict[str, Any] | None:
    """``folder/config.json`` as written, or None if there is none; ``ValueError`` if it cannot be read."""
    path = Path(folder) / CONFIG
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} cannot be read ({err})") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path} cannot be read (not a JSON object)")
    return record


def write_config(folder: Path | str, run: RunConfig) -> None:
    """Write ``folder/config.json`` (atomically)."""
    text = json.dumps(run.to_json(), indent=2)
    atomic_write(Path(folder) / CONFIG, lambda tmp: tmp.write_text(text))


# -- the CSV files ---------------------------------------------------------------------------------
def write_csv(path: Path | str, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``rows`` under ``columns`` to ``path`` atomically (a crash leaves the old file)."""

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns))
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write)


def read_csv(path: Path | str) -> list[dict[str, Any]]:
    """The rows of a CSV written by :func:`write_csv` (strings), or ``[]`` if there is no file."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [dict(r) for r in csv.DictReader(fh)]


def read_table(path: Path | str) -> dict[str, np.ndarray]:
    """A CSV written by :func:`write_csv` as ``{column: (rows,) float array}``; empty cells and ``nan``
    are NaN. A missing file raises ``FileNotFoundError``."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        columns = list(reader.fieldnames or [])
    return {
        k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows], dtype=float)
        for k in columns
    }


def read_metrics(folder: Path | str) -> dict[str, np.ndarray]:
    """A run folder's ``metrics.csv`` as ``{column: (E,) array}``."""
    return read_table(Path(folder) / METRICS)


def read_validation(folder: Path | str) -> dict[str, np.ndarray] | None:
    """A run folder's ``validation.csv`` as ``{column: (C,) array}``, or None if it has no check."""
    path = Path(folder) / VALIDATION
    if not path.exists():
        return None
    table = read_table(path)
    return table if table and len(next(iter(table.values()))) else None


def write_metrics(folder: Path | str, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``folder/metrics.csv`` (atomically): :data:`METRICS_COLUMNS` (the
    :data:`DIAGNOSTIC_COLUMNS` empty in rows without them: a resumed run of an older pamerge) and, for a
    run with the safety shield, :data:`SHIELD_COLUMNS`."""
    shield = bool(rows) and SHIELD_COLUMNS[0] in rows[0]
    columns = METRICS_COLUMNS + (SHIELD_COLUMNS if shield else ())
    write_csv(Path(folder) / METRICS, columns, rows)


def write_validation(folder: Path | str, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``folder/validation.csv`` (atomically)."""
    write_csv(Path(folder) / VALIDATION, VALIDATION_COLUMNS, rows)


def episode_row(
    episode: int,
    episode_seed: int,
    metrics: Mapping[str, Any],
    attention: Mapping[str, float],
    epsilon: float,
    wall_time: float,
) -> dict[str, Any]:
    """One ``metrics.csv`` row without its updates (see :func:`with_updates`): the episode's metrics
    (:meth:`MergeEnv.episode_metrics <pamerge.env.MergeEnv.episode_metrics>`), attention entropies,
    exploration ε and ``wall_time`` (s since the run began, rounded to ms)."""
    return {
        "episode": episode,
        "episode_seed": episode_seed,
        **metrics,
        **attention,
        "epsilon": epsilon,
        "wall_time": round(wall_time, 3),
    }


def with_updates(
    row: Mapping[str, Any],
    losses: Sequence[float],
    stats: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """``row`` with the episode's updates: their mean ``loss`` (NaN for none), their number and, from
    ``stats`` (:meth:`QMixLearner.take_stats <pamerge.qmix.QMixLearner.take_stats>`), the
    :data:`DIAGNOSTIC_COLUMNS`."""
    return {
        **row,
        "loss": float(np.mean(losses)) if losses else float("nan"),
        "updates": len(losses),
        **{k: stats[k] for k in DIAGNOSTIC_COLUMNS if stats is not None and k in stats},
    }


# -- the .pt files and the replay memory -----------------------------------------------------------
def policy_payload(
    run: RunConfig, agent: nn.Module, mixer: nn.Module, episodes: int, kind: str, **extra: Any
) -> dict[str, Any]:
    """What ``policy.pt`` (``kind="final"``) and ``best.pt`` (``kind="best"``) hold: the utility and mixer
    weights, the preset and algorithm, and where they came from (``extra``: e.g. the validation row)."""
    payload = {
        "algo": run.algo,
        "preset": run.preset.to_dict(),
        "seed": run.seed,
        "episodes": episodes,
        "agent": agent.state_dict(),
        "mixer": mixer.state_dict(),
        "kind": kind,
        **extra,
    }
    if run.schedule != SEQUENTIAL:
        payload["schedule"] = run.schedule
    if run.envs != 1:
        payload["envs"] = run.envs
    return payload


def checkpoint_payload(
    run: RunConfig,
    *,
    episode: int,
    episodes: int,
    total_steps: int,
    agent: nn.Module,
    mixer: nn.Module,
    learner: dict[str, Any],
    replay_file: str,
    best: dict[str, Any] | None,
    rng: np.random.Generator,
    **extra: Any,
) -> dict[str, Any]:
    """What ``checkpoint.pt`` holds: enough to continue the run exactly before episode ``episode`` of
    ``episodes`` (the total the run's schedules were computed for, e.g. the learning-rate decay).

    ``learner`` is :meth:`QMixLearner.state_dict <pamerge.qmix.QMixLearner.state_dict>` (networks,
    targets, optimiser); ``rng`` the run's exploration generator; the torch RNG state is taken here.
    ``extra`` holds what a schedule adds (the two-process one: ``pending``, ``sampling_rng``).
    """
    import torch

    return {
        "algo": run.algo,
        "preset": run.preset.to_dict(),
        "config": run.to_json(),
        "episode": episode,
        "episodes": episodes,
        "total_steps": total_steps,
        "agent": agent.state_dict(),
        "mixer": mixer.state_dict(),
        "learner": learner,
        "replay_file": replay_file,
        "best": best,
        "numpy_rng": json.dumps(rng.bit_generator.state),
        "torch_rng": torch.get_rng_state(),
        **extra,
    }


def save_replay(path: Path | str, replay: ReplayBuffer) -> None:
    """Write ``replay`` to ``path`` atomically."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            replay.save(fh)

    atomic_write(path, write)


def load_replay(path: Path | str) -> ReplayBuffer:
    """The replay memory saved beside a checkpoint; a missing or damaged file is a :class:`CheckpointError`."""
    import zipfile
    import zlib

    from pamerge.replay import ReplayBuffer

    try:
        return ReplayBuffer.load(path)
    except FileNotFoundError:
        raise CheckpointError(
            f"replay file {path} (named by checkpoint.pt) is missing; the run cannot resume"
        ) from None
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, KeyError, ValueError) as err:
        raise CheckpointError(
            f"replay file {path} is truncated or corrupted ({type(err).__name__}); "
            f"the run cannot resume from it"
        ) from None


def write_checkpoint(
    folder: Path | str, payload: dict[str, Any], rows: Sequence[Mapping[str, Any]] | None = None
) -> None:
    """Save ``folder/checkpoint.pt`` (atomically), then remove the replay files it no longer names;
    with ``rows``, write them to ``metrics.csv`` first.

    The replay file ``payload["replay_file"]`` must be written first: a crash in between leaves the
    previous checkpoint with its own replay file. ``metrics.csv`` goes before the checkpoint, so a
    crash between the two leaves rows beyond the checkpoint (resume drops them), never a checkpoint
    ahead of its rows (resume refuses a history with a gap). When a write fails (a full disk), the
    previous checkpoint stays as it was and the new replay file, which nothing names, is removed.
    """
    folder = Path(folder)
    try:
        if rows is not None:
            write_metrics(folder, rows)
        save_checkpoint(folder / CHECKPOINT, payload)
    except BaseException:
        _drop_unnamed_replay(folder, payload["replay_file"])
        raise
    for old in folder.glob("replay-e*.npz"):
        if old.name != payload["replay_file"]:
            old.unlink()


def _drop_unnamed_replay(folder: Path, name: str) -> None:
    """Remove ``folder/name`` unless the checkpoint in ``folder`` names it."""
    try:
        kept = load_checkpoint(folder / CHECKPOINT).get("replay_file")
    except CheckpointError:  # none (a failed first checkpoint), or unreadable: nothing names it
        kept = None
    if kept != name:
        (folder / name).unlink(missing_ok=True)


# -- the lock --------------------------------------------------------------------------------------
class FolderInUse(RuntimeError):
    """Another live process holds the run folder's lock (:func:`locked`)."""


_HELD: set[Path] = set()  # the locks this process holds (a stale lock may carry a reused pid: ours)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _read_lock(path: Path) -> tuple[int, str, str] | None:
    """``(pid, host, since)`` of a lock file, None if it vanished; ``ValueError`` if it is not one."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    pid, host, since = (text.split("\n", 2) + ["", ""])[:3]
    if not pid.isdigit() or not host:
        raise ValueError(f"{path} is not a pamerge lock ({text[:40]!r})")
    return int(pid), host, since.strip()


def _try_lock(path: Path, record: str) -> bool:
    """Create the lock file exclusively with ``record`` in it (a hard link of a complete temporary
    file: ``O_EXCL`` semantics, and no reader ever sees a half-written pid); False if it exists."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(record)
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError:  # a file system without hard links: O_EXCL, then the record
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            fh.write(record)
        return True
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def locked(folder: Path | str) -> Iterator[Path]:
    """Hold ``folder/.lock`` (:data:`LOCK`: the holder's pid, host and start time) while the block runs,
    so that two trainings never write one run folder; removed on the way out, whatever the exit.

    A lock held by a live process raises :class:`FolderInUse` naming it. A lock left by a process
    that is gone (killed with SIGKILL, a crash) is taken over when it was written on this host; one
    from another host (a shared file system) cannot be checked and is refused, saying so.
    """
    folder = Path(folder)
    path = folder / LOCK
    record = f"{os.getpid()}\n{socket.gethostname()}\n{time.strftime('%Y-%m-%d %H:%M:%S')}\n"
    for _ in range(10):  # each round: create it, or find why not (a stale lock taken over: again)
        if _try_lock(path, record):
            break
        try:
            holder = _read_lock(path)
        except (ValueError, OSError) as err:
            raise FolderInUse(
                f"{folder} has a lock file that cannot be read ({err}); if no training runs there, "
                f"delete {path}"
            ) from None
        if holder is None:  # released meanwhile
            continue
        pid, host, since = holder
        mine = pid == os.getpid() and path.resolve() in _HELD
        if host != socket.gethostname() or mine or (pid != os.getpid() and _pid_alive(pid)):
            where = "" if host == socket.gethostname() else f" on host {host}"
            gone = (
                f"; if that process is gone, delete {path}" if host != socket.gethostname() else ""
            )
            raise FolderInUse(
                f"{folder} is in use by another training run (pid {pid}{where}, since {since}): "
                f"wait for it to end or stop it, or train into another --out{gone}"
            )
        _take_over(path, holder)
    else:
        raise FolderInUse(f"{folder}: could not take its lock {path} (it keeps changing hands)")
    _HELD.add(path.resolve())
    try:
        yield path
    finally:
        _HELD.discard(path.resolve())
        try:
            if _read_lock(path) == _read_record(record):
                path.unlink()
        except (ValueError, OSError):
            pass


def _read_record(record: str) -> tuple[int, str, str]:
    pid, host, since = record.split("\n")[:3]
    return int(pid), host, since


def _take_over(path: Path, stale: tuple[int, str, str]) -> None:
    """Remove the stale lock ``stale`` at ``path``, unless another process replaced it meanwhile:
    renamed aside first (atomic), and put back if what was renamed is no longer the stale one."""
    aside = path.with_name(f"{path.name}.{os.getpid()}.stale")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    try:
        if _read_lock(aside) != stale:  # a live process's lock, taken since we read: restore it
            try:
                os.link(aside, path)
            except OSError:
                pass
    except ValueError:
        pass
    finally:
        aside.unlink(missing_ok=True)


# -- resume ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Resumed:
    """Where a resumed run continues from (see :func:`resume_from`)."""

    checkpoint: dict[str, Any]
    """The ``checkpoint.pt`` payload."""
    replay_file: Path
    """The replay memory it names (it exists)."""
    rows: list[dict[str, Any]]
    """``metrics.csv`` rows of the episodes complete at the checkpoint."""
    validation_rows: list[dict[str, Any]]
    """``validation.csv`` rows of the checks done by then."""
    elapsed: float
    """``wall_time`` (s) the run had reached: the clock continues from it."""

    @property
    def episode(self) -> int:
        """The episode (0-based) the run continues with."""
        return int(self.checkpoint["episode"])

    @property
    def total_steps(self) -> int:
        """Env steps acted so far."""
        return int(self.checkpoint["total_steps"])

    @property
    def best(self) -> dict[str, Any] | None:
        """The best validation check so far (what ``best.pt`` holds), or None."""
        return self.checkpoint.get("best")

    def restore_rngs(self, rng: np.random.Generator) -> None:
        """Put the exploration generator ``rng`` and torch's global RNG back where the checkpoint left them."""
        import torch

        rng.bit_generator.state = json.loads(self.checkpoint["numpy_rng"])
        torch.set_rng_state(self.checkpoint["torch_rng"])


class RescheduledWarning(UserWarning):
    """A resumed run continues with another total than its learning-rate decay was scheduled for."""


def _warn_rescheduled(ck: dict[str, Any], run: RunConfig, total: int) -> None:
    """Say so when extending (or shortening) a run whose learning rate decays over its episodes.

    The decay (:func:`pamerge.qmix.learning_rate`) runs from ``lr`` at the first episode to
    ``lr * lr_decay_to`` at the last, so the episodes already done followed the old total's schedule; the
    run continues on the new total's, which is not what an uninterrupted run of ``total`` episodes gives.
    A killed run resumed with its own total is exact. Checkpoints written before the total was recorded
    cannot be told apart, and stay silent.
    """
    decay = run.preset.train.lr_decay_to
    scheduled = ck.get("episodes")
    if decay == 1.0 or scheduled is None or int(scheduled) == total or int(ck["episode"]) == 0:
        return
    warnings.warn(
        f"the learning rate decays over the run's episodes (train.lr_decay_to = {decay}): the "
        f"{ck['episode']} episodes done followed the schedule of a {scheduled}-episode run, the rest "
        f"follow a {total}-episode one, so the result is not that of an uninterrupted {total}-episode "
        f"run (resuming with --episodes {scheduled} is exact)",
        RescheduledWarning,
        stacklevel=3,
    )


def resume_from(folder: Path | str, run: RunConfig, total: int) -> Resumed:
    """The state the run ``run`` in ``folder`` continues from, checked before anything runs.

    ``checkpoint.pt`` must be readable and written by the same configuration (else
    :class:`~pamerge.checkpoint.CheckpointError` naming the options that would rebuild it), the run must
    not be past ``total`` episodes (``ValueError``), and the replay file must exist.
    """
    folder = Path(folder)
    ck = load_checkpoint(folder / CHECKPOINT)
    problem = run.resume_problem(ck.get("config"), folder)
    if problem:
        raise CheckpointError(problem)
    if total < int(ck["episode"]):
        raise ValueError(
            f"episodes = {total} is invalid: the run in {folder} has already done {ck['episode']} "
            f"episodes; --episodes is the total, so give at least {ck['episode']}"
        )
    _warn_rescheduled(ck, run, total)
    recorded = _resume_config(folder, run)
    replay_file = folder / ck["replay_file"]
    if not replay_file.is_file():
        raise CheckpointError(
            f"replay file {replay_file} (named by checkpoint.pt) is missing; the run cannot resume"
        )
    _check_replay_header(replay_file, run)
    # A two-process checkpoint may hold an acted episode (with --envs, pending_block: a list of them)
    # whose updates (and rows) are not done yet; done counts the episodes whose rows are complete.
    pending, block = ck.get("pending"), ck.get("pending_block")
    if isinstance(block, list):
        pending = block[-1] if block else None
        done = int(ck["episode"]) - len(block)
    else:
        done = int(ck["episode"]) - (1 if pending else 0)
    rows = _resume_rows(folder / METRICS, done, "<", ("episode", "wall_time"))
    if [int(r["episode"]) for r in rows] != list(range(done)):
        have = f"{len(rows)} rows" if (folder / METRICS).exists() else "no file"
        raise CheckpointError(
            f"{folder / METRICS} does not hold episodes 0..{done - 1} ({have}), which "
            f"{folder / CHECKPOINT} has done; the run cannot resume without their history (restore "
            f"the file, or train into a new --out)"
        )
    checks = _resume_rows(folder / VALIDATION, done, "<=", ("episode",))
    best = ck.get("best")
    if isinstance(best, dict) and not any(int(r["episode"]) == best.get("episode") for r in checks):
        raise CheckpointError(
            f"{folder / VALIDATION} lacks the validation check after episode {best.get('episode')} "
            f"that {folder / CHECKPOINT} kept as the best; the run cannot resume without it "
            f"(restore the file, or train into a new --out)"
        )
    if pending:
        elapsed = float(pending["row"]["wall_time"])
    else:
        elapsed = float(rows[-1]["wall_time"]) if rows else 0.0
    if recorded is None:  # checked equal to the checkpoint's configuration above: rebuilt from it
        write_config(folder, run)
    return Resumed(ck, replay_file, rows, checks, elapsed)


def _resume_config(folder: Path, run: RunConfig) -> dict[str, Any] | None:
    """``config.json`` of a run being resumed (None if absent: then rewritten from the checkpoint),
    refused unless readable and the configuration the checkpoint was checked to be."""
    try:
        recorded = read_config(folder)
    except ValueError as err:
        raise CheckpointError(
            f"{err}; the run cannot resume from an unreadable configuration (delete the file to have "
            f"--resume rewrite it from checkpoint.pt)"
        ) from None
    if recorded is not None and run.differences(recorded):
        shown = ", ".join(
            f"{d.key}: {d.recorded!r} there, {d.now!r} in checkpoint.pt"
            for d in run.differences(recorded)[:3]
        )
        raise CheckpointError(
            f"{folder / CONFIG} does not match {folder / CHECKPOINT} ({shown}): the folder mixes two "
            f"runs (two trainings into one --out?); the run cannot resume"
        )
    return recorded


def _resume_rows(path: Path, done: int, before: str, needed: Sequence[str]) -> list[dict[str, Any]]:
    """The rows of ``path`` (a run's CSV) with ``episode`` ``<`` or ``<=`` ``done``; a damaged file (no
    header, a row cut short, a value that is no number) is a :class:`CheckpointError` naming it."""
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in needed if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"no column {missing[0]!r}")
            rows = []
            for n, r in enumerate(reader, start=2):  # line 1 is the header
                if None in r.values() or None in r:
                    raise ValueError(
                        f"line {n} has {'too few' if None in r.values() else 'too many'} fields"
                    )
                try:
                    for c in needed:
                        float(r[c])
                    episode = int(r["episode"])
                except ValueError:
                    raise ValueError(f"line {n} is no number where one belongs") from None
                if episode < done or (before == "<=" and episode == done):
                    rows.append(dict(r))
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError, csv.Error, ValueError) as err:
        raise CheckpointError(
            f"{path} is damaged ({err}); the run cannot resume from it (restore the file, or train "
            f"into a new --out)"
        ) from None
    return rows


def _check_replay_header(path: Path, run: RunConfig) -> None:
    """The replay file's shape fields (read alone: nothing is allocated) must be the run's: a file
    claiming another capacity or fleet is refused before its buffer would be allocated."""
    sc, tc = run.preset.scenario, run.preset.train
    want = {"capacity": tc.buffer_size, "n": sc.n_vehicles, "window": sc.window}
    try:
        with np.load(path, allow_pickle=False) as z:
            found = {k: int(z[k]) for k in want}
            size = int(z["size"])
    except Exception as err:  # any unreadable header: the loader says the same, at more cost
        raise CheckpointError(
            f"replay file {path} is truncated or corrupted ({type(err).__name__}); "
            f"the run cannot resume from it"
        ) from None
    bad = next((k for k in want if found[k] != want[k]), None)
    if bad is not None or not 0 <= size <= found["capacity"]:
        what = f"{bad} = {found[bad]:,}" if bad else f"size = {size:,}"
        need = f"the run's {want[bad]:,}" if bad else f"[0, capacity = {found['capacity']:,}]"
        raise CheckpointError(
            f"replay file {path} claims {what}, not {need}; it does not belong to this run and is "
            f"not loaded"
        )
