"""Collecting one episode for a recording: :class:`EpisodeTrace` and :func:`trace_episode`.

The episode runs through :func:`pamerge.runner.rollout`; the trace keeps, per state and per decision,
everything :mod:`pamerge.record.writer` sends to rerun (see :mod:`pamerge.record` for the layout).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pamerge.analysis import ENCODERS
from pamerge.config import ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.observation import NONE
from pamerge.policies import Policy, QMIXPolicy
from pamerge.reward import TERMS
from pamerge.runner import rollout
from pamerge.safety import ShieldedPolicy
from pamerge.scenario import agent_name
from pamerge.seeds import check_seed
from pamerge.state import SlotState

__all__ = [
    "ENCODERS",
    "HEAD_DIMS",
    "EpisodeTrace",
    "check_output",
    "check_policy",
    "check_fits",
    "check_focus",
    "trace_episode",
]

HEAD_DIMS = ("head", "query", "key")


def check_output(out: Path | str) -> Path:
    """Check that a recording can be written to ``out`` (a ``.rrd`` file in a writable folder), before
    any episode runs; creates missing parent folders. Raises ``ValueError`` naming the path."""
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"out = {str(out)!r} is invalid: a rerun recording file must end in .rrd")
    if out.is_dir():
        raise ValueError(f"out = {str(out)!r} is a directory; give a file name ending in .rrd")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".probe", dir=out.parent)
    except OSError as err:
        blocker = next((p for p in out.parents if p.exists()), None)
        why = (
            f"{blocker} is not a folder"
            if blocker is not None and not blocker.is_dir()
            else err.strerror or err
        )
        raise ValueError(f"out = {str(out)!r}: cannot write there ({why})") from None
    os.close(fd)
    os.unlink(probe)
    return out


@dataclass
class EpisodeTrace:
    """Everything a recording shows of one episode; ``K`` steps, ``N`` slots, ``A`` actions.

    Arrays over states have ``K + 1`` rows (state 0 is the one ``reset`` returns); arrays over
    decisions and rewards have ``K`` (decision ``k`` is taken in state ``k``, reward ``k`` is that of
    the transition ``k -> k + 1``).
    """

    policy: str
    seed: int
    scenario: ScenarioConfig
    names: list[str]
    """Agent names by slot, ``(N,)``."""
    ramp: np.ndarray
    """``(N,)`` bool: the vehicle enters on the merge road."""
    lanes: dict[str, np.ndarray]
    """Lane centre lines ``{lane_id: (P, 2)}``, m, simulator frame."""
    time: np.ndarray
    """``(K+1,)`` simulation time, s."""
    present: np.ndarray
    """``(K+1, N)`` bool: in the network."""
    centre: np.ndarray
    """``(K+1, N, 2)`` vehicle centre, m, simulator frame."""
    speed: np.ndarray
    """``(K+1, N)`` m/s."""
    collided: np.ndarray
    """``(K+1, N)`` bool: took part in a collision at or before this state."""
    front: np.ndarray
    """``(K+1, N)`` int: slot of f(i), or -1."""
    opposite: np.ndarray
    """``(K+1, N)`` int: slot of o(i), or -1."""
    alive: np.ndarray
    """``(K+1, N)`` bool: ``env.agents`` in this state (the last row is all False)."""
    action: np.ndarray
    """``(K, N)`` int: the chosen action index, -1 for none (IDM, or not an agent)."""
    terms: np.ndarray
    """``(K, len(TERMS))`` the weighted reward terms."""
    reward: np.ndarray
    """``(K,)`` r(t)."""
    q: np.ndarray | None = None
    """``(K, N, A)`` float32 Q-values, or None for policies without them."""
    attention: dict[str, np.ndarray] | None = None
    """``{"front"|"opposite": (K, N, H, T, T)}`` float32 attention weights, or None."""
    wanted: np.ndarray | None = None
    """``(K, N)`` int: under the safety shield (:mod:`pamerge.safety`), the action the policy chose before
    the shield (``action`` is the one applied; they differ where it stepped in), or None without it."""
    fallback: np.ndarray | None = None
    """``(K, N)`` bool: under the shield, no action was safe and the strongest braking was applied."""
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """K, the number of ``env.step`` calls."""
        return len(self.reward)

    @property
    def agents(self) -> list[str]:
        """Agents that took at least one decision (were in ``env.agents``)."""
        return [self.names[i] for i in np.flatnonzero(self.alive.any(0))]

    @property
    def vehicles(self) -> list[str]:
        """Vehicles that were in the network at some state."""
        return [self.names[i] for i in np.flatnonzero(self.present.any(0))]

    def default_focus(self) -> str | None:
        """The agent the layout shows by default: the one on the road longest (most decisions), so its
        panels are filled for most of the episode; ties go to ramp agents (they merge), then to the one
        that more often had a front or opposite vehicle to attend to. None if nobody decided."""
        if not self.alive.any():
            return None
        decisions = self.alive.sum(0).astype(float)  # (N,)
        seen = (self.alive & ((self.front != NONE) | (self.opposite != NONE))).sum(0)  # (N,)
        big = len(self.time) + 1.0  # > any count: a lexicographic score (decisions, ramp, seen)
        score = decisions * big * 2 + self.ramp * big + seen
        return self.names[int(np.argmax(np.where(self.alive.any(0), score, -1)))]

    def decision_span(self, agent: str) -> tuple[int, int]:
        """``(first, last)`` state rows in which ``agent`` decided (``ValueError`` if it never did)."""
        if agent not in self.names:
            raise ValueError(
                f"agent = {agent!r} is invalid: agents are {self.names[0]}..{self.names[-1]}"
            )
        rows = np.flatnonzero(self.alive[:, self.names.index(agent)])
        if not rows.size:
            raise ValueError(
                f"agent {agent} never decided in this {self.policy} episode (seed {self.seed})"
            )
        return int(rows[0]), int(rows[-1])


def trace_episode(policy: Policy, env: MergeEnv, seed: int) -> EpisodeTrace:
    """Run one episode of ``policy`` on scenario ``seed`` and collect what a recording shows."""
    seed = check_seed(seed)
    check_policy(policy, env)
    cfg = env.scenario
    names = list(env.possible_agents)
    rows: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "time",
            "present",
            "centre",
            "speed",
            "collided",
            "front",
            "opposite",
            "alive",
            "action",
            "terms",
            "q",
            "front_att",
            "opposite_att",
            "wanted",
            "fallback",
        )
    }
    hit = np.zeros(len(names), dtype=bool)

    def observe(state: SlotState) -> None:
        snap = state.snapshot
        hit[:] |= snap.collided
        heading = np.radians(snap.angle)
        centre = np.stack(
            [
                snap.x - 0.5 * cfg.vehicle_length * np.cos(heading),
                snap.y - 0.5 * cfg.vehicle_length * np.sin(heading),
            ],
            -1,
        )  # (N, 2) m
        for key, value in (
            ("time", snap.time),
            ("present", snap.present.copy()),
            ("centre", centre),
            ("speed", snap.v.copy()),
            ("collided", hit.copy()),
            ("front", state.front.copy()),
            ("opposite", state.opposite.copy()),
            ("alive", state.acting),
        ):
            rows[key].append(np.asarray(value))

    for step in rollout(env, policy, seed):
        if not rows["time"]:
            observe(step.state)
        rows["action"].append(
            np.full(len(names), -1) if step.actions is None else step.actions.copy()
        )
        q, att = step.decision.q, step.decision.attention
        wanted = getattr(step.decision, "wanted", None)  # a ShieldedDecision's (pamerge.safety)
        if wanted is not None:
            rows["wanted"].append(np.asarray(wanted).copy())
            rows["fallback"].append(np.asarray(step.decision.fallback).copy())
        if q is not None:
            rows["q"].append(np.asarray(q, dtype=np.float32))
        if att is not None:
            for enc in ENCODERS:
                rows[f"{enc}_att"].append(np.asarray(att[enc]))  # (N, H, T, T), fresh per decision
        rows["terms"].append(np.array([step.next.terms[t] for t in TERMS]))
        observe(step.next)
    if not rows["time"]:  # the episode was over at reset
        observe(env.last_state)
    k = len(rows["action"])
    stack = {key: np.stack(v) if v else None for key, v in rows.items()}
    return EpisodeTrace(
        policy=policy.name,
        seed=seed,
        scenario=cfg,
        names=names,
        ramp=np.array([v.route == "M" for v in env.vehicles]),
        lanes=env.lane_shapes(),
        time=stack["time"],
        present=stack["present"],
        centre=stack["centre"],
        speed=stack["speed"],
        collided=stack["collided"],
        front=stack["front"],
        opposite=stack["opposite"],
        alive=stack["alive"],
        action=stack["action"] if k else np.zeros((0, len(names)), int),
        terms=stack["terms"] if k else np.zeros((0, len(TERMS))),
        reward=stack["terms"].sum(1) if k else np.zeros(0),
        q=stack["q"] if stack["q"] is not None and len(stack["q"]) == k else None,
        attention=(
            {enc: stack[f"{enc}_att"] for enc in ENCODERS}
            if stack["front_att"] is not None
            else None
        ),
        wanted=stack["wanted"]
        if stack["wanted"] is not None and len(stack["wanted"]) == k
        else None,
        fallback=(
            stack["fallback"]
            if stack["fallback"] is not None and len(stack["fallback"]) == k
            else None
        ),
        metrics=env.episode_metrics(),
    )


def check_policy(policy: Policy, env: MergeEnv) -> None:
    """``ValueError`` unless ``policy`` can drive ``env`` (controller, and a learned policy's window/actions)."""
    if policy.controller != env.controller:
        raise ValueError(
            f"policy {policy.name!r} needs MergeEnv(controller={policy.controller!r}), "
            f"the env has controller={env.controller!r}"
        )
    inner = policy.policy if isinstance(policy, ShieldedPolicy) else policy
    if isinstance(inner, QMIXPolicy):
        check_fits(inner, env.scenario)


def check_fits(policy: QMIXPolicy, cfg: ScenarioConfig) -> None:
    """``ValueError`` unless the learned ``policy`` was trained with the window and actions of ``cfg``."""
    if policy.agent.window != cfg.window or policy.agent.n_actions != cfg.n_actions:
        raise ValueError(
            f"the {policy.name} policy was trained with w = {policy.agent.window} and "
            f"{policy.agent.n_actions} actions; the scenario has w = {cfg.window} and "
            f"{cfg.n_actions} actions: record it on its own preset"
        )


def check_focus(focus_agent: str | None, n: int) -> None:
    """``ValueError`` unless ``focus_agent`` is None or one of the ``n`` agent names."""
    names = [agent_name(i) for i in range(n)]
    if focus_agent is not None and focus_agent not in names:
        raise ValueError(
            f"focus_agent = {focus_agent!r} is invalid: agents are {names[0]}..{names[-1]}"
        )
