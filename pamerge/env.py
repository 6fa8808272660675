"""``MergeEnv``: the paper's highway merge as a native PettingZoo ``ParallelEnv``.

Agents are the N vehicles of an episode (``possible_agents``); ``agents`` holds those in the network
now: a vehicle appears at its departure and leaves on arrival (``terminated``), and a collision ends the
episode for everyone (``terminated``). After ``max_steps`` steps all remaining agents are ``truncated``.
While no vehicle is in the network (before the first departure, or between arrivals and the next
departure) the env advances the simulation by itself, so ``agents`` is empty only once the episode ends.

Each agent's action is an index into ``ScenarioConfig.accelerations`` (``Discrete(9)``), applied exactly
for one step (clipped only so the speed stays in ``[0, v_max]``). An agent missing from the actions dict
keeps its speed (0 m/s^2). Each agent receives the team reward r(t); ``infos[agent]`` holds its
``front`` and ``opposite`` vehicles (agent names or None), its ``slot`` and the reward ``terms``.

:meth:`episode_metrics` covers the transitions made by :meth:`step` (from the state ``reset`` returns
on), so its ``reward`` is the return the agents received.

``reset(seed=..., options={"vehicles": [VehicleSpec, ...]})`` replaces the sampled vehicles by
hand-built ones (tests, lessons); without it the seed's Table II draw is used.

For learning code: :meth:`state` is the mixer's global state, :attr:`obs_array` the ``(N, obs_dim)``
information states and :attr:`alive` the ``(N,)`` mask of slots in the network.

``controller="idm"`` runs the IDM baseline: the simulator drives every vehicle, actions must be empty,
and every quantity (reward terms, metrics) is measured exactly as for a learned policy.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any, Callable

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from pamerge.config import BACKENDS, RewardWeights, ScenarioConfig
from pamerge.metrics import EpisodeMetrics
from pamerge.observation import NONE, KinematicHistory, information_states, neighbours
from pamerge.reward import TERMS, reward_terms, total_reward
from pamerge.scenario import VehicleSpec, agent_name, sample_vehicles
from pamerge.sim import Simulator, Snapshot
from pamerge.transition import Transition

__all__ = ["MergeEnv", "CONTROLLERS"]

CONTROLLERS = ("rl", "idm")


def make_simulator(cfg: ScenarioConfig, backend: str, *, gui: bool = False, connection: str = "libsumo") -> Simulator:
    """The simulator for ``backend`` (``"sumo"`` or ``"highway"``); the one place a name becomes a class."""
    if backend == "sumo":
        from pamerge.sumo import SumoSimulator

        return SumoSimulator(cfg, connection=connection, gui=gui)
    if backend == "highway":
        if gui:
            raise ValueError("gui=True is only available with backend='sumo' (sumo-gui)")
        from pamerge.highway import HighwaySimulator

        return HighwaySimulator(cfg)
    raise ValueError(f"backend = {backend!r} is invalid: choose one of {list(BACKENDS)}")


def _action_index(act: Any, n: int, agent: str) -> int:
    """One agent's action as an index in ``[0, n)``: Python or numpy integers (0-d arrays included),
    never floats or bools (``4.7`` or ``True`` would otherwise be truncated silently)."""
    if isinstance(act, np.ndarray) and act.shape == ():
        act = act[()]
    if isinstance(act, (bool, np.bool_)) or not isinstance(act, (int, np.integer)) or not 0 <= act < n:
        raise ValueError(f"action {act!r} for {agent} is invalid: must be an integer in [0, {n})")
    return int(act)


class MergeEnv(ParallelEnv):
    """The multi-agent highway merge (see the module docstring)."""

    metadata = {"name": "pamerge_merge_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario: ScenarioConfig | None = None, reward: RewardWeights | None = None,
                 backend: str = "sumo", *, controller: str = "rl", gui: bool = False,
                 connection: str = "libsumo", seed: int = 0, simulator: Simulator | None = None) -> None:
        """``backend`` names the simulator (the user-facing way); ``simulator`` passes a ready
        :class:`~pamerge.sim.Simulator` instead (its ``cfg`` must be ``scenario``; ``backend`` then only
        labels it). The env owns either and stops it in :meth:`close`."""
        if backend not in BACKENDS:
            raise ValueError(f"backend = {backend!r} is invalid: choose one of {list(BACKENDS)}")
        if simulator is not None and scenario is not None and getattr(simulator, "cfg", scenario) != scenario:
            raise ValueError("simulator.cfg differs from scenario: build the simulator from the same ScenarioConfig")
        if controller not in CONTROLLERS:
            raise ValueError(f"controller = {controller!r} is invalid: choose one of {list(CONTROLLERS)}")
        self.scenario = scenario or getattr(simulator, "cfg", None) or ScenarioConfig()
        self.weights = reward or RewardWeights()
        self.backend, self.controller = backend, controller
        self.render_mode = None
        cfg = self.scenario
        self.possible_agents = [agent_name(i) for i in range(cfg.n_vehicles)]
        self._slot = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(cfg.obs_dim,), dtype=np.float32)
        self._act_space = spaces.Discrete(cfg.n_actions)
        self._acc = np.asarray(cfg.accelerations, dtype=float)
        self._keep_speed = int(np.argmin(np.abs(self._acc)))
        self.sim = simulator if simulator is not None else make_simulator(cfg, backend, gui=gui, connection=connection)
        self._seeds = np.random.default_rng(seed)
        self.history = KinematicHistory(cfg.n_vehicles, cfg.window)
        self.agents: list[str] = []
        self.vehicles: list[VehicleSpec] = []
        self.episode_seed: int | None = None
        self.t = 0
        self.snapshot = Snapshot.empty(cfg.n_vehicles)
        self.alive = np.zeros(cfg.n_vehicles, dtype=bool)
        self.obs_array = np.zeros((cfg.n_vehicles, cfg.obs_dim), dtype=np.float32)
        self.front = np.full(cfg.n_vehicles, NONE)
        self.opposite = np.full(cfg.n_vehicles, NONE)
        self.metrics = EpisodeMetrics(cfg.step_length, cfg.v_min)
        self._finished = np.zeros(cfg.n_vehicles, dtype=bool)
        self._seen = np.zeros(cfg.n_vehicles, dtype=bool)
        self._driven = np.ones(cfg.n_vehicles, dtype=bool)  # every vehicle is an agent (or IDM-driven)
        self._arrived = np.zeros(cfg.n_vehicles, dtype=bool)  # arrived during the current step() call
        self.snapshot_hooks: list[Callable[[Snapshot], None]] = []
        """Called with every simulation step's :class:`~pamerge.sim.Snapshot` inside ``step``/``step_slots``
        (fast-forwarded steps included, the steps ``reset`` runs before the first departure not): a
        public per-step observer, e.g. to recompute the reward terms under other weights."""
        self.last_transition: Transition | None = None
        """What the last ``reset``/``step`` produced, as a slot-indexed :class:`~pamerge.transition.Transition`."""

    # -- spaces ------------------------------------------------------------------------------------
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        """``Box((4 + 8(w+1),))`` float32: the information state S_i(t)."""
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        """``Discrete(len(accelerations))``: index into ``ScenarioConfig.accelerations``."""
        return self._act_space

    # -- episode -----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` fixes the vehicles (numpy) and SUMO's ``--seed``.

        ``options={"vehicles": [VehicleSpec, ...]}`` replaces the sampled vehicles by hand-built ones
        (one per slot ``0..N-1``), for tests and lessons that need known positions and speeds.
        """
        if seed is None:
            seed = int(self._seeds.integers(0, 2**31 - 1))
        elif not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise ValueError(f"seed = {seed!r} is invalid: must be an integer in [0, 2**31)")
        options = dict(options or {})
        unknown = sorted(set(options) - {"vehicles"})
        if unknown:  # a warning, not an error: PettingZoo's API test passes an arbitrary options dict
            warnings.warn(f"reset options {unknown} are unknown and ignored; the only option is 'vehicles'",
                          stacklevel=2)
        self.episode_seed = int(seed)
        cfg = self.scenario
        if options.get("vehicles") is not None:
            self.vehicles = self._check_vehicles(options["vehicles"])
        else:
            self.vehicles = sample_vehicles(cfg, np.random.default_rng(self.episode_seed))
        self.snapshot = self.sim.start(self.vehicles, self.episode_seed, controlled=self.controller == "rl")
        self.history.reset()
        self.t = 0
        self.metrics = EpisodeMetrics(cfg.step_length, cfg.v_min)
        self.alive[:] = False
        self._finished[:] = False
        self.agents = []
        self._seen = np.zeros(cfg.n_vehicles, dtype=bool)
        self._advance_while_empty(self._zero_terms(), hooks=False)
        # The steps run before the first vehicle appears are part of the initial state, not of any
        # transition an agent is rewarded for: the episode metrics start from the state returned here,
        # so metrics["reward"] is the sum of the rewards step() returns.
        self.metrics = EpisodeMetrics(cfg.step_length, cfg.v_min)
        self._observe()
        self.agents = self._alive_names()
        over = not self.agents   # max_steps ran out before the first departure
        self._transition(self._zero_terms(), 0, terminated=False, truncated=over)
        return self._obs_dict(self.agents), self._info_dict(self.agents, self._zero_terms())

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one action per agent for one step; see the module docstring for the rules.

        The PettingZoo face of :meth:`step_slots`: agent names in, per-agent dicts out.
        """
        if self.episode_seed is None:
            raise RuntimeError("call reset() before step()")
        slots = self._slot_actions(actions)
        before = list(self.agents)
        tr = self.step_slots(slots)
        keys = before + [a for a in self._alive_names() if a not in before]
        # Not snapshot.arrived: a vehicle that arrived before a fast-forward is not in the last snapshot's flags.
        collided = tr.collisions > 0
        terminated = {a: bool(collided or tr.arrived[self._slot[a]]) for a in keys}
        truncated = {a: bool(self.t >= self.scenario.max_steps and not terminated[a]) for a in keys}
        r = tr.reward
        return (self._obs_dict(keys), {a: r for a in keys}, terminated, truncated, self._info_dict(keys, tr.terms))

    def step_slots(self, actions: np.ndarray | None = None) -> Transition:
        """One step from an ``(N,)`` int array of action indices by slot; the array-level step.

        ``actions[i] = -1`` (or a slot that is not an agent now) means no command: the vehicle keeps
        its speed. ``None`` is the same as all -1 (and the only input ``controller="idm"`` accepts,
        besides all -1). Returns the :class:`~pamerge.transition.Transition` (also kept in
        :attr:`last_transition`); ``agents`` is updated as :meth:`step` does.
        """
        if self.episode_seed is None:
            raise RuntimeError("call reset() before step_slots()")
        accel = self._accelerations(self._check_slot_actions(actions))
        self._arrived[:] = False  # arrivals over every simulation step this call makes (see _advance)
        terms, collisions = self._advance(accel)
        if collisions == 0 and self.t < self.scenario.max_steps:
            collisions = self._advance_while_empty(terms)
        self._observe()
        collided = collisions > 0
        if collided or self.t >= self.scenario.max_steps:
            self.agents = []
        else:   # arrived vehicles leave; the episode is over once nobody is left and nobody is to come
            self._finished |= self._arrived
            alive = self._alive_names()
            stay = [a for a in self.agents if self.alive[self._slot[a]]]       # PettingZoo order: order
            self.agents = stay + [a for a in alive if a not in stay]          # of appearance
        over = not self.agents
        terminated = collided or (over and self.t < self.scenario.max_steps)
        return self._transition(terms, collisions, terminated=terminated, truncated=over and not terminated)

    def actions_from_slots(self, per_slot: np.ndarray) -> dict[str, int]:
        """The actions dict for ``env.agents`` from an ``(N,)`` array indexed by slot (learning code's layout)."""
        return {a: int(per_slot[self._slot[a]]) for a in self.agents}

    def slot(self, agent: str) -> int:
        """The fixed slot (index in ``0..N-1``) of ``agent``."""
        return self._slot[agent]

    def state(self) -> np.ndarray:
        """The mixer's global state: all N slots' information states, concatenated (zeros when absent)."""
        return self.obs_array.reshape(-1).copy()

    def lane_shapes(self) -> dict[str, np.ndarray]:
        """Centre lines of all lanes, ``{lane_id: (P, 2) array of x, y}`` in m (for drawing and recording)."""
        return self.sim.lane_shapes()

    def close(self) -> None:
        """Stop the simulator."""
        self.sim.close()

    def episode_metrics(self) -> dict[str, float]:
        """The running episode's metrics (see :class:`pamerge.metrics.EpisodeMetrics`)."""
        return self.metrics.as_dict()

    # -- internals ---------------------------------------------------------------------------------
    def _check_vehicles(self, vehicles: Any) -> list[VehicleSpec]:
        """Hand-built vehicles for ``reset(options={"vehicles": ...})``: one valid spec per slot."""
        cfg = self.scenario
        specs = sorted(vehicles, key=lambda v: getattr(v, "slot", -1))
        if not all(isinstance(v, VehicleSpec) for v in specs):
            raise ValueError("options['vehicles'] must be a list of pamerge.scenario.VehicleSpec")
        if [v.slot for v in specs] != list(range(cfg.n_vehicles)):
            raise ValueError(f"options['vehicles'] must hold one VehicleSpec per slot 0..{cfg.n_vehicles - 1} "
                             f"(ScenarioConfig.n_vehicles), got slots {[v.slot for v in specs]}")
        for v in specs:
            lanes = cfg.highway_lanes if v.route == "HW" else 1
            if v.route not in ("HW", "M") or not 0 <= v.lane < lanes:
                raise ValueError(f"{v}: route must be 'HW' (lane 0..{cfg.highway_lanes - 1}) or 'M' (lane 0)")
            if not (0.0 <= v.depart and 0.0 <= v.speed <= cfg.v_max and v.length == cfg.vehicle_length):
                raise ValueError(f"{v}: needs depart >= 0 s, speed in [0, v_max = {cfg.v_max}] m/s and "
                                 f"length = ScenarioConfig.vehicle_length = {cfg.vehicle_length} m")
        return specs

    def _slot_actions(self, actions: Any) -> np.ndarray | None:
        """A PettingZoo actions dict as an ``(N,)`` slot array (-1: no command); checks every entry."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action index}}, got {type(actions).__name__} "
                             f"{actions!r:.60}")
        if self.controller == "idm":
            if actions:
                raise ValueError("controller='idm' drives every vehicle itself: pass an empty actions dict")
            return None
        n = self.scenario.n_actions
        out = np.full(self.scenario.n_vehicles, -1, dtype=np.int64)
        for agent, act in actions.items():
            if agent not in self._slot:
                raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents[0]}..{self.possible_agents[-1]}")
            if not (type(act) is int and 0 <= act < n):  # the common case, checked first because it is cheap
                act = _action_index(act, n, agent)
            out[self._slot[agent]] = act
        return out

    def _check_slot_actions(self, actions: Any) -> np.ndarray | None:
        """Validate a :meth:`step_slots` input: ``None`` or an ``(N,)`` integer array in ``[-1, n_actions)``."""
        if actions is None:
            return None
        arr = np.asarray(actions)
        n, n_slots = self.scenario.n_actions, self.scenario.n_vehicles
        if arr.shape != (n_slots,) or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"actions must be an ({n_slots},) integer array (one action index per slot, -1 for "
                             f"none); got shape {arr.shape} dtype {arr.dtype}")
        if arr.min(initial=-1) < -1 or arr.max(initial=-1) >= n:
            raise ValueError(f"actions {arr.tolist()} are invalid: each must be -1 (none) or in [0, {n})")
        if self.controller == "idm":
            if (arr >= 0).any():
                raise ValueError("controller='idm' drives every vehicle itself: pass actions=None (or all -1)")
            return None
        return arr

    def _accelerations(self, actions: np.ndarray | None) -> dict[int, float]:
        """Commanded accelerations of the agents in the network, by slot (no command: keep the speed)."""
        agents = self.agents
        if actions is None or not agents:
            return {}
        dt, v_max = self.scenario.step_length, self.scenario.v_max
        k = len(agents)
        slots = np.fromiter((self._slot[a] for a in agents), np.int64, k)                         # (K,)
        index = actions[slots]                                                                    # (K,)
        index = np.where(index >= 0, index, self._keep_speed)
        v = self.snapshot.v[slots]                                                                # (K,) m/s
        acc = np.clip(self._acc[index], -v / dt, (v_max - v) / dt)  # m/s^2: the speed stays in [0, v_max]
        return dict(zip(slots.tolist(), acc.tolist()))

    def _advance(self, accel: dict[int, float], hooks: bool = True) -> tuple[dict[str, float], int]:
        """One simulation step: its reward terms and its number of collisions."""
        snap = self.sim.step(accel)
        self.snapshot = snap
        if hooks:
            for hook in self.snapshot_hooks:
                hook(snap)
        self.history.push(snap)
        self.t += 1
        terms = reward_terms(snap, self._driven, self.scenario, self.weights)
        self.metrics.add(snap, terms, total_reward(terms))
        self.alive = snap.present & ~self._finished
        self._seen |= snap.present | snap.arrived
        self._arrived |= snap.arrived
        return terms, snap.n_collisions

    def _advance_while_empty(self, terms: dict[str, float], hooks: bool = True) -> int:
        """Step with no actions while nobody is in the network but vehicles are still to come; adds the
        steps' reward terms into ``terms`` and returns their collisions."""
        collisions = 0
        while not self.alive.any() and not self._seen.all() and self.t < self.scenario.max_steps:
            more, collisions = self._advance({}, hooks)
            for k, val in more.items():
                terms[k] += val
            if collisions > 0:
                break
        return collisions

    def _transition(self, terms: dict[str, float], collisions: int, *, terminated: bool,
                    truncated: bool) -> Transition:
        tr = Transition(t=self.t, frame=self.history.data[:, -1].copy(), front=self.front, opposite=self.opposite,
                        alive=self.alive.copy(), obs=self.obs_array, reward=total_reward(terms), terms=terms,
                        collisions=int(collisions), arrived=self._arrived.copy(), terminated=bool(terminated),
                        truncated=bool(truncated), snapshot=self.snapshot, agents=tuple(self.agents),
                        slots=np.fromiter((self._slot[a] for a in self.agents), np.int64, len(self.agents)))
        self.last_transition = tr
        return tr

    def _alive_names(self) -> list[str]:
        return [self.possible_agents[i] for i in np.flatnonzero(self.alive)]

    def _observe(self) -> None:
        self.front, self.opposite = neighbours(self.snapshot, self.scenario.merge_position)
        self.obs_array = information_states(self.history.data, self.front, self.opposite)

    def _obs_dict(self, keys: list[str]) -> dict[str, np.ndarray]:
        obs = self.obs_array.copy()  # one copy per step; each agent gets a row of it
        return {a: obs[self._slot[a]] for a in keys}

    def _zero_terms(self) -> dict[str, float]:
        return dict.fromkeys(TERMS, 0.0)

    def _info_dict(self, keys: list[str], terms: dict[str, float]) -> dict[str, dict]:
        name = self.possible_agents
        out = {}
        for a in keys:
            i = self._slot[a]
            f, o = int(self.front[i]), int(self.opposite[i])
            out[a] = {"slot": i, "front": name[f] if f != NONE else None,
                      "opposite": name[o] if o != NONE else None, "terms": dict(terms)}
        return out
