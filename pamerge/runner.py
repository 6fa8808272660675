"""The one episode loop: reset, act, step, until the env says the episode is over.

Training, evaluation, recording, the benchmarks, the tests and the notebooks all run episodes through
:func:`rollout`, so there is one place where an episode starts, where a policy is asked what to do
and where the end is detected (by the env: :attr:`SlotState.done <pamerge.state.SlotState.done>`)::

    for step in rollout(env, policy, seed):
        step.state      # SlotState the decision was taken in (step.state.obs: (N, obs_dim))
        step.decision   # what the policy decided: .actions (N,), and .q / .attention if it has them
        step.actions    # = step.decision.actions: (N,) indices, -1 for none (None when IDM drives)
        step.next       # SlotState that followed: reward, terms, terminated, truncated, ...

A policy is anything with ``controller`` (``"rl"`` or ``"idm"``, the env's controller it needs) and
``act(state: SlotState) -> Decision`` (:class:`pamerge.decision.Policy`; a bare ``(N,)`` array or None
is read as ``Decision(actions)``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from pamerge.decision import Decision, Policy
from pamerge.env import MergeEnv
from pamerge.state import SlotState

__all__ = ["Actor", "Decision", "Policy", "Step", "rollout", "run_episode"]

Actor = Policy
"""The policy protocol under its former name here (kept for one release): :class:`pamerge.decision.Policy`."""


@dataclass(frozen=True, eq=False)
class Step:
    """One decision and its outcome: the transition ``state -> next``."""

    state: SlotState
    """Where the decision was taken."""
    decision: Decision
    """What the policy decided: the actions, and its Q-values and attention where it has them."""
    next: SlotState
    """What followed: the next state, the reward r(t) and its terms, the episode end."""

    @property
    def actions(self) -> np.ndarray | None:
        """``(N,)`` int64 action index per slot (-1: none), or None when the simulator drives (IDM)."""
        return self.decision.actions


def rollout(
    env: MergeEnv, policy: Policy, seed: int, *, options: dict[str, Any] | None = None
) -> Iterator[Step]:
    """Run one episode of ``policy`` on scenario ``seed`` and yield its steps in order.

    The episode ends when the env says so (``next.done``). ``options`` goes to ``env.reset``
    (e.g. ``{"vehicles": [...]}`` for hand-built scenarios). An episode whose vehicles all depart
    after ``max_steps`` yields nothing.
    """
    if policy.controller != env.controller:
        raise ValueError(
            f"policy {getattr(policy, 'name', policy)!r} needs MergeEnv(controller="
            f"{policy.controller!r}); the env has controller={env.controller!r}"
        )
    env.reset(seed=seed, options=options)
    state = env.last_state
    while not state.done:
        decision = Decision.of(policy.act(state))
        nxt = env.step_slots(decision.actions)
        yield Step(state, decision, nxt)
        state = nxt


def run_episode(
    env: MergeEnv,
    policy: Policy,
    seed: int,
    *,
    options: dict[str, Any] | None = None,
    on_step: Callable[[Step], None] | None = None,
) -> dict[str, float]:
    """Run one episode and return its metrics (:meth:`MergeEnv.episode_metrics`) plus
    ``collision_free`` (1.0 or 0.0) and ``seed``; ``on_step`` sees every :class:`Step`."""
    for step in rollout(env, policy, seed, options=options):
        if on_step is not None:
            on_step(step)
    m = env.episode_metrics()
    m["collision_free"] = float(m["collisions"] == 0)
    m["seed"] = seed
    return m
