"""What the temporal attention attends to: focus metrics over attention weights.

Every function takes attention weights shaped ``(..., H, T, T)`` [head, query, key], as a learned
policy's :attr:`Decision.attention <pamerge.decision.Decision.attention>` (or the network's
:attr:`~pamerge.nn.AgentQNetwork.last_attention`) gives them per encoder (``"front"``, ``"opposite"``):
each query row is a distribution over the ``T = w + 1`` past steps of a neighbour's history, keys
oldest first (key ``T - 1`` is the newest step, "now").

The metrics (all pure numpy, no torch needed):

* :func:`relative_entropy` -- per head, the entropy of a query row divided by that of the uniform
  row, ``log T``, averaged over queries: 1 = uniform (attends to nothing in particular), 0 = one-hot.
* :func:`received_weight` -- per head, the weight each past step receives, averaged over queries;
  :func:`newest_weight` and :func:`oldest_weight` pick its last and first entries (uniform: ``1/T``).
* :func:`weight_spread` -- how much the received weights vary between decisions (agents, steps):
  the mean total-variation distance of each decision's received weights from their mean; 0 when
  every decision attends alike, at most 1.
* :func:`attention_metrics` bundles them into :class:`AttentionMetrics` for a set of decisions;
  :func:`grouped_metrics` does so per group of a label array over an
  :class:`~pamerge.record.EpisodeTrace` (:func:`situation_labels`: approaching the merge beside a
  vehicle on the other road, following, free driving).

For training logs, :class:`EpisodeAttention` (and the one-call :func:`episode_attention_entropy`)
summarises one episode into ``attention_entropy_front`` and ``attention_entropy_opposite``: the mean
relative entropy over the decisions of agents that had that neighbour (NaN when none did). Decisions
without the neighbour are left out because the encoder then sees an all-zero history, whose keys are
equal, so its attention is uniform by construction and says nothing about what was learned.
For the input-representation experiments (notebook 09), :func:`experiment_table` gathers run folders
(one list per variant, one folder per training seed) into the JSON that notebook 09 shows
(``pamerge/pretrained/small/attention_experiments.json``): per seed, the late-training attention entropies
from ``metrics.csv`` and, given a ``pamerge evaluate`` JSON, held-out collisions and speed;
:func:`experiment_markdown` prints it as a table.

In an episode loop (a learned policy's decision carries the attention weights it was taken with)::

    acc = EpisodeAttention()
    for step in rollout(env, policy, seed):
        acc.add(step.decision.attention, neighbour_masks(step.state))
    row.update(acc.result())    # {"attention_entropy_front": ..., "attention_entropy_opposite": ...}
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pamerge.observation import NONE
from pamerge.run_folder import METRICS, read_config, read_csv

if TYPE_CHECKING:
    from pamerge.record.trace import EpisodeTrace
    from pamerge.state import SlotState

__all__ = [
    "ENCODERS",
    "AttentionDiverged",
    "SITUATIONS",
    "AttentionMetrics",
    "EpisodeAttention",
    "decision_entropies",
    "relative_entropy",
    "received_weight",
    "newest_weight",
    "oldest_weight",
    "weight_spread",
    "attention_metrics",
    "neighbour_masks",
    "episode_attention_entropy",
    "situation_labels",
    "grouped_metrics",
    "EXPERIMENT_EVAL_METRICS",
    "experiment_table",
    "experiment_markdown",
]

ENCODERS = ("front", "opposite")
"""The two attention encoders of the utility network, by the neighbour they read."""

SITUATIONS = ("merge", "follow", "free")
"""Labels of :func:`situation_labels`: with an opposite vehicle (approaching the merge beside a vehicle on
the other road), with only a front vehicle, with neither."""


class AttentionDiverged(FloatingPointError):
    """A network's attention weights came out NaN or infinite: its parameters diverged (raised by
    :meth:`EpisodeAttention.add`, so training reports divergence, not bad input). The CLI reports it
    as it does :class:`pamerge.train.TrainingDiverged`."""


def _as_weights(weights: Any) -> np.ndarray:
    """``weights`` as a float64 array ``(..., H, T, T)``; ``ValueError`` naming the shape otherwise."""
    if hasattr(weights, "detach"):  # a torch tensor (kept import-free: torch is not needed here)
        weights = weights.detach().cpu().numpy()
    a = np.asarray(weights, dtype=np.float64)
    if a.ndim < 3 or a.shape[-1] != a.shape[-2]:
        raise ValueError(
            f"attention weights of shape {a.shape} are invalid: expected (..., H, T, T) "
            f"[head, query, key] with as many queries as keys"
        )
    if a.shape[-1] < 2:
        raise ValueError(
            f"attention weights of shape {a.shape} are invalid: relative entropy needs T >= 2 steps"
        )
    if a.size and (not np.isfinite(a).all() or a.min() < 0):
        raise ValueError(
            "attention weights are invalid: they must be finite and >= 0 (softmax rows)"
        )
    return a


def relative_entropy(weights: Any) -> np.ndarray:
    """Entropy of each query row over ``log T`` (its uniform value), averaged over queries:
    ``(..., H, T, T) -> (..., H)``; 1 = uniform, 0 = all weight on one step."""
    a = _as_weights(weights)
    t = a.shape[-1]
    plogp = np.where(a > 0, a * np.log(np.where(a > 0, a, 1.0)), 0.0)  # 0 log 0 = 0
    return (-plogp.sum(-1) / np.log(t)).mean(-1)  # (..., H, T) rows -> (..., H)


def received_weight(weights: Any) -> np.ndarray:
    """The weight each past step (key) receives, averaged over queries: ``(..., H, T, T) -> (..., H, T)``,
    oldest step first; each row sums to 1."""
    return _as_weights(weights).mean(-2)


def newest_weight(weights: Any) -> np.ndarray:
    """Weight the newest step (the last key) receives, per head: ``(..., H, T, T) -> (..., H)``; uniform 1/T."""
    return received_weight(weights)[..., -1]


def oldest_weight(weights: Any) -> np.ndarray:
    """Weight the oldest step (the first key) receives, per head: ``(..., H, T, T) -> (..., H)``; uniform 1/T."""
    return received_weight(weights)[..., 0]


def weight_spread(weights: Any) -> np.ndarray:
    """How much the received weights differ between decisions: ``(M, H, T, T) -> (H,)``.

    The mean over the ``M`` decisions of the total-variation distance (half the L1 distance) between a
    decision's received weights and their mean over all ``M``: 0 when every decision attends alike,
    up to 1 for decisions that put all weight on different steps. NaN for ``M = 0``.
    """
    got = received_weight(weights)  # (M, H, T)
    if got.ndim != 3:
        raise ValueError(
            f"weight_spread needs (M, H, T, T) weights of M decisions, got {got.shape[:-1] + got.shape[-1:]}"
            f" received weights"
        )
    if not len(got):
        return np.full(got.shape[1], np.nan)
    return 0.5 * np.abs(got - got.mean(0)).sum(-1).mean(0)


@dataclass(frozen=True)
class AttentionMetrics:
    """Focus metrics of one encoder over ``decisions`` decisions; arrays are per head ``(H,)`` (NaN when
    there were no decisions)."""

    decisions: int
    """How many decisions (agent, step) the figures average over."""
    entropy: np.ndarray
    """``(H,)`` mean relative entropy (1 = uniform, 0 = one-hot)."""
    newest: np.ndarray
    """``(H,)`` mean weight of the newest step (uniform: ``1/T``)."""
    oldest: np.ndarray
    """``(H,)`` mean weight of the oldest step (uniform: ``1/T``)."""
    spread: np.ndarray
    """``(H,)`` :func:`weight_spread` of the decisions (0 = all attend alike)."""
    steps: int
    """``T``, the steps of history attended over (uniform weight ``1/T``)."""

    def describe(self) -> str:
        """One line with the figures averaged over heads, rounded (e.g. for a notebook)."""
        if not self.decisions:
            return "no decisions"
        return (
            f"{self.decisions} decisions: entropy {np.mean(self.entropy):.4f} of uniform, newest step "
            f"{np.mean(self.newest):.3f}, oldest {np.mean(self.oldest):.3f} (uniform {1 / self.steps:.3f}), "
            f"spread {np.mean(self.spread):.4f}"
        )


def attention_metrics(weights: Any) -> AttentionMetrics:
    """:class:`AttentionMetrics` of ``M`` decisions' weights ``(M, H, T, T)`` (any leading axes are
    flattened into decisions)."""
    a = _as_weights(weights)
    a = a.reshape(-1, *a.shape[-3:])  # (M, H, T, T)
    h, t = a.shape[1], a.shape[-1]
    if not len(a):
        nan = np.full(h, np.nan)
        return AttentionMetrics(0, nan, nan, nan, nan.copy(), t)
    return AttentionMetrics(
        len(a),
        relative_entropy(a).mean(0),
        newest_weight(a).mean(0),
        oldest_weight(a).mean(0),
        weight_spread(a),
        t,
    )


def neighbour_masks(state: SlotState) -> dict[str, np.ndarray]:
    """``{"front": (N,), "opposite": (N,)}`` bool: the agents deciding in ``state`` that have a front
    (an opposite) vehicle -- the masks :class:`EpisodeAttention` takes."""
    acting = state.acting
    return {"front": acting & (state.front != NONE), "opposite": acting & (state.opposite != NONE)}


def decision_entropies(
    attention: Mapping[str, Any], masks: Mapping[str, Any]
) -> dict[str, np.ndarray]:
    """Per encoder, the relative entropy (mean over heads) ``(M,)`` of each decision in ``masks``:
    ``attention[enc]`` ``(N, H, T, T)`` (numpy or torch) and ``masks[enc]`` ``(N,)`` bool, the agents that
    had that neighbour. What :meth:`EpisodeAttention.add` sums; :class:`AttentionDiverged` for NaN or
    infinite weights."""
    out = {}
    for enc in ENCODERS:
        raw = attention[enc]
        if hasattr(raw, "detach"):  # a torch tensor, as the network gives it
            raw = raw.detach().cpu().numpy()
        if not np.isfinite(raw).all():  # a softmax of finite numbers is finite: the weights went
            raise AttentionDiverged(  # NaN or inf in the last update
                f"the {enc} encoder's attention weights became NaN or infinite: the network's "
                f"parameters diverged; stopped. Try a lower lr or a reward_scale < 1"
            )
        a = _as_weights(raw)  # (N, H, T, T)
        mask = np.asarray(masks[enc], dtype=bool)
        if mask.shape != a.shape[:-3]:
            raise ValueError(
                f"the {enc} mask has shape {mask.shape}; the attention weights {a.shape} need "
                f"{a.shape[:-3]} (one entry per agent slot)"
            )
        out[enc] = (
            relative_entropy(a[mask]).mean(-1) if mask.any() else np.zeros(0)
        )  # (M, H) -> (M,)
    return out


class EpisodeAttention:
    """Accumulates one episode's attention into ``attention_entropy_front`` / ``_opposite``.

    Call :meth:`add` after each decision with its attention weights (``step.decision.attention``:
    ``{"front": (N, H, T, T), "opposite": ...}``, numpy or torch) and the ``(N,)`` masks of the agents
    that had a front / an opposite neighbour (:func:`neighbour_masks` of the state the decision was
    taken in); :meth:`result` gives the mean relative entropy (over heads and the masked decisions) per
    encoder, NaN for an encoder no decision used. Memory stays O(1) over the episode.
    """

    def __init__(self) -> None:
        self._sum = {enc: 0.0 for enc in ENCODERS}
        self._count = {enc: 0 for enc in ENCODERS}

    def add(self, attention: Mapping[str, Any] | None, masks: Mapping[str, Any]) -> None:
        """Add one decision step: ``attention`` as a decision holds it (None, e.g. VQMIX: ignored)."""
        if attention is None:
            return
        self.add_entropies(decision_entropies(attention, masks))

    def add_entropies(self, entropies: Mapping[str, np.ndarray]) -> None:
        """Add decisions given by their entropies (:func:`decision_entropies`, ``(M,)`` per encoder):
        :meth:`add` for a caller that computes them for several episodes' decisions in one call."""
        for enc in ENCODERS:
            e = entropies[enc]
            if len(e):
                self._sum[enc] += float(e.sum())  # sum of M means
                self._count[enc] += len(e)

    def result(self) -> dict[str, float]:
        """``{"attention_entropy_front": e_f, "attention_entropy_opposite": e_o}`` (NaN where no decision had
        that neighbour)."""
        return {
            f"attention_entropy_{enc}": self._sum[enc] / self._count[enc]
            if self._count[enc]
            else float("nan")
            for enc in ENCODERS
        }


def episode_attention_entropy(
    attention: Iterable[Mapping[str, Any] | None], front: Iterable[Any], opposite: Iterable[Any]
) -> dict[str, float]:
    """One episode's ``{"attention_entropy_front", "attention_entropy_opposite"}`` (see :class:`EpisodeAttention`).

    Args:
        attention: per decision step, the decision's attention dict (``(N, H, T, T)`` per encoder).
        front: per step, the ``(N,)`` bool mask of the deciding agents that had a front vehicle.
        opposite: per step, the same for an opposite vehicle.
    """
    acc = EpisodeAttention()
    for att, f, o in zip(attention, front, opposite, strict=True):
        acc.add(att, {"front": f, "opposite": o})
    return acc.result()


def situation_labels(trace: EpisodeTrace) -> np.ndarray:
    """``(K, N)`` str label of each decision of ``trace`` (:data:`SITUATIONS`; ``""`` where the slot did not
    decide): ``"merge"`` with an opposite vehicle, ``"follow"`` with only a front vehicle, ``"free"`` else."""
    k = trace.steps
    alive, front, opp = (
        trace.alive[:k],
        trace.front[:k],
        trace.opposite[:k],
    )  # decision k is taken in state k
    labels = np.where(opp != NONE, "merge", np.where(front != NONE, "follow", "free"))
    return np.where(alive, labels, "")


def grouped_metrics(
    trace: EpisodeTrace, labels: np.ndarray | None = None
) -> dict[str, dict[str, AttentionMetrics]]:
    """``{label: {encoder: AttentionMetrics}}`` over the decisions of ``trace`` grouped by ``labels``
    (``(K, N)``, ``""`` = leave out; default :func:`situation_labels`). Per encoder only the decisions whose
    agent had that neighbour count. E.g. ``np.broadcast_to(trace.names, trace.action.shape)`` groups by agent.
    """
    if trace.attention is None:
        raise ValueError(
            f"the {trace.policy} trace has no attention weights (only PA-QMIX policies have them)"
        )
    labels = situation_labels(trace) if labels is None else np.asarray(labels)
    k = trace.steps
    if labels.shape != (k, len(trace.names)):
        raise ValueError(
            f"labels of shape {labels.shape} are invalid: expected (K, N) = {(k, len(trace.names))}"
        )
    has = {"front": trace.front[:k] != NONE, "opposite": trace.opposite[:k] != NONE}  # (K, N)
    out: dict[str, dict[str, AttentionMetrics]] = {}
    for label in sorted(set(labels[trace.alive[:k]].tolist()) - {""}):
        group = (labels == label) & trace.alive[:k]
        out[label] = {
            enc: attention_metrics(trace.attention[enc][group & has[enc]]) for enc in ENCODERS
        }
    return out


EXPERIMENT_EVAL_METRICS = ("collisions", "collision_free", "mean_speed", "reward")
"""Held-out episode metrics :func:`experiment_table` averages per seed (names of ``pamerge.evaluate``)."""

_ENTROPY_COLUMNS = tuple(f"attention_entropy_{enc}" for enc in ENCODERS)


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _late_entropies(run: Path, last_fraction: float) -> dict[str, Any]:
    """Mean of each entropy column over the last ``last_fraction`` of a run's ``metrics.csv`` episodes."""
    path = run / METRICS
    if not path.is_file():
        raise ValueError(
            f"run folder {run} has no metrics.csv (give folders written by pamerge train)"
        )
    rows = read_csv(path)
    if not rows:
        raise ValueError(f"{path} has no episodes yet")
    missing = [c for c in _ENTROPY_COLUMNS if c not in rows[0]]
    if missing:
        raise ValueError(
            f"{path} has no {missing[0]} column: it was written before the attention entropies were "
            f"logged; train the run again"
        )
    late = rows[len(rows) - max(1, math.ceil(last_fraction * len(rows))) :]  # at least one episode
    out: dict[str, Any] = {"episodes": len(rows), "late_episodes": len(late)}
    for col in _ENTROPY_COLUMNS:
        vals = np.array(
            [float(r[col]) for r in late]
        )  # NaN: no decision had that neighbour (or VQMIX)
        out[col] = _finite_or_none(float(np.nanmean(vals))) if np.isfinite(vals).any() else None
    return out


def _eval_rows(evaluation: Mapping[str, Any], run: Path) -> list[dict[str, Any]]:
    """The held-out episodes of ``evaluation`` whose checkpoint (``source``) lies in ``run``."""
    target = run.resolve()
    exact, by_name = [], []
    for rows in evaluation.get("episodes", {}).values():
        for r in rows:
            src = r.get("source")
            if not src:
                continue
            folder = Path(src).parent
            if folder.resolve() == target:
                exact.append(r)
            elif (
                folder.name == run.name
            ):  # evaluated from another working directory: match by folder name
                by_name.append(r)
    return exact or by_name


def experiment_table(
    run_dirs_by_variant: Mapping[str, Sequence[Path | str]],
    evaluation: Mapping[str, Any] | Path | str | None = None,
    last_fraction: float = 0.2,
) -> dict[str, Any]:
    """The attention-experiment table (notebook 09) as a JSON-ready dict, from training run folders.

    Args:
        run_dirs_by_variant: ``{variant: [run folder, ...]}``, one folder (``pamerge train --out``) per
            training seed, e.g. ``{"absolute/row": ["runs/abs-s0", "runs/abs-s1"], "relative/row": [...]}``.
        evaluation: a ``pamerge evaluate`` result (dict or JSON path) that evaluated these runs'
            ``policy.pt``; each run's held-out episodes are those whose checkpoint lies in its folder
            (matched by path, else by folder name). None: no held-out columns.
        last_fraction: the share of the last training episodes the entropies are averaged over.

    Returns:
        ``{"last_fraction", "eval_metrics", "variants": {variant: {"algo", "model", "seeds": {seed: row},
        "mean": row}}}``; a seed's row holds ``run``, ``episodes``, ``late_episodes``, the mean
        ``attention_entropy_front`` / ``_opposite`` over the late episodes (None where no episode had that
        neighbour, or for VQMIX), and with an evaluation ``eval_episodes`` and the mean of each of
        :data:`EXPERIMENT_EVAL_METRICS`; ``mean`` averages the seeds' rows (None where none has a value).
    """
    if not 0.0 < last_fraction <= 1.0:
        raise ValueError(f"last_fraction = {last_fraction!r} is invalid: must be in (0, 1]")
    if isinstance(evaluation, (str, Path)):
        evaluation = json.loads(Path(evaluation).read_text())
    if not run_dirs_by_variant:
        raise ValueError("run_dirs_by_variant is empty: give {variant: [run folder, ...]}")
    variants: dict[str, Any] = {}
    for variant, runs in run_dirs_by_variant.items():
        if isinstance(runs, (str, Path)) or not runs:
            raise ValueError(
                f"variant {variant!r}: give a list of run folders (one per training seed), got {runs!r}"
            )
        seeds: dict[str, dict[str, Any]] = {}
        info: dict[str, Any] = {}
        for run in map(Path, runs):
            cfg = read_config(run)
            if cfg is None:
                raise ValueError(
                    f"run folder {run} has no config.json (give folders written by pamerge train)"
                )
            model = cfg["preset"]["model"]
            rep = {
                k: model.get(k, default)
                for k, default in (
                    ("history_features", "absolute"),
                    ("history_norm", "row"),
                    ("positional_encoding", False),
                )
            }
            this = {"algo": cfg["algo"], "preset": cfg["preset"].get("name"), "model": rep}
            if info and this != info:
                raise ValueError(
                    f"variant {variant!r} mixes runs of different configurations: {info} and {this} "
                    f"({run})"
                )
            info = this
            seed = str(cfg["seed"])
            if seed in seeds:
                raise ValueError(
                    f"variant {variant!r} has two runs with training seed {seed} ({seeds[seed]['run']} "
                    f"and {run})"
                )
            row: dict[str, Any] = {"run": str(run), **_late_entropies(run, last_fraction)}
            if evaluation is not None:
                eps = _eval_rows(evaluation, run)
                row["eval_episodes"] = len(eps)
                for m in EXPERIMENT_EVAL_METRICS:
                    row[m] = (
                        _finite_or_none(float(np.mean([float(e[m]) for e in eps]))) if eps else None
                    )
            seeds[seed] = row
        keys = [*_ENTROPY_COLUMNS, *(EXPERIMENT_EVAL_METRICS if evaluation is not None else ())]
        mean = {}
        for k in keys:
            vals = [r[k] for r in seeds.values() if r.get(k) is not None]
            mean[k] = float(np.mean(vals)) if vals else None
        variants[variant] = {
            **info,
            "seeds": dict(sorted(seeds.items(), key=lambda kv: int(kv[0]))),
            "mean": mean,
        }
    return {
        "last_fraction": last_fraction,
        "eval_metrics": list(EXPERIMENT_EVAL_METRICS) if evaluation is not None else [],
        "variants": variants,
    }


def experiment_markdown(table: Mapping[str, Any]) -> str:
    """A markdown table of :func:`experiment_table`'s result: one line per variant, seed means (rounded)."""
    evals = list(table.get("eval_metrics", []))
    head = ["variant", "algo", "seeds", "entropy front", "entropy opposite", *evals]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * len(head)) + " |"]

    def fmt(x: Any, digits: int = 3) -> str:
        return "n/a" if x is None else f"{x:.{digits}f}"

    for name, v in table["variants"].items():
        m = v["mean"]
        cells = [
            name,
            v["algo"],
            str(len(v["seeds"])),
            fmt(m["attention_entropy_front"]),
            fmt(m["attention_entropy_opposite"]),
            *(fmt(m.get(k), 2) for k in evals),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
