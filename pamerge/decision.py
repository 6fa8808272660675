"""What a policy is and what it returns: the :class:`Policy` protocol and its :class:`Decision`.

A policy has a ``name``, the env ``controller`` it needs (``"rl"``: it sends actions; ``"idm"``: the
simulator drives every vehicle) and ``act(state)``, which returns what it decided in the slot-indexed
:class:`~pamerge.state.SlotState` ``state``: a :class:`Decision` holding the ``(N,)`` action indices
(-1 = no command; ``None`` when the simulator drives) and, where the policy has them, its Q-values and
attention weights. Recordings and training logs read those from the decision, so a policy needs no
attribute that is set as a side effect of acting.

A policy that has nothing but actions to report may return the ``(N,)`` array itself (or ``None``):
:meth:`Decision.of` reads it as ``Decision(actions)``. The smallest policy is therefore::

    class KeepSpeed:
        name, controller = "keep-speed", "rl"

        def act(self, state):
            return np.where(state.acting, 4, -1)      # action 4 = 0 m/s^2 for every agent

:func:`pamerge.runner.rollout` runs an episode with any policy; :mod:`pamerge.policies` has the learned
ones, the IDM baselines and the random one. This module needs numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from pamerge.config import ScenarioConfig
    from pamerge.state import SlotState

__all__ = ["Decision", "Policy"]


@dataclass(frozen=True, eq=False)
class Decision:
    """What a policy decided in one state; ``N`` slots, ``A`` actions, ``H`` heads, ``T = w + 1`` steps."""

    actions: np.ndarray | None
    """``(N,)`` int64 action index per slot (-1: none), or None when the simulator drives (IDM)."""
    q: np.ndarray | None = None
    """``(N, A)`` the Q-values the actions were chosen from, or None for a policy without them."""
    attention: Mapping[str, np.ndarray] | None = None
    """``{"front": (N, H, T, T), "opposite": (N, H, T, T)}`` attention weights [head, query, key] of the
    two encoders, or None (VQMIX, baselines)."""

    def __post_init__(self) -> None:
        # Arrays are kept as given (no copy); anything else (a list, a CPU tensor) becomes numpy. The
        # policies that act every step hand over numpy arrays, so a decision costs a type check per field.
        a, q, att = self.actions, self.q, self.attention
        if a is not None and not (isinstance(a, np.ndarray) and a.dtype == np.int64):
            object.__setattr__(self, "actions", np.asarray(a, dtype=np.int64))
        if q is not None and not isinstance(q, np.ndarray):
            object.__setattr__(self, "q", np.asarray(q))
        if att is not None and not all(isinstance(v, np.ndarray) for v in att.values()):
            object.__setattr__(self, "attention", {k: np.asarray(v) for k, v in att.items()})

    @classmethod
    def of(cls, answer: object) -> Decision:
        """A policy's ``act`` answer as a :class:`Decision`: a bare ``(N,)`` array or ``None`` is
        ``Decision(answer)``."""
        return answer if isinstance(answer, Decision) else cls(answer)  # type: ignore[arg-type]


class Policy(Protocol):
    """What :func:`pamerge.runner.rollout`, evaluation and recording need from a policy.

    ``rollout`` uses ``controller`` and ``act``; evaluation and recording also ``name`` and, through
    :func:`pamerge.policies.env_for`, ``scenario`` where the policy has it (a policy without it drives
    the evaluation's scenario unchanged).
    """

    name: str
    """Shown in results and recordings, e.g. ``"pa-qmix"`` or ``"idm"``."""
    controller: str
    """``"rl"`` (it sends actions) or ``"idm"`` (the simulator drives every vehicle)."""

    def act(self, state: SlotState) -> Decision:
        """What to do in ``state``: actions for the slots in ``state.agents`` (others ignored)."""
        ...

    def scenario(self, cfg: ScenarioConfig) -> ScenarioConfig:
        """The scenario this policy's env runs, given the evaluation's ``cfg``."""
        ...
