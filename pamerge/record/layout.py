"""The viewer layout of a recording (a rerun blueprint) and the inline Jupyter viewer."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pamerge.record.trace import ENCODERS, EpisodeTrace

__all__ = ["entity_path", "make_blueprint", "show"]


def entity_path(root: str, *parts: str) -> str:
    """``/root/part/...`` without empty parts (``root`` is empty for a single-episode recording)."""
    return "/" + "/".join(p for p in (root, *parts) if p)


def _road_view(trace: EpisodeTrace, root: str, name: str) -> rrb.Spatial2DView:
    pts = np.concatenate(list(trace.lanes.values()))
    bounds = rrb.VisualBounds2D(x_range=(pts[:, 0].min() - 5, pts[:, 0].max() + 5),
                                y_range=(-pts[:, 1].max() - 8, -pts[:, 1].min() + 8))
    contents = [entity_path(root, "road/**"), entity_path(root, "vehicles/**")]
    contents += [entity_path(root, "agents", a, "neighbours") for a in trace.agents]
    return rrb.Spatial2DView(name=name, origin=entity_path(root), contents=contents, visual_bounds=bounds)


def make_blueprint(traces: Mapping[str, EpisodeTrace], focus_agent: str | None = None) -> rrb.Blueprint:
    """The initial layout: a road view per root (``{root: trace}``), the focus agent's attention,
    received weights and Q-values (from the first root that has them), and the reward plots of all."""
    roads = [_road_view(tr, root, f"{tr.policy}: road (seed {tr.seed})") for root, tr in traces.items()]
    learned = [(root, tr) for root, tr in traces.items() if tr.q is not None]
    panels: list[Any] = []
    if learned:
        root, tr = learned[0]
        focus = focus_agent or tr.default_focus()
        base = entity_path(root, "agents", focus or "")
        if tr.attention is not None:
            # rows: queries, columns: keys (past steps, oldest left), one head at a time on the slider
            heads = rrb.TensorSliceSelection(width=2, height=1, slider=[0],
                                             indices=[rr.TensorDimensionIndexSelection(dimension=0, index=0)])
            panels += [rrb.TensorView(name=f"{focus} attention: {enc} (head on the slider)",
                                      origin=f"{base}/attention/{enc}", slice_selection=heads,
                                      scalar_mapping=rrb.TensorScalarMapping(colormap="Viridis")) for enc in ENCODERS]
            panels += [rrb.BarChartView(name=f"{focus}: weight per past step ({enc})", origin=f"{base}/received/{enc}")
                       for enc in ENCODERS]
        panels.append(rrb.BarChartView(name=f"{focus}: Q-values by acceleration", origin=f"{base}/q"))
    plots = [rrb.TimeSeriesView(name="team reward r(t)", contents=[entity_path(r, "reward/total") for r in traces]),
             rrb.TimeSeriesView(name="return", contents=[entity_path(r, "reward/return") for r in traces]),
             rrb.TimeSeriesView(name="reward terms", contents=[entity_path(r, "reward/terms/**") for r in traces]),
             rrb.TextLogView(name="events", contents=[entity_path(r, "events") for r in traces])]
    rows: list[Any] = [*roads]
    if panels:
        rows.append(rrb.Horizontal(*panels))
    rows.append(rrb.Horizontal(*plots))
    shares = [1.0] * len(roads) + ([1.5] if panels else []) + [1.2]
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares), rrb.TimePanel(timeline="time"), collapse_panels=False)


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
    viewer = Viewer(recording=rec, blueprint=recording.blueprint, width=width, height=height,
                    use_global_recording=False)
    viewer.display()
    rec.send_chunks(reader.store())
    rec.flush()
    return viewer
