"""Recordings: one episode written to a rerun ``.rrd`` file, to watch what every agent attends to.

``record_episode(policy, env, seed, out)`` runs one episode and writes ``out`` atomically (a temporary
file renamed at the end: a crash leaves no half file). Open it with ``rerun out.rrd`` (the viewer of
``pip install rerun-sdk==0.41``) or inline in Jupyter with :func:`show`. ``record_comparison`` puts
IDM and a learned policy on the same seed into one file, under two roots, with the two roads one
above the other and their rewards in the same plots (``rerun compare.rrd``; two separate files would
open as two recordings the viewer shows one at a time). ``pamerge record`` (in :mod:`pamerge.cli`) calls them.

The package: :mod:`~pamerge.record.trace` runs the episode (through :func:`pamerge.runner.rollout`)
and collects an :class:`EpisodeTrace`; :mod:`~pamerge.record.writer` encodes it column-wise and writes
the file; :mod:`~pamerge.record.layout` holds the viewer layout and the notebook widget;
:mod:`~pamerge.record.readback` reads a file back without a viewer.

Timelines: ``step`` (sequence) counts env steps, 0 being the state ``reset`` returns;
``time`` (duration) is the simulation clock in seconds. At step ``k`` the recording holds the state
after ``k`` steps, the decision taken in it (attention, Q-values, action) and the reward of the
transition that led to it (steps ``1..K``).

Entity tree (``{root}`` is empty for one episode, e.g. ``idm`` / ``pa-qmix`` in a comparison)::

    map                             Transform3D: minus the focus agent's centre while it is on the road, so
                                    a view with origin ``{root}`` follows it (the zoom); origin
                                    ``{root}/map`` shows the whole road, still
    map/road, map/road/centre       LineStrips2D, static: every lane, lane_width wide, and its centre line
    map/vehicles/vehNN              Boxes2D, length x width, label "NN v" (number, speed m/s); blue: entered on
                                    the highway, orange: on the ramp, red: collided
    map/neighbours/vehNN            Arrows2D to the front vehicle f(i) (green) and opposite o(i) (purple)
    map/legend/...                  static boxes, arrows and a text saying what the colours and labels mean
    zoom/labels                     Points2D labels of the vehicles near the focus agent, in its frame
                                    (rerun 0.41 draws labels of moved entities at unmoved positions)
    agents/vehNN/attention/front    Tensor (H, T, T) [head, query, key]: attention weights of the front
    agents/vehNN/attention/opposite   and the opposite encoder (T = w + 1, oldest step first); a static
                                    value_range 1/T -+ d fitted to the episode (see ``layout.attention_range``)
    agents/vehNN/received/front     BarChart (T,): the weight each past step receives minus 1/T (0 = uniform),
    agents/vehNN/received/opposite    mean over heads and queries; x = lag in steps (-w .. 0, 0 = now); only
                                    in decisions that had that neighbour
    agents/vehNN/q                  BarChart (A,): Q_i(o_i, a); bars centred on the action's acceleration, m/s^2
    agents/vehNN/chosen             BarChart (1,): the chosen action's bar, drawn over ``q`` in yellow
    agents/vehNN/action             Scalars: the chosen action index
    agents/vehNN/command, .../speed Scalars: the chosen acceleration (m/s^2), the speed (m/s)
    agents/vehNN/wanted             Scalars (points), under the safety shield only: the acceleration the
                                    policy wanted at the decisions where the shield replaced it
    reward/total, reward/return     Scalars: r(t) and its running sum
    reward/terms/<term>             Scalars: the 8 named terms of ``pamerge.reward.TERMS``
    events                          TextLog: "time s  [root: ]what" for departures, arrivals, collisions
                                    and, under the shield, each stretch of replaced decisions of an agent
                                    ("shield: vehNN wanted +2.0, applied -6.0 m/s², 3 step(s)")

Only what a policy has is logged: IDM and random have no attention or Q-values, VQMIX no attention; a
policy under the safety shield (``pamerge record --shield``, :func:`pamerge.safety.shielded`) also logs
what it wanted where the shield stepped in.

Choosing the agent: the layout (see :mod:`~pamerge.record.layout`) shows the agent ``focus_agent``
(default: the one on the road longest, see :meth:`EpisodeTrace.default_focus`), and the time panel opens
on its decisions. Every agent's data is in the file: in the viewer select an attention, Q or speed view
and change its *origin* to ``agents/vehNN/...``; the zoom follows the focus agent only (the ``map``
transform is written for it).

Drawing: rerun's 2D views point y down, so vehicles and road are logged at ``(x, -y)`` (the ramp
appears below the highway, as on a map). rerun 0.41 has no rotated 2D boxes: a box is centred exactly
(front bumper minus half a length along the heading) but drawn axis-aligned, so ramp vehicles are
drawn ``ramp_angle`` (15 deg) off their heading. Outlines and arrows have radii in UI points, so they
are as thick on the whole road as zoomed in.

All data of an episode is collected in memory (:class:`EpisodeTrace`) and sent column-wise once at
the end (``send_columns``): per-step ``rr.log`` calls would cost more than the episode itself.
"""

from pamerge.record.layout import make_blueprint, show
from pamerge.record.readback import EntityInfo, read_entities, read_scalars, read_tensors
from pamerge.record.trace import EpisodeTrace, check_output, trace_episode
from pamerge.record.writer import APP_ID, RecordingSummary, record_comparison, record_episode
from pamerge.seeds import SEED_LIMIT, check_seed

__all__ = [
    "APP_ID",
    "SEED_LIMIT",
    "EpisodeTrace",
    "RecordingSummary",
    "EntityInfo",
    "check_seed",
    "check_output",
    "trace_episode",
    "record_episode",
    "record_comparison",
    "make_blueprint",
    "show",
    "read_entities",
    "read_tensors",
    "read_scalars",
]
