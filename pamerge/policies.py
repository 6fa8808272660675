"""Policies that drive a :class:`~pamerge.env.MergeEnv`: learned (PA-QMIX, VQMIX), IDM baselines and random.

Every policy follows :class:`pamerge.decision.Policy` (re-exported here): a ``name``, the env
``controller`` it needs (``"rl"``: it sends actions; ``"idm"``: SUMO or highway-env drives),
``act(state) -> Decision`` from the slot-indexed :class:`~pamerge.state.SlotState` it decides in (the
``(N,)`` action indices, -1 = no command, ``None`` when the simulator drives; a learned policy adds its
Q-values and attention) and ``scenario(cfg)``, the scenario its env must run (the same ``cfg`` except for
``idm-fast``); :func:`env_for` builds that env. :func:`pamerge.runner.rollout` runs an episode with one.
Learned policies act greedily (ε = 0) on each agent's own information state only: the mixer is not
needed at execution (paper, IGM).

The three IDM baselines, named for what they model (all on the same scenarios as the learned policies):

* ``idm`` -- SUMO's stock IDM drives every vehicle (desired speed ``v_desired``). SUMO's junction model
  makes merge-road vehicles yield to the highway, so it cannot crash: a *safe* reference.
* ``idm-fast`` -- the same stock IDM with desired speed ``v_max``, the agents' speed cap: the same safe
  car-following, no longer slowed by a desired speed the agents do not have.
* ``idm-blind`` -- an IDM that does not see the merge conflict (:class:`BlindIDMPolicy`): the most
  plausible reading of the paper's IDM that "continues to have more frequent crashes".
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.checkpoint import load_checkpoint
from pamerge.config import (
    ACCELERATIONS,
    Preset,
    RewardWeights,
    ScenarioConfig,
    get_preset,
    obs_dim_for,
)
from pamerge.decision import Decision, Policy
from pamerge.env import MergeEnv
from pamerge.nn import AgentQNetwork
from pamerge.sim import IDM_PARAMS, DriverParams
from pamerge.state import SlotState

__all__ = [
    "Decision",
    "Policy",
    "QMIXPolicy",
    "IDMPolicy",
    "BlindIDMPolicy",
    "RandomPolicy",
    "load_policy",
    "make_policy",
    "resolve_policy",
    "env_for",
    "make_env",
    "idm_acceleration",
    "POLICY_NAMES",
    "BASELINES",
]

BASELINES = ("idm", "idm-blind", "idm-fast", "random")
"""The policies that need no checkpoint."""

POLICY_NAMES = (*ALGOS, *BASELINES)


class _SameScenario:
    def scenario(self, cfg: ScenarioConfig) -> ScenarioConfig:
        """``cfg`` itself: this policy drives the evaluation's scenario unchanged."""
        return cfg


class QMIXPolicy(_SameScenario):
    """Greedy decentralised execution of a trained utility network."""

    controller = "rl"

    def __init__(self, agent: AgentQNetwork, name: str, preset: Preset) -> None:
        self.agent, self.name, self.preset = agent.eval(), name, preset
        self.last_q: np.ndarray | None = None
        """``(N, A)`` values of the last call; kept for one release: read ``Decision.q`` instead."""

    @torch.no_grad()
    def act(self, state: SlotState) -> Decision:
        """argmax_a Q_i(o_i, a) for every agent in the network (-1 for the other slots), with the
        values ``(N, A)`` and the attention weights of the decision."""
        if state.obs.shape[-1] != obs_dim_for(self.agent.window):
            raise ValueError(
                f"the policy was trained with w = {self.agent.window} (information states of "
                f"{obs_dim_for(self.agent.window)} numbers) but the env gives {state.obs.shape[-1]}"
            )
        q, att = self.agent.decide_with_attention(torch.from_numpy(state.obs))
        self.last_q = q = q.numpy()  # (N, A), = agent(obs) bit for bit
        attention = None if att is None else {k: v.numpy() for k, v in att.items()}
        return Decision(np.where(state.acting, q.argmax(-1), -1), q, attention)


class IDMPolicy:
    """The stock baseline: the simulator's IDM drives every vehicle (``controller="idm"``).

    ``fast=False`` (``idm``): desired speed ``ScenarioConfig.idm_speed`` (default ``v_desired``);
    ``fast=True`` (``idm-fast``): desired speed ``v_max``, the speed the agents may reach.
    """

    controller = "idm"

    def __init__(self, fast: bool = False) -> None:
        self.fast = bool(fast)
        self.name = "idm-fast" if self.fast else "idm"

    def act(self, state: SlotState) -> Decision:
        """No actions: the simulator drives."""
        return Decision(None)

    def scenario(self, cfg: ScenarioConfig) -> ScenarioConfig:
        """``cfg``, for ``idm-fast`` with the IDM's desired speed raised to ``v_max``."""
        return dataclasses.replace(cfg, idm_desired_speed=cfg.v_max) if self.fast else cfg


def idm_acceleration(
    v: np.ndarray, gap: np.ndarray, v_front: np.ndarray, v0: float, p: DriverParams = IDM_PARAMS
) -> np.ndarray:
    """The IDM acceleration (Treiber et al. 2000), m/s^2, elementwise over ``(K,)`` arrays.

    ``a = accel [1 - (v/v0)^delta - (s*/gap)^2]``, ``s* = min_gap + max(0, v tau + v (v - v_front) /
    (2 sqrt(accel decel)))``; ``gap`` is the bumper gap to the front vehicle (m; ``inf`` for none, which
    leaves the free-road term), ``v0`` the desired speed (m/s). A gap at or below 0 gives ``-inf``.
    """
    free = 1.0 - (v / v0) ** p.delta
    s_star = p.min_gap + np.maximum(
        0.0, v * p.tau + v * (v - v_front) / (2.0 * np.sqrt(p.accel * p.decel))
    )
    with np.errstate(divide="ignore"):
        inter = np.where(np.isinf(gap), 0.0, (s_star / np.maximum(gap, 0.0)) ** 2)
    return p.accel * (free - inter)


class BlindIDMPolicy(_SameScenario):
    """``idm-blind``: an IDM that follows its front vehicle and does not see the merge conflict.

    How it is built: every agent's acceleration is the IDM formula (:func:`idm_acceleration`, with
    :data:`pamerge.sim.IDM_PARAMS`' accel, decel, tau, min_gap, delta and desired speed ``v_desired``,
    the numbers of SUMO's ``idm`` vType) computed from its own speed and its **front vehicle only**:
    the same ``front`` slot the learned agents see (``SlotState.front``), the gap being the distance
    between the two front bumpers in the frame (``SlotState.frame``) minus the vehicle length. It is
    sent through the agents' own interface (``controller="rl"``: SUMO's safe-speed checks and
    right-of-way are off for it, as for the agents) as the nearest action of the discrete action set,
    so it drives with exactly the agents' means and information, minus their opposite vehicle.

    Why it is the most plausible reading of the paper's crashing IDM: the paper reports that "IDM
    continues to have more frequent crashes", but SUMO's stock IDM (``idm``) cannot crash here, because
    SUMO's junction model makes merge-road vehicles yield. IDM itself is a pure car-following model: it
    knows the vehicle ahead and nothing about a stream merging in from the side. A merge-road IDM
    vehicle that only follows its front vehicle drives into the junction whatever comes along lane 0,
    and a lane-0 vehicle does not brake for a vehicle merging in front of it until it is its leader:
    car-following alone cannot resolve the merge conflict, which is what the paper's attention over
    the opposite vehicle is for (README, "Results", has how often it crashes).
    """

    name = "idm-blind"
    controller = "rl"

    def __init__(
        self, cfg: ScenarioConfig | None = None, params: DriverParams = IDM_PARAMS
    ) -> None:
        self.cfg = cfg or ScenarioConfig()
        self.params = params
        self._acc = np.asarray(self.cfg.accelerations, dtype=float)  # (A,) m/s^2

    def act(self, state: SlotState) -> Decision:
        """The action nearest to each agent's front-vehicle-only IDM acceleration (-1 for non-agents)."""
        cfg, frame, front = self.cfg, state.frame, state.front  # (N, 4), (N,)
        has_front = front >= 0
        f = np.where(has_front, front, 0)
        gap = (
            np.linalg.norm(frame[f, :2] - frame[:, :2], axis=1) - cfg.vehicle_length
        )  # (N,) m, bumper gap
        gap = np.where(has_front, gap, np.inf)
        v = frame[:, 2]  # (N,) m/s
        acc = idm_acceleration(
            v, gap, np.where(has_front, frame[f, 2], v), cfg.v_desired, self.params
        )
        nearest = np.argmin(np.abs(acc[:, None] - self._acc[None, :]), axis=1)  # (N,)
        return Decision(np.where(state.acting, nearest, -1))


class RandomPolicy(_SameScenario):
    """Uniformly random accelerations, seeded; per episode once :meth:`start_episode` is called."""

    name = "random"
    controller = "rl"

    def __init__(self, seed: int = 0, n_actions: int = len(ACCELERATIONS)) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.n_actions = n_actions

    def start_episode(self, scenario_seed: int) -> None:
        """Draw the coming episode's actions from ``(seed, scenario_seed)``, so they depend on the
        scenario alone, not on which process runs it or what ran before (evaluation calls this before
        every episode: its rows are the same for any number of workers)."""
        self.rng = np.random.default_rng([self.seed, scenario_seed])

    def act(self, state: SlotState) -> Decision:
        """A uniform action for every agent (drawn in ``state.agents`` order)."""
        out = np.full(len(state.alive), -1, dtype=np.int64)
        out[state.slots] = self.rng.integers(0, self.n_actions, size=len(state.slots))
        return Decision(out)


def load_policy(path: Path | str) -> QMIXPolicy:
    """A greedy policy from a ``policy.pt`` or ``checkpoint.pt`` (clear errors for bad files)."""
    data = load_checkpoint(path)
    preset = Preset.from_dict(data["preset"])
    sc = preset.scenario
    agent = AgentQNetwork(
        preset.model, sc.window, sc.n_actions, attention=get_algorithm(data["algo"]).attention
    )
    try:
        agent.load_state_dict(data["agent"])
    except RuntimeError as err:
        raise ValueError(
            f"checkpoint {path}: the weights do not fit a {data['algo']} network of its own preset "
            f"({str(err).splitlines()[0]})"
        ) from None
    return QMIXPolicy(agent, data["algo"], preset)


def make_policy(
    name: str,
    checkpoint: Path | str | None = None,
    seed: int = 0,
    n_actions: int = len(ACCELERATIONS),
    scenario: ScenarioConfig | None = None,
) -> Policy:
    """Resolve a policy name from the command line (the one place names become objects);
    ``seed`` and ``n_actions`` are the random policy's, ``scenario`` (default: ``ScenarioConfig()``)
    the one ``idm-blind`` drives in (its action set, vehicle length and desired speed)."""
    if name not in POLICY_NAMES:
        raise ValueError(f"policy = {name!r} is invalid: choose one of {list(POLICY_NAMES)}")
    if name in ("idm", "idm-fast"):
        return IDMPolicy(fast=name == "idm-fast")
    if name == "idm-blind":
        return BlindIDMPolicy(scenario)
    if name == "random":
        return RandomPolicy(seed, n_actions)
    if checkpoint is None:
        raise ValueError(f"policy {name!r} needs a checkpoint (--checkpoint PATH)")
    policy = load_policy(checkpoint)
    if policy.name != name:
        raise ValueError(f"checkpoint {checkpoint} holds a {policy.name} policy, not {name}")
    return policy


def resolve_policy(
    name: str,
    checkpoint: Path | str | None = None,
    preset: Preset | None = None,
    seed: int = 0,
) -> tuple[Policy, Preset]:
    """The policy a command line names and the preset its episodes run on (``pamerge record``).

    ``name="checkpoint"`` is the learned policy in ``checkpoint``, others are :func:`make_policy`'s. The
    preset is ``preset`` if given, else the checkpoint's (so that a baseline named beside a checkpoint
    drives comparable scenarios), else ``small``.
    """
    if name == "checkpoint":
        if checkpoint is None:
            raise ValueError(
                "--policy checkpoint needs --checkpoint PATH (or choose --policy idm or random)"
            )
        learned = load_policy(checkpoint)
        return learned, preset or learned.preset
    if preset is None and checkpoint is not None:
        preset = Preset.from_dict(load_checkpoint(checkpoint)["preset"])
    preset = preset or get_preset("small")
    sc = preset.scenario
    return make_policy(name, checkpoint, seed=seed, n_actions=sc.n_actions, scenario=sc), preset


def env_for(
    policy: Policy,
    scenario: ScenarioConfig,
    reward: RewardWeights | None = None,
    backend: str = "sumo",
    **kwargs: Any,
) -> MergeEnv:
    """The :class:`~pamerge.env.MergeEnv` ``policy`` runs in: its controller, on ``policy.scenario(scenario)``
    (``scenario`` itself for a policy without that method); ``kwargs`` go to ``MergeEnv``."""
    own = getattr(policy, "scenario", None)
    return MergeEnv(
        own(scenario) if own is not None else scenario,
        reward,
        backend,
        controller=policy.controller,
        **kwargs,
    )


make_env = env_for
""":func:`env_for` under its former name (kept for one release). :func:`pamerge.make_env` is the one
that builds an env from a backend and a preset name."""
