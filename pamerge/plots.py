"""Figures like the paper's: training curves (Fig. 2) and the evaluation comparison (Fig. 3).

Every function returns the matplotlib ``Figure`` and, given ``out``, also writes ``out.png`` and
``out.svg``. Training curves are smoothed with a trailing moving average; with several seeds the line
is the mean over seeds and the band spans the lowest to the highest seed.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.rcParams.setdefault("svg.hashsalt", "pamerge")  # reproducible SVG ids
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["read_metrics", "smooth", "training_curves", "evaluation_comparison", "summary_table", "save"]

COLORS = {"pa-qmix": "#1f77b4", "vqmix": "#ff7f0e", "idm": "#2ca02c", "random": "#7f7f7f"}
TRAIN_PANELS = (("reward", "reward per episode"), ("mean_speed", "mean velocity (m/s)"),
                ("collisions", "collisions per episode"), ("fuel_g", "fuel per episode (g)"))
EVAL_PANELS = (("reward", "reward per episode"), ("mean_speed", "mean velocity (m/s)"),
               ("fuel_g", "fuel per episode (g)"), ("collisions", "collisions per episode"))


def read_metrics(run: Path | str) -> dict[str, np.ndarray]:
    """A run folder's ``metrics.csv`` as ``{column: (E,) array}``."""
    with open(Path(run) / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows]) for k in rows[0]}


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` episodes (shorter at the start)."""
    if window <= 1:
        return x
    c = np.cumsum(np.insert(np.nan_to_num(x), 0, 0.0))
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(0, n - window)
    return (c[n] - c[lo]) / (n - lo)


def save(fig: plt.Figure, out: Path | str | None) -> None:
    """Write ``out.png`` and ``out.svg`` (no-op for None)."""
    if out is None:
        return
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"), dpi=110, bbox_inches="tight")
    fig.savefig(out.with_suffix(".svg"), bbox_inches="tight", metadata={"Date": None})


def training_curves(runs: Mapping[str, Sequence[Path | str]], out: Path | str | None = None,
                    window: int = 10) -> plt.Figure:
    """Fig. 2: ``{label: [run folders (one per seed)]}`` -> reward, velocity, collisions, fuel per episode."""
    fig, axes = plt.subplots(1, len(TRAIN_PANELS), figsize=(4.2 * len(TRAIN_PANELS), 3.2), constrained_layout=True)
    for label, folders in runs.items():
        data = [read_metrics(f) for f in folders]
        if not data:
            continue
        n_ep = min(len(d["episode"]) for d in data)
        for ax, (key, title) in zip(axes, TRAIN_PANELS):
            curves = np.stack([smooth(d[key][:n_ep], window) for d in data])  # (seeds, E)
            x = np.arange(n_ep)
            color = COLORS.get(label)
            ax.plot(x, curves.mean(0), color=color, label=f"{label} ({len(data)} seed{'s' * (len(data) > 1)})")
            if len(data) > 1:
                ax.fill_between(x, curves.min(0), curves.max(0), color=color, alpha=0.2, linewidth=0)
            ax.set_title(title)
            ax.set_xlabel("episode")
    axes[0].legend(fontsize=8)
    return _finish(fig, out)


def evaluation_comparison(result: Mapping, labels: Sequence[str] | None = None,
                          out: Path | str | None = None) -> plt.Figure:
    """Fig. 3: per-episode metrics of each policy on the same held-out seeds, with mean ± 95% CI."""
    episodes = result["episodes"]
    labels = list(labels or episodes)
    fig, axes = plt.subplots(1, len(EVAL_PANELS), figsize=(4.2 * len(EVAL_PANELS), 3.2), constrained_layout=True)
    for ax, (key, title) in zip(axes, EVAL_PANELS):
        for k, label in enumerate(labels):
            values = np.array([r[key] for r in episodes[label]], dtype=float)
            s = result["summary"][label][key]
            color = COLORS.get(label, f"C{k}")
            jitter = np.linspace(-0.25, 0.25, len(values)) if len(values) > 1 else np.zeros(1)
            ax.scatter(k + jitter, values, s=6, color=color, alpha=0.35)
            ax.errorbar(k, s["mean"], yerr=s["ci95"], fmt="o", color="black", capsize=4, zorder=3)
            ax.bar(k, s["mean"], color=color, alpha=0.5, width=0.7)
        ax.set_xticks(range(len(labels)), labels, rotation=20)
        ax.set_title(title)
    first = result["summary"][labels[0]]["reward"]
    fig.suptitle(f"held-out evaluation on {first['n']} scenarios (dots: episodes of every checkpoint; bars: mean, "
                 f"whiskers: 95% CI over scenarios)", fontsize=10)
    return _finish(fig, out)


def summary_table(result: Mapping, metrics: Sequence[str] = ("reward", "mean_speed", "mean_speed_highway",
                                                             "mean_speed_ramp", "fuel_g", "collisions",
                                                             "collision_free", "arrivals", "waiting_time"),
                  digits: int = 2) -> str:
    """A Markdown table of ``mean ± ci95`` per policy and metric (n = scenarios; learned policies are
    averaged over their checkpoints on each scenario first)."""
    head = "| policy | n | checkpoints | " + " | ".join(metrics) + " |"
    lines = [head, "|" + " --- |" * (len(metrics) + 3)]
    for label, s in result["summary"].items():
        cells = [f"{s[m]['mean']:.{digits}f} ± {s[m]['ci95']:.{digits}f}" for m in metrics]
        first = s[metrics[0]]
        ckpts = first.get("sources", 1) if label not in ("idm", "random") else "-"
        lines.append(f"| {label} | {first['n']} | {ckpts} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _finish(fig: plt.Figure, out: Path | str | None) -> plt.Figure:
    save(fig, out)
    return fig
