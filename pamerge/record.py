"""Recordings: one episode written to a rerun ``.rrd`` file, to watch what every agent attends to.

``record_episode(policy, env, seed, out)`` runs one episode and writes ``out`` atomically (a temporary
file renamed at the end: a crash leaves no half file). Open it with ``rerun out.rrd`` (the viewer of
``pip install rerun-sdk==0.41``) or inline in Jupyter with :func:`show`. ``record_comparison`` puts
IDM and a learned policy on the same seed into one file, under two roots, with the two roads one
above the other and their rewards in the same plots (``rerun compare.rrd``; two separate files would
open as two recordings the viewer shows one at a time). ``pamerge record`` is :func:`record_cli`.

Timelines: ``step`` (sequence) counts ``env.step`` calls, 0 being the state ``reset`` returns;
``time`` (duration) is the simulation clock in seconds. At step ``k`` the recording holds the state
after ``k`` steps, the decision taken in it (attention, Q-values, action) and the reward of the
transition that led to it (steps ``1..K``).

Entity tree (``{root}`` is empty for one episode, e.g. ``idm`` / ``pa-qmix`` in a comparison)::

    road, road/centre               LineStrips2D, static: every lane, lane_width wide, and its centre line
    vehicles/vehNN                  Boxes2D, length x width, label "vehNN 8.3 m/s"; blue: entered on the
                                    highway, orange: on the ramp, red: collided
    agents/vehNN/neighbours         Arrows2D to the front vehicle f(i) (green) and opposite o(i) (purple)
    agents/vehNN/attention/front    Tensor (H, T, T) [head, query, key]: attention weights of the front
    agents/vehNN/attention/opposite   and the opposite encoder (T = w + 1, oldest step first)
    agents/vehNN/received/front     BarChart (T,): the weight each past step receives, the mean over
    agents/vehNN/received/opposite    heads and queries; x = lag in steps (-w .. 0, 0 = now)
    agents/vehNN/q                  BarChart (A,): Q_i(o_i, a); x = the action's acceleration, m/s^2
    agents/vehNN/action, .../speed  Scalars: the chosen action index, the speed (m/s)
    reward/total, reward/return     Scalars: r(t) and its running sum
    reward/terms/<term>             Scalars: the 8 named terms of ``pamerge.reward.TERMS``
    events                          TextLog: departures, arrivals, collisions

Only what a policy has is logged: IDM and random have no attention or Q-values, VQMIX no attention.

Choosing the agent: the blueprint (the initial layout) shows the agent ``focus_agent`` (default: the
ramp agent that most often had a front or opposite vehicle to attend to). Every agent's data is in
the file: in the viewer select an attention, Q or action view and change its *origin* to
``agents/vehNN/...``, or drag an entity from the streams panel into the view.

Drawing: rerun's 2D views point y down, so vehicles and road are logged at ``(x, -y)`` (the ramp
appears below the highway, as on a map). rerun 0.41 has no rotated 2D boxes: a box is centred exactly
(front bumper minus half a length along the heading) but drawn axis-aligned, so ramp vehicles are
drawn ``ramp_angle`` (15 deg) off their heading.

All data of an episode is collected in memory (:class:`EpisodeTrace`) and sent column-wise once at
the end (``send_columns``): per-step ``rr.log`` calls would cost more than the episode itself.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from pamerge.checkpoint import atomic_write, load_checkpoint
from pamerge.config import Preset, ScenarioConfig, get_preset
from pamerge.env import MergeEnv, info_terms
from pamerge.observation import NONE
from pamerge.policies import Policy, QMIXPolicy, load_policy, make_policy
from pamerge.reward import TERMS
from pamerge.scenario import agent_name

__all__ = ["APP_ID", "SEED_LIMIT", "EpisodeTrace", "RecordingSummary", "EntityInfo", "check_seed", "check_output",
           "trace_episode", "record_episode", "record_comparison", "record_cli", "make_blueprint", "show",
           "read_entities", "read_tensors", "read_scalars"]

APP_ID = "pamerge"
"""The rerun application id of every recording (recordings of one app open side by side in a viewer)."""
SEED_LIMIT = 2**31
"""Scenario seeds are integers in ``[0, SEED_LIMIT)`` (SUMO's ``--seed`` is a 32-bit int)."""
ENCODERS = ("front", "opposite")
HEAD_DIMS = ("head", "query", "key")

_HIGHWAY, _RAMP, _COLLIDED = (31, 119, 180, 255), (255, 127, 14, 255), (214, 39, 40, 255)
_ARROW = {"front": (44, 160, 44, 255), "opposite": (148, 103, 189, 255)}


def check_seed(seed: Any) -> int:
    """``seed`` as an int if it is an integer in ``[0, 2**31)``, else ``ValueError`` naming it."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"seed = {seed!r} is invalid: must be an integer in [0, 2**31)")
    return int(seed)


def check_output(out: Path | str) -> Path:
    """Check that a recording can be written to ``out`` (a ``.rrd`` file in a writable folder), before
    any episode runs; creates missing parent folders. Raises ``ValueError`` naming the path."""
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"out = {str(out)!r} is invalid: a rerun recording file must end in .rrd")
    if out.is_dir():
        raise ValueError(f"out = {str(out)!r} is a directory; give a file name ending in .rrd")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".probe", dir=out.parent)
    except OSError as err:
        blocker = next((p for p in out.parents if p.exists()), None)
        why = f"{blocker} is not a folder" if blocker is not None and not blocker.is_dir() else err.strerror or err
        raise ValueError(f"out = {str(out)!r}: cannot write there ({why})") from None
    os.close(fd)
    os.unlink(probe)
    return out


@dataclass
class EpisodeTrace:
    """Everything a recording shows of one episode; ``K`` steps, ``N`` slots, ``A`` actions.

    Arrays over states have ``K + 1`` rows (state 0 is the one ``reset`` returns); arrays over
    decisions and rewards have ``K`` (decision ``k`` is taken in state ``k``, reward ``k`` is that of
    the transition ``k -> k + 1``).
    """

    policy: str
    seed: int
    scenario: ScenarioConfig
    names: list[str]
    """Agent names by slot, ``(N,)``."""
    ramp: np.ndarray
    """``(N,)`` bool: the vehicle enters on the merge road."""
    lanes: dict[str, np.ndarray]
    """Lane centre lines ``{lane_id: (P, 2)}``, m, simulator frame."""
    time: np.ndarray
    """``(K+1,)`` simulation time, s."""
    present: np.ndarray
    """``(K+1, N)`` bool: in the network."""
    centre: np.ndarray
    """``(K+1, N, 2)`` vehicle centre, m, simulator frame."""
    speed: np.ndarray
    """``(K+1, N)`` m/s."""
    collided: np.ndarray
    """``(K+1, N)`` bool: took part in a collision at or before this state."""
    front: np.ndarray
    """``(K+1, N)`` int: slot of f(i), or -1."""
    opposite: np.ndarray
    """``(K+1, N)`` int: slot of o(i), or -1."""
    alive: np.ndarray
    """``(K+1, N)`` bool: ``env.agents`` in this state (the last row is all False)."""
    action: np.ndarray
    """``(K, N)`` int: the chosen action index, -1 for none (IDM, or not an agent)."""
    terms: np.ndarray
    """``(K, len(TERMS))`` the weighted reward terms."""
    reward: np.ndarray
    """``(K,)`` r(t)."""
    q: np.ndarray | None = None
    """``(K, N, A)`` float32 Q-values, or None for policies without them."""
    attention: dict[str, np.ndarray] | None = None
    """``{"front"|"opposite": (K, N, H, T, T)}`` float32 attention weights, or None."""
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """K, the number of ``env.step`` calls."""
        return len(self.reward)

    @property
    def agents(self) -> list[str]:
        """Agents that took at least one decision (were in ``env.agents``)."""
        return [self.names[i] for i in np.flatnonzero(self.alive.any(0))]

    @property
    def vehicles(self) -> list[str]:
        """Vehicles that were in the network at some state."""
        return [self.names[i] for i in np.flatnonzero(self.present.any(0))]

    def default_focus(self) -> str | None:
        """The agent the layout shows by default: the one that decided most often with a front or an
        opposite vehicle to attend to, ramp agents first (they merge); None if nobody decided."""
        if not self.alive.any():
            return None
        seen = (self.alive & ((self.front != NONE) | (self.opposite != NONE))).sum(0)  # (N,)
        score = seen + self.alive.sum(0) / (len(self.time) + 1)  # ties: more decisions
        score = score + (len(self.time) + 1) * (self.ramp & (seen > 0))
        return self.names[int(np.argmax(np.where(self.alive.any(0), score, -1)))]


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


def trace_episode(policy: Policy, env: MergeEnv, seed: int) -> EpisodeTrace:
    """Run one episode of ``policy`` on scenario ``seed`` and collect what a recording shows."""
    seed = check_seed(seed)
    _check_policy(policy, env)
    env.reset(seed=seed)
    cfg, slot = env.scenario, env.slot
    names = list(env.possible_agents)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("time", "present", "centre", "speed", "collided", "front",
                                                         "opposite", "alive", "action", "terms", "q", "front_att",
                                                         "opposite_att")}
    hit = np.zeros(len(names), dtype=bool)

    def observe() -> None:
        snap = env.snapshot
        hit[:] |= snap.collided
        heading = np.radians(snap.angle)
        centre = np.stack([snap.x - 0.5 * cfg.vehicle_length * np.cos(heading),
                           snap.y - 0.5 * cfg.vehicle_length * np.sin(heading)], -1)  # (N, 2) m
        alive = np.zeros(len(names), dtype=bool)
        alive[[slot(a) for a in env.agents]] = True
        for key, value in (("time", snap.time), ("present", snap.present.copy()), ("centre", centre),
                           ("speed", snap.v.copy()), ("collided", hit.copy()), ("front", env.front.copy()),
                           ("opposite", env.opposite.copy()), ("alive", alive)):
            rows[key].append(np.asarray(value))

    observe()
    while env.agents:
        actions = policy.act(env)
        chosen = np.full(len(names), -1)
        for a, act in actions.items():
            chosen[slot(a)] = int(act)
        rows["action"].append(chosen)
        q = getattr(policy, "last_q", None)
        if q is not None:
            rows["q"].append(np.asarray(q, dtype=np.float32))
        att = getattr(getattr(policy, "agent", None), "last_attention", None)
        if att is not None:
            for enc in ENCODERS:
                rows[f"{enc}_att"].append(att[enc].numpy())  # (N, H, T, T), a fresh tensor per call
        _, _, _, _, infos = env.step(actions)
        terms = info_terms(next(iter(infos.values())))
        rows["terms"].append(np.array([terms[t] for t in TERMS]))
        observe()
    k = len(rows["action"])
    stack = {key: np.stack(v) if v else None for key, v in rows.items()}
    return EpisodeTrace(
        policy=policy.name, seed=seed, scenario=cfg, names=names,
        ramp=np.array([v.route == "M" for v in env.vehicles]), lanes=env.sim.lane_shapes(),
        time=stack["time"], present=stack["present"], centre=stack["centre"], speed=stack["speed"],
        collided=stack["collided"], front=stack["front"], opposite=stack["opposite"], alive=stack["alive"],
        action=stack["action"] if k else np.zeros((0, len(names)), int),
        terms=stack["terms"] if k else np.zeros((0, len(TERMS))),
        reward=stack["terms"].sum(1) if k else np.zeros(0),
        q=stack["q"] if stack["q"] is not None and len(stack["q"]) == k else None,
        attention=({enc: stack[f"{enc}_att"] for enc in ENCODERS} if stack["front_att"] is not None else None),
        metrics=env.episode_metrics())


def _check_policy(policy: Policy, env: MergeEnv) -> None:
    if policy.controller != env.controller:
        raise ValueError(f"policy {policy.name!r} needs MergeEnv(controller={policy.controller!r}), "
                         f"the env has controller={env.controller!r}")
    if isinstance(policy, QMIXPolicy):
        _check_fits(policy, env.scenario)


def _check_fits(policy: QMIXPolicy, cfg: ScenarioConfig) -> None:
    if policy.agent.window != cfg.window or policy.agent.n_actions != cfg.n_actions:
        raise ValueError(f"the {policy.name} policy was trained with w = {policy.agent.window} and "
                         f"{policy.agent.n_actions} actions; the scenario has w = {cfg.window} and "
                         f"{cfg.n_actions} actions: record it on its own preset")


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


def _path(root: str, *parts: str) -> str:
    return "/" + "/".join(p for p in (root, *parts) if p)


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
        self.rec.send_columns(_path(self.root, entity), indexes=index, columns=columns)

    def bar_axis(self, entity: str, x: np.ndarray) -> None:
        """Static x positions (and widths 0.8) of a bar chart whose values change over time."""
        batches = rr.BarChart(np.zeros(len(x)), abscissa=x, widths=np.full(len(x), 0.8)).as_component_batches()
        self.rec.log(_path(self.root, entity), [b for b in batches if b.component_descriptor().component
                                                != "BarChart:values"], static=True)

    def write(self) -> None:
        tr, rec = self.tr, self.rec
        strips = [np.c_[p[:, 0], -p[:, 1]] for p in tr.lanes.values()]
        rec.log(_path(self.root, "road"), rr.LineStrips2D(strips, radii=tr.scenario.lane_width / 2,
                                                          colors=(90, 90, 90), draw_order=-20.0), static=True)
        rec.log(_path(self.root, "road", "centre"), rr.LineStrips2D(strips, radii=0.08, colors=(200, 200, 200),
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


def _road_view(trace: EpisodeTrace, root: str, name: str) -> rrb.Spatial2DView:
    pts = np.concatenate(list(trace.lanes.values()))
    bounds = rrb.VisualBounds2D(x_range=(pts[:, 0].min() - 5, pts[:, 0].max() + 5),
                                y_range=(-pts[:, 1].max() - 8, -pts[:, 1].min() + 8))
    contents = [_path(root, "road/**"), _path(root, "vehicles/**")]
    contents += [_path(root, "agents", a, "neighbours") for a in trace.agents]
    return rrb.Spatial2DView(name=name, origin=_path(root), contents=contents, visual_bounds=bounds)


def make_blueprint(traces: Mapping[str, EpisodeTrace], focus_agent: str | None = None) -> rrb.Blueprint:
    """The initial layout: a road view per root (``{root: trace}``), the focus agent's attention,
    received weights and Q-values (from the first root that has them), and the reward plots of all."""
    roads = [_road_view(tr, root, f"{tr.policy}: road (seed {tr.seed})") for root, tr in traces.items()]
    learned = [(root, tr) for root, tr in traces.items() if tr.q is not None]
    panels: list[Any] = []
    if learned:
        root, tr = learned[0]
        focus = focus_agent or tr.default_focus()
        base = _path(root, "agents", focus or "")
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
    plots = [rrb.TimeSeriesView(name="team reward r(t)", contents=[_path(r, "reward/total") for r in traces]),
             rrb.TimeSeriesView(name="return", contents=[_path(r, "reward/return") for r in traces]),
             rrb.TimeSeriesView(name="reward terms", contents=[_path(r, "reward/terms/**") for r in traces]),
             rrb.TextLogView(name="events", contents=[_path(r, "events") for r in traces])]
    rows: list[Any] = [*roads]
    if panels:
        rows.append(rrb.Horizontal(*panels))
    rows.append(rrb.Horizontal(*plots))
    shares = [1.0] * len(roads) + ([1.5] if panels else []) + [1.2]
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares), rrb.TimePanel(timeline="time"), collapse_panels=False)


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


def _check_focus(focus_agent: str | None, n: int) -> None:
    names = [agent_name(i) for i in range(n)]
    if focus_agent is not None and focus_agent not in names:
        raise ValueError(f"focus_agent = {focus_agent!r} is invalid: agents are {names[0]}..{names[-1]}")


def record_episode(policy: Policy, env: MergeEnv, seed: int, out: Path | str, *,
                   focus_agent: str | None = None) -> RecordingSummary:
    """Run one episode of ``policy`` on ``env`` (scenario ``seed``) and write it to ``out`` (``.rrd``).

    Bad input fails before the episode: a seed outside ``[0, 2**31)``, an unwritable ``out``, a policy
    that needs another controller or window, an unknown ``focus_agent``. ``focus_agent`` (e.g.
    ``"veh03"``) is the agent the initial layout shows; None picks one (see the module docstring).
    """
    seed, out = check_seed(seed), check_output(out)
    _check_focus(focus_agent, env.scenario.n_vehicles)
    _check_policy(policy, env)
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
    _check_fits(learned, cfg)
    _check_focus(focus_agent, cfg.n_vehicles)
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


def record_cli(args: argparse.Namespace) -> list[RecordingSummary]:
    """``pamerge record``: ``args`` has checkpoint, policy ("checkpoint" | "idm" | "random"), seed, preset,
    backend, out, and optionally focus (an agent name) and compare (IDM and the checkpoint in one file)."""
    seed, out = check_seed(args.seed), check_output(args.out)
    focus, compare = getattr(args, "focus", None), getattr(args, "compare", False)
    preset = get_preset(args.preset) if args.preset else None
    if args.policy == "checkpoint":
        if args.checkpoint is None:
            raise ValueError("--policy checkpoint needs --checkpoint PATH (or choose --policy idm or random)")
        learned = load_policy(args.checkpoint)
        preset = preset or learned.preset
        if compare:
            return _print(record_comparison(learned, seed, out, scenario=preset.scenario, backend=args.backend,
                                            focus_agent=focus))
        policy: Policy = learned
    else:
        if compare:
            raise ValueError("--compare records IDM beside a learned policy: use --policy checkpoint --checkpoint C")
        policy = make_policy(args.policy, seed=seed)
        if preset is None and args.checkpoint is not None:  # the checkpoint's scenario, for comparable seeds
            preset = Preset.from_dict(load_checkpoint(args.checkpoint)["preset"])
        preset = preset or get_preset("small")
    env = MergeEnv(preset.scenario, preset.reward, backend=args.backend, controller=policy.controller, seed=seed)
    try:
        return _print([record_episode(policy, env, seed, out, focus_agent=focus)])
    finally:
        env.close()


def _print(summaries: list[RecordingSummary]) -> list[RecordingSummary]:
    for s in summaries:
        print(s.describe())
    return summaries


def show(recording: RecordingSummary, *, width: int | None = None, height: int | None = 640) -> Any:
    """Show a recording inline in Jupyter (the rerun-notebook widget), with its layout; returns the widget.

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


# -- reading back ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EntityInfo:
    """One entity of a recording: its components and the steps it has rows at (empty if static)."""

    components: frozenset[str]
    steps: np.ndarray
    static: bool


def _chunks(path: Path | str, entity: str | None = None) -> list[Any]:
    from rerun.chunk import RrdReader

    if not Path(path).is_file():
        raise FileNotFoundError(f"recording {path} does not exist")
    return [c for c in RrdReader(path).store().stream() if entity is None or c.entity_path == entity]


def read_entities(path: Path | str) -> dict[str, EntityInfo]:
    """``{entity_path: EntityInfo}`` of the recording in ``path`` (the first recording of the file)."""
    comps: dict[str, set[str]] = {}
    steps: dict[str, list[np.ndarray]] = {}
    static: dict[str, bool] = {}
    for chunk in _chunks(path):
        batch, e = chunk.to_record_batch(), chunk.entity_path
        comps.setdefault(e, set()).update(n for n in batch.schema.names if ":" in n)
        steps.setdefault(e, [])
        if "step" in batch.schema.names:
            steps[e].append(batch.column("step").to_numpy())
        static[e] = static.get(e, True) and chunk.is_static
    return {e: EntityInfo(frozenset(comps[e]), np.unique(np.concatenate(steps[e])) if steps[e] else np.zeros(0, int),
                          static[e]) for e in comps}


def _rows(path: Path | str, entity: str, component: str) -> tuple[np.ndarray, pa.ListArray]:
    """Steps and the list column of ``component`` over the non-empty rows of ``entity``, sorted by step."""
    parts = [(c.to_record_batch().column("step").to_numpy(), c.to_record_batch().column(component))
             for c in _chunks(path, entity) if component in c.to_record_batch().schema.names]
    if not parts:
        raise ValueError(f"the recording {path} has no {component} at {entity}")
    steps = np.concatenate([s for s, _ in parts])
    col = pa.concat_arrays([c for _, c in parts])
    keep = np.flatnonzero(np.asarray(col.value_lengths().fill_null(0)) > 0)
    order = keep[np.argsort(steps[keep], kind="stable")]
    return steps[order], col.take(pa.array(order))


def read_tensors(path: Path | str, entity: str, component: str = "Tensor:data") -> tuple[np.ndarray, np.ndarray]:
    """``(steps (M,), values (M, *shape))`` of a tensor-valued component (``Tensor:data``,
    ``BarChart:values``), e.g. ``read_tensors(p, "/agents/veh03/attention/front")`` gives ``(M, H, T, T)``."""
    steps, col = _rows(path, entity, component)
    tensors = col.flatten()  # struct<shape, names, buffer>, one per row
    shape = tensors.field("shape")[0].as_py()
    union = tensors.field("buffer")
    code = int(np.asarray(union.type_codes)[0])
    child = union.field(list(union.type.type_codes).index(code))
    values = child.flatten().to_numpy(zero_copy_only=False)
    return steps, values.reshape(len(steps), *shape).astype(np.float32)


def read_scalars(path: Path | str, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps (M,), values (M,))`` of a ``Scalars`` entity, e.g. ``"/reward/total"``."""
    steps, col = _rows(path, entity, "Scalars:scalars")
    return steps, col.flatten().to_numpy(zero_copy_only=False)
