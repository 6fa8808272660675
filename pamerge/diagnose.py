"""Why a training run does (not) settle: its learner diagnostics, and its snapshots on held-out scenarios.

``pamerge diagnose RUN`` (:func:`diagnose`) reads a run folder and draws one figure:

* the learner's diagnostics per episode (``metrics.csv``'s :data:`~pamerge.run_folder.DIAGNOSTIC_COLUMNS`):
  the TD error, ``Q_tot`` against its TD target, the gradient norm before clipping with the share of
  updates clipped, the learning rate and the replay's age mix;
* the greedy policy's collisions and mean speed after each validation check (``validation.csv``, a few
  fixed scenarios) beside the same run's snapshots (``snapshots/``, written with
  ``--set train.snapshot_every=N``) evaluated on ``episodes`` held-out scenarios
  (:func:`pamerge.evaluate.run_policies`, :func:`pamerge.seeds.eval_seeds`), with their 95% intervals;
* where the folder still holds its ``checkpoint.pt`` and replay file, :func:`replay_values`: the
  last learner's ``Q_tot`` on transitions drawn from its replay, against the range a discounted return
  can take, by the transitions' age. A value estimate running away on a few (old) transitions shows
  there while the per-episode means of ``metrics.csv`` stay sane.

The held-out curve tells policy changes from validation noise: where it is flat and the validation checks
swing, the swings come from checking on few scenarios; where it moves with them, the policy changes. The
grey band around the held-out curve is where a check of the validation's size would fall by scenario
sampling alone (``held-out mean ± 1.96 · held-out SD / sqrt(validation scenarios)``);
:func:`noise_summary` puts that in numbers (also written beside the figure, as JSON).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pamerge.run_folder import (
    DIAGNOSTIC_COLUMNS,
    METRICS,
    RunConfig,
    read_config,
    read_metrics,
    read_validation,
    snapshots,
)

__all__ = [
    "evaluate_snapshots",
    "replay_values",
    "noise_summary",
    "diagnose",
    "diagnosis_figure",
    "HELD_OUT_METRICS",
]

HELD_OUT_METRICS = ("collisions", "collision_free", "mean_speed", "reward")
"""What :func:`evaluate_snapshots` summarises of each snapshot's held-out episodes."""


def _run_config(folder: Path) -> RunConfig:
    record = read_config(folder)
    if record is None or not (folder / METRICS).exists():
        raise ValueError(
            f"RUN = {str(folder)!r} is invalid: not a training run folder (it needs config.json and "
            f"metrics.csv, as pamerge train --out writes them)"
        )
    return RunConfig.from_json(record)


def evaluate_snapshots(
    folder: Path | str, episodes: int = 50, *, workers: int = 1, progress: bool = True
) -> list[dict[str, Any]]:
    """Every snapshot of the run in ``folder`` on the first ``episodes`` held-out scenarios (the same for
    each snapshot): one row per snapshot, ``{"episode": episodes trained, "scenarios": n, "<m>": mean,
    "<m>_sd": standard deviation over the episodes, "<m>_ci": half-width of the 95% t-interval}`` for
    each of :data:`HELD_OUT_METRICS`; ``[]`` for a run without snapshots. The run's own preset and
    backend (its shield too, if it trained with one) are used."""
    from pamerge.evaluate import PolicySpec, run_policies
    from pamerge.seeds import eval_seeds
    from pamerge.stats import confidence_interval

    folder = Path(folder)
    run = _run_config(folder)
    found = snapshots(folder)
    if not found:
        return []
    specs = [PolicySpec(run.algo, str(path), label=f"ep{ep:04d}") for ep, path in found]
    rows = run_policies(
        specs,
        run.preset,
        eval_seeds(episodes),
        backend=run.backend,
        workers=workers,
        progress=progress,
    )
    table = []
    for ep, _ in found:
        episode_rows = rows[f"ep{ep:04d}"]
        entry: dict[str, Any] = {"episode": ep, "scenarios": len(episode_rows)}
        for key in HELD_OUT_METRICS:
            values = [float(r[key]) for r in episode_rows]
            mean, half = confidence_interval(values)
            sd = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
            entry |= {key: mean, f"{key}_sd": sd, f"{key}_ci": half}
        table.append(entry)
    return table


AGE_BINS = (0, 100, 500, 900)
"""Where :func:`replay_values` cuts the transitions' ages (episodes back from the newest); the last bin
is open."""


def replay_values(
    folder: Path | str, samples: int = 8192, *, seed: int = 0
) -> dict[str, Any] | None:
    """The run's last learner (``checkpoint.pt``) on ``samples`` transitions drawn from its replay file
    (uniformly, with replacement, generator ``seed``): ``Q_tot(s, a)`` and the TD error ``y - Q_tot`` in
    loss units against the range a discounted return can take, ``[r_min, r_max] / (1 - γ)`` with
    ``r_min``, ``r_max`` the smallest and largest reward the replay holds (times ``reward_scale``).

    Returns ``{"episodes": trained, "bound": [low, high], "q_median", "q_max", "outside": share of the
    drawn transitions whose Q_tot lies outside the bound, "top1_mse_share": share of the batch's squared
    TD error from its 1% largest, "by_age": [{"ages": [a0, a1], "n", "outside", "td_abs", "q_max"}]}``
    (ages in episodes back from the newest, :data:`AGE_BINS`); None for a folder without its checkpoint
    or replay file (a shipped run keeps neither)."""
    from pamerge.algorithms import get_algorithm
    from pamerge.checkpoint import load_checkpoint
    from pamerge.config import Preset
    from pamerge.qmix import QMixLearner
    from pamerge.run_folder import CHECKPOINT, load_replay

    folder = Path(folder)
    if not (folder / CHECKPOINT).is_file():
        return None
    ck = load_checkpoint(folder / CHECKPOINT)
    replay_file = folder / str(ck.get("replay_file", ""))
    if not replay_file.is_file():
        return None
    preset = Preset.from_dict(ck["preset"])
    tc = preset.train
    learner = QMixLearner(
        preset.scenario, preset.model, tc, attention=get_algorithm(ck["algo"]).attention
    )
    learner.load_state_dict(ck["learner"])
    replay = load_replay(replay_file)
    batch = replay.sample(samples, np.random.default_rng(seed))
    q_t, y_t = learner.values_and_targets(batch, tc.reward_scale)
    q, td = q_t.numpy(), (y_t - q_t).numpy()
    rewards = tc.reward_scale * replay.rewards()
    low, high = float(rewards.min()) / (1 - tc.gamma), float(rewards.max()) / (1 - tc.gamma)
    outside = (q < low) | (q > high)
    age = np.asarray(batch.age)
    squared = np.sort(td**2)[::-1]
    by_age = []
    for a0, a1 in zip(AGE_BINS, (*AGE_BINS[1:], None)):
        m = (age >= a0) & (age < (a1 if a1 is not None else np.inf))
        if m.any():
            by_age.append(
                {
                    "ages": [a0, a1],
                    "n": int(m.sum()),
                    "outside": float(outside[m].mean()),
                    "td_abs": float(np.abs(td[m]).mean()),
                    "q_max": float(np.abs(q[m]).max()),
                }
            )
    return {
        "episodes": int(ck["episode"]),
        "samples": samples,
        "bound": [low, high],
        "q_median": float(np.median(q)),
        "q_max": float(np.abs(q).max()),
        "outside": float(outside.mean()),
        "top1_mse_share": float(
            squared[: max(1, len(td) // 100)].sum() / max(squared.sum(), 1e-30)
        ),
        "by_age": by_age,
    }


def noise_summary(
    validation: Mapping[str, np.ndarray] | None,
    held_out: Sequence[Mapping[str, Any]],
    metric: str = "collisions",
    after: float = 0.0,
) -> dict[str, Any]:
    """How much of the validation checks' swing scenario sampling explains, at the snapshots' episodes.

    For the episodes that have both a validation check and a held-out snapshot: ``checks`` (how many),
    ``validation_sd`` (the SD of the checks' ``metric`` over those episodes), ``held_out_sd`` (the SD of
    the snapshots' held-out means: how much the policy itself changes), ``noise_sd`` (the SD a check of
    the validation's size would have by scenario sampling alone, ``held-out SD / sqrt(scenarios)``,
    averaged over the snapshots), and ``outside_band`` (checks farther than ``1.96 noise`` from their
    snapshot's held-out mean). ``after``: only the checks after that many episodes (e.g. the second
    half of training, where a run should have settled). Empty counts (``checks = 0``) where nothing
    matches."""
    out: dict[str, Any] = {"metric": metric, "after": after, "checks": 0}
    if validation is None or not held_out:
        return out
    by_episode = {int(e): i for i, e in enumerate(validation["episode"])}
    pairs = [
        (h, by_episode[h["episode"]])
        for h in held_out
        if h["episode"] in by_episode and h["episode"] > after
    ]
    if not pairs:
        return out
    checks = np.array([validation[metric][i] for _, i in pairs])  # (C,)
    n_val = np.array([validation["scenarios"][i] for _, i in pairs])  # (C,)
    means = np.array([h[metric] for h, _ in pairs])  # (C,)
    noise = np.array([h[f"{metric}_sd"] for h, _ in pairs]) / np.sqrt(n_val)  # (C,)
    ddof = 1 if len(pairs) > 1 else 0
    return out | {
        "checks": len(pairs),
        "validation_scenarios": int(n_val[0]),
        "held_out_scenarios": int(pairs[0][0]["scenarios"]),
        "validation_sd": float(np.std(checks, ddof=ddof)),
        "held_out_sd": float(np.std(means, ddof=ddof)),
        "noise_sd": float(np.mean(noise)),
        "outside_band": int(np.sum(np.abs(checks - means) > 1.96 * noise + 1e-12)),
        "validation_mean": float(np.mean(checks)),
        "held_out_mean": float(np.mean(means)),
    }


def _plot_columns(
    ax: Any,
    x: np.ndarray,
    table: Mapping[str, np.ndarray],
    keys: Sequence[str],
    colors: Sequence[str],
    window: int,
) -> bool:
    """Draw ``keys`` of ``table`` (raw thin, trailing mean bold); False if the run has none of them."""
    from pamerge.plots import smooth

    drawn = False
    for key, color in zip(keys, colors):
        y = table.get(key)
        if y is None or not np.isfinite(y).any():
            continue
        ok = np.isfinite(y)
        ax.plot(x[ok], y[ok], color=color, lw=0.6, alpha=0.35)
        ax.plot(x[ok], smooth(y[ok], window), color=color, lw=1.8, label=key)
        drawn = True
    return drawn


def _no_data(ax: Any, what: str) -> None:
    ax.text(
        0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.4"
    )


def diagnosis_figure(
    metrics: Mapping[str, np.ndarray],
    validation: Mapping[str, np.ndarray] | None,
    held_out: Sequence[Mapping[str, Any]],
    *,
    title: str = "",
    out: Path | str | None = None,
    window: int = 10,
    values: Mapping[str, Any] | None = None,
) -> Any:
    """The figure of :func:`diagnose` from a run's tables (``read_metrics``, ``read_validation``) and
    :func:`evaluate_snapshots`' rows; written to ``out`` (``.png`` and ``.svg``) unless None.
    ``values`` (:func:`replay_values`) adds its numbers to the ``Q_tot`` panel."""
    import matplotlib.pyplot as plt

    from pamerge.plots import COLORS, _finish, smooth

    x = metrics["episode"] + 1  # episodes done
    fig, axes = plt.subplots(2, 3, figsize=(13.5, 6.6), constrained_layout=True)
    older = "no diagnostics: a run of an older pamerge"
    ax = axes[0, 0]
    if not _plot_columns(ax, x, metrics, ["td_error"], ["#d62728"], window):
        _no_data(ax, older)
    ax.set_title("TD error |y - Q_tot| (loss units)", fontsize=10)
    td = metrics.get("td_error")
    if td is not None and np.isfinite(td).any() and np.nanmin(td) > 0:
        ax.set_yscale("log")
    ax = axes[0, 1]
    if _plot_columns(ax, x, metrics, ["q_tot", "q_target"], ["#1f77b4", "#ff7f0e"], window):
        ax.legend(fontsize=8, loc="upper left")
        q_max = metrics.get("q_tot_max")
        if q_max is not None and np.isfinite(q_max).any() and np.nanmin(q_max) > 0:
            twin = ax.twinx()  # the batch's largest |Q_tot|: where a value running away shows first
            has = np.isfinite(q_max)
            twin.plot(x[has], smooth(q_max[has], window), color="0.4", lw=1.0, ls="--")
            twin.set_yscale("log")
            twin.set_ylabel("largest |Q_tot| of a batch (dashed)", fontsize=8)
    else:
        _no_data(ax, older)
    if values is not None:
        low, high = values["bound"]
        ax.text(
            0.98,
            0.03,
            f"last learner on {values['samples']} replayed transitions:\n"
            f"{values['outside']:.2%} of Q_tot outside [{low:.0f}, {high:.0f}],\n"
            f"largest |Q_tot| {values['q_max']:.0f}; top 1% of TD errors:\n"
            f"{values['top1_mse_share']:.0%} of the squared error",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=7,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"},
        )
    ax.set_title("Q_tot(s, a) and its TD target y (batch means)", fontsize=10)
    ax = axes[0, 2]
    if _plot_columns(ax, x, metrics, ["grad_norm"], ["#2ca02c"], window):
        twin = ax.twinx()
        clipped = metrics["clipped"]
        twin.plot(x, smooth(np.nan_to_num(clipped), window), color="0.4", lw=1.0, ls="--")
        twin.set_ylim(-0.02, 1.02)
        twin.set_ylabel("share of updates clipped (dashed)", fontsize=8)
    else:
        _no_data(ax, older)
    ax.set_title("gradient norm before clipping", fontsize=10)
    ax = axes[1, 0]
    if _plot_columns(ax, x, metrics, ["lr"], ["#9467bd"], 1):
        ax.set_ylim(0, 1.05 * np.nanmax(metrics["lr"]))  # from 0: a constant rate reads as one
        twin = ax.twinx()
        twin.plot(x, metrics["replay_age"], color="#8c564b", lw=1.0, ls="--")
        twin.set_ylabel("replay age, episodes (dashed)", fontsize=8)
    else:
        _no_data(ax, older)
    ax.set_title("learning rate; mean age of sampled transitions", fontsize=10)
    color = COLORS.get("pa-qmix")
    for ax, key, label in (
        (axes[1, 1], "collisions", "collisions per episode"),
        (axes[1, 2], "mean_speed", "mean velocity (m/s)"),
    ):
        ax.plot(x, smooth(metrics[key], window), color="0.6", lw=1.0, label="training (ε-greedy)")
        if validation is not None:
            n_val = int(validation["scenarios"][0])
            ax.plot(
                validation["episode"],
                validation[key],
                "o-",
                color="#ff7f0e",
                ms=3,
                lw=1.0,
                label=f"validation ({n_val} fixed scenarios)",
            )
        if held_out:
            hx = np.array([h["episode"] for h in held_out])
            hy = np.array([h[key] for h in held_out])
            ci = np.array([h[f"{key}_ci"] for h in held_out])
            ax.errorbar(
                hx,
                hy,
                yerr=ci,
                fmt="s-",
                color=color,
                ms=4,
                lw=1.6,
                capsize=3,
                label=f"snapshots, {held_out[0]['scenarios']} held-out (95% CI)",
            )
            if validation is not None:
                noise = 1.96 * np.array([h[f"{key}_sd"] for h in held_out]) / math.sqrt(n_val)
                ax.fill_between(
                    hx,
                    np.maximum(hy - noise, 0.0),  # a count or a speed is never negative
                    hy + noise,
                    color="0.5",
                    alpha=0.18,
                    lw=0,
                    label=f"where a {n_val}-scenario check falls by chance",
                )
        ax.set_title(f"greedy policy: {label}", fontsize=10)
    axes[1, 1].legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("episodes trained")
    if title:
        fig.suptitle(title, fontsize=11)
    return _finish(fig, out)


def diagnose(
    folder: Path | str,
    *,
    episodes: int = 50,
    workers: int = 1,
    out: Path | str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate the snapshots of the run in ``folder`` (:func:`evaluate_snapshots`), draw
    :func:`diagnosis_figure` to ``out`` (default ``folder/diagnosis.png``; an ``.svg`` beside it) and
    write the numbers beside it as JSON (``out`` with suffix ``.json``: the held-out rows and
    :func:`noise_summary` for collisions and mean speed, over all checks and over the second half of
    training; :func:`replay_values`, None without the checkpoint and replay). Returns that record,
    with ``"figure"``."""
    from pamerge.checkpoint import check_writable_file

    folder = Path(folder)
    run = _run_config(folder)
    out = check_writable_file(  # before any episode runs
        Path(out) if out is not None else folder / "diagnosis.png", "--out", ".png"
    )
    check_writable_file(out.with_suffix(".json"), "--out")
    metrics, validation = read_metrics(folder), read_validation(folder)
    held_out = evaluate_snapshots(folder, episodes, workers=workers, progress=progress)
    title = f"{folder.name}: {run.algo}, preset {run.preset.name}, seed {run.seed}"
    import matplotlib.pyplot as plt

    values = replay_values(folder)
    plt.close(diagnosis_figure(metrics, validation, held_out, title=title, out=out, values=values))
    record = {
        "run": str(folder),
        "held_out": held_out,
        "noise": {k: noise_summary(validation, held_out, k) for k in ("collisions", "mean_speed")},
        # the second half of training, where the question is whether a settled policy still moves
        "noise_second_half": {
            k: noise_summary(validation, held_out, k, after=len(metrics["episode"]) / 2)
            for k in ("collisions", "mean_speed")
        },
        "diagnostics": [k for k in DIAGNOSTIC_COLUMNS if k in metrics],
        "replay_values": values,
        "figure": str(out),
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    return record
