"""Policies that drive a :class:`~pamerge.env.MergeEnv`: learned (PA-QMIX, VQMIX), IDM and random.

A policy has a ``name``, the env ``controller`` it needs (``"rl"``: it sends actions; ``"idm"``: SUMO or
highway-env drives) and ``act(env) -> {agent: action}``. Learned policies act greedily (ε = 0) on each
agent's own information state only: the mixer is not needed at execution (paper, IGM).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pamerge.checkpoint import ALGOS, load_checkpoint
from pamerge.config import Preset
from pamerge.env import MergeEnv
from pamerge.nn import AgentQNetwork

__all__ = ["Policy", "QMIXPolicy", "IDMPolicy", "RandomPolicy", "load_policy", "make_policy", "POLICY_NAMES"]

POLICY_NAMES = (*ALGOS, "idm", "random")


class Policy(Protocol):
    """What evaluation and recording need from a policy."""

    name: str
    controller: str

    def act(self, env: MergeEnv) -> dict[str, int]:
        """Actions for ``env.agents`` now."""
        ...


class QMIXPolicy:
    """Greedy decentralised execution of a trained utility network."""

    controller = "rl"

    def __init__(self, agent: AgentQNetwork, name: str, preset: Preset) -> None:
        self.agent, self.name, self.preset = agent.eval(), name, preset
        self.last_q: np.ndarray | None = None      # (N, A) values of the last call, for recordings

    @torch.no_grad()
    def act(self, env: MergeEnv) -> dict[str, int]:
        """argmax_a Q_i(o_i, a) for every agent in the network."""
        if env.scenario.window != self.agent.window:
            raise ValueError(f"the policy was trained with w = {self.agent.window} but the env has "
                             f"w = {env.scenario.window}")
        self.last_q = self.agent(torch.from_numpy(env.obs_array)).numpy()   # (N, A)
        best = self.last_q.argmax(-1)
        return env.actions_from_slots(best)


class IDMPolicy:
    """The baseline: the simulator's IDM drives every vehicle (``controller="idm"``)."""

    name = "idm"
    controller = "idm"

    def act(self, env: MergeEnv) -> dict[str, int]:
        """No actions: the simulator drives."""
        return {}


class RandomPolicy:
    """Uniformly random accelerations, seeded."""

    name = "random"
    controller = "rl"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, env: MergeEnv) -> dict[str, int]:
        """A uniform action for every agent."""
        n = env.scenario.n_actions
        return {a: int(self.rng.integers(0, n)) for a in env.agents}


def load_policy(path: Path | str) -> QMIXPolicy:
    """A greedy policy from a ``policy.pt`` or ``checkpoint.pt`` (clear errors for bad files)."""
    data = load_checkpoint(path)
    preset = Preset.from_dict(data["preset"])
    sc = preset.scenario
    agent = AgentQNetwork(preset.model, sc.window, sc.n_actions, attention=data["algo"] == "pa-qmix")
    try:
        agent.load_state_dict(data["agent"])
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path}: the weights do not fit a {data['algo']} network of its own preset "
                         f"({str(err).splitlines()[0]})") from None
    return QMIXPolicy(agent, data["algo"], preset)


def make_policy(name: str, checkpoint: Path | str | None = None, seed: int = 0) -> Policy:
    """Resolve a policy name from the command line (the one place names become objects)."""
    if name not in POLICY_NAMES:
        raise ValueError(f"policy = {name!r} is invalid: choose one of {list(POLICY_NAMES)}")
    if name == "idm":
        return IDMPolicy()
    if name == "random":
        return RandomPolicy(seed)
    if checkpoint is None:
        raise ValueError(f"policy {name!r} needs a checkpoint (--checkpoint PATH)")
    policy = load_policy(checkpoint)
    if policy.name != name:
        raise ValueError(f"checkpoint {checkpoint} holds a {policy.name} policy, not {name}")
    return policy
