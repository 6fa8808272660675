"""Policies that drive a :class:`~pamerge.env.MergeEnv`: learned (PA-QMIX, VQMIX), IDM and random.

A policy has a ``name``, the env ``controller`` it needs (``"rl"``: it sends actions; ``"idm"``: SUMO or
highway-env drives) and ``act(state) -> (N,) action indices`` from the slot-indexed
:class:`~pamerge.transition.Transition` it decides in (-1 = no command; ``None`` when the simulator
drives). :func:`pamerge.runner.rollout` runs an episode with one. Learned policies act greedily
(ε = 0) on each agent's own information state only: the mixer is not needed at execution (paper, IGM).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.checkpoint import load_checkpoint
from pamerge.config import ACCELERATIONS, Preset, obs_dim_for
from pamerge.nn import AgentQNetwork
from pamerge.transition import Transition

__all__ = ["Policy", "QMIXPolicy", "IDMPolicy", "RandomPolicy", "load_policy", "make_policy", "POLICY_NAMES"]

POLICY_NAMES = (*ALGOS, "idm", "random")


class Policy(Protocol):
    """What evaluation and recording need from a policy."""

    name: str
    controller: str

    def act(self, state: Transition) -> np.ndarray | None:
        """``(N,)`` action indices for the agents of ``state`` (-1: none), or None (IDM drives)."""
        ...


class QMIXPolicy:
    """Greedy decentralised execution of a trained utility network."""

    controller = "rl"

    def __init__(self, agent: AgentQNetwork, name: str, preset: Preset) -> None:
        self.agent, self.name, self.preset = agent.eval(), name, preset
        self.last_q: np.ndarray | None = None      # (N, A) values of the last call, for recordings

    @torch.no_grad()
    def act(self, state: Transition) -> np.ndarray:
        """argmax_a Q_i(o_i, a) for every agent in the network (-1 for the other slots)."""
        if state.obs.shape[-1] != obs_dim_for(self.agent.window):
            raise ValueError(f"the policy was trained with w = {self.agent.window} (information states of "
                             f"{obs_dim_for(self.agent.window)} numbers) but the env gives {state.obs.shape[-1]}")
        self.last_q = self.agent(torch.from_numpy(state.obs)).numpy()   # (N, A)
        return np.where(state.acting, self.last_q.argmax(-1), -1)


class IDMPolicy:
    """The baseline: the simulator's IDM drives every vehicle (``controller="idm"``)."""

    name = "idm"
    controller = "idm"

    def act(self, state: Transition) -> None:
        """No actions: the simulator drives."""
        return None


class RandomPolicy:
    """Uniformly random accelerations, seeded."""

    name = "random"
    controller = "rl"

    def __init__(self, seed: int = 0, n_actions: int = len(ACCELERATIONS)) -> None:
        self.rng = np.random.default_rng(seed)
        self.n_actions = n_actions

    def act(self, state: Transition) -> np.ndarray:
        """A uniform action for every agent (drawn in ``state.agents`` order)."""
        out = np.full(len(state.alive), -1, dtype=np.int64)
        out[state.slots] = self.rng.integers(0, self.n_actions, size=len(state.slots))
        return out


def load_policy(path: Path | str) -> QMIXPolicy:
    """A greedy policy from a ``policy.pt`` or ``checkpoint.pt`` (clear errors for bad files)."""
    data = load_checkpoint(path)
    preset = Preset.from_dict(data["preset"])
    sc = preset.scenario
    agent = AgentQNetwork(preset.model, sc.window, sc.n_actions, attention=get_algorithm(data["algo"]).attention)
    try:
        agent.load_state_dict(data["agent"])
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path}: the weights do not fit a {data['algo']} network of its own preset "
                         f"({str(err).splitlines()[0]})") from None
    return QMIXPolicy(agent, data["algo"], preset)


def make_policy(name: str, checkpoint: Path | str | None = None, seed: int = 0,
                n_actions: int = len(ACCELERATIONS)) -> Policy:
    """Resolve a policy name from the command line (the one place names become objects);
    ``seed`` and ``n_actions`` are the random policy's."""
    if name not in POLICY_NAMES:
        raise ValueError(f"policy = {name!r} is invalid: choose one of {list(POLICY_NAMES)}")
    if name == "idm":
        return IDMPolicy()
    if name == "random":
        return RandomPolicy(seed, n_actions)
    if checkpoint is None:
        raise ValueError(f"policy {name!r} needs a checkpoint (--checkpoint PATH)")
    policy = load_policy(checkpoint)
    if policy.name != name:
        raise ValueError(f"checkpoint {checkpoint} holds a {policy.name} policy, not {name}")
    return policy
