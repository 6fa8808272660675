"""Figures like the paper's: training curves (Fig. 2) and the evaluation comparison (Fig. 3), and
the road with its vehicles and the links the agents attend to (:func:`draw_road`).

Every function returns the matplotlib ``Figure`` and, given ``out``, also writes ``out.png`` and
``out.svg``. Training curves are smoothed with a trailing moving average; with several seeds every
seed is drawn thin and the mean bold, with its 95% confidence band over seeds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.rcParams.setdefault("svg.hashsalt", "pamerge")  # reproducible SVG ids
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from pamerge.config import ScenarioConfig  # noqa: E402
from pamerge.run_folder import read_metrics, read_validation  # noqa: E402  (kept importable here)
from pamerge.sim import ROAD_RAMP, Snapshot  # noqa: E402

if TYPE_CHECKING:
    from pamerge.env import MergeEnv

__all__ = [
    "read_metrics",
    "read_validation",
    "seed_band",
    "smooth",
    "training_curves",
    "evaluation_comparison",
    "seed_strip",
    "summary_table",
    "save",
    "lane_polygon",
    "draw_road",
]

COLORS = {
    "pa-qmix": "#1f77b4",
    "vqmix": "#ff7f0e",
    "idm": "#2ca02c",
    "idm-blind": "#d62728",
    "idm-fast": "#9467bd",
    "random": "#7f7f7f",
    "vqmix-sequential": "#8c564b",
}  # the last: the paper-scale VQMIX run of the sequential loop
TRAIN_PANELS = (
    ("reward", "reward per episode"),
    ("mean_speed", "mean velocity (m/s)"),
    ("collisions", "collisions per episode"),
    ("fuel_g", "fuel per episode (g)"),
)
EVAL_PANELS = (
    ("reward", "reward per episode"),
    ("mean_speed", "mean velocity (m/s)"),
    ("fuel_g", "fuel per episode (g)"),
    ("collisions", "collisions per episode"),
)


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


def seed_band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and its 95% t-interval, ``curves (S, E) -> (mean, low, high)`` each ``(E,)``
    (the band is empty for one seed)."""
    from pamerge.evaluate import confidence_interval

    stats = np.array([confidence_interval(curves[:, e]) for e in range(curves.shape[1])])  # (E, 2)
    return stats[:, 0], stats[:, 0] - stats[:, 1], stats[:, 0] + stats[:, 1]


def training_curves(
    runs: Mapping[str, Sequence[Path | str]],
    out: Path | str | None = None,
    window: int = 10,
    panels: Sequence[str] | None = None,
) -> plt.Figure:
    """Fig. 2 over seeds: ``{label: [run folders (one per seed)]}`` -> reward, velocity, collisions, fuel.

    Top row: training episodes (trailing mean over ``window``); bottom row, where the runs have a
    ``validation.csv``: the validation checks. Every seed's curve is drawn thin, the mean over seeds
    bold with its 95% confidence band (t-interval over seeds). ``panels``: the metrics to draw, a
    subset of ``reward``, ``mean_speed``, ``collisions``, ``fuel_g`` (default: all four).
    """
    known = dict(TRAIN_PANELS)
    if panels is not None:
        bad = [k for k in panels if k not in known]
        if bad or not panels:
            raise ValueError(f"panels = {list(panels)!r} is invalid: choose among {list(known)}")
    chosen = [(k, known[k]) for k in panels] if panels is not None else list(TRAIN_PANELS)
    with_val = any(read_validation(f) is not None for fs in runs.values() for f in fs)
    n_rows = 2 if with_val else 1
    fig, axes = plt.subplots(
        n_rows,
        len(chosen),
        figsize=(4.2 * len(chosen), 3.0 * n_rows),
        constrained_layout=True,
        squeeze=False,
    )
    for label, folders in runs.items():
        color = COLORS.get(label)
        for row, reader in enumerate((read_metrics, read_validation)[:n_rows]):
            data = [d for d in (reader(f) for f in folders) if d is not None]
            if not data:
                continue
            n = min(len(d["episode"]) for d in data)
            x = data[0]["episode"][:n] + (1 if row == 0 else 0)  # episodes done
            for ax, (key, title) in zip(axes[row], chosen):
                curves = np.stack(
                    [smooth(d[key][:n], window) if row == 0 else d[key][:n] for d in data]
                )  # (S, E)
                for c in curves:
                    ax.plot(x, c, color=color, lw=0.6, alpha=0.35)
                mean, lo, hi = seed_band(curves)
                ax.plot(
                    x,
                    mean,
                    color=color,
                    lw=2.0,
                    label=f"{label} ({len(data)} seed{'s' * (len(data) > 1)})",
                )
                if len(data) > 1:
                    ax.fill_between(x, lo, hi, color=color, alpha=0.2, linewidth=0)
                ax.set_title(("training: " if row == 0 else "validation: ") + title, fontsize=10)
                ax.set_xlabel("episodes trained")
    axes[0, 0].legend(fontsize=8)
    return _finish(fig, out)


def evaluation_comparison(
    result: Mapping, labels: Sequence[str] | None = None, out: Path | str | None = None
) -> plt.Figure:
    """Fig. 3: per-episode metrics of each policy on the same held-out seeds, with mean ± 95% CI."""
    episodes = result["episodes"]
    labels = list(labels or episodes)
    fig, axes = plt.subplots(
        1, len(EVAL_PANELS), figsize=(4.2 * len(EVAL_PANELS), 3.2), constrained_layout=True
    )
    for ax, (key, title) in zip(axes, EVAL_PANELS):
        for k, label in enumerate(labels):
            values = np.array([r[key] for r in episodes[label]], dtype=float)
            s = result["summary"][label][key]
            color = COLORS.get(
                label, COLORS.get(label.removesuffix("-final"), f"C{k}")
            )  # -final: its algorithm's
            jitter = np.linspace(-0.25, 0.25, len(values)) if len(values) > 1 else np.zeros(1)
            ax.scatter(k + jitter, values, s=6, color=color, alpha=0.35)
            ax.errorbar(k, s["mean"], yerr=s["ci95"], fmt="o", color="black", capsize=4, zorder=3)
            ax.bar(k, s["mean"], color=color, alpha=0.5, width=0.7)
        ax.set_xticks(range(len(labels)), labels, rotation=20)
        ax.set_title(title)
    first = result["summary"][labels[0]]["reward"]
    fig.suptitle(
        f"held-out evaluation on {first['n']} scenarios (dots: episodes of every checkpoint; bars: mean, "
        f"whiskers: 95% CI over scenarios)",
        fontsize=10,
    )
    return _finish(fig, out)


SEED_PANELS = (("collisions", "collisions per episode"), ("mean_speed", "mean velocity (m/s)"))


def seed_strip(
    result: Mapping,
    summary: Mapping | None = None,
    panels: Sequence[tuple[str, str]] = SEED_PANELS,
    labels: Sequence[str] | None = None,
    out: Path | str | None = None,
) -> plt.Figure:
    """Per-seed strip plot: one dot per training seed (its mean over the held-out scenarios), the mean over
    seeds as a bar with its 95% t-interval; a single-run policy (a baseline) as a diamond with a band
    over the bar's width: its 95% interval over scenarios (hierarchical bootstrap of one seed).

    ``summary`` is :func:`pamerge.stats.seed_summary` of ``result`` (computed when None).
    """
    from pamerge.stats import seed_summary

    summary = summary or seed_summary(result, metrics=[k for k, _ in panels])
    stats = summary["labels"]
    labels = [lb for lb in (labels or result["episodes"]) if lb in stats]
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(max(4.0, 1.0 + 0.9 * len(labels)) * len(panels) / 1.4, 3.6),
        constrained_layout=True,
        squeeze=False,
    )
    for ax, (key, title) in zip(axes[0], panels):
        for k, label in enumerate(labels):
            s = stats[label][key]
            color = COLORS.get(
                label, COLORS.get(label.removesuffix("-final"), f"C{k}")
            )  # -final: its algorithm's
            dots = np.array(list(s["per_seed"].values()))  # (S,) seed means
            if dots.size > 1:
                ax.bar(k, s["mean"], color=color, alpha=0.35, width=0.7)
                ax.errorbar(
                    k, s["mean"], yerr=s["ci95"], fmt="_", color="black", capsize=5, ms=14, zorder=3
                )
                jitter = np.linspace(-0.18, 0.18, dots.size)
                ax.scatter(
                    k + jitter, dots, s=22, color=color, edgecolor="black", linewidth=0.5, zorder=4
                )
            else:
                ax.fill_between(
                    [k - 0.35, k + 0.35],
                    s["boot_low"],
                    s["boot_high"],
                    color=color,
                    alpha=0.3,
                    lw=0,
                )
                ax.scatter(
                    [k],
                    dots,
                    s=40,
                    marker="D",
                    color=color,
                    edgecolor="black",
                    linewidth=0.5,
                    zorder=4,
                )
        names = [lb.replace("-final", "\nfinal") for lb in labels]  # long labels on two lines
        ax.set_xticks(
            range(len(labels)),
            [
                f"{nm}\n({stats[lb]['seeds']} seed{'s' * (stats[lb]['seeds'] > 1)})"
                if stats[lb]["seeds"] > 1
                else f"{nm}\n(1 run)"
                for lb, nm in zip(labels, names)
            ],
            fontsize=8,
        )
        ax.set_title(title, fontsize=10)
        ax.set_xlim(-0.6, len(labels) - 0.4)
        ax.grid(axis="y", alpha=0.3)
    n_sc = max(stats[lb]["scenarios"] for lb in labels)
    fig.suptitle(
        f"held-out evaluation, {n_sc} scenarios per seed: dots = training seeds (scenario means), bar and "
        f"whisker = mean and 95% CI over seeds;\ndiamond and band = a single-run baseline and its 95% CI "
        f"over scenarios",
        fontsize=9,
    )
    return _finish(fig, out)


def summary_table(
    result: Mapping,
    metrics: Sequence[str] = (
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
    ),
    digits: int = 2,
) -> str:
    """A Markdown table of ``mean ± ci95`` per policy and metric (n = scenarios; learned policies are
    averaged over their checkpoints on each scenario first). ``checkpoints`` says how many files and
    which kind (``policy.pt``: final, ``best.pt``: best validation check). A metric no policy has
    (e.g. ``collisions_mingap`` on highway-env, or an older evaluation) is left out; one only some
    policies have shows ``-``."""
    from pamerge.policies import BASELINES

    metrics = [m for m in metrics if any(m in s for s in result["summary"].values())]
    head = "| policy | n | checkpoints | " + " | ".join(metrics) + " |"
    lines = [head, "|" + " --- |" * (len(metrics) + 3)]
    for label, s in result["summary"].items():
        cells = [
            f"{s[m]['mean']:.{digits}f} ± {s[m]['ci95']:.{digits}f}" if m in s else "-"
            for m in metrics
        ]
        first = s[metrics[0]]
        ckpts = "-"
        if label not in BASELINES:
            files = sorted(
                {
                    Path(str(r.get("source", ""))).name
                    for r in result.get("episodes", {}).get(label, [])
                }
            )
            ckpts = (
                f"{first.get('sources', 1)} ({', '.join(files)})"
                if files
                else str(first.get("sources", 1))
            )
        lines.append(f"| {label} | {first['n']} | {ckpts} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def lane_polygon(centre: np.ndarray, width: float) -> np.ndarray:
    """The outline of a lane of ``width`` (m) around its centre line: ``(P, 2) -> (2P, 2)``, m."""
    centre = np.asarray(centre, dtype=float)
    if centre.ndim != 2 or centre.shape[1] != 2 or len(centre) < 2:
        raise ValueError(f"a lane centre line must be (P >= 2, 2) points; got shape {centre.shape}")
    tangent = np.gradient(centre, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return np.concatenate([centre + width / 2 * normal, (centre - width / 2 * normal)[::-1]])


def draw_road(
    ax: plt.Axes,
    road: MergeEnv | Mapping[str, Any],
    snapshot: Snapshot | None = None,
    *,
    scenario: ScenarioConfig | None = None,
    front: np.ndarray | None = None,
    opposite: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    title: bool = True,
) -> plt.Axes:
    """Draw the lanes, the vehicles of ``snapshot`` and arrows to each agent's front and opposite vehicle.

    Args:
        ax: the axes to draw on (x and y in m, equal aspect).
        road: a :class:`~pamerge.env.MergeEnv` (its lanes, and by default the snapshot and neighbours
            of ``env.last_state``, its agent names and scenario), or ``{lane id: (P, 2) centre
            line, m}``.
        snapshot: the traffic to draw; None draws the env's last transition (or the road alone).
        scenario: lane width, vehicle size and merge point; default the env's, else ``ScenarioConfig()``.
        front, opposite: ``(N,)`` slot of each agent's front / opposite vehicle, -1 for none; arrows
            are solid green to ``f(i)`` and dashed red to ``o(i)``.
        names: a label per slot (default ``vehNN``).
        title: write a title with the time and the legend of colours.

    Vehicles are drawn length × width behind their front bumper (``snapshot.x``, ``.y``), rotated by
    their heading, blue on the highway and orange on the merge road.
    """
    if hasattr(road, "lane_shapes") and hasattr(road, "scenario"):  # a MergeEnv
        env = road
        lanes = env.lane_shapes()
        now = env.last_state  # None before the first reset
        if snapshot is None and now is not None:
            snapshot = now.snapshot
            front = now.front if front is None else front
            opposite = now.opposite if opposite is None else opposite
        scenario = scenario or env.scenario
        names = names or env.possible_agents
    elif isinstance(road, Mapping):
        lanes = road
    else:
        raise TypeError(
            f"draw_road needs a MergeEnv or a {{lane: (P, 2) centre line}} mapping; got {type(road).__name__}"
        )
    cfg = scenario or ScenarioConfig()
    for centre in lanes.values():
        centre = np.asarray(centre, dtype=float)
        ax.fill(*lane_polygon(centre, cfg.lane_width).T, color="0.82", lw=0, zorder=0)
        ax.plot(centre[:, 0], centre[:, 1], color="white", lw=0.6, ls=(0, (6, 6)), zorder=1)
    ax.axvline(cfg.merge_position, color="0.4", lw=0.8, ls=":", zorder=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if snapshot is None:
        return ax
    n = len(snapshot.present)
    names = list(names) if names is not None else [f"veh{i:02d}" for i in range(n)]
    heading = np.radians(snapshot.angle)  # (N,) rad
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (N, 2)
    bumper = np.stack([snapshot.x, snapshot.y], axis=1)  # (N, 2) m, front bumper
    centre = bumper - cfg.vehicle_length / 2 * direction  # (N, 2) m
    for i in np.flatnonzero(snapshot.present):
        back = bumper[i] - cfg.vehicle_length * direction[i]
        corner = back + cfg.vehicle_width / 2 * np.array([direction[i, 1], -direction[i, 0]])
        colour = "tab:orange" if snapshot.road[i] == ROAD_RAMP else "tab:blue"
        ax.add_patch(
            Rectangle(
                corner,
                cfg.vehicle_length,
                cfg.vehicle_width,
                angle=float(snapshot.angle[i]),
                color=colour,
                zorder=3,
            )
        )
        ax.annotate(names[i], centre[i] + (0, 2.6), ha="center", fontsize=8)
    links = [(front, "-", "tab:green"), (opposite, "--", "tab:red")]
    for i in np.flatnonzero(snapshot.present):
        for slots, style, colour in links:
            j = -1 if slots is None else int(slots[i])
            if j >= 0:
                ax.annotate(
                    "",
                    xy=centre[j],
                    xytext=centre[i],
                    zorder=4,
                    arrowprops=dict(
                        arrowstyle="->",
                        ls=style,
                        color=colour,
                        lw=1.2,
                        connectionstyle="arc3,rad=0.12",
                        shrinkA=4,
                        shrinkB=4,
                    ),
                )
    if title:
        ax.set_title(
            f"t = {snapshot.time:.1f} s    blue: highway, orange: merge road    green: front f(i), "
            f"red dashed: opposite o(i)    dotted: merge point",
            fontsize=9,
        )
    return ax


def _finish(fig: plt.Figure, out: Path | str | None) -> plt.Figure:
    save(fig, out)
    return fig
