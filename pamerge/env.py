"""``MergeEnv``: the paper's highway merge as a native PettingZoo ``ParallelEnv``.

Agents are the N vehicles of an episode (``possible_agents``); ``agents`` holds those in the network
now: a vehicle appears at its departure and leaves on arrival (``terminated``), and a collision ends the
episode for everyone (``terminated``). After ``max_steps`` steps all remaining agents are ``truncated``.
While no vehicle is in the network (before the first departure, or between arrivals and the next
departure) the env advances the simulation by itself, so ``agents`` is empty only once the episode ends.

Each agent's action is an index into ``ScenarioConfig.accelerations`` (``Discrete(9)``), applied exactly
for one step (clipped only so the speed stays in ``[0, v_max]``). An agent missing from the actions dict
keeps its speed (0 m/s^2). Each agent receives the team reward r(t). ``infos[agent]`` holds numbers only
(so array-level clients such as TorchRL can stack them): its ``slot``, the slots of its ``front`` and
``opposite`` vehicles (-1 for none; :meth:`MergeEnv.agent_name` turns a slot into a name), ``alive``
(still in ``agents`` after this step) and the 8 weighted reward terms as ``r_<term>`` (:func:`info_terms`).
``step()`` after the episode has ended raises ``RuntimeError``: call ``reset()``.

``pad_absent=True`` is for fixed-agent clients (TorchRL's ``PettingZooWrapper``, BenchMARL): every
dict then holds every possible agent from ``reset`` on; an absent agent (not departed yet, or gone) has
a zero observation, ``alive = False``, the team reward, and is done once it has left (or when the
episode ends). ``agents`` still lists only the vehicles in the network, and actions for other agents
are checked but not applied (such clients send one for every slot).


:meth:`episode_metrics` covers the transitions made by :meth:`step` (from the state ``reset`` returns
on), so its ``reward`` is the return the agents received.

``reset(seed=..., options={"vehicles": [VehicleSpec, ...]})`` replaces the sampled vehicles by
hand-built ones (tests, lessons); without it the seed's Table II draw is used.

Seeds: ``reset(seed=s)`` plays scenario ``s`` (any integer in ``[0, 2**64)``; see :mod:`pamerge.seeds`).
``reset()`` draws the next scenario from the env's stream of training seeds (never an evaluation or
validation one), which ``MergeEnv(seed=s)`` starts from ``s`` and every ``reset(seed=s)`` restarts from
``s`` (gymnasium's rule). Without a seed the stream starts from the operating system's entropy
(:attr:`MergeEnv.stream_seed` records it), so envs built alike -- a vectorising trainer's, also in
separate processes, where a per-process counter would repeat -- draw different scenarios; TorchRL's
``set_seed`` chain gives each env of a ``SerialEnv``/``ParallelEnv`` its own seed, and so its own
reproducible stream. Training and evaluation pass every episode's seed, so they never touch the stream.

For learning code: :meth:`step_slots` is the array-level step (an ``(N,)`` action array by slot in, a
:class:`~pamerge.state.SlotState` out; the env decides ``terminated`` / ``truncated`` there, once),
:attr:`last_state` the latest one (also after ``reset``), and :func:`pamerge.runner.rollout` the one
episode loop over it. :meth:`state` is the mixer's global state and :attr:`state_space` its ``Box``;
``snapshot_hooks`` observe every simulation step. The arrays behind them (``obs_array``, ``alive``,
``history``, ``snapshot``, ``sim``) are the env's own: read a ``SlotState`` instead.

The simulator is built by :func:`pamerge.backends.make_simulator` from ``backend`` (this module imports
no backend); on the highway-env backends :meth:`render` draws the traffic (``render_mode = "rgb_array"``).
Every step's array work (neighbours, windows, information states, the sums of the reward and the
metrics) runs in :mod:`pamerge.kernels`, compiled by numba, where numba is installed, and in the numpy
definitions otherwise (:func:`compiled_kernels`): the same numbers either way, bit for bit.
The episode-end rule is :func:`episode_end`, used by every step.

``controller="idm"`` runs the IDM baseline: the simulator drives every vehicle, actions must be empty,
and every quantity (reward terms, metrics) is measured exactly as for a learned policy.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping
from functools import partial
from types import ModuleType
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from pamerge.backends import make_simulator  # also pamerge.env.make_simulator, for one release
from pamerge.config import BACKENDS, Preset, RewardWeights, ScenarioConfig, get_preset
from pamerge.env_checks import (
    check_init,
    check_simulator,
    check_vehicles,
    dict_actions,
    short,
    slot_actions,
)
from pamerge.metrics import EpisodeMetrics
from pamerge.observation import NONE, KinematicHistory, neighbours
from pamerge.reward import TERMS, reward_terms, step_sums, total_reward
from pamerge.scenario import VehicleSpec, agent_name, sample_vehicles
from pamerge.seeds import check_seed, entropy_seed, seed_stream, sim_seed, stream_seed
from pamerge.sim import Drawable, Simulator, Snapshot
from pamerge.state import SlotState

__all__ = ["MergeEnv", "CONTROLLERS", "info_terms", "episode_end", "compiled_kernels"]

CONTROLLERS = ("rl", "idm")

_INFO_TERMS = tuple(f"r_{t}" for t in TERMS)  # the terms' keys in infos
_count = np.count_nonzero


def compiled_kernels() -> ModuleType | None:
    """:mod:`pamerge.kernels` (the step's array work compiled by numba, bit for bit the numpy
    definitions) if numba is installed and ``PAMERGE_NUMBA`` is not ``0``; else None (numpy)."""
    if os.environ.get("PAMERGE_NUMBA", "1") == "0":
        return None
    try:
        from pamerge import kernels
    except ImportError:  # numba is not installed
        return None
    return kernels


def info_terms(info: Mapping[str, Any]) -> dict[str, float]:
    """The named reward terms ``{term: value}`` (order of :data:`pamerge.reward.TERMS`) of one agent's info."""
    return {t: float(info[f"r_{t}"]) for t in TERMS}


def episode_end(
    collided: bool, at_limit: bool, nobody_left: bool, left: np.ndarray | bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(terminated, truncated)`` after a step: the episode-end rule, the one place it is written.

    * a collision ends the episode for everyone: every agent is terminated;
    * an agent that has left the network (arrived at the end of the highway) is terminated;
    * everyone gone before the time limit (nobody in the network and nobody still to come) ends the
      episode: terminated;
    * the time limit (``ScenarioConfig.max_steps`` steps) truncates whoever is not terminated.

    ``collided``: a collision happened during the step; ``at_limit``: the step count reached
    ``max_steps``; ``nobody_left``: no agent is in the network after the step (the episode is over);
    ``left``: whether the agent has left by arriving, an ``(N,)`` bool array by slot, or one bool
    (False: the episode as a whole). Returns two bool arrays of ``left``'s shape.
    """
    ends = collided or (nobody_left and not at_limit)  # terminated for everyone
    terminated = np.logical_or(left, ends)
    truncated = np.logical_and(at_limit, np.logical_not(terminated))
    return terminated, truncated


class MergeEnv(ParallelEnv):
    """The multi-agent highway merge (see the module docstring)."""

    metadata = {
        "name": "pamerge_merge_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }
    """``render_modes``: ``"rgb_array"`` on a backend that draws (:meth:`render`)."""

    def __init__(
        self,
        scenario: ScenarioConfig | None = None,
        reward: RewardWeights | None = None,
        backend: str = "sumo",
        *,
        controller: str = "rl",
        gui: bool = False,
        connection: str = "libsumo",
        seed: int | None = None,
        simulator: Simulator | None = None,
        pad_absent: bool = False,
        preset: str | Preset | None = None,
    ) -> None:
        """``backend`` names the simulator (the user-facing way); ``simulator`` passes a ready
        :class:`~pamerge.sim.Simulator` instead (its ``cfg`` must be ``scenario``; ``backend`` then only
        labels it). The env owns either and stops it in :meth:`close`. ``pad_absent``: see the module
        docstring (every agent in every dict, for TorchRL). ``seed`` starts the stream of scenarios
        that unseeded resets draw (None: from the OS; see the module docstring). ``preset`` (a name in
        :data:`pamerge.config.PRESETS` or a :class:`~pamerge.config.Preset`) gives the scenario and the
        reward weights at once, instead of ``scenario`` and ``reward``."""
        check_init(scenario, reward, seed, pad_absent, preset)
        if simulator is not None:
            check_simulator(simulator)
        if preset is not None:
            p = get_preset(preset) if isinstance(preset, str) else preset
            scenario, reward = p.scenario, p.reward
        if backend not in BACKENDS:
            raise ValueError(f"backend = {backend!r} is invalid: choose one of {list(BACKENDS)}")
        if (
            simulator is not None
            and scenario is not None
            and getattr(simulator, "cfg", scenario) != scenario
        ):
            raise ValueError(
                "simulator.cfg differs from scenario: build the simulator from the same ScenarioConfig"
            )
        if controller not in CONTROLLERS:
            raise ValueError(
                f"controller = {controller!r} is invalid: choose one of {list(CONTROLLERS)}"
            )
        self.scenario = scenario or getattr(simulator, "cfg", None) or ScenarioConfig()
        self.weights = reward or RewardWeights()
        self.backend, self.controller = backend, controller
        cfg = self.scenario
        self.possible_agents = [agent_name(i) for i in range(cfg.n_vehicles)]
        self._slot = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(cfg.obs_dim,), dtype=np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(cfg.state_dim,), dtype=np.float32)
        """The ``Box((N * obs_dim,))`` float32 space of :meth:`state` (PettingZoo's ``state_test``)."""
        self.pad_absent = pad_absent
        self._act_space = spaces.Discrete(cfg.n_actions)
        self._acc = np.asarray(cfg.accelerations, dtype=float)
        self._keep_speed = int(np.argmin(np.abs(self._acc)))
        self._acc_list = self._acc.tolist()  # m/s^2, Python floats for _accelerations
        self.sim = (
            simulator
            if simulator is not None
            else make_simulator(cfg, backend, gui=gui, connection=connection)
        )
        self.render_mode = "rgb_array" if isinstance(self.sim, Drawable) else None
        """``"rgb_array"`` where :meth:`render` can draw (the highway-env backends), else None."""
        self.stream_seed: int = entropy_seed() if seed is None else int(seed)
        """The seed the stream of unseeded resets started from, last: ``MergeEnv(seed=env.stream_seed)``
        replays the stream of an env built without one."""
        self._seeds = seed_stream(self.stream_seed)
        self.history = KinematicHistory(cfg.n_vehicles, cfg.window)
        # The step's array work: numba's compiled kernels where installed, the numpy definitions
        # otherwise (the same numbers bit for bit).
        fast = compiled_kernels()
        self._neighbours = neighbours if fast is None else fast.neighbours
        self._step_sums = step_sums if fast is None else fast.step_sums
        self._push = self.history.push if fast is None else partial(fast.push, self.history)
        self._states = (
            self.history.information_states
            if fast is None
            else partial(fast.information_states, self.history)
        )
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
        self._arrived = np.zeros(
            cfg.n_vehicles, dtype=bool
        )  # arrived during the current step() call
        self.snapshot_hooks: list[Callable[[Snapshot], None]] = []
        """Called with every simulation step's :class:`~pamerge.sim.Snapshot` inside ``step``/``step_slots``
        (fast-forwarded steps included, the steps ``reset`` runs before the first departure not): a
        public per-step observer, e.g. to recompute the reward terms under other weights."""
        self._agents_key: tuple[str, ...] = ()  # agents whose slots _agent_slots holds
        self._agents_slots = np.zeros(0, dtype=np.int64)
        # _step's agents update: the agents list it last made and the alive mask (bytes) it made it from
        self._agents_made: tuple[list[str] | None, bytes] = (None, b"")
        self._alive_cache: tuple[bytes, list[str]] = (b"", [])  # _alive_names, by alive mask
        self._reward = 0.0  # r(t) of the last simulation step (_advance)
        self._failed_start: str | None = None  # why the last reset's simulator start failed
        self.last_state: SlotState | None = None
        """What the last ``reset``/``step`` produced, as a slot-indexed :class:`~pamerge.state.SlotState`."""

    @property
    def last_transition(self) -> SlotState | None:
        """The old name of :attr:`last_state`, kept for one release."""
        return self.last_state

    # -- spaces ------------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        """``Box((4 + 8(w+1),))`` float32: the information state S_i(t)."""
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        """``Discrete(len(accelerations))``: index into ``ScenarioConfig.accelerations``."""
        return self._act_space

    # -- episode -----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` fixes the vehicles (numpy) and SUMO's ``--seed``.

        ``options={"vehicles": [VehicleSpec, ...]}`` replaces the sampled vehicles by hand-built ones
        (one per slot ``0..N-1``), for tests and lessons that need known positions and speeds.
        """
        stream = (self.stream_seed, self._seeds, self._seeds.bit_generator.state)
        seed, vehicles = self._reset_args(seed, options)  # every check first: a refused reset
        cfg = self.scenario  # changes nothing
        if vehicles is None:
            vehicles = sample_vehicles(cfg, np.random.default_rng(seed))
        try:
            snapshot = self.sim.start(vehicles, sim_seed(seed), controlled=self.controller == "rl")
        except BaseException as err:
            self._start_failed(stream, err)
            raise
        self._failed_start = None
        self.episode_seed, self.vehicles, self.snapshot = seed, vehicles, snapshot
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
        over = not self.agents  # max_steps ran out before the first departure
        self._transition(self._zero_terms(), 0, terminated=False, truncated=over)
        self._warn_if_over_at_reset()
        keys = list(self.possible_agents) if self.pad_absent else self.agents
        return self._obs_dict(keys), self._info_dict(keys, self._zero_terms())

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one action per agent for one step; see the module docstring for the rules.

        The PettingZoo face of :meth:`step_slots`: agent names in, per-agent dicts out.
        """
        self._check_running("step")
        slots = dict_actions(
            actions, self.scenario, self.controller, self.possible_agents, slot=self._slot
        )
        before = list(self.agents)
        tr = self._step(slots)  # dict_actions checked every entry: no second check by step_slots
        known = set(before)
        keys = before + [a for a in self._alive_names() if a not in known]
        # Not snapshot.arrived: a vehicle that arrived before a fast-forward is not in the last snapshot's flags.
        collided = tr.collisions > 0
        term, trunc = episode_end(
            collided, self.t >= self.scenario.max_steps, not self.agents, tr.arrived
        )
        term, trunc = term.tolist(), trunc.tolist()  # (N,) python bools: one conversion per step
        terminated = {a: term[self._slot[a]] for a in keys}
        truncated = {a: trunc[self._slot[a]] for a in keys}
        r = tr.reward
        if self.pad_absent:
            return self._padded_step(keys, r, terminated, truncated, tr.terms, collided)
        return (
            self._obs_dict(keys),
            {a: r for a in keys},
            terminated,
            truncated,
            self._info_dict(keys, tr.terms),
        )

    def step_slots(self, actions: np.ndarray | None = None) -> SlotState:
        """One step from an ``(N,)`` int array of action indices by slot; the array-level step.

        ``actions[i] = -1`` (or a slot that is not an agent now) means no command: the vehicle keeps
        its speed. ``None`` is the same as all -1 (and the only input ``controller="idm"`` accepts,
        besides all -1). Returns the :class:`~pamerge.state.SlotState` (also kept in
        :attr:`last_state`); ``agents`` is updated as :meth:`step` does.
        """
        self._check_running("step_slots")
        return self._step(slot_actions(actions, self.scenario, self.controller))

    def _step(self, actions: np.ndarray | None) -> SlotState:
        """:meth:`step_slots` after its checks: ``actions`` is a checked ``(N,)`` slot array or None."""
        accel = self._accelerations(actions)
        self._arrived[:] = (
            False  # arrivals over every simulation step this call makes (see _advance)
        )
        terms, collisions = self._advance(accel)
        reward = self._reward  # r(t) of that one simulation step
        if collisions == 0 and self.t < self.scenario.max_steps:
            t = self.t
            collisions = self._advance_while_empty(terms)
            if self.t != t:  # fast-forwarded: the terms now add up several steps
                reward = None
        self._observe()
        collided = collisions > 0
        if collided or self.t >= self.scenario.max_steps:
            self.agents = []
        else:  # arrived vehicles leave; the episode is over once nobody is left and nobody is to come
            self._finished |= self._arrived
            made, mask = self._agents_made
            key = self.alive.tobytes()
            # The list made here holds exactly the alive slots: while they are the same, it stays.
            if made is not self.agents or key != mask:
                alive, slot = self.alive.tolist(), self._slot  # (N,) python bools
                stay = [a for a in self.agents if alive[slot[a]]]  # PettingZoo order: order
                staying = set(stay)  # of appearance
                self.agents = stay + [a for a in self._alive_names() if a not in staying]
                self._agents_made = (self.agents, key)
        terminated, truncated = episode_end(
            collided, self.t >= self.scenario.max_steps, not self.agents
        )
        return self._transition(
            terms, collisions, terminated=bool(terminated), truncated=bool(truncated), reward=reward
        )

    def actions_from_slots(self, per_slot: np.ndarray) -> dict[str, int]:
        """The actions dict for ``env.agents`` from an ``(N,)`` array indexed by slot (learning code's layout)."""
        return {a: int(per_slot[self._slot[a]]) for a in self.agents}

    def slot(self, agent: str) -> int:
        """The fixed slot (index in ``0..N-1``) of ``agent``."""
        try:
            return self._slot[agent]
        except (KeyError, TypeError):  # TypeError: an unhashable name
            raise ValueError(
                f"unknown agent {short(agent)}; agents are {self.possible_agents[0]}.."
                f"{self.possible_agents[-1]}"
            ) from None

    def agent_name(self, slot: int) -> str | None:
        """The agent in ``slot`` (as the ints in ``infos``: ``front``, ``opposite``); None for -1 (no vehicle)."""
        if (
            isinstance(slot, (bool, np.bool_))
            or not isinstance(slot, (int, np.integer))
            or not -1 <= slot < len(self.possible_agents)
        ):
            raise ValueError(
                f"slot = {slot!r} is invalid: must be an integer in [-1, {len(self.possible_agents)})"
            )
        return None if slot == NONE else self.possible_agents[slot]

    def neighbour_names(self, agent: str) -> tuple[str | None, str | None]:
        """``(front, opposite)`` of ``agent`` now, as agent names (None where there is none)."""
        if agent not in self._slot:
            raise ValueError(
                f"unknown agent {agent!r}; agents are {self.possible_agents[0]}..{self.possible_agents[-1]}"
            )
        i = self._slot[agent]
        return self.agent_name(int(self.front[i])), self.agent_name(int(self.opposite[i]))

    def state(self) -> np.ndarray:
        """The mixer's global state: all N slots' information states, concatenated (zeros when absent)."""
        return self.obs_array.reshape(-1).copy()

    def lane_shapes(self) -> dict[str, np.ndarray]:
        """Centre lines of all lanes, ``{lane_id: (P, 2) array of x, y}`` in m (for drawing and recording)."""
        return self.sim.lane_shapes()

    def render(
        self,
        width: int = 1000,
        height: int = 150,
        scaling: float = 2.5,
        centre: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """The traffic now, drawn by the simulator: an ``(height, width, 3)`` uint8 RGB image.

        Only a :class:`~pamerge.sim.Drawable` simulator draws (the highway-env backends, with
        highway-env's own graphics; ``render_mode == "rgb_array"``). ``scaling`` is px per m and
        ``centre`` the SUMO-frame point (m) in the middle of the image (default: the middle of the
        highway, one lane below lane 0). Headless: set ``SDL_VIDEODRIVER=dummy``.
        :func:`pamerge.frames.episode_frames` draws a whole episode.
        """
        if not isinstance(self.sim, Drawable):
            raise ValueError(
                f"backend {self.backend!r} cannot be drawn by highway-env: use 'highway' or "
                f"'highway-native' (SUMO draws in sumo-gui: gui=True)"
            )
        return self.sim.render(width, height, scaling, centre)

    def close(self) -> None:
        """Stop the simulator and remove its temporary files."""
        self.sim.close()

    def reseed(self, seed: int) -> None:
        """Restart the stream of scenarios that unseeded resets draw from ``seed`` (any integer in
        ``[0, 2**64)``), without starting an episode; the scenarios drawn are training ones."""
        seed = check_seed(seed, "seed")
        self.stream_seed, self._seeds = seed, seed_stream(seed)

    def episode_metrics(self) -> dict[str, float]:
        """The running episode's metrics (see :class:`pamerge.metrics.EpisodeMetrics`)."""
        return self.metrics.as_dict()

    # -- internals ---------------------------------------------------------------------------------
    def _reset_args(self, seed: Any, options: Any) -> tuple[int, list[VehicleSpec] | None]:
        """Check ``reset``'s arguments without changing any state; the episode seed and hand-built vehicles."""
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(
                f"options = {short(options)} is invalid: must be None or a dict, "
                f"e.g. {{'vehicles': [VehicleSpec, ...]}}"
            )
        options = dict(options or {})
        unknown = sorted(set(options) - {"vehicles"}, key=str)
        if (
            unknown
        ):  # a warning, not an error: PettingZoo's API test passes an arbitrary options dict
            warnings.warn(
                f"reset options {unknown} are unknown and ignored; the only option is 'vehicles'",
                stacklevel=3,
            )
        vehicles = (
            check_vehicles(self.scenario, options["vehicles"])
            if options.get("vehicles") is not None
            else None
        )
        # The stream changes last, so that a refused reset does not advance or restart it.
        if seed is None:
            return stream_seed(self._seeds), vehicles
        seed = check_seed(seed, "seed")
        self.stream_seed, self._seeds = seed, seed_stream(seed)
        return seed, vehicles

    def _start_failed(self, stream: tuple, err: BaseException) -> None:
        """After the simulator failed to start an episode: every field as it was before ``reset`` (the
        scenario stream included: ``stream`` is what ``reset`` saved), the simulator stopped (it may
        hold a half-loaded episode) and stepping refused, since the old episode's simulation is gone."""
        self.stream_seed, self._seeds, state = stream
        self._seeds.bit_generator.state = state
        try:
            self.sim.close()
        except Exception:  # pragma: no cover - the start's own error is the one to report
            pass
        text = " ".join(str(err).split())[:200]
        self._failed_start = f"{type(err).__name__}: {text}" if text else type(err).__name__

    def _check_running(self, call: str) -> None:
        if self._failed_start is not None:
            raise RuntimeError(
                f"the last reset() failed ({self._failed_start}); the episode before it cannot go "
                f"on (its simulation was stopped): call reset()"
            )
        if self.episode_seed is None:
            raise RuntimeError(f"call reset() before {call}()")
        if not self.agents:
            raise RuntimeError("episode over: call reset()")

    def _warn_if_over_at_reset(self) -> None:
        if not self.agents:
            first = min((v.depart for v in self.vehicles), default=float("nan"))
            warnings.warn(
                f"the episode is over at reset(): no vehicle entered the network within max_steps = "
                f"{self.scenario.max_steps} steps ({self.scenario.max_steps * self.scenario.step_length:g} s; "
                f"first departure at {first:g} s); step() will raise. Raise ScenarioConfig.max_steps",
                RuntimeWarning,
                stacklevel=3,
            )

    def _accelerations(self, actions: np.ndarray | None) -> dict[int, float]:
        """Commanded accelerations of the agents in the network, by slot (no command: keep the speed)."""
        agents = self.agents
        if actions is None or not agents:
            return {}
        dt, v_max, keep = self.scenario.step_length, self.scenario.v_max, self._keep_speed
        table, index, speed = self._acc_list, actions.tolist(), self.snapshot.v.tolist()
        accel = {}
        for i in self._agent_slots().tolist():
            k = index[i]
            a = table[k if k >= 0 else keep]  # m/s^2
            # clipped so the speed stays in [0, v_max]: ndarray.clip's comparisons, in this order
            # (the same floats, signed zeros included)
            low, high = -speed[i] / dt, (v_max - speed[i]) / dt
            a = a if a > low else low
            accel[i] = a if a < high else high
        return accel

    def _advance(self, accel: dict[int, float], hooks: bool = True) -> tuple[dict[str, float], int]:
        """One simulation step: its reward terms and its number of collisions."""
        snap = self.sim.step(accel)
        self.snapshot = snap
        if hooks:
            for hook in self.snapshot_hooks:
                hook(snap)
        self._push(snap)
        self.t += 1
        cfg = self.scenario
        # Every vehicle is driven by the policy, or by the IDM (agents None); the sums are computed once,
        # for the reward and the metrics. metrics.waiting_time: the episode's waiting before this step
        # (the "cumulative" waiting reading).
        sums = self._step_sums(snap, cfg.v_min, cfg.v_desired)
        terms = reward_terms(
            snap, None, cfg, self.weights, waited=self.metrics.waiting_time, sums=sums
        )
        self._reward = total_reward(terms)
        self.metrics.add(snap, terms, self._reward, sums)
        self.alive = snap.present & ~self._finished
        self._seen |= snap.present
        if sums.arrived:
            self._seen |= snap.arrived
            self._arrived |= snap.arrived
        return terms, snap.n_collisions

    def _advance_while_empty(self, terms: dict[str, float], hooks: bool = True) -> int:
        """Step with no actions while nobody is in the network but vehicles are still to come; adds the
        steps' reward terms into ``terms`` and returns their collisions."""
        collisions, n = 0, self.scenario.n_vehicles
        while (
            not _count(self.alive) and _count(self._seen) < n and self.t < self.scenario.max_steps
        ):
            more, collisions = self._advance({}, hooks)
            for k, val in more.items():
                terms[k] += val
            if collisions > 0:
                break
        return collisions

    def _transition(
        self,
        terms: dict[str, float],
        collisions: int,
        *,
        terminated: bool,
        truncated: bool,
        reward: float | None = None,
    ) -> SlotState:
        """The SlotState of now, kept in ``last_state``; ``reward``: ``total_reward(terms)`` if the
        caller has it."""
        tr = SlotState(
            t=self.t,
            frame=self.history.data[:, -1].copy(),
            front=self.front,
            opposite=self.opposite,
            alive=self.alive.copy(),
            obs=self.obs_array,
            reward=total_reward(terms) if reward is None else reward,
            terms=terms,
            collisions=int(collisions),
            arrived=self._arrived.copy(),
            terminated=bool(terminated),
            truncated=bool(truncated),
            snapshot=self.snapshot,
            agents=tuple(self.agents),
            slots=self._agent_slots().copy(),
        )  # its own array, as every field of a SlotState
        self.last_state = tr
        return tr

    def _agent_slots(self) -> np.ndarray:
        """``(K,)`` int64 slots of ``self.agents``, in order; rebuilt only when the agents change (shared:
        do not modify)."""
        key = tuple(self.agents)
        if key != self._agents_key:
            self._agents_key = key
            self._agents_slots = np.fromiter(map(self._slot.__getitem__, key), np.int64, len(key))
        return self._agents_slots

    def _alive_names(self) -> list[str]:
        """The agents in the alive slots, in slot order (a new list; kept until the mask changes)."""
        key = self.alive.tobytes()
        if key != self._alive_cache[0]:
            names = self.possible_agents
            self._alive_cache = (key, [names[i] for i in np.flatnonzero(self.alive).tolist()])
        return list(self._alive_cache[1])

    def _observe(self) -> None:
        self.front, self.opposite = self._neighbours(self.snapshot, self.scenario.merge_position)
        self.obs_array = self._states(self.front, self.opposite)

    def _obs_dict(self, keys: list[str]) -> dict[str, np.ndarray]:
        obs = self.obs_array.copy()  # one copy per step; each agent gets a row of it
        return {a: obs[self._slot[a]] for a in keys}

    def _zero_terms(self) -> dict[str, float]:
        return dict.fromkeys(TERMS, 0.0)

    def _info_dict(self, keys: list[str], terms: dict[str, float]) -> dict[str, dict]:
        """Numbers only: slots (-1 for none), the alive flag and the terms, one flat dict per agent."""
        named = {k: float(terms[t]) for k, t in zip(_INFO_TERMS, TERMS)}
        alive = set(self.agents)
        # (N,) python ints, one conversion per step; neighbours() gives absent slots none (-1)
        front, opposite = self.front.tolist(), self.opposite.tolist()
        # every agent's dict: a copy of one with the keys in order, its four own values set
        base = {"slot": NONE, "front": NONE, "opposite": NONE, "alive": False, **named}
        out = {}
        for a in keys:
            i = self._slot[a]
            out[a] = info = base.copy()
            info["slot"], info["front"], info["opposite"] = i, front[i], opposite[i]
            info["alive"] = a in alive
        return out

    def _padded_step(
        self,
        keys: list[str],
        r: float,
        terminated: dict[str, bool],
        truncated: dict[str, bool],
        terms: dict[str, float],
        collided: bool,
    ) -> tuple[dict, dict, dict, dict, dict]:
        """``step``'s dicts for every possible agent (``pad_absent=True``); see the module docstring."""
        term, trunc = dict(terminated), dict(truncated)
        # An absent agent has left before this step (every such exit is an arrival) or not departed yet.
        gone_term, gone_trunc = episode_end(
            collided, self.t >= self.scenario.max_steps, not self.agents, self._finished
        )
        gone_term, gone_trunc = gone_term.tolist(), gone_trunc.tolist()  # (N,) python bools
        for a in self.possible_agents:
            if a in term:
                continue
            i = self._slot[a]
            term[a], trunc[a] = gone_term[i], gone_trunc[i]
            if term[a] or trunc[a]:
                self._finished[i] = True
        order = list(self.possible_agents)
        obs = self._obs_dict(keys)
        zero = np.zeros(self.scenario.obs_dim, dtype=np.float32)
        obs = {a: obs[a] if a in obs else zero.copy() for a in order}
        return (
            obs,
            dict.fromkeys(order, r),
            {a: term[a] for a in order},
            {a: trunc[a] for a in order},
            self._info_dict(order, terms),
        )
