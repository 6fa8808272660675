"""Writing traces to a rerun ``.rrd`` file: column-wise, atomically (see :mod:`pamerge.record`)."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from pamerge.checkpoint import atomic_write
from pamerge.config import ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.observation import NONE
from pamerge.policies import Policy, QMIXPolicy, load_policy, make_policy
from pamerge.record.layout import entity_path, make_blueprint
from pamerge.record.trace import (ENCODERS, HEAD_DIMS, EpisodeTrace, check_fits, check_focus, check_output,
                                  check_policy, trace_episode)
from pamerge.reward import TERMS
from pamerge.seeds import check_seed

__all__ = ["APP_ID", "RecordingSummary", "record_episode", "record_comparison"]

APP_ID = "pamerge"
"""The rerun application id of every recording (recordings of one app open side by side in a viewer)."""

_HIGHWAY, _RAMP, _COLLIDED = (31, 119, 180, 255), (255, 127, 14, 255), (214, 39, 40, 255)
_ARROW = {"front": (44, 160, 44, 255), "opposite": (148, 103, 189, 255)}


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

    def describe(self) -> str:
        """One line for the command line."""
        focus = f"; layout shows {self.focus_agent}" if self.focus_agent else ""
        return (f"{self.policy} on seed {self.seed}: {self.steps} steps, {self.vehicles} vehicles, "
                f"{self.collisions} collision(s), return {self.reward:.1f}{focus}; "
                f"{self.bytes / 1e6:.1f} MB in {self.path} (open with: rerun {self.path})")


# -- writing -----------------------------------------------------------------------------------------
class _ArrowBatch:
    """A ready arrow array as a rerun component batch."""

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _tensor_column(template: rr.ComponentColumnList, values: np.ndarray, dim_names: Sequence[str] | None,
                   lengths: np.ndarray) -> rr.ComponentColumn:
    """A column of ``M`` tensors ``values (M, *shape)`` split into rows of ``lengths`` (0 or 1).

    rerun 0.41's converters build one tensor per call; this builds the arrow array of all ``M`` at
    once (same type as ``template``, a one-tensor column of the component to send).
    """
    col = next(iter(template))
    dtype = col.component_batch.as_arrow_array().type  # struct<shape, names, buffer: dense_union>
    m, shape = values.shape[0], values.shape[1:]
    nd, size = len(shape), int(np.prod(shape))
    per = pa.array(np.arange(m + 1, dtype=np.int32) * nd)
    shapes = pa.ListArray.from_arrays(per, pa.array(np.tile(np.asarray(shape, np.uint64), m)))
    names = (pa.nulls(m, dtype.field("names").type) if dim_names is None else
             pa.ListArray.from_arrays(per, pa.array(list(dim_names) * m, pa.string())))
    union = dtype.field("buffer").type
    code = {np.float16: "F16", np.float32: "F32", np.float64: "F64"}[values.dtype.type]
    i = [f.name for f in union].index(code)
    child = pa.ListArray.from_arrays(pa.array(np.arange(m + 1, dtype=np.int32) * size), pa.array(values.reshape(-1)))
    children = [child.cast(f.type) if j == i else pa.nulls(0, f.type) for j, f in enumerate(union)]
    buffer = pa.Array.from_buffers(union, m, [None, pa.array(np.full(m, union.type_codes[i], np.int8)).buffers()[1],
                                              pa.array(np.arange(m, dtype=np.int32)).buffers()[1]], children=children)
    array = pa.StructArray.from_arrays([shapes.cast(dtype.field("shape").type), names.cast(dtype.field("names").type),
                                        buffer], fields=list(dtype))
    return rr.ComponentColumn(col.descriptor, _ArrowBatch(array), lengths=lengths)

def _span(mask: np.ndarray) -> np.ndarray:
    """Rows to send for an entity shown where ``mask (K+1,)``: from its first True to one past its last
    (that row is empty, so the viewer stops drawing it)."""
    on = np.flatnonzero(mask)
    return np.arange(on[0], min(on[-1] + 2, len(mask))) if on.size else np.zeros(0, int)


class _Writer:
    """Sends one :class:`EpisodeTrace` under ``root`` of a recording stream, column by column."""

    def __init__(self, rec: rr.RecordingStream, trace: EpisodeTrace, root: str) -> None:
        self.rec, self.tr, self.root = rec, trace, root

    def send(self, entity: str, rows: np.ndarray, columns: Any) -> None:
        """Send ``columns`` at state rows ``rows`` (indices into the step timeline)."""
        index = [rr.TimeColumn("step", sequence=rows), rr.TimeColumn("time", duration=self.tr.time[rows])]
        self.rec.send_columns(entity_path(self.root, entity), indexes=index, columns=columns)

    def bar_axis(self, entity: str, x: np.ndarray) -> None:
        """Static x positions (and widths 0.8) of a bar chart whose values change over time."""
        batches = rr.BarChart(np.zeros(len(x)), abscissa=x, widths=np.full(len(x), 0.8)).as_component_batches()
        self.rec.log(entity_path(self.root, entity), [b for b in batches if b.component_descriptor().component
                                                != "BarChart:values"], static=True)

    def write(self) -> None:
        tr, rec = self.tr, self.rec
        strips = [np.c_[p[:, 0], -p[:, 1]] for p in tr.lanes.values()]
        rec.log(entity_path(self.root, "road"), rr.LineStrips2D(strips, radii=tr.scenario.lane_width / 2,
                                                          colors=(90, 90, 90), draw_order=-20.0), static=True)
        rec.log(entity_path(self.root, "road", "centre"), rr.LineStrips2D(strips, radii=0.08, colors=(200, 200, 200),
                                                                    draw_order=-19.0), static=True)
        for i, name in enumerate(tr.names):
            self.vehicle(i, name)
            self.agent(i, name)
        self.rewards()
        self.events()

    def vehicle(self, i: int, name: str) -> None:
        tr = self.tr
        rows = _span(tr.present[:, i])
        if not rows.size:
            return
        on = tr.present[rows, i]
        c = tr.centre[rows[on], i]
        colour = np.where(tr.collided[rows[on], i, None], _COLLIDED, _RAMP if tr.ramp[i] else _HIGHWAY)
        half = np.tile([tr.scenario.vehicle_length / 2, tr.scenario.vehicle_width / 2], (len(c), 1))
        labels = [f"{name} {v:.1f} m/s" for v in tr.speed[rows[on], i]]
        self.send(f"vehicles/{name}", rows, rr.Boxes2D.columns(centers=np.c_[c[:, 0], -c[:, 1]], half_sizes=half,
                                                               colors=colour.astype(np.uint8), labels=labels)
                  .partition(on.astype(int)))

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
            self.send(f"{base}/neighbours", rows, rr.Arrows2D.columns(
                origins=np.repeat(own[:, None], 2, 1)[has] * flip, vectors=(other - own[:, None])[has] * flip,
                colors=np.array([_ARROW["front"], _ARROW["opposite"]], np.uint8)[np.nonzero(has)[1]],
                radii=np.full(int(has.sum()), 0.15, np.float32)).partition(has.sum(1)))
        act = tr.action[decided, i]
        if (act >= 0).any():
            self.send(f"{base}/action", decided, rr.Scalars.columns(scalars=act.astype(float)))
        self.send(f"{base}/speed", decided, rr.Scalars.columns(scalars=tr.speed[decided, i]))
        lengths = on.astype(int)
        if tr.q is not None:
            self.bar_axis(f"{base}/q", np.asarray(tr.scenario.accelerations, dtype=float))
            q = tr.q[decided, i]  # (M, A)
            self.send(f"{base}/q", rows, [_tensor_column(rr.BarChart.columns(values=q[0]), q, None, lengths)])
        if tr.attention is not None:
            for enc in ENCODERS:
                a = tr.attention[enc][decided, i].astype(np.float16)  # (M, H, T, T); f16 halves the file
                self.send(f"{base}/attention/{enc}", rows,
                          [_tensor_column(rr.Tensor.columns(data=a[0]), a, HEAD_DIMS, lengths)])
                got = a.astype(np.float32).mean(axis=(1, 2))  # (M, T): mean over heads and queries
                t = got.shape[1]
                self.bar_axis(f"{base}/received/{enc}", np.arange(1 - t, 1, dtype=float))
                self.send(f"{base}/received/{enc}", rows,
                          [_tensor_column(rr.BarChart.columns(values=got[0]), got, None, lengths)])

    def rewards(self) -> None:
        tr = self.tr
        if not tr.steps:
            return
        rows = np.arange(1, tr.steps + 1)  # reward k is received on reaching state k + 1
        self.send("reward/total", rows, rr.Scalars.columns(scalars=tr.reward))
        self.send("reward/return", rows, rr.Scalars.columns(scalars=np.cumsum(tr.reward)))
        for j, term in enumerate(TERMS):
            self.send(f"reward/terms/{term}", rows, rr.Scalars.columns(scalars=tr.terms[:, j]))

    def events(self) -> None:
        tr = self.tr
        rows: list[int] = []
        text: list[str] = []
        level: list[str] = []

        def add(k: int, line: str, lvl: str) -> None:
            rows.append(k)
            text.append(line)
            level.append(lvl)

        for k in range(len(tr.time)):
            was = tr.present[k - 1] if k else np.zeros_like(tr.present[0])
            now = tr.present[k]
            for i in np.flatnonzero(now & ~was):
                add(k, f"{tr.names[i]} entered on the {'ramp' if tr.ramp[i] else 'highway'}", "INFO")
            for i in np.flatnonzero(was & ~now):
                add(k, f"{tr.names[i]} arrived", "INFO")
            hit = tr.collided[k] & ~(tr.collided[k - 1] if k else False)
            if hit.any():
                add(k, "collision: " + " and ".join(tr.names[i] for i in np.flatnonzero(hit)), "ERROR")
        if rows:
            self.send("events", np.array(rows), rr.TextLog.columns(text=text, level=level))

def _write(out: Path, traces: Mapping[str, EpisodeTrace], focus_agent: str | None, name: str) -> rrb.Blueprint:
    """Write the traces (``{root: trace}``) into one recording at ``out``, atomically; returns its layout."""
    blueprint = make_blueprint(traces, focus_agent)

    def write(tmp: Path) -> None:
        rec = rr.RecordingStream(APP_ID, recording_id=f"{name.replace(' ', '-')}-{uuid.uuid4().hex[:8]}")
        rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(name)
        for root, trace in traces.items():
            _Writer(rec, trace, root).write()
        rec.flush()
        rec.disconnect()  # closes the file and writes its footer

    atomic_write(out, write)
    return blueprint


def _summary(out: Path, trace: EpisodeTrace, focus: str | None, blueprint: rrb.Blueprint) -> RecordingSummary:
    return RecordingSummary(out, trace.policy, trace.seed, trace.steps, len(trace.vehicles),
                            int(trace.metrics.get("collisions", 0)), float(trace.reward.sum()),
                            focus if trace.q is not None else None, out.stat().st_size, blueprint)

def record_episode(policy: Policy, env: MergeEnv, seed: int, out: Path | str, *,
                   focus_agent: str | None = None) -> RecordingSummary:
    """Run one episode of ``policy`` on ``env`` (scenario ``seed``) and write it to ``out`` (``.rrd``).

    Bad input fails before the episode: a seed outside ``[0, 2**31)``, an unwritable ``out``, a policy
    that needs another controller or window, an unknown ``focus_agent``. ``focus_agent`` (e.g.
    ``"veh03"``) is the agent the initial layout shows; None picks one (see the module docstring).
    """
    seed, out = check_seed(seed), check_output(out)
    check_focus(focus_agent, env.scenario.n_vehicles)
    check_policy(policy, env)
    trace = trace_episode(policy, env, seed)
    focus = focus_agent or trace.default_focus()
    blueprint = _write(out, {"": trace}, focus, f"{trace.policy} seed {seed}")
    return _summary(out, trace, focus, blueprint)


def record_comparison(policy: QMIXPolicy | Path | str, seed: int, out: Path | str, *,
                      scenario: ScenarioConfig | None = None, backend: str = "sumo",
                      focus_agent: str | None = None) -> list[RecordingSummary]:
    """IDM and a learned policy (a :class:`QMIXPolicy` or its checkpoint) on the same scenario seed, in
    one ``.rrd`` under the roots ``idm`` and the policy's name: the roads one above the other, rewards
    in the same plots, one time line. ``scenario`` defaults to the policy's preset."""
    seed, out = check_seed(seed), check_output(out)
    learned = policy if isinstance(policy, QMIXPolicy) else load_policy(policy)
    cfg = scenario or learned.preset.scenario
    check_fits(learned, cfg)
    check_focus(focus_agent, cfg.n_vehicles)
    traces = {}
    for pol in (make_policy("idm"), learned):
        env = MergeEnv(cfg, learned.preset.reward, backend=backend, controller=pol.controller, seed=seed)
        try:  # one at a time: libsumo runs one simulation per process
            traces[pol.name] = trace_episode(pol, env, seed)
        finally:
            env.close()
    focus = focus_agent or traces[learned.name].default_focus()
    blueprint = _write(out, traces, focus, f"idm vs {learned.name} seed {seed}")
    return [_summary(out, tr, focus, blueprint) for tr in traces.values()]
