"""The safety shield: which of the actions are safe for agent i now, from agent i's own information state.

A shield (Alshiekh et al. 2018) removes the actions that could lead to a collision before the policy's
choice is applied. This one is *decentralised* and *factored* per agent (Elsayed-Aly et al. 2021): agent
i's safe actions are computed from its own information state S_i(t) only -- its ego row and the newest
rows of its front and opposite vehicles, exactly as :mod:`pamerge.observation` builds them -- plus the
road's fixed geometry and time base (:class:`~pamerge.config.ScenarioConfig`). No global state, no
simulator access: the same function serves execution (:func:`shielded`) and, on stored information
states, training masks (:meth:`Shield.allowed`).

What it assumes (each one is a place a collision can still come from; the tests check them in SUMO):

* **Response time = one decision step** (``ScenarioConfig.step_length``): the candidate acceleration is
  held for one step, then the ego can brake.
* **Kinematics of the env**: over one step the speed changes by ``a dt`` clipped to ``[0, v_max]`` and the
  position by ``dt (v + v') / 2`` (SUMO's ballistic update, which ``MergeEnv`` feeds with accelerations
  clipped exactly so). highway-env's native port integrates by explicit Euler sub-steps, a few
  millimetres per step away from this; ``min_gap`` absorbs it.
* **The braking the ego can count on** is its own strongest braking action, ``b_e = -min(accelerations)``
  (6 m/s^2), applied step by step as the env applies it (the last step ends at 0 m/s).
* **Any other vehicle may brake as hard as any vehicle can**: ``SafetyConfig.leader_decel`` (the vehicle
  types' ``emergency_decel``, 9 m/s^2), from now on, and never reverses.
* **Every vehicle is an agent running this shield** (``controller="rl"``, the paper's setting): a vehicle
  told to yield at the merge brakes at ``b_e`` if it must.
* **Geometry**: positions in S_i are front-bumper coordinates; every vehicle is ``vehicle_length`` long.
  A vehicle below lane 0 (``y < 0``, before the merge point) is on the merge road and its distance to
  the merge point is the straight line to ``(merge_position, 0)``: SUMO's straight ramp and junction
  lane and highway-env's sine-shaped ramp both stay within a few decimetres of it, inside ``min_gap``,
  so one rule serves both simulators. Everything else drives along +x, ``s = x``. This is the path
  coordinate ``s`` of :mod:`pamerge.sim`, read from (x, y).

**Car following (RSS, Shalev-Shwartz et al. 2017).** With the bumper gap ``g = s_f - s_i - L`` to the
front vehicle (speed ``v_f``), an acceleration ``a`` is safe when, after holding ``a`` for one step
(ego at ``v'``, ``x' = dt (v + v') / 2`` further) while the front vehicle brakes at ``b_l`` from now on,

1. the gap after the step is at least ``min_gap``: ``g + (v_f^2 - v_f'^2) / (2 b_l) - x' >= min_gap``
   with ``v_f' = max(v_f - b_l dt, 0)``; and
2. the ego can still stop behind it: ``g + v_f^2 / (2 b_l) - x' - D_e(v') >= min_gap``, ``D_e`` the
   distance the ego covers braking at ``b_e`` from ``v'`` to a stop.

Under these braking assumptions the gap first grows, then shrinks (never the other way), so its two ends
are its minimum: the gap stays above ``min_gap`` all the way. The rule is *invariant*: a state that
satisfies it for some action still has a safe action (``-b_e``) one step later, whatever the front
vehicle did within its assumed braking. A safe set can only become empty when a vehicle appears in
front (a merge, an insertion) too close.

**The merge.** Agent i and its opposite vehicle o (both before the merge point, on the two merging
streams) are projected onto one path coordinate: whichever passes the merge point second must keep the
car-following rule to the other as a *virtual leader*, as if it were already in front on its lane.
Who passes first is decided from the two rows alone, so both vehicles decide it alike (i sees o and o
sees i with the same numbers): it is the order in which the second vehicle has more *room* to stay
behind the first, the room being the rule's margin for the second vehicle behind the first if it brakes
now. An order that is already safe (room at least ``min_gap``) is therefore chosen -- the two orders are
never both safe, as each needs the second vehicle behind the first -- and otherwise the order that
needs less braking to become safe; rooms within ``tie_margin`` are a tie, which the highway vehicle
wins. The vehicle told to pass second and not yet able to keep the rule falls back (brakes) until it can.

Why not the time to the merge point, the more obvious criterion: a merge-road vehicle that has stopped
just before the merge point (on highway-env's sine-shaped ramp, already half across lane 0) has a long
arrival time, so it would be told to yield to the lane-0 vehicle behind it, which then drives into it
-- a stopped vehicle cannot fall behind. By room, the stopped vehicle stays first and the other brakes.

The order needs no memory to be stable (no hysteresis state): once an order is safe the second vehicle
keeps it safe (the invariance above) and the other order's room stays negative, so it cannot flip;
while neither is safe the rooms change continuously and the second vehicle's braking widens their
difference. :class:`ShieldStats` counts the swaps that remain (``merge_flips``).

**The conflict zone.** The two roads only touch in the last ``conflict_zone`` metres before the merge
point. An action after which the ego could still stop before that zone satisfies the merge rule
whatever the order: far from the merge nobody has to fall in behind anyone yet, and braking keeps this
true, so the union of the two ways to be merge-safe is still invariant.

**What the information state hides.** S_i holds one opposite vehicle, the one whose distance to the
merge point is closest to i's. Another vehicle of the other stream can then be nearer the merge than i
without i knowing; if o, i's opposite, has it as its own opposite, o does not know about i either, and
i passing first in front of o would not be matched by anyone yielding (a lane-0 vehicle whose opposite
switched from the merging vehicle ahead of it to one further back accelerated into the first one). The
observation itself bounds where such a hidden vehicle k can be: ``|d_k - d_i| >= |d_o - d_i|`` (else k
would be the opposite), and it is ahead of o on o's road, so at least ``L + min_gap`` ahead of o with a
worst-case stop point at least o's own stop point plus ``L + min_gap`` (o keeps the rule behind it).
With ``SafetyConfig.hidden_leader`` (the default) the vehicle passing first keeps the rule behind that
least favourable hidden vehicle too, unless it can still stop before the conflict zone. A vehicle passing
second needs no such guard: anything hidden ahead of it is ahead of the vehicle it follows.

**The standstill (an open problem).** The guard can deadlock: two vehicles that come to rest side by
side at the start of the conflict zone tie, the highway vehicle passes first, and its least favourable
hidden vehicle stands at rest ``L + min_gap`` ahead of the merge-road one -- exactly ``min_gap`` ahead of
its own bumper, so no forward move keeps the rule; the merge-road vehicle yields to it, and both wait
for the rest of the episode. ``SafetyConfig.creep_speed`` > 0 turns on a convention each vehicle can
compute from its own rows: the vehicle passing first may *creep* past the guard -- an action after
which its speed is at most ``creep_speed`` and it can still stop before the merge point, while its
opposite vehicle is at rest (it waits for the ego) -- and braking keeps these true, so the rule stays
invariant. It resolves the deadlock in SUMO, where the two roads only touch in the last metres before
the merge point. But it drops exactly the case the guard exists for: the hidden vehicle can really be
there, at rest ahead of the ego's opposite vehicle in the conflict zone (itself waiting on its own
guard), and on highway-env's sine-shaped ramp, which overlaps lane 0 for most of the zone, the creeping
vehicle runs into it (``tests/test_safety.py`` has the scenario). No convention on these rows alone can
tell that vehicle from an empty road; seeing it needs more than one opposite vehicle in the information
state. So the default is 0, the strict guard, and the standstill stays a known price of the shield.

**Fallback.** When no action is safe, the strongest braking action is the one allowed (:meth:`Shield.allowed`)
and the case is counted (:class:`ShieldStats`).

Related shields: MARL_CAVs' priority-based safety supervisor (Chen et al., highway-env) orders the agents
by lane and distance to the merge end and predicts each action's trajectory on a copy of the whole
simulation -- centralised, with simulator access; MARL-MASS (Hegde & Bouroche) filters continuous actions
with control barrier functions. This one is decentralised, for discrete actions, and runs unchanged on
SUMO and highway-env.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pamerge.config import N_FEATURES, SafetyConfig, ScenarioConfig
from pamerge.decision import Decision
from pamerge.state import SlotState

__all__ = [
    "Shield",
    "ShieldCheck",
    "ShieldStats",
    "ShieldedDecision",
    "ShieldedPolicy",
    "shielded",
    "safe_action_mask",
    "path_coordinate",
    "braking_distance",
    "rss_margin",
    "stopping_distance",
    "GOES_FIRST",
    "YIELDS",
    "NO_CONFLICT",
]

REST_SPEED = 0.1
"""m/s: a vehicle this slow or slower is at rest for the standstill convention (:mod:`pamerge.safety`)."""

GOES_FIRST = 1
"""``ShieldCheck.merge_role``: the agent passes the merge point before its opposite vehicle."""
YIELDS = -1
"""``ShieldCheck.merge_role``: the agent passes second and keeps the rule to its opposite vehicle."""
NO_CONFLICT = 0
"""``ShieldCheck.merge_role``: no opposite vehicle (or the agent is past the merge point)."""


def path_coordinate(x: np.ndarray, y: np.ndarray, merge_position: float) -> np.ndarray:
    """The path coordinate ``s`` (m) of vehicles whose front bumpers are at ``(x, y)``, elementwise.

    Below lane 0 before the merge point (``y < 0``, ``x < merge_position``) a vehicle is on the merge road:
    ``s = merge_position - |(merge_position, 0) - (x, y)|``; anywhere else ``s = x``. The two agree where
    the merge road meets lane 0, so ``s`` is continuous through the merge.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ramp = (y < 0.0) & (x < merge_position)
    return np.where(ramp, merge_position - np.hypot(merge_position - x, y), x)


def braking_distance(v: np.ndarray, decel: float, dt: float) -> np.ndarray:
    """Distance (m) the ego covers braking at ``decel`` (m/s^2) from ``v`` (m/s) to a stop, step by step
    as the env applies it: full steps of ``-decel``, then one step ending at 0 m/s (``dt v_r / 2`` for the
    speed ``v_r < decel dt`` left). Elementwise; at most ``decel dt^2 / 8`` more than ``v^2 / (2 decel)``."""
    v = np.maximum(np.asarray(v, dtype=float), 0.0)
    full = np.floor(v / (decel * dt))  # whole braking steps
    rest = v - full * decel * dt  # (..) m/s left for the last step, in [0, decel dt)
    return (v * v - rest * rest) / (2.0 * decel) + rest * dt / 2.0


def stopping_distance(
    v: np.ndarray, accel: np.ndarray, *, dt: float, v_max: float, ego_decel: float
) -> np.ndarray:
    """Distance (m) the ego covers holding ``accel`` for one step and then braking at ``ego_decel`` to a
    stop, from speed ``v`` (m/s); elementwise, as :func:`rss_margin` counts it."""
    v = np.asarray(v, dtype=float)
    v1 = np.clip(v + np.asarray(accel, dtype=float) * dt, 0.0, v_max)
    return dt * (v + v1) / 2.0 + braking_distance(v1, ego_decel, dt)


def rss_margin(
    gap: np.ndarray,
    v: np.ndarray,
    v_lead: np.ndarray,
    accel: np.ndarray,
    *,
    dt: float,
    v_max: float,
    ego_decel: float,
    lead_decel: float,
) -> np.ndarray:
    """How much room (m) is left under the car-following rule after holding ``accel`` for one step.

    ``gap`` (m) is the bumper gap now, ``v`` / ``v_lead`` the speeds (m/s) of the ego and its (virtual)
    leader; all broadcast together. Returns ``min(gap after the step, gap once both have stopped)`` under
    the worst case of the module docstring (leader braking at ``lead_decel`` from now, ego at ``ego_decel``
    after the step); the action is safe when this is at least ``SafetyConfig.min_gap``.
    """
    v, v_lead = np.asarray(v, dtype=float), np.asarray(v_lead, dtype=float)
    v1 = np.clip(v + np.asarray(accel, dtype=float) * dt, 0.0, v_max)  # ego speed after the step
    ego_step = dt * (v + v1) / 2.0  # m, the env's ballistic update with its clipped acceleration
    lead_v1 = np.maximum(v_lead - lead_decel * dt, 0.0)
    lead_step = (v_lead * v_lead - lead_v1 * lead_v1) / (2.0 * lead_decel)  # m, worst case
    after_step = gap + lead_step - ego_step
    stopped = (
        gap + v_lead * v_lead / (2.0 * lead_decel) - ego_step - braking_distance(v1, ego_decel, dt)
    )
    return np.minimum(after_step, stopped)


@dataclass(frozen=True, eq=False)
class ShieldCheck:
    """The shield's verdict on a batch of information states; ``...`` is the batch shape, ``A`` the actions."""

    safe: np.ndarray
    """``(..., A)`` bool: the action satisfies every rule (car following, merge)."""
    fallback: np.ndarray
    """``(..., )`` bool: a present agent with no safe action (it gets the strongest braking)."""
    front_ok: np.ndarray
    """``(..., )`` bool: some action satisfies the car-following rule alone."""
    present: np.ndarray
    """``(..., )`` bool: the row holds a vehicle (a non-zero ego row)."""
    front_margin: np.ndarray
    """``(..., A)`` room left to the front vehicle after each action, m (``inf``: none)."""
    merge_margin: np.ndarray
    """``(..., A)`` room left under the merge rule, m: to the opposite vehicle as a virtual leader when
    passing second, to the nearest place a hidden vehicle could be when passing first (``inf``: no
    merge constraint)."""
    stop_margin: np.ndarray
    """``(..., A)`` room, m, left before the conflict zone if the ego stops after the action (``inf``: no
    merge constraint); an action with ``stop_margin >= 0`` is merge-safe whatever ``merge_margin``."""
    merge_role: np.ndarray
    """``(..., )`` int: :data:`GOES_FIRST`, :data:`YIELDS` or :data:`NO_CONFLICT`."""
    s: np.ndarray
    """``(..., 3)`` path coordinates (m) of the ego, front and opposite vehicles (NaN where absent)."""
    creep: np.ndarray
    """``(..., A)`` bool: the action is merge-safe by the standstill convention alone (the vehicle
    passing first creeping past the hidden-vehicle guard; see the module docstring)."""


class Shield:
    """The rule of the module docstring for one scenario: ``check(obs)``, ``allowed(obs)``.

    ``scenario`` gives the geometry, the time base, the speed cap and the action set; ``safety`` the
    shield's own parameters (its ``enabled`` flag is for the run-level code: a ``Shield`` always checks).
    """

    def __init__(self, scenario: ScenarioConfig, safety: SafetyConfig | None = None) -> None:
        self.scenario = scenario
        self.safety = safety or SafetyConfig()
        acc = np.asarray(scenario.accelerations, dtype=float)
        if acc.min() >= 0:
            raise ValueError(
                f"ScenarioConfig.accelerations = {scenario.accelerations!r} has no braking action; "
                "the shield needs one (its strongest braking is what a vehicle can count on)"
            )
        self.accelerations = acc  # (A,) m/s^2
        self.ego_decel = float(-acc.min())  # m/s^2, the braking the ego can count on
        self.fallback_action = int(np.argmin(acc))
        """Index of the strongest braking action, the one allowed when no action is safe."""
        self.keep_speed_action = int(np.argmin(np.abs(acc)))
        """Index of the action nearest 0 m/s^2, what the env applies for an agent sending no command."""
        self._t = scenario.window + 1  # rows per neighbour history
        self._kw = dict(
            dt=scenario.step_length,
            v_max=scenario.v_max,
            ego_decel=self.ego_decel,
            lead_decel=self.safety.leader_decel,
        )

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return len(self.accelerations)

    def rows(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ego, front and opposite rows ``(x, y, v, a)`` of information states ``obs`` ``(..., D)``:
        three ``(..., 4)`` arrays (the neighbours' newest rows; zeros where there is none)."""
        obs = np.asarray(obs, dtype=float)
        f, t = N_FEATURES, self._t
        if obs.shape[-1] != f + 2 * f * t:
            raise ValueError(
                f"information states of {obs.shape[-1]} numbers do not fit the scenario's window "
                f"w = {self.scenario.window} ({f + 2 * f * t} numbers)"
            )
        ego = obs[..., :f]
        front = obs[..., f + f * (t - 1) : f + f * t]  # newest row of vec(F_i)
        opp = obs[..., f + f * t + f * (t - 1) :]  # newest row of vec(O_i)
        return ego, front, opp

    def check(self, obs: np.ndarray) -> ShieldCheck:
        """The verdict on ``obs`` ``(..., D)`` (one agent, all N slots, or a replay batch alike)."""
        cfg, m = self.scenario, self.safety.min_gap
        ego, front, opp = self.rows(obs)
        present = np.any(ego != 0.0, axis=-1)
        has_f = present & np.any(front != 0.0, axis=-1)
        merge_x = cfg.merge_position
        s_e = path_coordinate(ego[..., 0], ego[..., 1], merge_x)
        s_f = path_coordinate(front[..., 0], front[..., 1], merge_x)
        s_o = path_coordinate(opp[..., 0], opp[..., 1], merge_x)
        v_e, v_f, v_o = ego[..., 2], front[..., 2], opp[..., 2]
        acc = self.accelerations  # (A,)
        L = cfg.vehicle_length

        def margin(gap: np.ndarray, v_lead: np.ndarray, v: np.ndarray, a: Any) -> np.ndarray:
            return rss_margin(gap, v, v_lead, a, **self._kw)

        # -- car following: (..., A) --------------------------------------------------------------
        front_margin = np.where(
            has_f[..., None],
            margin((s_f - s_e - L)[..., None], v_f[..., None], v_e[..., None], acc),
            np.inf,
        )
        # -- the merge ------------------------------------------------------------------------------
        conflict = present & np.any(opp != 0.0, axis=-1) & (s_e < merge_x)
        brake = -self.ego_decel
        # Room the second vehicle would have behind the first, braking now, for each order (m).
        ego_first = margin(s_e - s_o - L, v_e, v_o, brake)  # o behind i
        opp_first = margin(s_o - s_e - L, v_o, v_e, brake)  # i behind o
        # The highway vehicle is the upper one (the merge road lies below lane 0); equal y: the one ahead in x.
        ego_highway = (ego[..., 1] > opp[..., 1]) | (
            (ego[..., 1] == opp[..., 1]) & (ego[..., 0] > opp[..., 0])
        )
        tie = np.abs(ego_first - opp_first) <= self.safety.tie_margin
        ego_first = np.where(tie, ego_highway, ego_first > opp_first)
        role = np.where(conflict, np.where(ego_first, GOES_FIRST, YIELDS), NO_CONFLICT)
        yields = role == YIELDS
        merge_margin = np.where(
            yields[..., None],
            margin((s_o - s_e - L)[..., None], v_o[..., None], v_e[..., None], acc),
            np.inf,
        )
        if self.safety.hidden_leader:
            # Passing first, the ego must still stay behind any vehicle of the other stream that its
            # information state hides: one closer to the merge point than the ego by at least
            # delta = |d_e - d_o| (else it, not o, would be the opposite vehicle), ahead of o on o's road
            # with o keeping the rule behind it. Its lowest possible position and the lowest possible
            # stop point under its worst-case braking make a virtual leader (s_h, v_h).
            delta = np.abs(s_o - s_e)
            s_h = np.maximum(s_e + delta, s_o + L + m)
            stop_h = np.maximum(
                s_h, s_o + braking_distance(v_o, self.ego_decel, self._kw["dt"]) + L + m
            )
            v_h = np.sqrt(2.0 * self.safety.leader_decel * (stop_h - s_h))
            hidden = (role == GOES_FIRST) & (s_h < merge_x)
            merge_margin = np.where(
                hidden[..., None],
                margin((s_h - s_e - L)[..., None], v_h[..., None], v_e[..., None], acc),
                merge_margin,
            )
            # The standstill convention (off unless creep_speed > 0; see the module docstring): at rest
            # beside its opposite vehicle the guard's least favourable hidden vehicle stands L + min_gap
            # ahead, so the vehicle passing first could never move and the other waits behind it. It
            # may creep (speed after the step at most creep_speed, m/s) while the opposite vehicle is at
            # rest and it can still stop before the merge point; braking keeps these true.
            v1 = np.clip(v_e[..., None] + acc * self._kw["dt"], 0.0, cfg.v_max)  # (..., A) m/s
            stop_at = s_e[..., None] + stopping_distance(
                v_e[..., None], acc, dt=self._kw["dt"], v_max=cfg.v_max, ego_decel=self.ego_decel
            )
            creep = (
                hidden[..., None]
                & (v_o <= REST_SPEED)[..., None]  # the opposite vehicle waits for the ego
                & (v1 <= self.safety.creep_speed)
                & (stop_at <= merge_x)
                & (self.safety.creep_speed > 0.0)
            )
        else:
            creep = np.zeros(merge_margin.shape, dtype=bool)
        # Before the conflict zone the two roads are apart: a vehicle that can still stop before it
        # cannot touch the other stream, whatever the order; only once it could not does the merge
        # rule above bind. (Both are kept true by braking, so the union is still invariant.)
        kw = {k: self._kw[k] for k in ("dt", "v_max", "ego_decel")}
        stop_margin = (merge_x - self.safety.conflict_zone) - (
            s_e[..., None] + stopping_distance(v_e[..., None], acc, **kw)
        )
        stop_margin = np.where(np.isfinite(merge_margin), stop_margin, np.inf)
        merge_ok = (merge_margin >= m) | (stop_margin >= 0.0) | creep
        safe = present[..., None] & (front_margin >= m) & merge_ok
        fallback = present & ~safe.any(axis=-1)
        front_ok = (front_margin >= m).any(axis=-1)
        nan = np.nan
        s = np.stack(
            [
                np.where(present, s_e, nan),
                np.where(has_f, s_f, nan),
                np.where(conflict, s_o, nan),
            ],
            axis=-1,
        )
        return ShieldCheck(
            safe,
            fallback,
            front_ok,
            present,
            front_margin,
            merge_margin,
            stop_margin,
            role.astype(np.int64),
            s,
            creep,
        )

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """``(..., A)`` bool: the safe actions, or the strongest braking alone where none is safe (absent
        rows: every action, so a mask over all slots never leaves a row empty)."""
        return self.allowed_by(self.check(obs))

    def allowed_by(self, c: ShieldCheck) -> np.ndarray:
        """:meth:`allowed` from a verdict already computed (``c = check(obs)``)."""
        out = c.safe.copy()
        out[c.fallback] = False
        out[c.fallback, self.fallback_action] = True
        out[~c.present] = True
        return out


def safe_action_mask(
    obs: np.ndarray, scenario: ScenarioConfig, safety: SafetyConfig | None = None
) -> np.ndarray:
    """``(..., A)`` bool: the actions the shield allows for information states ``obs`` ``(..., D)`` (the
    safe ones; the strongest braking alone where none is safe). A pure function: ``Shield(scenario,
    safety).allowed(obs)``."""
    return Shield(scenario, safety).allowed(obs)


@dataclass
class ShieldStats:
    """What the shield did in one episode, counted in agent decisions (one per acting agent per step)."""

    decisions: int = 0
    """Agent decisions the shield saw."""
    interventions: int = 0
    """Decisions it changed (the policy's action was unsafe), fallbacks included."""
    fallbacks: int = 0
    """Decisions with no safe action (the strongest braking was applied)."""
    fallbacks_entry: int = 0
    """Fallbacks of a vehicle that has had no safe action since its first decision: it entered the
    network already too close to the vehicle ahead (the simulator's insertion rule is not this one)."""
    fallbacks_merge: int = 0
    """Fallbacks where car following alone left a safe action: the merge order emptied the set (the
    vehicle told to pass second could not yet keep the rule behind the other)."""
    merge_yields: int = 0
    """Decisions in which the agent was the one to pass the merge point second."""
    merge_flips: int = 0
    """Decisions in which the merge order against the same opposite vehicle swapped since the agent's
    previous decision (who passes first changed its mind)."""
    _last_role: dict[int, tuple[int, int]] = field(
        default_factory=dict, repr=False
    )  # slot: (opposite, role)
    _entering: set[int] = field(
        default_factory=set, repr=False
    )  # slots with no safe action since entry
    _seen: set[int] = field(
        default_factory=set, repr=False
    )  # slots that have decided in this episode

    @property
    def intervention_rate(self) -> float:
        """Share of decisions changed (0 when there were none)."""
        return self.interventions / self.decisions if self.decisions else 0.0

    def add(
        self,
        slots: np.ndarray,
        changed: np.ndarray,
        check: ShieldCheck,
        opposite: np.ndarray | None = None,
    ) -> None:
        """Count one step: the acting ``slots`` ``(K,)``, which of their actions were ``changed`` ``(K,)``,
        the ``check`` of all N slots and, for ``merge_flips``, the ``(N,)`` opposite slots (who each
        opposite vehicle is; the shield itself does not need it)."""
        none = check.fallback[slots]
        self.decisions += len(slots)
        self.interventions += int(changed.sum())
        self.fallbacks += int(none.sum())
        self.fallbacks_merge += int((none & check.front_ok[slots]).sum())
        self.merge_yields += int((check.merge_role[slots] == YIELDS).sum())
        for k, i in enumerate(slots.tolist()):
            if i not in self._seen:
                self._seen.add(i)
                if none[k]:
                    self._entering.add(i)
            if not none[k]:
                self._entering.discard(i)
            elif i in self._entering:
                self.fallbacks_entry += 1
            if opposite is not None:
                role, o = int(check.merge_role[i]), int(opposite[i])
                before = self._last_role.get(i)
                if role != NO_CONFLICT and before is not None and before == (o, -role):
                    self.merge_flips += 1
                self._last_role[i] = (o, role)

    def as_dict(self) -> dict[str, float]:
        """The counts and the rate, for an episode row (``shield_`` prefixed keys)."""
        return {
            "shield_decisions": self.decisions,
            "shield_interventions": self.interventions,
            "shield_fallbacks": self.fallbacks,
            "shield_fallbacks_entry": self.fallbacks_entry,
            "shield_fallbacks_merge": self.fallbacks_merge,
            "shield_merge_yields": self.merge_yields,
            "shield_merge_flips": self.merge_flips,
            "shield_intervention_rate": self.intervention_rate,
        }


@dataclass(frozen=True, eq=False)
class ShieldedDecision(Decision):
    """A :class:`~pamerge.decision.Decision` after the shield: ``actions`` are the ones applied, ``q`` and
    ``attention`` the wrapped policy's; ``wanted`` and ``fallback`` say where the shield stepped in."""

    wanted: np.ndarray | None = None
    """``(N,)`` int64 the actions the wrapped policy chose (-1: none); differs from ``actions`` where the
    shield replaced an unsafe one."""
    fallback: np.ndarray | None = None
    """``(N,)`` bool: no action was safe, the strongest braking was applied."""

    @property
    def changed(self) -> np.ndarray:
        """``(N,)`` bool: the slots whose action the shield replaced."""
        if self.wanted is None or self.actions is None:
            return np.zeros(0 if self.actions is None else len(self.actions), dtype=bool)
        return self.wanted != self.actions


class ShieldedPolicy:
    """A policy whose unsafe actions are replaced by safe ones (see :func:`shielded`).

    ``filter(state, wanted, q)`` is the shield step by itself: it takes the ``(N,)`` actions a policy
    chose (and its ``(N, A)`` Q-values, if any) and returns the applied ones, so a policy whose ``act``
    returns more than actions wraps the same way. ``last_wanted`` / ``last_applied`` / ``last_fallback``
    hold the last step's ``(N,)`` arrays (for recordings: which agent, what it wanted, what it got);
    ``stats`` the running episode's :class:`ShieldStats`.
    """

    def __init__(
        self, policy: Any, scenario: ScenarioConfig, safety: SafetyConfig | None = None
    ) -> None:
        self.policy = policy
        self.name = f"{policy.name}-shield"  # "+" would need escaping in rerun entity paths
        self.controller = policy.controller
        self.shield = Shield(scenario, safety)
        self.stats = ShieldStats()
        self.last_wanted: np.ndarray | None = None
        self.last_applied: np.ndarray | None = None
        self.last_fallback: np.ndarray | None = None
        self.last_check: ShieldCheck | None = None
        self._last_t = -1

    def scenario(self, cfg: ScenarioConfig) -> ScenarioConfig:
        """The wrapped policy's scenario (the shield changes actions, not the env)."""
        return self.policy.scenario(cfg)

    def begin_episode(self) -> None:
        """Start counting a new episode (also detected by itself: see :meth:`act`)."""
        self.stats = ShieldStats()
        self._last_t = -1

    def start_episode(self, scenario_seed: int) -> None:
        """Before the episode of ``scenario_seed``: start counting it (:meth:`begin_episode`) and hand the
        seed on to the wrapped policy if it takes one (the random policy draws each episode from it)."""
        self.begin_episode()
        inner = getattr(self.policy, "start_episode", None)
        if inner is not None:
            inner(scenario_seed)

    def act(self, state: SlotState) -> Decision:
        """The wrapped policy's decision with each unsafe action replaced by a safe one: a
        :class:`ShieldedDecision` (its Q-values and attention kept, the wanted actions beside the applied
        ones); a decision without actions (the simulator drives) passes through unchanged.

        A state whose step count is not above the last one's, or whose reward terms are all exactly zero
        (the state ``reset`` returns), starts a new episode's counts; call :meth:`begin_episode` to be
        explicit.
        """
        if state.t <= self._last_t or not any(state.terms.values()):
            self.begin_episode()
        self._last_t = state.t
        inner = Decision.of(self.policy.act(state))
        if inner.actions is None:
            return inner
        applied = self.filter(state, inner.actions, inner.q)
        return ShieldedDecision(
            applied, inner.q, inner.attention, wanted=inner.actions, fallback=self.last_fallback
        )

    def filter(
        self, state: SlotState, wanted: np.ndarray, q: np.ndarray | None = None
    ) -> np.ndarray:
        """``(N,)`` applied actions for the ``(N,)`` wanted ones in ``state`` (``q``: ``(N, A)`` Q-values).

        A safe choice is kept. An unsafe one becomes, under ``SafetyConfig.replacement = "q"`` with
        Q-values, the safe action of highest Q (the policy's own next preference); otherwise the safe
        acceleration nearest the wanted one (ties: the lower, more cautious one). With no safe action:
        the strongest braking. Slots that do not act keep their -1; an acting agent's -1 (keep the speed)
        stays -1 when keeping the speed is safe.
        """
        shield = self.shield
        check = shield.check(state.obs)  # (N, A) over all slots; absent rows are ignored below
        out = wanted.copy()
        idx = np.flatnonzero(state.acting)
        safe = check.safe[idx]  # (K, A)
        # An agent sending no command (-1) keeps its speed (the env's rule): check that action.
        want = np.where(wanted[idx] >= 0, wanted[idx], shield.keep_speed_action)
        ok = safe[np.arange(len(idx)), want]
        use_q = shield.safety.replacement == "q" and q is not None
        if use_q:
            score = np.where(safe, np.asarray(q, dtype=float)[idx], -np.inf)
        else:
            acc = shield.accelerations
            # nearest acceleration first, then the lower one: distance plus a tie-breaking nudge
            score = np.where(
                safe, -np.abs(acc[None, :] - acc[want][:, None]) - 1e-9 * acc[None, :], -np.inf
            )
        best = score.argmax(axis=1)  # (K,)
        none = ~safe.any(axis=1)
        best = np.where(none, shield.fallback_action, best)
        out[idx] = np.where(ok, wanted[idx], best)
        self.stats.add(idx, ~ok, check, getattr(state, "opposite", None))
        fb = np.zeros(len(wanted), dtype=bool)
        fb[idx] = none
        self.last_wanted, self.last_applied, self.last_fallback = wanted, out, fb
        self.last_check = check
        return out


def shielded(
    policy: Any, scenario: ScenarioConfig | None = None, safety: SafetyConfig | None = None
) -> Any:
    """``policy`` with the shield: unsafe actions replaced by safe ones, counted per episode.

    Works for any policy of :mod:`pamerge.policies` that sends actions (learned, ``idm-blind``,
    ``random``); a ``controller="idm"`` policy (SUMO or highway-env drives) is returned unchanged.
    ``scenario`` is the scenario the env runs (geometry, step, action set); None takes the one a learned
    policy (``preset.scenario``) or ``idm-blind`` (``cfg``) carries. ``safety`` defaults to
    :class:`~pamerge.config.SafetyConfig` ``()``; calling this is what turns the shield on.
    """
    if getattr(policy, "controller", None) == "idm":
        return policy
    if scenario is None:
        preset = getattr(policy, "preset", None)
        scenario = getattr(preset, "scenario", None) or getattr(policy, "cfg", None)
        if not isinstance(scenario, ScenarioConfig):
            raise ValueError(
                f"policy {getattr(policy, 'name', policy)!r} carries no scenario: pass the one its env "
                "runs, shielded(policy, preset.scenario)"
            )
    return ShieldedPolicy(policy, scenario, safety)
