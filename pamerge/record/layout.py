"""The viewer layout of a recording (a rerun blueprint) and the inline Jupyter viewer.

What a person sees on opening a file (all rows fit a 1440x900 window, side panels collapsed)::

    | whole road (all vehicles, legend)            | zoom: 70 m following the focus agent       |
    | focus: front attention | opposite attention | weight - 1/T per lag | Q (chosen) | speed  |
      (heatmaps: one head on the slider, opening on the least uniform one; colours 1/T -+ d, in the title)
    | r(t) | return | large reward terms | small reward terms | events                            |

In a comparison (``idm`` and a learned policy) the roads and zooms are stacked, one per root, the
reward plots hold one line per root, and the terms sit in one tab per root. The time panel opens on
the focus agent's decisions (selected range), played from its first decision.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe
from rerun.encodings import AbsoluteTimeRange

from pamerge.analysis import relative_entropy
from pamerge.observation import NONE
from pamerge.record.trace import ENCODERS, EpisodeTrace
from pamerge.reward import TERMS

__all__ = [
    "ZOOM_HALF_WIDTH",
    "attention_range",
    "entity_path",
    "focus_of",
    "focused_head",
    "legend_origin",
    "large_terms",
    "make_blueprint",
    "show",
]

ZOOM_HALF_WIDTH = 35.0
"""Half the width of the zoomed road view, m (about 6 car lengths each side of the focus agent)."""
_LARGE = 0.1  # a reward term is "large" when its peak |value| is >= 10 % of the largest term's peak


def entity_path(root: str, *parts: str) -> str:
    """``/root/part/...`` without empty parts (``root`` is empty for a single-episode recording)."""
    return "/" + "/".join(p for p in (root, *parts) if p)


def attention_range(trace: EpisodeTrace, encoder: str) -> tuple[float, float]:
    """The colour range of ``encoder``'s attention heatmaps: ``1/T -+ d`` with ``d`` the 90th percentile of
    ``|weight - 1/T|`` over the decisions that had that neighbour (the larger tenth is clamped to the end colours).

    Fitted to the data because learned weights stay near uniform (0.09-0.11 for T = 10): on a fixed
    0-1 scale every heatmap is one flat colour. Centred on ``1/T`` so that with a diverging colour map
    uniform is the middle colour, more weight than uniform one side and less the other.
    """
    if trace.attention is None:
        raise ValueError(f"the {trace.policy} trace has no attention weights")
    a = trace.attention[encoder]  # (K, N, H, T, T)
    t = a.shape[-1]
    k = trace.steps
    who = trace.front if encoder == "front" else trace.opposite
    used = trace.alive[:k] & (who[:k] != NONE)  # (K, N)
    dev = np.abs(a[used] - 1.0 / t)
    d = float(np.percentile(dev, 90)) if dev.size else 0.0
    d = float(
        f"{max(d, 1e-3):.2g}"
    )  # two significant digits: the range is printed in the view's title
    return 1.0 / t - d, 1.0 / t + d


def focused_head(trace: EpisodeTrace, encoder: str, agent: str) -> int:
    """The head of ``encoder`` whose attention is least uniform (lowest mean relative entropy) over
    ``agent``'s decisions with that neighbour: the one the heatmap opens on (0 if it never had one)."""
    assert trace.attention is not None
    i, k = trace.names.index(agent), trace.steps
    who = trace.front if encoder == "front" else trace.opposite
    used = trace.alive[:k, i] & (who[:k, i] != NONE)  # (K,)
    if not used.any():
        return 0
    return int(np.argmin(relative_entropy(trace.attention[encoder][:k][used, i]).mean(0)))


def legend_origin(trace: EpisodeTrace) -> tuple[float, float]:
    """Where the colour legend sits on the road view, ``(x, y)`` in view coordinates (m, y down): above
    the start of the highway, clear of every lane."""
    pts = np.concatenate(list(trace.lanes.values()))
    return float(pts[:, 0].min()) + 8.0, float(-pts[:, 1].max() - 12.0)


def large_terms(traces: Mapping[str, EpisodeTrace]) -> list[str]:
    """The reward terms drawn in the "large" plot: peak ``|value|`` >= 10 % of the largest term's (over all
    traces); the others get their own plot, where they are not flattened into a line at 0."""
    peak = np.zeros(len(TERMS))
    for tr in traces.values():
        if tr.steps:
            peak = np.maximum(peak, np.abs(tr.terms).max(0))
    if not peak.any():
        return list(TERMS)
    return [t for t, p in zip(TERMS, peak) if p >= _LARGE * peak.max()]


def _road_view(trace: EpisodeTrace, root: str, name: str) -> rrb.Spatial2DView:
    """The whole road, labels hidden (at ~3 px/m they would be bigger than the cars and overlap)."""
    pts = np.concatenate(list(trace.lanes.values()))
    _, legend_y = legend_origin(trace)
    bounds = rrb.VisualBounds2D(
        x_range=(pts[:, 0].min() - 5, pts[:, 0].max() + 5),
        y_range=(legend_y - 6, -pts[:, 1].min() + 8),
    )
    hide = {
        entity_path(root, "map", "vehicles", v): rr.Boxes2D.from_fields(show_labels=False)
        for v in trace.vehicles
    }
    return rrb.Spatial2DView(
        name=name,
        origin=entity_path(root, "map"),
        contents=entity_path(root, "map", "**"),
        visual_bounds=bounds,
        overrides=hide,
    )


def _zoom_view(trace: EpisodeTrace, root: str, focus: str, name: str) -> rrb.Spatial2DView:
    """70 m of road around ``focus``: the view's origin is ``{root}``, in which ``map`` is moved to keep the
    focus agent (the one the recording was written for) at (0, 0)."""
    width = trace.scenario.lane_width
    bounds = rrb.VisualBounds2D(
        x_range=(-ZOOM_HALF_WIDTH, ZOOM_HALF_WIDTH), y_range=(-4 * width, 4 * width)
    )
    # the legend sits on the whole road; the labels are drawn by ``zoom/labels`` (see the writer's ``follow``)
    contents = [
        entity_path(root, "map", "**"),
        "- " + entity_path(root, "map", "legend", "**"),
        entity_path(root, "zoom", "**"),
    ]
    hide = {
        entity_path(root, "map", "vehicles", v): rr.Boxes2D.from_fields(show_labels=False)
        for v in trace.vehicles
    }
    return rrb.Spatial2DView(
        name=name, origin=entity_path(root), contents=contents, visual_bounds=bounds, overrides=hide
    )


def _focus_panels(
    root: str, trace: EpisodeTrace, focus: str, traces: Mapping[str, EpisodeTrace]
) -> list[Any]:
    """The focus agent's attention heatmaps, received weights, Q-values and speed."""
    base = entity_path(root, "agents", focus)
    panels: list[Any] = []
    if trace.attention is not None:
        # rows: queries, columns: keys (past steps, oldest left), one head at a time on the slider
        for enc in ENCODERS:
            lo, hi = attention_range(trace, enc)
            heads = rrb.TensorSliceSelection(
                width=2,
                height=1,
                slider=[0],
                indices=[
                    rr.TensorDimensionIndexSelection(
                        dimension=0, index=focused_head(trace, enc, focus)
                    )
                ],
            )
            panels.append(
                rrb.TensorView(
                    name=f"{enc}: {lo:.3f} cyan…{hi:.3f} yellow",
                    origin=f"{base}/attention/{enc}",
                    slice_selection=heads,
                    scalar_mapping=rrb.TensorScalarMapping(colormap="CyanToYellow"),
                )
            )
        panels.append(
            rrb.BarChartView(
                name="green front, purple opp.: weight−1/T by lag (none: no neighbour)",
                origin=base,
                contents=[f"{base}/received/{enc}" for enc in ENCODERS],
                plot_legend=rrb.PlotLegend(visible=False),
            )
        )
    if trace.q is not None:
        panels.append(
            rrb.BarChartView(
                name=f"Q by command m/s², yellow = chosen ({focus})",
                origin=base,
                contents=[f"{base}/q", f"{base}/chosen"],
                plot_legend=rrb.PlotLegend(visible=False),
            )
        )
    speed = [entity_path(r, "agents", focus, "speed") for r in traces]
    speed += [
        entity_path(r, "agents", focus, "command")
        for r, tr in traces.items()
        if tr.q is not None or tr.wanted is not None
    ]
    speed += [
        entity_path(r, "agents", focus, "wanted")
        for r, tr in traces.items()
        if tr.wanted is not None
    ]
    panels.append(rrb.TimeSeriesView(name=f"speed m/s, command m/s² ({focus})", contents=speed))
    return panels


def _reward_plots(traces: Mapping[str, EpisodeTrace]) -> list[Any]:
    large = large_terms(traces)
    small = [t for t in TERMS if t not in large]

    def terms(root: str, which: list[str], label: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=label, contents=[entity_path(root, "reward", "terms", t) for t in which]
        )

    per_root = [
        rrb.Horizontal(
            terms(r, large, f"large terms: {', '.join(large)}"),
            *([terms(r, small, "small terms")] if small else []),
            name=f"{tr.policy} reward terms",
        )
        for r, tr in traces.items()
    ]
    compare = len(traces) > 1
    # time and policy are in the text: the viewer's time and entity columns are too narrow to read ("+2...")
    columns = [
        rrbe.TimelineColumn("time", visible=False),
        rrbe.TimelineColumn("step", visible=False),
    ]
    log_columns = [
        rrbe.TextLogColumn("loglevel"),
        rrbe.TextLogColumn("entitypath", visible=False),
        rrbe.TextLogColumn("body"),
    ]
    return [
        rrb.TimeSeriesView(
            name="team reward r(t)", contents=[entity_path(r, "reward/total") for r in traces]
        ),
        rrb.TimeSeriesView(
            name="return", contents=[entity_path(r, "reward/return") for r in traces]
        ),
        rrb.Tabs(*per_root) if compare else per_root[0],
        rrb.TextLogView(
            name="events",
            contents=[entity_path(r, "events") for r in traces],
            columns=rrb.TextLogColumns(timeline_columns=columns, text_log_columns=log_columns),
        ),
    ]


def _time_panel(trace: EpisodeTrace | None, focus: str | None) -> rrb.TimePanel:
    """The time panel on the ``time`` line; with a focus agent, its decisions selected and played in a loop
    (the viewer then starts at its first decision instead of the first departure)."""
    if trace is None or focus is None or not trace.alive[:, trace.names.index(focus)].any():
        return rrb.TimePanel(timeline="time", state="collapsed")
    first, last = trace.decision_span(focus)
    span = AbsoluteTimeRange(
        rr.TimeInt(seconds=float(trace.time[first])), rr.TimeInt(seconds=float(trace.time[last]))
    )
    return rrb.TimePanel(
        timeline="time",
        state="collapsed",
        time_selection=span,
        loop_mode="selection",
        play_state="playing",
    )


def _main(traces: Mapping[str, EpisodeTrace]) -> tuple[str, EpisodeTrace]:
    """The root whose agent panels the layout shows: the first with Q-values, else the first."""
    learned = [(root, tr) for root, tr in traces.items() if tr.q is not None]
    return (learned or list(traces.items()))[0]


def focus_of(traces: Mapping[str, EpisodeTrace], focus_agent: str | None = None) -> str | None:
    """The agent a recording of ``traces`` follows: ``focus_agent``, or the main root's
    :meth:`~pamerge.record.trace.EpisodeTrace.default_focus`."""
    return focus_agent or _main(traces)[1].default_focus()


def make_blueprint(
    traces: Mapping[str, EpisodeTrace], focus_agent: str | None = None
) -> rrb.Blueprint:
    """The initial layout (see the module docstring) of ``{root: trace}``: roads and zooms per root, the
    focus agent's panels from the first root with Q-values (else the first root), the reward plots of all.
    ``focus_agent`` None picks :meth:`EpisodeTrace.default_focus`."""
    root, tr = _main(traces)
    focus = focus_agent or tr.default_focus()
    roads = [_road_view(t, r, f"{t.policy}: whole road, seed {t.seed}") for r, t in traces.items()]
    rows: list[Any] = []
    if focus is None:  # nobody decided: nothing to follow
        rows.append(rrb.Vertical(*roads))
    else:
        zooms = [
            _zoom_view(t, r, focus, f"{t.policy}: following {focus}") for r, t in traces.items()
        ]
        rows.append(
            rrb.Horizontal(rrb.Vertical(*roads), rrb.Vertical(*zooms), column_shares=[1.6, 1.0])
        )
        panels = _focus_panels(root, tr, focus, traces)
        shares = [
            1.3 if isinstance(p, rrb.TensorView) else 1.0 for p in panels
        ]  # titles carry the colour scale
        rows.append(rrb.Horizontal(*panels, column_shares=shares))
    rows.append(rrb.Horizontal(*_reward_plots(traces), column_shares=[1.0, 1.0, 2.0, 1.6]))
    shares = [1.0 + 0.5 * (len(traces) - 1)] + ([1.3] if focus is not None else []) + [1.0]
    return rrb.Blueprint(
        rrb.Vertical(*rows, row_shares=shares),
        _time_panel(tr, focus),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def show(recording: Any, *, width: int | None = None, height: int | None = 640) -> Any:
    """Show a recording (a :class:`~pamerge.record.writer.RecordingSummary`) inline in Jupyter (the
    rerun-notebook widget), with its layout; returns the widget.

    The file's chunks are streamed into the widget. The widget's code comes from app.rerun.io when a
    browser renders it; without a browser (nbconvert, CI) nothing is drawn and nothing fails.
    """
    from rerun.chunk import RrdReader
    from rerun.notebook import Viewer

    reader = RrdReader(recording.path)
    entry = reader.recordings()[0]
    rec = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id)
    viewer = Viewer(
        recording=rec,
        blueprint=recording.blueprint,
        width=width,
        height=height,
        use_global_recording=False,
    )
    viewer.display()
    rec.send_chunks(reader.store())
    rec.flush()
    return viewer
