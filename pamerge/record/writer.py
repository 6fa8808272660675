"""Writing traces to a rerun ``.rrd`` file: column-wise, atomically (see :mod:`pamerge.record`)."""

from __future__ import annotations

import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from pamerge.checkpoint import atomic_write
from pamerge.config import SafetyConfig, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.interrupt import terminate_raises
from pamerge.observation import NONE
from pamerge.policies import Policy, QMIXPolicy, load_policy, make_policy
from pamerge.record.layout import (
    ZOOM_HALF_WIDTH,
    attention_range,
    entity_path,
    focus_of,
    legend_origin,
    make_blueprint,
)
from pamerge.record.trace import (
    ENCODERS,
    HEAD_DIMS,
    EpisodeTrace,
    check_fits,
    check_focus,
    check_output,
    check_policy,
    trace_episode,
)
from pamerge.reward import TERMS
from pamerge.safety import shielded
from pamerge.seeds import check_seed

__all__ = ["APP_ID", "RecordingSummary", "record_episode", "record_comparison"]

APP_ID = "pamerge"
"""The rerun application id of every recording (recordings of one app open side by side in a viewer)."""

_HIGHWAY, _RAMP, _COLLIDED = (31, 119, 180, 255), (255, 127, 14, 255), (214, 39, 40, 255)
_ARROW = {"front": (44, 160, 44, 255), "opposite": (148, 103, 189, 255)}
_SPEED, _SPEED_IDM = (
    (90, 170, 250, 255),
    (190, 190, 190, 255),
)  # a learned policy's speed, IDM's (or random's)
_Q_COLOUR, _CHOSEN = (120, 140, 160, 255), (255, 200, 60, 255)
_WANTED = (214, 39, 40, 255)  # the shield: what the policy wanted where it was replaced
_BAR = 0.8  # bar width in the charts: accelerations (m/s^2) or lags (steps)
# line radii in UI points (negative in rerun): as thick at every zoom, on the whole road and zoomed in
_OUTLINE, _ARROW_RADIUS = -1.5, -2.5


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`record_episode` wrote."""

    path: Path
    policy: str
    seed: int
    steps: int
    vehicles: int
    collisions: int
    reward: float
    """The return, sum of r(t)."""
    focus_agent: str | None
    """The agent the layout shows (None for policies without Q-values)."""
    bytes: int
    blueprint: rrb.Blueprint | None = field(default=None, repr=False, compare=False)
    """The layout stored in the file (for :func:`show`)."""
    trace: EpisodeTrace | None = field(default=None, repr=False, compare=False)
    """The episode the file was written from (its attention, Q-values, ...), for analysis without
    running the episode again."""

    def describe(self) -> str:
        """One line for the command line."""
        focus = f"; layout shows {self.focus_agent}" if self.focus_agent else ""
        return (
            f"{self.policy} on seed {self.seed}: {self.steps} steps, {self.vehicles} vehicles, "
            f"{self.collisions} collision(s), return {self.reward:.1f}{focus}; "
            f"{self.bytes / 1e6:.1f} MB in {self.path} (open with: rerun {self.path})"
        )


# -- writing -----------------------------------------------------------------------------------------
class _ArrowBatch:
    """A ready arrow array as a rerun component batch."""

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _tensor_column(
    template: rr.ComponentColumnList,
    values: np.ndarray,
    dim_names: Sequence[str] | None,
    lengths: np.ndarray,
    component: str | None = None,
) -> rr.ComponentColumn:
    """A column of ``M`` tensors ``values (M, *shape)`` split into rows of ``lengths`` (0 or 1).

    rerun 0.41's converters build one tensor per call; this builds the arrow array of all ``M`` at
    once (same type as ``template``, a one-tensor column of the component to send).
    """
    col = next(c for c in template if component is None or c.descriptor.component == component)
    dtype = col.component_batch.as_arrow_array().type  # struct<shape, names, buffer: dense_union>
    m, shape = values.shape[0], values.shape[1:]
    nd, size = len(shape), int(np.prod(shape))
    per = pa.array(np.arange(m + 1, dtype=np.int32) * nd)
    shapes = pa.ListArray.from_arrays(per, pa.array(np.tile(np.asarray(shape, np.uint64), m)))
    names = (
        pa.nulls(m, dtype.field("names").type)
        if dim_names is None
        else pa.ListArray.from_arrays(per, pa.array(list(dim_names) * m, pa.string()))
    )
    union = dtype.field("buffer").type
    code = {np.float16: "F16", np.float32: "F32", np.float64: "F64"}[values.dtype.type]
    i = [f.name for f in union].index(code)
    child = pa.ListArray.from_arrays(
        pa.array(np.arange(m + 1, dtype=np.int32) * size), pa.array(values.reshape(-1))
    )
    children = [child.cast(f.type) if j == i else pa.nulls(0, f.type) for j, f in enumerate(union)]
    buffer = pa.Array.from_buffers(
        union,
        m,
        [
            None,
            pa.array(np.full(m, union.type_codes[i], np.int8)).buffers()[1],
            pa.array(np.arange(m, dtype=np.int32)).buffers()[1],
        ],
        children=children,
    )
    array = pa.StructArray.from_arrays(
        [shapes.cast(dtype.field("shape").type), names.cast(dtype.field("names").type), buffer],
        fields=list(dtype),
    )
    return rr.ComponentColumn(col.descriptor, _ArrowBatch(array), lengths=lengths)


def _span(mask: np.ndarray) -> np.ndarray:
    """Rows to send for an entity shown where ``mask (K+1,)``: from its first True to one past its last
    (that row is empty, so the viewer stops drawing it)."""
    on = np.flatnonzero(mask)
    return np.arange(on[0], min(on[-1] + 2, len(mask))) if on.size else np.zeros(0, int)


class _Writer:
    """Sends one :class:`EpisodeTrace` under ``root`` of a recording stream, column by column."""

    def __init__(
        self, rec: rr.RecordingStream, trace: EpisodeTrace, root: str, focus: str | None
    ) -> None:
        self.rec, self.tr, self.root, self.focus = rec, trace, root, focus
        # one colour range per encoder for every agent, so colours compare across agents
        self.ranges = (
            {enc: attention_range(trace, enc) for enc in ENCODERS}
            if trace.attention is not None
            else {}
        )

    def send(self, entity: str, rows: np.ndarray, columns: Any) -> None:
        """Send ``columns`` at state rows ``rows`` (indices into the step timeline)."""
        index = [
            rr.TimeColumn("step", sequence=rows),
            rr.TimeColumn("time", duration=self.tr.time[rows]),
        ]
        self.rec.send_columns(entity_path(self.root, entity), indexes=index, columns=columns)

    def bar_axis(self, entity: str, x: np.ndarray, width: float, colour: tuple[int, ...]) -> None:
        """Static x positions, widths and colour of a bar chart whose values change over time; rerun
        draws a bar from its abscissa to abscissa + width, so the bars are shifted by half a width to
        be centred on ``x``."""
        batches = rr.BarChart(
            np.zeros(len(x)), abscissa=x - width / 2, widths=np.full(len(x), width), color=colour
        ).as_component_batches()
        self.rec.log(
            entity_path(self.root, entity),
            [b for b in batches if b.component_descriptor().component != "BarChart:values"],
            static=True,
        )

    def write(self) -> None:
        tr, rec = self.tr, self.rec
        strips = [np.c_[p[:, 0], -p[:, 1]] for p in tr.lanes.values()]
        rec.log(
            entity_path(self.root, "map", "road"),
            rr.LineStrips2D(
                strips, radii=tr.scenario.lane_width / 2, colors=(90, 90, 90), draw_order=-20.0
            ),
            static=True,
        )
        rec.log(
            entity_path(self.root, "map", "road", "centre"),
            rr.LineStrips2D(strips, radii=0.08, colors=(200, 200, 200), draw_order=-19.0),
            static=True,
        )
        self.legend()
        self.follow()
        for i, name in enumerate(tr.names):
            self.vehicle(i, name)
            self.agent(i, name)
        self.rewards()
        self.events()

    def legend(self) -> None:
        """What the colours mean, drawn on the map above the highway's start (static)."""
        x0, y0 = legend_origin(self.tr)  # top-left corner in view coordinates (x, -y), m
        half = (self.tr.scenario.vehicle_length / 2, self.tr.scenario.vehicle_width / 2)
        boxes = [(_HIGHWAY, "highway"), (_RAMP, "ramp"), (_COLLIDED, "collided")]
        self.rec.log(
            entity_path(self.root, "map", "legend", "cars"),
            rr.Boxes2D(
                centers=[(x0 + 3 + 34 * j, y0) for j in range(len(boxes))],
                half_sizes=[half] * len(boxes),
                colors=[c for c, _ in boxes],
                labels=[t for _, t in boxes],
                radii=_OUTLINE,
            ),
            static=True,
        )
        self.rec.log(
            entity_path(self.root, "map", "legend", "labels"),
            rr.Points2D(
                [(x0 + 230, y0)],
                radii=0.0,
                labels=["zoom labels: 03 29 = veh03 at 29 m/s"],
                show_labels=True,
                colors=(220, 220, 220),
            ),
            static=True,
        )
        arrows = [(_ARROW["front"], "front f(i)"), (_ARROW["opposite"], "opposite o(i)")]
        self.rec.log(
            entity_path(self.root, "map", "legend", "arrows"),
            rr.Arrows2D(
                origins=[(x0 + 102 + 40 * j, y0) for j in range(len(arrows))],
                vectors=[(12, 0)] * len(arrows),
                colors=[c for c, _ in arrows],
                labels=[t for _, t in arrows],
                radii=_ARROW_RADIUS,
            ),
            static=True,
        )

    def follow(self) -> None:
        """``map`` moved by minus the focus agent's centre while it is on the road: a view with origin
        ``{root}`` then keeps the agent in its middle (the zoom), one with origin ``{root}/map`` does not
        move (the whole road). (A view whose origin is a moving child frame would be simpler, but rerun
        0.41 draws the labels of the other entities there at untransformed positions.)"""
        if self.focus is None:
            return
        i = self.tr.names.index(self.focus)
        rows = np.flatnonzero(self.tr.present[:, i])
        if not rows.size:
            return
        tr = self.tr
        c = tr.centre[rows, i]  # (R, 2) m
        self.send(
            "map",
            rows,
            rr.Transform3D.columns(translation=np.c_[-c[:, 0], c[:, 1], np.zeros(len(c))]),
        )
        # labels of the vehicles near the focus agent, in its frame, a little above each car
        rel = tr.centre[rows] - c[:, None]  # (R, N, 2) m
        near = tr.present[rows] & (np.abs(rel[..., 0]) < ZOOM_HALF_WIDTH + 5)  # (R, N)
        r, j = np.nonzero(near)
        # above the car on the left (upper) lane, below it elsewhere, so two lanes' labels never meet
        up = tr.centre[rows[r], j, 1] > tr.scenario.lane_width / 2
        off = (tr.scenario.vehicle_width / 2 + 1.5) * np.where(up, -1.0, 1.0)  # view y points down
        pos = np.c_[rel[r, j, 0], -rel[r, j, 1] + off]
        text = [f"{tr.names[k][3:]} {v:.0f}" for k, v in zip(j, tr.speed[rows[r], j])]
        colour = np.where(
            tr.collided[rows[r], j, None], _COLLIDED, np.where(tr.ramp[j, None], _RAMP, _HIGHWAY)
        )
        self.rec.log(
            entity_path(self.root, "zoom", "labels"),
            rr.Points2D.from_fields(show_labels=True),
            static=True,
        )
        self.send(
            "zoom/labels",
            rows,
            rr.Points2D.columns(
                positions=pos,
                labels=text,
                colors=colour.astype(np.uint8),
                radii=np.zeros(len(pos), np.float32),
            ).partition(near.sum(1)),
        )

    def vehicle(self, i: int, name: str) -> None:
        tr = self.tr
        rows = _span(tr.present[:, i])
        if not rows.size:
            return
        on = tr.present[rows, i]
        c = tr.centre[rows[on], i]
        colour = np.where(
            tr.collided[rows[on], i, None], _COLLIDED, _RAMP if tr.ramp[i] else _HIGHWAY
        )
        half = np.tile([tr.scenario.vehicle_length / 2, tr.scenario.vehicle_width / 2], (len(c), 1))
        labels = [
            f"{name[3:]} {v:.0f}" for v in tr.speed[rows[on], i]
        ]  # "03 8": number and speed (m/s)
        self.send(
            f"map/vehicles/{name}",
            rows,
            rr.Boxes2D.columns(
                centers=np.c_[c[:, 0], -c[:, 1]],
                half_sizes=half,
                colors=colour.astype(np.uint8),
                labels=labels,
                radii=np.full(len(c), _OUTLINE, np.float32),
            ).partition(on.astype(int)),
        )

    def agent(self, i: int, name: str) -> None:
        tr = self.tr
        rows = _span(tr.alive[:, i])
        if not rows.size:
            return
        on = tr.alive[rows, i]
        decided = rows[on]  # states in which agent i decided; rows of the decision arrays too
        base = f"agents/{name}"
        # neighbours: up to 2 arrows per state (front, then opposite), agent centre -> neighbour centre
        who = np.stack([tr.front[rows, i], tr.opposite[rows, i]], 1)  # (R, 2) slots or NONE
        has = on[:, None] & (who != NONE)  # (R, 2)
        if has.any():
            own = tr.centre[rows, i]  # (R, 2) m
            other = tr.centre[rows[:, None], np.where(has, who, i)]  # (R, 2 arrows, 2) m
            flip = np.array([1.0, -1.0])
            self.send(
                f"map/neighbours/{name}",
                rows,
                rr.Arrows2D.columns(
                    origins=np.repeat(own[:, None], 2, 1)[has] * flip,
                    vectors=(other - own[:, None])[has] * flip,
                    colors=np.array([_ARROW["front"], _ARROW["opposite"]], np.uint8)[
                        np.nonzero(has)[1]
                    ],
                    radii=np.full(int(has.sum()), _ARROW_RADIUS, np.float32),
                ).partition(has.sum(1)),
            )
        act = tr.action[decided, i]
        if (act >= 0).any():
            self.send(f"{base}/action", decided, rr.Scalars.columns(scalars=act.astype(float)))
            accel = np.asarray(tr.scenario.accelerations, dtype=float)[np.maximum(act, 0)]
            self.send(
                f"{base}/command",
                decided,
                rr.Scalars.columns(scalars=np.where(act >= 0, accel, np.nan)),
            )
        self.send(f"{base}/speed", decided, rr.Scalars.columns(scalars=tr.speed[decided, i]))
        self.series(
            f"{base}/speed", f"{tr.policy} speed", _SPEED if tr.q is not None else _SPEED_IDM
        )
        if (act >= 0).any():
            self.series(f"{base}/command", f"{tr.policy} command", _CHOSEN)
        if tr.wanted is not None:
            # the shield: the acceleration the policy wanted, at the decisions where it was replaced
            want = tr.wanted[decided, i]
            changed = (want != act) & (want >= 0)
            if changed.any():
                accel = np.asarray(tr.scenario.accelerations, dtype=float)
                self.send(
                    f"{base}/wanted",
                    decided[changed],
                    rr.Scalars.columns(scalars=accel[want[changed]]),
                )
                self.rec.log(
                    entity_path(self.root, f"{base}/wanted"),
                    rr.SeriesPoints(names=f"{tr.policy}: wanted, shield replaced", colors=_WANTED),
                    static=True,
                )
        lengths = on.astype(int)
        if tr.q is not None:
            x = np.asarray(tr.scenario.accelerations, dtype=float)
            self.bar_axis(f"{base}/q", x, _BAR, _Q_COLOUR)
            q = tr.q[decided, i]  # (M, A)
            self.send(
                f"{base}/q",
                rows,
                [_tensor_column(rr.BarChart.columns(values=q[0]), q, None, lengths)],
            )
            # the chosen action: one bar drawn over the Q-values in another colour
            best = q[np.arange(len(q)), np.maximum(act, 0)][:, None]  # (M, 1)
            where = (x[np.maximum(act, 0)] - _BAR / 2)[
                :, None
            ]  # (M, 1): left edge, so the bar is centred
            self.rec.log(
                entity_path(self.root, f"{base}/chosen"),
                [
                    b
                    for b in rr.BarChart([0.0], widths=[_BAR], color=_CHOSEN).as_component_batches()
                    if b.component_descriptor().component in ("BarChart:widths", "BarChart:color")
                ],
                static=True,
            )
            template = rr.BarChart.columns(values=best[0], abscissa=where[0])
            self.send(
                f"{base}/chosen",
                rows,
                [
                    _tensor_column(template, best, None, lengths, "BarChart:values"),
                    _tensor_column(template, where, None, lengths, "BarChart:abscissa"),
                ],
            )
        if tr.attention is not None:
            for j, enc in enumerate(ENCODERS):
                a = tr.attention[enc][decided, i].astype(
                    np.float16
                )  # (M, H, T, T); f16 halves the file
                t = a.shape[-1]
                lo, hi = self.ranges[enc]
                self.rec.log(
                    entity_path(self.root, f"{base}/attention/{enc}"),
                    rr.Tensor.from_fields(value_range=(lo, hi)),
                    static=True,
                )
                self.send(
                    f"{base}/attention/{enc}",
                    rows,
                    [_tensor_column(rr.Tensor.columns(data=a[0]), a, HEAD_DIMS, lengths)],
                )
                # received weight minus uniform, so "no focus" is a flat 0 and the y axis shows the scale
                got = (
                    tr.attention[enc][decided, i].mean(axis=(1, 2)) - 1.0 / t
                )  # (M, T), from float32
                # no neighbour: the history is all zeros, attention is uniform by construction; no bars
                seen = (tr.front if enc == "front" else tr.opposite)[decided, i] != NONE  # (M,)
                # the two encoders side by side in one chart: front left of each lag, opposite right
                lag = np.arange(1 - t, 1, dtype=float) + (j - 1) * _BAR / 2
                self.bar_axis(f"{base}/received/{enc}", lag, _BAR / 2, _ARROW[enc])
                shown = lengths.copy()
                shown[lengths > 0] = seen
                if seen.any():
                    self.send(
                        f"{base}/received/{enc}",
                        rows,
                        [
                            _tensor_column(
                                rr.BarChart.columns(values=got[0]), got[seen], None, shown
                            )
                        ],
                    )

    def series(self, entity: str, name: str, colour: tuple[int, ...] | None = None) -> None:
        """The legend name (and colour) of a time series, static: in a comparison the root tells the lines apart."""
        self.rec.log(
            entity_path(self.root, entity), rr.SeriesLines(names=name, colors=colour), static=True
        )

    def rewards(self) -> None:
        tr = self.tr
        if not tr.steps:
            return
        self.series("reward/total", f"{tr.policy} r(t)")
        self.series("reward/return", f"{tr.policy} return")
        for term in TERMS:
            self.series(f"reward/terms/{term}", term)
        rows = np.arange(1, tr.steps + 1)  # reward k is received on reaching state k + 1
        self.send("reward/total", rows, rr.Scalars.columns(scalars=tr.reward))
        self.send("reward/return", rows, rr.Scalars.columns(scalars=np.cumsum(tr.reward)))
        for j, term in enumerate(TERMS):
            self.send(f"reward/terms/{term}", rows, rr.Scalars.columns(scalars=tr.terms[:, j]))

    def shield_events(self) -> list[tuple[int, str]]:
        """``(state row, text)`` for each stretch of decisions in which the shield replaced an agent's
        action: the first step's wanted and applied accelerations, and how many steps it lasted."""
        tr = self.tr
        if tr.wanted is None:
            return []
        accel = np.asarray(tr.scenario.accelerations, dtype=float)
        changed = (tr.wanted != tr.action) & (tr.wanted >= 0)  # (K, N)
        out = []
        for i in np.flatnonzero(changed.any(0)):
            c = changed[:, i].astype(int)
            starts = np.flatnonzero(np.diff(c, prepend=0) == 1)
            ends = np.flatnonzero(np.diff(c, append=0) == -1)
            for a, b in zip(starts, ends):
                fb = (
                    " (no safe action: fallback)"
                    if tr.fallback is not None and tr.fallback[a, i]
                    else ""
                )
                out.append(
                    (
                        int(a),
                        f"shield: {tr.names[i]} wanted {accel[tr.wanted[a, i]]:+.1f}, applied "
                        f"{accel[tr.action[a, i]]:+.1f} m/s²{fb}, {b - a + 1} step(s)",
                    )
                )
        return out

    def events(self) -> None:
        tr = self.tr
        rows: list[int] = []
        text: list[str] = []
        level: list[str] = []

        def add(k: int, line: str, lvl: str) -> None:
            rows.append(k)
            # the time (and in a comparison the policy) in the text: the viewer's columns are too narrow
            text.append(f"{tr.time[k]:5.1f} s  {self.root + ': ' if self.root else ''}{line}")
            level.append(lvl)

        for k, line in self.shield_events():
            add(k, line, "WARN")
        for k in range(len(tr.time)):
            was = tr.present[k - 1] if k else np.zeros_like(tr.present[0])
            now = tr.present[k]
            for i in np.flatnonzero(now & ~was):
                add(
                    k, f"{tr.names[i]} entered on the {'ramp' if tr.ramp[i] else 'highway'}", "INFO"
                )
            for i in np.flatnonzero(was & ~now):
                add(k, f"{tr.names[i]} arrived", "INFO")
            hit = tr.collided[k] & ~(tr.collided[k - 1] if k else False)
            if hit.any():
                add(
                    k,
                    "collision: " + " and ".join(tr.names[i] for i in np.flatnonzero(hit)),
                    "ERROR",
                )
        if rows:
            order = np.argsort(rows, kind="stable")  # the shield's lines come first, then in time
            self.send(
                "events",
                np.array(rows)[order],
                rr.TextLog.columns(text=[text[j] for j in order], level=[level[j] for j in order]),
            )


def _write(
    out: Path, traces: Mapping[str, EpisodeTrace], focus_agent: str | None, name: str
) -> rrb.Blueprint:
    """Write the traces (``{root: trace}``) into one recording at ``out``, atomically; returns its layout."""
    focus_agent = focus_of(traces, focus_agent)
    blueprint = make_blueprint(traces, focus_agent)

    def write(tmp: Path) -> None:
        rec = rr.RecordingStream(
            APP_ID, recording_id=f"{name.replace(' ', '-')}-{uuid.uuid4().hex[:8]}"
        )
        rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(name)
        for root, trace in traces.items():
            _Writer(rec, trace, root, focus_agent).write()
        rec.flush()
        rec.disconnect()  # closes the file and writes its footer

    atomic_write(out, write)
    return blueprint


def _summary(
    out: Path, trace: EpisodeTrace, focus: str | None, blueprint: rrb.Blueprint
) -> RecordingSummary:
    return RecordingSummary(
        out,
        trace.policy,
        trace.seed,
        trace.steps,
        len(trace.vehicles),
        int(trace.metrics.get("collisions", 0)),
        float(trace.reward.sum()),
        focus if trace.q is not None else None,
        out.stat().st_size,
        blueprint,
        trace,
    )


def record_episode(
    policy: Policy, env: MergeEnv, seed: int, out: Path | str, *, focus_agent: str | None = None
) -> RecordingSummary:
    """Run one episode of ``policy`` on ``env`` (scenario ``seed``) and write it to ``out`` (``.rrd``).

    Bad input fails before the episode: a seed outside ``[0, 2**64)``, an unwritable ``out``, a policy
    that needs another controller or window, an unknown ``focus_agent``. ``focus_agent`` (e.g.
    ``"veh03"``) is the agent the initial layout shows; None picks one (see the module docstring).
    """
    seed, out = check_seed(seed), check_output(out)
    check_focus(focus_agent, env.scenario.n_vehicles)
    check_policy(policy, env)
    with terminate_raises():  # SIGTERM: the caller's cleanup runs (SUMO's folder goes), no .rrd
        trace = trace_episode(policy, env, seed)
        focus = focus_agent or trace.default_focus()
        blueprint = _write(out, {"": trace}, focus, f"{trace.policy} seed {seed}")
    return _summary(out, trace, focus, blueprint)


def record_comparison(
    policy: QMIXPolicy | Path | str,
    seed: int,
    out: Path | str,
    *,
    scenario: ScenarioConfig | None = None,
    backend: str = "sumo",
    focus_agent: str | None = None,
    shield: SafetyConfig | None = None,
) -> list[RecordingSummary]:
    """IDM and a learned policy (a :class:`QMIXPolicy` or its checkpoint) on the same scenario seed, in
    one ``.rrd`` under the roots ``idm`` and the policy's name: the roads one above the other, rewards
    in the same plots, one time line. ``scenario`` defaults to the policy's preset; ``shield`` (a
    :class:`~pamerge.config.SafetyConfig`) drives the learned policy under the safety shield (its root
    is then ``<name>-shield``)."""
    seed, out = check_seed(seed), check_output(out)
    learned = policy if isinstance(policy, QMIXPolicy) else load_policy(policy)
    cfg = scenario or learned.preset.scenario
    check_fits(learned, cfg)
    check_focus(focus_agent, cfg.n_vehicles)
    reward = learned.preset.reward
    if shield is not None:
        learned = shielded(learned, cfg, shield)
    traces = {}
    with terminate_raises():  # SIGTERM: each env is closed (SUMO's folder goes), no .rrd written
        for pol in (make_policy("idm"), learned):
            env = MergeEnv(cfg, reward, backend=backend, controller=pol.controller, seed=seed)
            try:  # one at a time: libsumo runs one simulation per process
                traces[pol.name] = trace_episode(pol, env, seed)
            finally:
                env.close()
        focus = focus_agent or traces[learned.name].default_focus()
        blueprint = _write(out, traces, focus, f"idm vs {learned.name} seed {seed}")
    return [_summary(out, tr, focus, blueprint) for tr in traces.values()]
