"""Frozen, validated configuration for every part of pamerge.

The numbers of the paper live here and nowhere else:

* :class:`ScenarioConfig` -- Table II (vehicle generation) plus the road geometry, the action set,
  the window ``w`` and the simulation step.
* :class:`RewardWeights` -- Table III, the coefficients ``c1 .. c8`` of the 8 reward terms.
* :class:`ModelConfig` -- sizes of the partial-attention utility network and the QMIX mixer.
* :class:`TrainConfig` -- Table I (optimiser, batch, gamma, epsilon schedule, replay size, ...).
* :class:`SafetyConfig` -- the safety shield of :mod:`pamerge.safety` (not in the paper; off by default).

A :class:`Preset` bundles the five; ``PRESETS`` holds ``tiny`` (CI and notebooks), ``small``
(a laptop in minutes) and ``paper`` (the paper's scale). Every value is checked when the object is
built: a bad one raises ``ValueError`` naming the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ACCELERATIONS",
    "BACKENDS",
    "COLLISION_CRITERIA",
    "WAITING_READINGS",
    "N_FEATURES",
    "HISTORY_FEATURES",
    "HISTORY_NORMS",
    "obs_dim_for",
    "ScenarioConfig",
    "RewardWeights",
    "ModelConfig",
    "TrainConfig",
    "SafetyConfig",
    "SHIELD_REPLACEMENTS",
    "TD_LOSSES",
    "Preset",
    "PRESET_SECTIONS",
    "PRESETS",
    "get_preset",
]

#: The paper's action set (Table I): accelerations in m/s^2, one per ``Discrete(9)`` action.
ACCELERATIONS: tuple[float, ...] = (-6.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 6.0)

#: Simulators that can run the merge: SUMO, highway-env mirroring SUMO's dynamics ("highway"), and
#: highway-env with its own dynamics ("highway-native", pamerge.highway.native).
BACKENDS: tuple[str, ...] = ("sumo", "highway", "highway-native")

#: TD losses of ``TrainConfig.td_loss``: the paper's squared error, or Huber's (:func:`pamerge.qmix.qmix_loss`).
TD_LOSSES: tuple[str, ...] = ("mse", "huber")

#: What counts as a collision (``ScenarioConfig.collision_criterion``): "overlap", the vehicles' bodies
#: touch (SUMO ``--collision.mingap-factor 0``); "mingap", SUMO's default (factor -1): a gap below a
#: fraction of the follower's minGap (2.5 m) counts too, 1 x for the agents' vType, 0.5 x for SUMO's
#: IDM; crossing vehicles inside the junction collide when their shapes overlap, under both.
COLLISION_CRITERIA: tuple[str, ...] = ("overlap", "mingap")

#: Readings of the paper's waiting term (``RewardWeights.waiting_reading``), see :mod:`pamerge.reward`.
WAITING_READINGS: tuple[str, ...] = ("per_step", "cumulative")

#: How the shield replaces an unsafe action (``SafetyConfig.replacement``): the safe action of highest
#: Q-value when the policy exposes its Q-values (else the nearest), or the safe acceleration nearest the
#: one the policy chose.
SHIELD_REPLACEMENTS: tuple[str, ...] = ("q", "nearest")

#: Kinematic features per vehicle and time step: (x, y, v, a).
N_FEATURES = 4

#: What the attention encoders read of a neighbour's history (``ModelConfig.history_features``):
#: its rows as they are (the paper) or relative to the ego vehicle's newest state (pamerge.nn.agent).
HISTORY_FEATURES: tuple[str, ...] = ("absolute", "relative")

#: How an encoder normalises a history before embedding it (``ModelConfig.history_norm``): LayerNorm over
#: the 4 features of each row (the paper), or each feature across the window (pamerge.nn.attention).
HISTORY_NORMS: tuple[str, ...] = ("row", "window")


def obs_dim_for(window: int) -> int:
    """Length of the information state S_i(t) for window ``w``: ``4 + 8 (w + 1)`` (84 for w = 9).

    The one place this formula is written: own state, then the front and opposite vehicles' histories.
    """
    return N_FEATURES + 2 * N_FEATURES * (window + 1)


def _fail(owner: object, name: str, value: Any, allowed: str) -> None:
    raise ValueError(f"{type(owner).__name__}.{name} = {value!r} is invalid: {allowed}")


def _check_numbers(obj: object) -> None:
    """Reject NaN/inf in any float field (or float inside a tuple field)."""
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        items = value if isinstance(value, tuple) else (value,)
        for item in items:
            if isinstance(item, bool):
                continue
            if isinstance(item, (int, float)) and not math.isfinite(item):
                _fail(obj, f.name, value, "must be a finite number")


def _positive(obj: object, name: str, *, allow_zero: bool = False) -> None:
    value = getattr(obj, name)
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        _fail(obj, name, value, "must be a number")
    if value < 0 or (value == 0 and not allow_zero):
        _fail(obj, name, value, "must be >= 0" if allow_zero else "must be > 0")


def _integer(obj: object, name: str, lo: int, hi: int | None = None) -> None:
    value = getattr(obj, name)
    if (
        not isinstance(value, int)
        or isinstance(value, bool)
        or value < lo
        or (hi is not None and value > hi)
    ):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        _fail(obj, name, value, f"must be an integer {rng}")


def _interval(obj: object, name: str, lo: float = 0.0) -> None:
    value = getattr(obj, name)
    if not (isinstance(value, tuple) and len(value) == 2) or not lo <= value[0] <= value[1]:
        _fail(obj, name, value, f"must be a pair (low, high) with {lo} <= low <= high")


@dataclass(frozen=True)
class ScenarioConfig:
    """The merge scenario: Table II, the geometry, the action set and the time base.

    Positions are in metres in one frame: the highway runs along +x from x = 0 to
    ``highway_length``, lane 0 (the right lane) centred on y = 0 and lane 1 above it; the merge road
    comes in from below and joins lane 0 at x = ``merge_position``.
    """

    n_vehicles: int = 16
    """N, the number of vehicles (= agents) per episode (Table II: 16)."""
    p_ramp: float = 0.5
    """Probability that a vehicle takes route M (the merge road) rather than HW (Table II: 0.5)."""
    depart_max: float = 100.0
    """Departure times are Uniform[0, depart_max] s (Table II: 100 s)."""
    v0_highway: tuple[float, float] = (7.0, 10.0)
    """Initial speed of HW vehicles, Uniform[low, high] m/s (Table II)."""
    v0_ramp: tuple[float, float] = (4.0, 8.0)
    """Initial speed of M vehicles, Uniform[low, high] m/s (Table II)."""
    vehicle_length: float = 5.0
    """Vehicle length, m (Table II)."""
    vehicle_width: float = 1.8
    """Vehicle width, m (SUMO's passenger default; used for drawing and highway-env collisions)."""
    highway_length: float = 400.0
    """Length of the highway, m (paper: 400 m)."""
    highway_lanes: int = 2
    """Lanes on the highway (paper: 2). HW vehicles start in one of them uniformly at random."""
    lane_width: float = 3.2
    """Lane width, m (SUMO default)."""
    ramp_length: float = 100.0
    """Length of the merge road, m (paper: 100 m)."""
    merge_position: float = 200.0
    """x where the merge road joins highway lane 0, m (not given by the paper; 200 leaves room after)."""
    ramp_angle: float = 15.0
    """Angle between the merge road and the highway, degrees."""
    window: int = 9
    """w: each information state holds the last w + 1 kinematic states of two neighbours (paper: 9)."""
    step_length: float = 0.1
    """Simulation step and decision interval, s (paper: 0.1 s)."""
    max_steps: int = 1000
    """Episode length cap in steps (paper: 1000)."""
    accelerations: tuple[float, ...] = ACCELERATIONS
    """The discrete action set, m/s^2 (paper: 9 values from -6 to 6)."""
    v_desired: float = 15.0
    """Desired speed of every vehicle, m/s (the paper leaves it open). Also the IDM desired speed."""
    v_min: float = 2.0
    """Minimum allowed speed, m/s: time spent below it counts as waiting (paper leaves it open)."""
    v_max: float = 30.0
    """Speed cap, m/s: the lane speed limit; commanded speeds are clipped to [0, v_max]."""
    idm_desired_speed: float | None = None
    """Desired speed of the simulator-driven IDM vehicles (``controller="idm"``), m/s; None: ``v_desired``
    (the paper's baseline). The ``idm-fast`` baseline sets it to ``v_max``, the agents' speed cap."""
    collision_criterion: str = "overlap"
    """What counts as a collision and ends the episode: ``"overlap"`` (bodies touch: pamerge's default,
    SUMO ``--collision.mingap-factor 0``) or ``"mingap"`` (SUMO's own default: a bumper gap below the
    follower's minGap of 2.5 m counts too; 1.25 m for SUMO's IDM vehicles). SUMO only; see
    :data:`COLLISION_CRITERIA`."""

    @property
    def idm_speed(self) -> float:
        """The desired speed the simulator's IDM drives with, m/s (``idm_desired_speed`` or ``v_desired``)."""
        return self.v_desired if self.idm_desired_speed is None else self.idm_desired_speed

    def __post_init__(self) -> None:
        _check_numbers(self)
        _integer(self, "n_vehicles", 1, 1000)
        if not 0.0 <= self.p_ramp <= 1.0:
            _fail(self, "p_ramp", self.p_ramp, "must be a probability in [0, 1]")
        _positive(self, "depart_max", allow_zero=True)
        _interval(self, "v0_highway")
        _interval(self, "v0_ramp")
        for name in (
            "vehicle_length",
            "vehicle_width",
            "highway_length",
            "lane_width",
            "ramp_length",
            "step_length",
            "v_desired",
            "v_max",
        ):
            _positive(self, name)
        _positive(self, "v_min", allow_zero=True)
        _integer(self, "highway_lanes", 1, 8)
        _integer(
            self, "window", 1, 1000
        )  # w + 1 >= 2 steps: attention over one step is no attention
        _integer(self, "max_steps", 1)
        if self.depart_max > self.max_steps * self.step_length * (1 + 1e-9):
            _fail(
                self,
                "depart_max",
                self.depart_max,
                f"must be <= the episode's length max_steps * step_length = "
                f"{self.max_steps * self.step_length:g} s (a vehicle departing later never enters)",
            )
        if self.v_min >= self.v_max:
            _fail(self, "v_min", self.v_min, f"must be below v_max = {self.v_max} m/s")
        if not 0.0 < self.merge_position < self.highway_length:
            _fail(
                self,
                "merge_position",
                self.merge_position,
                f"must lie inside the highway, in (0, {self.highway_length})",
            )
        if not 0.0 < self.ramp_angle < 90.0:
            _fail(self, "ramp_angle", self.ramp_angle, "must be in (0, 90) degrees")
        if not (isinstance(self.accelerations, tuple) and len(self.accelerations) >= 1) or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) for a in self.accelerations
        ):
            _fail(
                self,
                "accelerations",
                self.accelerations,
                "must be a non-empty tuple of numbers (m/s^2)",
            )
        if max(self.v0_highway[1], self.v0_ramp[1], self.v_desired) > self.v_max:
            _fail(self, "v_max", self.v_max, "must be >= every initial speed and v_desired")
        if self.idm_desired_speed is not None:
            _positive(self, "idm_desired_speed")
            if self.idm_desired_speed > self.v_max:
                _fail(
                    self,
                    "idm_desired_speed",
                    self.idm_desired_speed,
                    f"must be None (v_desired) or a speed in (0, v_max = {self.v_max}] m/s",
                )
        if self.collision_criterion not in COLLISION_CRITERIA:
            _fail(
                self,
                "collision_criterion",
                self.collision_criterion,
                f"choose one of {list(COLLISION_CRITERIA)}",
            )
        if self.ramp_length * math.cos(math.radians(self.ramp_angle)) >= self.merge_position:
            _fail(
                self,
                "ramp_length",
                self.ramp_length,
                "must fit before the merge point (ramp_length * cos(ramp_angle) < merge_position)",
            )

    @property
    def n_actions(self) -> int:
        """Size of the discrete action space."""
        return len(self.accelerations)

    @property
    def obs_dim(self) -> int:
        """Length of the information state S_i(t): 4 + 8 (w + 1) (84 for w = 9)."""
        return obs_dim_for(self.window)

    @property
    def state_dim(self) -> int:
        """Length of the mixer's global state: N slots of S_i(t)."""
        return self.n_vehicles * self.obs_dim


@dataclass(frozen=True)
class RewardWeights:
    """Table III: the coefficients of the 8 reward terms (all >= 0; the signs are in reward.py)."""

    collision: float = 40.0
    """c1: penalty per collision."""
    flow_highway: float = 0.5
    """c2: weight of the mean highway speed (m/s)."""
    flow_merging: float = 0.9
    """c3: weight of the mean merge-road speed (m/s)."""
    waiting: float = 1.0
    """c4: penalty per second of vehicle time spent below v_min."""
    goal: float = 1.0
    """c5: reward per vehicle reaching the end of the highway."""
    velocity: float = 3.0
    """c6: penalty on each agent's relative deviation from v_desired."""
    efficiency: float = 0.00001
    """c7: penalty per mg/s of each agent's fuel consumption."""
    comfort: float = 0.01
    """c8: penalty per m/s^2 of each agent's |acceleration|."""
    waiting_reading: str = "per_step"
    """How T_waiting(t) is read (the paper: "cumulative time"; see :mod:`pamerge.reward`): ``"per_step"``
    (pamerge's default: vehicle-seconds below v_min during this step) or ``"cumulative"`` (the waiting
    time accumulated in the episode so far, up to and including this step)."""

    def __post_init__(self) -> None:
        _check_numbers(self)
        for f in dataclasses.fields(self):
            if f.name != "waiting_reading":
                _positive(self, f.name, allow_zero=True)
        if self.waiting_reading not in WAITING_READINGS:
            _fail(
                self,
                "waiting_reading",
                self.waiting_reading,
                f"choose one of {list(WAITING_READINGS)}",
            )


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the networks (the paper gives none; chosen small so 2 CPU cores can train) and the encoders'
    input representation (the defaults are the paper's)."""

    d_model: int = 32
    """Embedding width of the partial-attention encoders."""
    n_heads: int = 4
    """Attention heads per encoder; must divide d_model."""
    ffn_hidden: int = 64
    """Hidden width of each encoder's feed-forward block."""
    q_hidden: int = 64
    """Hidden width of the utility network that maps S'_i(t) to action values."""
    mixer_embed: int = 32
    """Width of the QMIX mixing layer."""
    hypernet_hidden: int = 64
    """Hidden width of the mixer's hypernetworks."""
    feature_scale: tuple[float, float, float, float] = (0.01, 0.1, 0.1, 0.2)
    """Fixed scale applied to (x [m], y [m], v [m/s], a [m/s^2]) before the networks see them."""
    history_features: str = "absolute"
    """What the encoders read: ``"absolute"`` rows (x, y, v, a) (the paper) or ``"relative"`` to the ego
    vehicle's newest state (gap, lateral offset, relative speed, relative acceleration); see
    :class:`pamerge.nn.AgentQNetwork`. Not in the paper: the input-representation experiment of notebook 09."""
    history_norm: str = "row"
    """``"row"``: LayerNorm over the 4 features of each row (the paper); ``"window"``: each feature
    standardised across the window's w + 1 steps, its mean and spread embedded alongside; see
    :class:`pamerge.nn.PartialAttentionEncoder`. Not in the paper."""
    positional_encoding: bool = False
    """Add a learned per-step embedding (initialised sinusoidal) to the embedded rows, so attention can
    tell the steps apart by position; the paper has none. Not in the paper."""

    def __post_init__(self) -> None:
        _check_numbers(self)
        if self.history_features not in HISTORY_FEATURES:
            _fail(
                self,
                "history_features",
                self.history_features,
                f"choose one of {list(HISTORY_FEATURES)}",
            )
        if self.history_norm not in HISTORY_NORMS:
            _fail(self, "history_norm", self.history_norm, f"choose one of {list(HISTORY_NORMS)}")
        if not isinstance(self.positional_encoding, bool):
            _fail(self, "positional_encoding", self.positional_encoding, "must be True or False")
        for name in (
            "d_model",
            "n_heads",
            "ffn_hidden",
            "q_hidden",
            "mixer_embed",
            "hypernet_hidden",
        ):
            _integer(self, name, 1, 4096)
        if self.d_model % self.n_heads:
            _fail(self, "n_heads", self.n_heads, f"must divide d_model = {self.d_model}")
        if len(self.feature_scale) != 4 or min(self.feature_scale) <= 0:
            _fail(self, "feature_scale", self.feature_scale, "must be 4 positive numbers")


@dataclass(frozen=True)
class TrainConfig:
    """Table I plus the choices the paper leaves open."""

    episodes: int = 1000
    """Training episodes (paper: 1000)."""
    batch_size: int = 256
    """B, transitions per gradient update (paper: 256)."""
    gamma: float = 0.99
    """Discount factor (paper: 0.99)."""
    lr: float = 1e-4
    """AdamW learning rate (paper: 1e-4)."""
    lr_decay_to: float = 1.0
    """Fraction of ``lr`` reached at the last episode, decaying linearly per episode (1 = constant, the
    paper; the paper leaves the schedule open)."""
    weight_decay: float = 0.01
    """AdamW weight decay (PyTorch default)."""
    eps_start: float = 1.0
    """Initial exploration probability (paper: 1.0)."""
    eps_min: float = 0.05
    """Floor of the exploration probability (paper: 0.05)."""
    eps_decay: float = 0.99
    """Per-episode multiplicative decay of epsilon (paper: 0.99)."""
    target_update_episodes: int = 4
    """Copy the online networks into the target networks every this many episodes (paper: 4); not used
    when ``target_update_updates`` is set."""
    target_update_updates: int = 0
    """Copy the online networks into the target networks every this many gradient updates instead (0 =
    every ``target_update_episodes`` episodes, the paper): a refresh period that does not stretch with
    the episode length (the paper's ``K`` counts episodes)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (paper: 1e6)."""
    update_every: int = 4
    """Environment steps between gradient updates (paper leaves it open)."""
    learning_starts: int = 1000
    """Transitions in the replay before the first update."""
    double_q: bool = False
    """Use double-Q targets (online argmax, target evaluation) instead of the paper's max."""
    grad_clip: float = 10.0
    """Clip the gradient norm to this value; 0 disables clipping."""
    td_loss: str = "mse"
    """The TD loss: ``"mse"`` (the paper's squared error, eq. (7)) or ``"huber"`` (squared below
    ``huber_delta``, linear above it: a large TD error pulls with a bounded gradient); see
    :data:`TD_LOSSES`."""
    huber_delta: float = 1.0
    """Where the Huber loss turns from squared to linear, in loss units (rewards x ``reward_scale``);
    used with ``td_loss = "huber"`` only."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many episodes (and at the end)."""
    validate_every: int = 10
    """Validate the greedy policy every this many episodes (and after the last one): see
    :mod:`pamerge.validation` (the paper has no validation; it decides ``best.pt``)."""
    validation_episodes: int = 5
    """Validation scenarios per check (0 disables validation and ``best.pt``)."""
    snapshot_every: int = 0
    """Keep the greedy weights every this many episodes as ``snapshots/ep<NNNN>.pt`` (a policy file, as
    ``policy.pt``), for ``pamerge diagnose`` to evaluate on held-out scenarios; 0 = none."""
    reward_scale: float = 1.0
    """Multiply rewards by this inside the loss only (the paper's r(t) is ~10-30 per step; 1 = paper)."""
    compile: bool = False
    """Run the update's forward and backward through ``torch.compile`` (:class:`pamerge.qmix.QMixLearner`;
    eager, with one warning, where it cannot compile). Not bit-identical to eager; the same seed still
    gives the same run on one machine. Compiling costs time once per process, repaid only by a run with
    many updates (the README's performance page has the figures)."""

    def __post_init__(self) -> None:
        _check_numbers(self)
        for name in (
            "episodes",
            "batch_size",
            "target_update_episodes",
            "buffer_size",
            "update_every",
            "checkpoint_every",
            "validate_every",
        ):
            _integer(self, name, 1)
        _integer(self, "learning_starts", 0)
        _integer(self, "target_update_updates", 0)
        _integer(self, "snapshot_every", 0)
        if self.td_loss not in TD_LOSSES:
            _fail(self, "td_loss", self.td_loss, f"choose one of {list(TD_LOSSES)}")
        _positive(self, "huber_delta")
        if self.buffer_size <= max(self.learning_starts, 1):  # it holds buffer_size - 1 transitions
            _fail(
                self,
                "buffer_size",
                self.buffer_size,
                f"must be > learning_starts = {self.learning_starts} (and >= 2): the replay holds at "
                f"most buffer_size - 1 transitions, and updates start at learning_starts",
            )
        _integer(self, "validation_episodes", 0, 1_000)
        if not 0.0 <= self.gamma <= 1.0:
            _fail(self, "gamma", self.gamma, "must be in [0, 1]")
        _positive(self, "lr")
        if not 0.0 < self.lr_decay_to <= 1.0:
            _fail(self, "lr_decay_to", self.lr_decay_to, "must be in (0, 1]")
        _positive(self, "weight_decay", allow_zero=True)
        _positive(self, "grad_clip", allow_zero=True)
        _positive(self, "reward_scale")
        for name in ("eps_start", "eps_min", "eps_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                _fail(self, name, getattr(self, name), "must be in [0, 1]")
        if self.eps_min > self.eps_start:
            _fail(self, "eps_min", self.eps_min, f"must be <= eps_start = {self.eps_start}")
        if not isinstance(self.compile, bool):
            _fail(self, "compile", self.compile, "must be True or False")


@dataclass(frozen=True)
class SafetyConfig:
    """The safety shield (:mod:`pamerge.safety`): which of the actions are safe for each agent, from its own
    information state. Not in the paper; off by default, so a preset without it drives as before.

    The braking the ego vehicle itself can count on is not a field: it is its strongest braking action,
    ``-min(ScenarioConfig.accelerations)`` (6 m/s^2 in the paper's action set)."""

    enabled: bool = False
    """Apply the shield (the run-level switch a run's record keeps; :func:`pamerge.safety.shielded` is the
    shield itself)."""
    min_gap: float = 1.0
    """Bumper gap, m, that must remain to the front vehicle (and to a virtual leader at the merge) at every
    moment of the assumed worst case; it also absorbs the error of reading distances from (x, y)."""
    leader_decel: float = 9.0
    """Hardest braking assumed of any other vehicle, m/s^2: the vehicle types' ``emergency_decel``
    (:data:`pamerge.sim.AGENT_PARAMS`, :data:`pamerge.sim.IDM_PARAMS`), as hard as any vehicle can brake."""
    tie_margin: float = 0.1
    """Merge: of two conflicting vehicles the one passing second is the one that has more room to stay
    behind the other (:mod:`pamerge.safety`); rooms closer than this, m, count as a tie, which the highway
    vehicle wins (it passes first)."""
    conflict_zone: float = 30.0
    """Distance before the merge point, m, from which a merge-road vehicle and a lane-0 vehicle can touch
    (SUMO's 15-degree ramp: about 12 m; highway-env's sine-shaped ramp, which runs beside lane 0 for its
    last tens of metres: about 28 m). A vehicle that can still stop before it needs no merge order."""
    hidden_leader: bool = True
    """Merge: the vehicle passing first also keeps the rule behind the nearest place where a vehicle of
    the other stream could be without being its opposite vehicle (its information state shows one
    opposite vehicle only; see :mod:`pamerge.safety`). False trusts that nothing is hidden."""
    creep_speed: float = 0.0
    """The standstill convention, m/s (0: off, the default): the vehicle passing first may creep past the
    hidden-vehicle guard at up to this speed (after the step) while its opposite vehicle is at rest and it
    can still stop before the merge point, so two vehicles at rest side by side at the conflict zone do
    not wait for each other for the rest of the episode. It gives up the guard's guarantee, and in
    highway-env's geometry it collides (:mod:`pamerge.safety` says where); kept as an option for
    experiments, not for safety."""
    replacement: str = "q"
    """How an unsafe action is replaced: ``"q"`` (the safe action of highest Q-value when the policy exposes
    its Q-values, else as ``"nearest"``) or ``"nearest"`` (the safe acceleration nearest the chosen one);
    see :data:`SHIELD_REPLACEMENTS`."""

    def __post_init__(self) -> None:
        _check_numbers(self)
        if not isinstance(self.enabled, bool):
            _fail(self, "enabled", self.enabled, "must be True or False")
        _positive(self, "min_gap", allow_zero=True)
        _positive(self, "leader_decel")
        _positive(self, "tie_margin", allow_zero=True)
        _positive(self, "conflict_zone", allow_zero=True)
        if not isinstance(self.hidden_leader, bool):
            _fail(self, "hidden_leader", self.hidden_leader, "must be True or False")
        _positive(self, "creep_speed", allow_zero=True)
        if self.replacement not in SHIELD_REPLACEMENTS:
            _fail(
                self, "replacement", self.replacement, f"choose one of {list(SHIELD_REPLACEMENTS)}"
            )


@dataclass(frozen=True)
class Preset:
    """A named bundle of the configs (``safety``: added after the first release; a record without it reads
    back with the shield off)."""

    name: str
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    reward: RewardWeights = field(default_factory=RewardWeights)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Preset:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``, a missing section is its default."""
        parts: dict[str, Any] = {"name": data.get("name", "custom")}
        for key, kind in (
            ("scenario", ScenarioConfig),
            ("reward", RewardWeights),
            ("model", ModelConfig),
            ("train", TrainConfig),
            ("safety", SafetyConfig),
        ):
            raw = dict(data.get(key, {}))
            known = {f.name for f in dataclasses.fields(kind)}
            unknown = sorted(set(raw) - known)
            if unknown:
                raise ValueError(
                    f"{kind.__name__}: unknown field(s) {unknown}; allowed: {sorted(known)}"
                )
            raw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
            parts[key] = kind(**raw)
        return cls(**parts)

    def with_overrides(self, overrides: Sequence[str]) -> Preset:
        """This preset with each ``"SECTION.FIELD=VALUE"`` of ``overrides`` applied, in order
        (``pamerge train --set``).

        ``SECTION`` is one of :data:`PRESET_SECTIONS`; ``VALUE`` is parsed by the field's type (``true`` /
        ``false`` for flags, comma-separated numbers for tuples) and checked by the section's own
        validation. The result's name records the changes (``small+model.history_features=relative``);
        no overrides give this preset itself. Bad input raises ``ValueError`` naming the bad part and
        what is allowed.
        """
        if not overrides:
            return self
        sections = _sections(type(self))
        parts = {name: getattr(self, name) for name in sections}
        for item in overrides:
            key, eq, text = item.partition("=")
            section, dot, name = key.strip().partition(".")
            if not eq or not dot or not name:
                raise ValueError(
                    f"--set {item!r} is invalid: expected SECTION.FIELD=VALUE, e.g. "
                    f"model.history_features=relative (sections: {', '.join(sections)})"
                )
            if section not in parts:
                raise ValueError(
                    f"--set {item!r}: unknown section {section!r}; choose one of {list(sections)}"
                )
            kind = type(parts[section])
            fields = [f.name for f in dataclasses.fields(kind)]
            if name not in fields:
                raise ValueError(
                    f"--set {item!r}: {kind.__name__} has no field {name!r}; its fields: {fields}"
                )
            value = _parse_value(text.strip(), typing.get_type_hints(kind)[name], key.strip())
            parts[section] = dataclasses.replace(parts[section], **{name: value})  # validates it
        name = "+".join([self.name, *(o.replace(" ", "") for o in overrides)])
        return dataclasses.replace(self, name=name, **parts)


def _sections(kind: type) -> tuple[str, ...]:
    """The fields of the preset class ``kind`` that hold a config dataclass, in declaration order."""
    return tuple(
        f.name
        for f in dataclasses.fields(kind)
        if f.default_factory is not dataclasses.MISSING
        and dataclasses.is_dataclass(f.default_factory)
    )


PRESET_SECTIONS = _sections(Preset)
"""The configuration sections of a :class:`Preset` (each a frozen dataclass): what ``--set`` can change."""

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _parse_value(text: str, kind: Any, where: str) -> Any:
    """``text`` as a value of the field type ``kind`` (bool, int, float, str, or a tuple of numbers)."""

    def fail(allowed: str) -> typing.NoReturn:
        raise ValueError(f"--set {where}={text!r} is invalid: {allowed}")

    if kind is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        fail(f"expected true or false (or {'/'.join(_TRUE[1:])} / {'/'.join(_FALSE[1:])})")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            fail("expected an integer")
    if kind is float:
        try:
            return float(text)
        except ValueError:
            fail("expected a number")
    if kind is str:
        return text
    if typing.get_origin(kind) is tuple:  # e.g. feature_scale = 0.01,0.1,0.1,0.2
        args = typing.get_args(kind)
        item = args[0] if args else float
        try:
            return tuple(item(v) for v in text.split(","))
        except ValueError:
            fail("expected comma-separated numbers, e.g. 0.01,0.1,0.1,0.2")
    fail(f"fields of type {kind} cannot be set from the command line")


PRESETS: dict[str, Preset] = {
    # CI and notebooks: 4 vehicles released in 10 s, 200 steps, a few episodes.
    "tiny": Preset(
        name="tiny",
        scenario=ScenarioConfig(n_vehicles=4, depart_max=10.0, max_steps=200),
        model=ModelConfig(
            d_model=16, n_heads=2, ffn_hidden=32, q_hidden=32, mixer_embed=16, hypernet_hidden=32
        ),
        train=TrainConfig(
            episodes=3,
            batch_size=32,
            buffer_size=5_000,
            learning_starts=64,
            update_every=4,
            checkpoint_every=1,
            lr=5e-4,
            validate_every=1,
            validation_episodes=1,
        ),
    ),
    # A laptop in minutes: 8 vehicles released in 30 s, episodes of 40 s. Each change against Table I
    # has its reason, and the runs that showed it, in the README's results pages ("Presets"): fewer
    # episodes, a smaller batch and replay; a higher lr decaying linearly to a tenth (the paper gives no
    # schedule) so the greedy policy settles; a faster ε decay so ε reaches its floor within the run;
    # rewards x0.01 in the loss and double-Q targets, without which the Q-values (r ~ +15 per step)
    # diverge; the paper's K = 4 target refresh kept.
    "small": Preset(
        name="small",
        scenario=ScenarioConfig(n_vehicles=8, depart_max=30.0, max_steps=400),
        train=TrainConfig(
            episodes=80,
            batch_size=128,
            buffer_size=200_000,
            learning_starts=1_000,
            update_every=4,
            eps_decay=0.95,
            target_update_episodes=4,
            lr=5e-4,
            lr_decay_to=0.1,
            checkpoint_every=10,
            reward_scale=0.01,
            double_q=True,
            validate_every=5,
            validation_episodes=5,
        ),
    ),
    # The paper: Tables I-III as they are, and four choices the paper leaves open, set for 2 cores:
    # rewards x0.01 in the loss and double-Q targets (the small preset's stabilisers); one update of 256
    # per 32 env steps, DQN's replay ratio of 8 samples per transition; validation every 20 episodes;
    # and the learning rate decaying linearly from Table I's 1e-4 to a tenth of it by the last episode
    # (the paper gives no schedule): with it the final policy no longer depends on where training
    # stopped as much as with the constant rate ("paper-table1" below). The README's "Presets" and the
    # results page say why, with the measurements. The update is compiled (TrainConfig.compile): its
    # ~30 000 updates repay the compile time, which the small preset's ~6 000 do not ("Performance").
    "paper": Preset(
        name="paper",
        train=TrainConfig(
            update_every=32,
            reward_scale=0.01,
            double_q=True,
            validate_every=20,
            compile=True,
            lr_decay_to=0.1,
        ),
    ),
    # The paper with Table I's learning rate as the paper states it: constant 1e-4. Otherwise "paper".
    "paper-table1": Preset(
        name="paper-table1",
        train=TrainConfig(
            update_every=32, reward_scale=0.01, double_q=True, validate_every=20, compile=True
        ),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; an unknown name raises ``ValueError`` listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
