"""The learning maths of QMIX (paper eqs. (6) and (7)), as small pure functions, plus
:class:`QMixLearner`, which owns the networks, their target copies and the optimiser.

* target ``y(m) = r(m) + γ (1 - done(m)) max_{a'} Q_tot(o'(m), a'; θ⁻)`` -- by the IGM property the
  joint max is each agent's own max, mixed by the target mixer;
* loss ``L(θ) = 1/B Σ_m (y(m) - Q_tot(o(m), a(m); θ))²``;
* ε-greedy with ``ε_e = max(ε_min, ε_0 · decay^e)`` for episode ``e``; targets copied every K episodes.

Absent agents are masked everywhere: they take no action, their Q is excluded from the mixer, and
they contribute nothing to the max over next actions.

Choices the paper leaves open (documented in TrainConfig): episode ends by time limit bootstrap (only
a collision or the last vehicle leaving is terminal), optional double-Q targets, gradient-norm
clipping, and a reward scale.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pamerge.config import ModelConfig, ScenarioConfig, TrainConfig
from pamerge.decision import Decision
from pamerge.nn import AgentQNetwork, QMixer
from pamerge.replay import Batch

__all__ = [
    "epsilon",
    "learning_rate",
    "target_update_due",
    "update_due",
    "td_target",
    "qmix_loss",
    "chosen_q",
    "greedy_q",
    "epsilon_greedy",
    "EpsilonGreedyActor",
    "QMixLearner",
    "TrainingDiverged",
]


def epsilon(episode: int, cfg: TrainConfig) -> float:
    """Exploration probability of episode ``episode`` (0-based): ``max(eps_min, eps_start · eps_decay^e)``."""
    return max(cfg.eps_min, cfg.eps_start * cfg.eps_decay**episode)


def learning_rate(episode: int, cfg: TrainConfig, episodes: int | None = None) -> float:
    """Learning rate of episode ``episode`` (0-based) of a run of ``episodes`` (default ``cfg.episodes``):
    linear from ``lr`` at the first episode to ``lr · lr_decay_to`` at the last (constant when 1)."""
    if cfg.lr_decay_to == 1.0:
        return cfg.lr
    total = episodes if episodes is not None else cfg.episodes
    frac = min(1.0, episode / max(1, total - 1))
    return cfg.lr * (1.0 - (1.0 - cfg.lr_decay_to) * frac)


def target_update_due(episode: int, cfg: TrainConfig) -> bool:
    """True after episode ``episode`` (0-based) when the target networks are to be refreshed."""
    return (episode + 1) % cfg.target_update_episodes == 0


def update_due(step: int, stored: int, cfg: TrainConfig) -> bool:
    """True when a gradient update follows env step ``step`` (1-based, counted over the whole run):
    one every ``update_every`` steps, once the replay holds ``stored >= learning_starts`` (at least 1)
    transitions."""
    return step % cfg.update_every == 0 and stored >= max(cfg.learning_starts, 1)


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite (:meth:`QMixLearner.update` returns it); the last good
    checkpoint of the run is kept."""


def td_target(reward: Tensor, done: Tensor, next_q_tot: Tensor, gamma: float) -> Tensor:
    """``y = r + γ (1 - done) Q_tot'``; all ``(B,)``."""
    return reward + gamma * (1.0 - done) * next_q_tot


def qmix_loss(q_tot: Tensor, target: Tensor) -> Tensor:
    """Mean squared TD error over the batch; the target carries no gradient."""
    return ((target.detach() - q_tot) ** 2).mean()


def chosen_q(q: Tensor, actions: Tensor) -> Tensor:
    """``Q_i(o_i, a_i)``: ``q (B, N, A)``, ``actions (B, N)`` -> ``(B, N)``."""
    return q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def greedy_q(q_target: Tensor, q_online: Tensor | None = None) -> Tensor:
    """``max_a Q_i`` per agent ``(B, N)``; with ``q_online`` the double-Q choice (online argmax)."""
    if q_online is None:
        return q_target.max(-1).values
    return chosen_q(q_target, q_online.argmax(-1))


def epsilon_greedy(
    q: np.ndarray, alive: np.ndarray, eps: float, rng: np.random.Generator
) -> np.ndarray:
    """Actions ``(N,)`` from values ``q (N, A)``: random with probability ``eps``, else greedy; -1 if absent."""
    n, a = q.shape
    greedy = q.argmax(-1)
    explore = rng.random(n) < eps
    random = rng.integers(0, a, size=n)
    return np.where(alive, np.where(explore, random, greedy), -1)


class EpsilonGreedyActor:
    """The exploring policy of training: :func:`epsilon_greedy` on the learner's online values.

    Set ``epsilon`` before each episode; ``rng`` is the run's generator (exploration draws come from it).
    """

    name = "epsilon-greedy"
    controller = "rl"

    def __init__(
        self, learner: QMixLearner, rng: np.random.Generator, epsilon: float = 1.0
    ) -> None:
        self.learner, self.rng, self.epsilon = learner, rng, epsilon

    def act(self, state: Any) -> Decision:
        """``(N,)`` actions for ``state`` (a :class:`~pamerge.state.SlotState`), -1 where absent, with
        the online values ``(N, A)`` and attention they were chosen from."""
        q, att = self.learner.agent.decide_with_attention(torch.from_numpy(state.obs))
        q = q.numpy()  # (N, A), = learner.q_values(state.obs) bit for bit
        attention = None if att is None else {k: v.numpy() for k, v in att.items()}
        return Decision(epsilon_greedy(q, state.alive, self.epsilon, self.rng), q, attention)


class QMixLearner:
    """Online and target utility networks + mixers, the AdamW optimiser, and one update step."""

    def __init__(
        self, scenario: ScenarioConfig, model: ModelConfig, train: TrainConfig, *, attention: bool
    ) -> None:
        self.scenario, self.model, self.train_cfg = scenario, model, train
        n, obs_dim = scenario.n_vehicles, scenario.obs_dim
        self.agent = AgentQNetwork(model, scenario.window, scenario.n_actions, attention=attention)
        self.mixer = QMixer.from_config(model, n, n * obs_dim)
        self.target_agent = copy.deepcopy(self.agent).requires_grad_(False)
        self.target_mixer = copy.deepcopy(self.mixer).requires_grad_(False)
        self.params = [*self.agent.parameters(), *self.mixer.parameters()]
        # foreach: AdamW's multi-tensor step, the same arithmetic as the per-parameter loop (bit for bit, checked
        # in tests/test_qmix.py) in fewer, larger ops; torch picks it by default on GPUs only.
        self.optimizer = torch.optim.AdamW(
            self.params, lr=train.lr, weight_decay=train.weight_decay, foreach=True
        )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Online action values ``(N, obs_dim) -> (N, A)`` (also fills ``agent.last_attention``), through
        :meth:`AgentQNetwork.decide <pamerge.nn.AgentQNetwork.decide>`: the forward's numbers, faster."""
        return self.agent.decide(torch.from_numpy(obs)).numpy()

    def set_lr(self, lr: float) -> None:
        """Use learning rate ``lr`` (1/step) from the next update on."""
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def update_target(self) -> None:
        """θ⁻ <- θ."""
        self.target_agent.load_state_dict(self.agent.state_dict())
        self.target_mixer.load_state_dict(self.mixer.state_dict())

    @staticmethod
    def _agent_q(net: AgentQNetwork, obs: Tensor, alive: Tensor) -> Tensor:
        """``(B, N, A)`` values, computed for alive agents only (absent slots are 0 and masked later)."""
        q = obs.new_zeros((*obs.shape[:-1], net.n_actions))  # (B, N, A)
        q[alive] = net(obs[alive])  # (alive, O) -> (alive, A)
        return q

    def loss(self, batch: Batch, reward_scale: float = 1.0) -> Tensor:
        """The QMIX loss on ``batch`` (differentiable w.r.t. the online networks)."""
        b, n, _ = batch.obs.shape
        obs, next_obs = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)  # (B, N, O)
        alive, next_alive = (
            torch.from_numpy(batch.alive),
            torch.from_numpy(batch.next_alive),
        )  # (B, N)
        actions = torch.from_numpy(batch.actions).clamp(min=0)  # (B, N)
        q = chosen_q(self._agent_q(self.agent, obs, alive), actions)  # (B, N)
        q_tot = self.mixer(q, obs.reshape(b, -1), alive)  # (B,)
        with torch.no_grad():
            q_next_t = self._agent_q(self.target_agent, next_obs, next_alive)  # (B, N, A)
            q_next_o = (
                self._agent_q(self.agent, next_obs, next_alive) if self.train_cfg.double_q else None
            )
            next_tot = self.target_mixer(
                greedy_q(q_next_t, q_next_o), next_obs.reshape(b, -1), next_alive
            )
            y = td_target(
                torch.from_numpy(batch.reward) * reward_scale,
                torch.from_numpy(batch.done),
                next_tot,
                self.train_cfg.gamma,
            )
        return qmix_loss(q_tot, y)

    def update(self, batch: Batch, reward_scale: float = 1.0) -> float:
        """One AdamW step on ``batch``; returns the loss (NaN is returned, not raised)."""
        loss = self.loss(batch, reward_scale)
        if not torch.isfinite(loss):
            return float("nan")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.train_cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.train_cfg.grad_clip)
        self.optimizer.step()
        return float(loss.detach())

    # -- (de)serialisation -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, dict]:
        """Everything needed to continue training exactly."""
        return {
            "agent": self.agent.state_dict(),
            "mixer": self.mixer.state_dict(),
            "target_agent": self.target_agent.state_dict(),
            "target_mixer": self.target_mixer.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, dict]) -> None:
        """Inverse of :meth:`state_dict`; mismatching shapes raise ``ValueError``."""
        try:
            self.agent.load_state_dict(state["agent"])
            self.mixer.load_state_dict(state["mixer"])
            self.target_agent.load_state_dict(state.get("target_agent", state["agent"]))
            self.target_mixer.load_state_dict(state.get("target_mixer", state["mixer"]))
            if "optimizer" in state:
                self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, KeyError) as err:
            raise ValueError(
                f"the checkpoint does not fit this configuration/algorithm: {err}"
            ) from None
