"""The learning maths of QMIX (paper eqs. (6) and (7)), as small pure functions, plus
:class:`QMixLearner`, which owns the networks, their target copies and the optimiser.

* target ``y(m) = r(m) + γ (1 - done(m)) max_{a'} Q_tot(o'(m), a'; θ⁻)`` -- by the IGM property the
  joint max is each agent's own max, mixed by the target mixer;
* loss ``L(θ) = 1/B Σ_m (y(m) - Q_tot(o(m), a(m); θ))²``;
* ε-greedy with ``ε_e = max(ε_min, ε_0 · decay^e)`` for episode ``e``; targets copied every K episodes.

Two settling options beside the paper's (``TrainConfig``): a Huber TD loss (``td_loss = "huber"``) and a
target refresh counted in updates (``target_update_updates``), which :meth:`QMixLearner.update` does
itself (:func:`target_update_due` is then never due).

Each update also keeps its statistics (:data:`UPDATE_STATS`: TD error, ``Q_tot`` and its target, the
batch's largest ``|Q_tot|``, gradient norm, whether it was clipped, the sampled transitions' age), from
tensors the update has anyway and with one synchronisation per update (the loss's);
:meth:`QMixLearner.take_stats` hands over those of the updates since the last call, per episode, for
``metrics.csv`` (:func:`pamerge.run_folder.with_updates`).

Absent agents are masked everywhere: they take no action, their Q is excluded from the mixer, and
they contribute nothing to the max over next actions.

Choices the paper leaves open (documented in TrainConfig): episode ends by time limit bootstrap (only
a collision or the last vehicle leaving is terminal), optional double-Q targets, gradient-norm
clipping, and a reward scale.

Two ways to the same loss: :meth:`QMixLearner.reference_loss` writes it plainly (each network's
``forward`` on all ``(B, N)`` slots); :meth:`QMixLearner.loss`, which training uses, gathers the alive
agents' rows once and runs the networks' cheaper :meth:`~pamerge.nn.AgentQNetwork.values` on them
(optionally compiled, ``TrainConfig.compile``). They agree up to float rounding (``tests/test_qmix.py``).
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pamerge.config import ModelConfig, ScenarioConfig, TrainConfig
from pamerge.decision import Decision
from pamerge.nn import AgentQNetwork, QMixer
from pamerge.replay import Batch
from pamerge.safety import Shield, ShieldStats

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
    "CompiledValues",
    "UPDATE_STATS",
]

UPDATE_STATS = ("td_error", "q_tot", "q_target", "q_tot_max", "grad_norm", "clipped", "replay_age")
"""What :meth:`QMixLearner.update` keeps of each update, in this order (means over the batch ``B``):
``td_error`` = mean ``|y - Q_tot|`` in loss units (rewards x ``reward_scale``); ``q_tot`` = mean online
``Q_tot(s, a)`` of the sampled transitions; ``q_target`` = mean TD target ``y``; ``q_tot_max`` = the
largest ``|Q_tot(s, a)|`` of the batch (not a mean: a few transitions whose value runs away show here
first); ``grad_norm`` = the
gradient's global L2 norm before clipping; ``clipped`` = 1 if clipping scaled it down, else 0;
``replay_age`` = mean age of the sampled transitions in episodes, counted back from the newest episode
in the replay (NaN for a batch without :attr:`Batch.age <pamerge.replay.Batch.age>`)."""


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
    """True after episode ``episode`` (0-based) when the target networks are to be refreshed; never with
    ``cfg.target_update_updates`` (then :meth:`QMixLearner.update` refreshes them, counting updates)."""
    if cfg.target_update_updates > 0:
        return False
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


def qmix_loss(q_tot: Tensor, target: Tensor, kind: str = "mse", delta: float = 1.0) -> Tensor:
    """The TD loss over the batch (``(B,)`` -> scalar); the target carries no gradient.

    ``kind="mse"``: the mean squared TD error (the paper's eq. (7)); ``"huber"``: the mean Huber loss of
    the TD error with threshold ``delta`` (``δ²/2`` below it, ``delta (|δ| - delta/2)`` above; torch's
    ``huber_loss``), whose gradient is bounded by ``delta`` per transition."""
    if kind == "huber":
        return torch.nn.functional.huber_loss(q_tot, target.detach(), delta=delta)
    return ((target.detach() - q_tot) ** 2).mean()


def chosen_q(q: Tensor, actions: Tensor) -> Tensor:
    """``Q_i(o_i, a_i)``: ``q (B, N, A)``, ``actions (B, N)`` -> ``(B, N)``."""
    return q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def greedy_q(
    q_target: Tensor, q_online: Tensor | None = None, allowed: Tensor | None = None
) -> Tensor:
    """``max_a Q_i`` per agent ``(B, N)``; with ``q_online`` the double-Q choice (online argmax).

    ``allowed`` ``(B, N, A)`` bool (the safety shield's actions, :mod:`pamerge.safety`) restricts the max
    and the argmax to those actions; a row allowing none counts as allowing all."""
    if allowed is not None:
        allowed = allowed | ~allowed.any(-1, keepdim=True)
        if q_online is None:
            return q_target.masked_fill(~allowed, -torch.inf).max(-1).values
        return chosen_q(q_target, q_online.masked_fill(~allowed, -torch.inf).argmax(-1))
    if q_online is None:
        return q_target.max(-1).values
    return chosen_q(q_target, q_online.argmax(-1))


def epsilon_greedy(
    q: np.ndarray,
    alive: np.ndarray,
    eps: float,
    rng: np.random.Generator,
    allowed: np.ndarray | None = None,
) -> np.ndarray:
    """Actions ``(N,)`` from values ``q (N, A)``: random with probability ``eps``, else greedy; -1 if absent.

    ``allowed`` ``(N, A)`` bool (the safety shield's actions, every row with at least one) restricts both:
    the greedy action is the best allowed one, a random one is drawn uniformly among the allowed."""
    n, a = q.shape
    if allowed is None:
        greedy = q.argmax(-1)
        explore = rng.random(n) < eps
        random = rng.integers(0, a, size=n)
    else:
        greedy = np.where(allowed, q, -np.inf).argmax(-1)
        explore = rng.random(n) < eps
        k = rng.integers(0, allowed.sum(-1))  # (N,) which allowed action, counted from the lowest
        random = (np.cumsum(allowed, -1) > k[:, None]).argmax(-1)
    return np.where(alive, np.where(explore, random, greedy), -1)


class EpsilonGreedyActor:
    """The exploring policy of training: :func:`epsilon_greedy` on the learner's online values.

    Set ``epsilon`` before each episode; ``rng`` is the run's generator (exploration draws come from it).
    With ``shield`` (a :class:`pamerge.safety.Shield`) both the greedy and the random choice are made
    among the actions it allows (:meth:`allowed`), and ``stats`` (a :class:`pamerge.safety.ShieldStats`,
    fresh from :meth:`begin_episode`) counts the decisions whose greedy action it ruled out (the
    intervention rate of the greedy policy under the shield) and its fallbacks.
    """

    name = "epsilon-greedy"
    controller = "rl"

    def __init__(
        self,
        learner: QMixLearner,
        rng: np.random.Generator,
        epsilon: float = 1.0,
        shield: Shield | None = None,
    ) -> None:
        self.learner, self.rng, self.epsilon = learner, rng, epsilon
        self.shield = shield
        self.stats = ShieldStats()
        self._cache: tuple[Any, np.ndarray, Any] | None = (
            None  # (state, allowed, check) of the last
        )

    def begin_episode(self) -> None:
        """Start a new episode's shield counts."""
        self.stats, self._cache = ShieldStats(), None

    def _checked(self, state: Any) -> tuple[np.ndarray, Any]:
        if self._cache is None or self._cache[0] is not state:  # each state is checked once
            check = self.shield.check(state.obs)
            self._cache = (state, self.shield.allowed_by(check), check)
        return self._cache[1], self._cache[2]

    def allowed(self, state: Any) -> np.ndarray:
        """``(N, A)`` bool: the actions the shield allows in ``state`` (all, without a shield)."""
        if self.shield is None:
            return np.ones((len(state.alive), self.learner.agent.n_actions), dtype=bool)
        return self._checked(state)[0]

    def masks(self, step: Any) -> dict[str, np.ndarray]:
        """The allowed actions of a :class:`~pamerge.runner.Step`'s two states, as keyword arguments of
        :meth:`ReplayBuffer.add_step <pamerge.replay.ReplayBuffer.add_step>` (none without a shield)."""
        if self.shield is None:
            return {}
        return {"allowed": self.allowed(step.state), "next_allowed": self.allowed(step.next)}

    def shield_row(self) -> dict[str, float]:
        """The episode's ``metrics.csv`` shield columns (:data:`pamerge.run_folder.SHIELD_COLUMNS`;
        none without a shield)."""
        if self.shield is None:
            return {}
        st = self.stats
        return {"shield_intervention_rate": st.intervention_rate, "shield_fallbacks": st.fallbacks}

    def act(self, state: Any) -> Decision:
        """``(N,)`` actions for ``state`` (a :class:`~pamerge.state.SlotState`), -1 where absent, with
        the online values ``(N, A)`` and attention they were chosen from."""
        q, att = self.learner.agent.decide_with_attention(torch.from_numpy(state.obs))
        q = q.numpy()  # (N, A), = learner.q_values(state.obs) bit for bit
        attention = None if att is None else {k: v.numpy() for k, v in att.items()}
        return self.choose(state, q, attention)

    def choose(
        self, state: Any, q: np.ndarray, attention: dict[str, np.ndarray] | None
    ) -> Decision:
        """:meth:`act` given the online values ``q`` ``(N, A)`` (and attention) of ``state``, computed
        elsewhere: batched acting (:mod:`pamerge.vector`) runs one forward for several envs' agents."""
        if self.shield is None:
            return Decision(epsilon_greedy(q, state.alive, self.epsilon, self.rng), q, attention)
        allowed, check = self._checked(state)
        actions = epsilon_greedy(q, state.alive, self.epsilon, self.rng, allowed)
        idx = np.flatnonzero(state.alive)
        ruled_out = ~allowed[idx, q[idx].argmax(-1)]  # the greedy action was unsafe
        self.stats.add(idx, ruled_out, check, getattr(state, "opposite", None))
        return Decision(actions, q, attention)


_MIN_ROWS = 2
"""Fewest agent rows :func:`_loss_inputs` hands on: a compiled network (:class:`CompiledValues`) has one
symbolic row count for every batch, and torch specialises counts of 0 and 1, so shorter lists get zero rows
aimed at a spare slot."""


def _alive_rows(obs: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The alive slots' rows ``(M, O)`` of ``obs`` ``(B, N, O)`` and their flat slot numbers ``b N + i``
    ``(M,)``; padded to :data:`_MIN_ROWS` with zero rows in slot ``B N`` (a spare one, dropped later)."""
    b, n, o = obs.shape
    slots = np.flatnonzero(alive)  # (M,)
    rows = obs.reshape(b * n, o)[slots]  # (M, O)
    if len(slots) < _MIN_ROWS:
        pad = _MIN_ROWS - len(slots)
        slots = np.concatenate([slots, np.full(pad, b * n, slots.dtype)])
        rows = np.concatenate([rows, np.zeros((pad, o), rows.dtype)])
    return rows, slots


def _loss_inputs(batch: Batch, reward_scale: float) -> tuple[Tensor, ...]:
    """``batch`` as the tensors :meth:`QMixLearner._loss` reads: the alive agents' rows ``(M, O)``, their
    actions ``(M,)`` and flat slot numbers ``(M,)`` (:func:`_alive_rows`); the next state's alive agents'
    rows and slots (``M'``); the global states ``(B, N O)``; the scaled rewards and the done flags ``(B,)``;
    and for a :class:`~pamerge.replay.MaskedBatch` the next state's allowed actions of those rows
    ``(M', A)`` (the safety shield's; every action allowed in a spare row), else nothing."""
    b, n, o = batch.obs.shape
    rows, slots = _alive_rows(batch.obs, batch.alive)
    next_rows, next_slots = _alive_rows(batch.next_obs, batch.next_alive)
    actions = np.append(np.maximum(batch.actions.reshape(-1), 0), 0)[slots]  # (M,), spare slot: 0
    allowed = getattr(batch, "next_allowed", None)  # (B, N, A) bool, a MaskedBatch's
    masks: tuple[Tensor, ...] = ()
    if allowed is not None:
        flat = np.concatenate([allowed.reshape(b * n, -1), np.ones((1, allowed.shape[-1]), bool)])
        masks = (torch.from_numpy(flat[next_slots]),)  # (M', A); slot B N: the spare row
    return (
        torch.from_numpy(rows),
        torch.from_numpy(actions.astype(np.int64)),
        torch.from_numpy(slots),
        torch.from_numpy(next_rows),
        torch.from_numpy(next_slots),
        torch.from_numpy(batch.obs.reshape(b, n * o)),
        torch.from_numpy(batch.next_obs.reshape(b, n * o)),
        torch.from_numpy(batch.reward * np.float32(reward_scale)),
        torch.from_numpy(batch.done),
        *masks,
    )


def _network_values(net: AgentQNetwork, rows: Tensor) -> Tensor:
    """``net.values(rows)``: the function :class:`CompiledValues` compiles."""
    return net.values(rows)


class CompiledValues:
    """:meth:`AgentQNetwork.values <pamerge.nn.AgentQNetwork.values>` through ``torch.compile``: each
    encoder's forward and backward as a few generated kernels instead of dozens of small operations.

    The row count is marked dynamic, so one graph serves every batch (no recompiling as the number of
    alive agents changes); torch builds one graph for the online network (with its backward) and one for
    the no-gradient calls. Where compiling fails or is unavailable it warns once and calls ``net.values``.
    The mixers stay eager: matrix products, which compiling does not speed up.
    """

    def __init__(self) -> None:
        self.compiled: Any = None
        self.failed = False

    def __call__(self, net: AgentQNetwork, rows: Tensor) -> Tensor:
        """``net.values(rows)`` (``(M, O) -> (M, A)``), compiled."""
        if self.failed:
            return net.values(rows)
        try:
            if self.compiled is None:
                self.compiled = torch.compile(_network_values)
            torch._dynamo.mark_dynamic(rows, 0)
            return self.compiled(net, rows)
        except Exception as err:
            self.fall_back(err)
            return net.values(rows)

    def fall_back(self, err: BaseException) -> None:
        """Run eagerly from now on, saying why once."""
        self.failed = True
        reason = (str(err).strip().splitlines() or [""])[0][:200]
        warnings.warn(
            f"torch.compile failed ({type(err).__name__}: {reason}); the update runs eagerly",
            RuntimeWarning,
            stacklevel=3,
        )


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
        # fused: AdamW's one-pass kernel, the per-parameter loop's arithmetic (equal up to float rounding,
        # checked in tests/test_qmix.py) in one pass over all parameters instead of one op per tensor and step.
        self.optimizer = torch.optim.AdamW(
            self.params, lr=train.lr, weight_decay=train.weight_decay, fused=True
        )
        # How the utility networks are evaluated in the loss: compiled (TrainConfig.compile) or eagerly.
        self._values: Any = CompiledValues() if train.compile else _network_values
        self.n_updates = (
            0  # gradient updates done (the refresh of target_update_updates counts them)
        )
        self._stats: list[
            tuple[float, ...]
        ] = []  # one UPDATE_STATS tuple per update since take_stats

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

    def reference_loss(self, batch: Batch, reward_scale: float = 1.0) -> Tensor:
        """The QMIX loss on ``batch`` written plainly, the definition :meth:`loss` is checked against
        (``tests/test_qmix.py``): every network through its ``forward`` on the ``(B, N)`` slots, absent
        slots' values set to 0 and masked in the mixers. The same number as :meth:`loss` up to float
        rounding, several times slower."""
        b = batch.obs.shape[0]
        obs, next_obs = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)  # (B, N, O)
        alive = torch.from_numpy(batch.alive)  # (B, N)
        next_alive = torch.from_numpy(batch.next_alive)  # (B, N)
        actions = torch.from_numpy(batch.actions).clamp(min=0)  # (B, N)

        def agent_q(net: AgentQNetwork, x: Tensor, mask: Tensor) -> Tensor:
            q = x.new_zeros((*x.shape[:-1], net.n_actions))  # (B, N, A), 0 where absent
            q[mask] = net(x[mask])  # (alive, O) -> (alive, A)
            return q

        q = chosen_q(agent_q(self.agent, obs, alive), actions)  # (B, N)
        q_tot = self.mixer(q, obs.reshape(b, -1), alive)  # (B,)
        with torch.no_grad():
            q_next_t = agent_q(self.target_agent, next_obs, next_alive)  # (B, N, A)
            q_next_o = (
                agent_q(self.agent, next_obs, next_alive) if self.train_cfg.double_q else None
            )
            allowed = getattr(batch, "next_allowed", None)  # a MaskedBatch's: the shield's actions
            allowed = None if allowed is None else torch.from_numpy(allowed)
            next_tot = self.target_mixer(
                greedy_q(q_next_t, q_next_o, allowed), next_obs.reshape(b, -1), next_alive
            )
            y = td_target(
                torch.from_numpy(batch.reward) * reward_scale,
                torch.from_numpy(batch.done),
                next_tot,
                self.train_cfg.gamma,
            )
        return self._td_loss(q_tot, y)

    def _td_loss(self, q_tot: Tensor, target: Tensor) -> Tensor:
        """The configured TD loss (``TrainConfig.td_loss``, :func:`qmix_loss`) of ``(B,)`` values."""
        tc = self.train_cfg
        return qmix_loss(q_tot, target, tc.td_loss, tc.huber_delta)

    def loss(self, batch: Batch, reward_scale: float = 1.0) -> Tensor:
        """The QMIX loss on ``batch`` (differentiable w.r.t. the online networks).

        The utility networks see the alive agents' rows only (``M`` of the ``B N`` slots, gathered once
        per batch) through :meth:`AgentQNetwork.values <pamerge.nn.AgentQNetwork.values>`; an absent
        slot gets ``Q_i = 0``, so it adds nothing to ``Q_tot`` nor to the max over next actions. Equal
        to :meth:`reference_loss` up to float rounding.
        """
        return self._loss(*_loss_inputs(batch, reward_scale))

    def values_and_targets(self, batch: Batch, reward_scale: float = 1.0) -> tuple[Tensor, Tensor]:
        """The online ``Q_tot(s, a)`` and the TD target ``y`` of ``batch``, ``(B,)`` each, without a
        gradient: what :meth:`loss` compares (``pamerge.diagnose.replay_values`` reads them)."""
        with torch.no_grad():
            return self._terms(*_loss_inputs(batch, reward_scale))

    def _loss(self, *inputs: Tensor) -> Tensor:
        """:meth:`loss` on tensors (see :func:`_loss_inputs` and :meth:`_terms`)."""
        return self._td_loss(*self._terms(*inputs))

    def _terms(
        self,
        rows: Tensor,
        actions: Tensor,
        slots: Tensor,
        next_rows: Tensor,
        next_slots: Tensor,
        state: Tensor,
        next_state: Tensor,
        reward: Tensor,
        done: Tensor,
        next_allowed: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The online ``Q_tot(s, a)`` ``(B,)`` (differentiable) and the TD target ``y`` ``(B,)`` (no
        gradient) of the tensors of :func:`_loss_inputs`; ``next_allowed`` ``(M', A)`` restricts the
        next state's max (and double-Q argmax) to the shield's actions."""
        b, n = state.shape[0], self.mixer.n_agents

        def slot_values(values: Tensor, where: Tensor) -> Tensor:
            """Per-row values ``(M,)`` into their slots ``(B, N)``, 0 elsewhere (slot ``B N`` is spare)."""
            return state.new_zeros(b * n + 1).index_put((where,), values)[: b * n].view(b, n)

        q = slot_values(chosen_q(self._values(self.agent, rows), actions), slots)  # (B, N)
        q_tot = self.mixer(q, state)  # (B,); absent agents are 0 already, so no mask
        with torch.no_grad():
            q_next_t = self._values(self.target_agent, next_rows)  # (M', A)
            q_next_o = self._values(self.agent, next_rows) if self.train_cfg.double_q else None
            next_q = slot_values(greedy_q(q_next_t, q_next_o, next_allowed), next_slots)  # (B, N)
            y = td_target(reward, done, self.target_mixer(next_q, next_state), self.train_cfg.gamma)
        return q_tot, y

    def update(self, batch: Batch, reward_scale: float = 1.0) -> float:
        """One AdamW step on ``batch``; returns the loss (NaN is returned, not raised).

        Keeps the update's :data:`UPDATE_STATS` (:meth:`take_stats`) and, with
        ``TrainConfig.target_update_updates``, refreshes the targets after every that many updates."""
        inputs = _loss_inputs(batch, reward_scale)
        age = getattr(batch, "age", None)  # (B,) episodes, set by ReplayBuffer.sample
        age_mean = float(np.mean(age)) if age is not None and len(age) else float("nan")
        if not isinstance(self._values, CompiledValues) or self._values.failed:
            return self._update(inputs, age_mean)
        try:  # a compiled backward is built at its first call, so compiling can fail here too
            return self._update(inputs, age_mean)
        except Exception as err:
            self._values.fall_back(err)
            return self._update(inputs, age_mean)

    def _update(self, inputs: tuple[Tensor, ...], age: float) -> float:
        q_tot, y = self._terms(*inputs)
        return self._step(self._td_loss(q_tot, y), (q_tot, y), age)

    def _step(
        self, loss: Tensor, terms: tuple[Tensor, Tensor] | None = None, age: float = float("nan")
    ) -> float:
        """Backpropagate ``loss``, clip, and step the optimiser; keep the update's statistics (those of
        ``Q_tot`` and ``y`` from ``terms``, ``(B,)`` each; NaN without); returns the loss."""
        if not torch.isfinite(loss):
            return float("nan")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for p in self.params:  # K's biases: a softmax ignores them, so their gradient is exactly 0
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        clip = self.train_cfg.grad_clip
        if clip > 0:  # the norm before clipping, which clip_grad_norm_ computes anyway
            norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        else:
            norm = torch.nn.utils.get_total_norm([p.grad for p in self.params])
        self.optimizer.step()
        with torch.no_grad():  # one tensor, so that reading the statistics is the loss's one sync
            parts = [loss.detach(), norm]
            if terms is not None:
                q_tot, y = terms
                parts += [(y - q_tot).abs().mean(), q_tot.mean(), y.mean(), q_tot.abs().max()]
            values = torch.stack(parts).tolist() + [float("nan")] * (6 - len(parts))
        value, grad, td, q, target, q_max = values
        # clip_grad_norm_ scales by max_norm / (norm + 1e-6) where that is below 1
        self._stats.append(
            (td, q, target, q_max, grad, float(clip > 0 and grad + 1e-6 > clip), age)
        )
        self.n_updates += 1
        every = self.train_cfg.target_update_updates
        if every > 0 and self.n_updates % every == 0:
            self.update_target()
        return value

    def take_stats(self) -> dict[str, float]:
        """The statistics of the updates since the last call, and clear them: ``lr`` (the learning
        rate now) and the mean of each of :data:`UPDATE_STATS` over those updates (``clipped``: the share
        of them clipped), NaN for none; the ``metrics.csv`` diagnostics
        (:data:`pamerge.run_folder.DIAGNOSTIC_COLUMNS`)."""
        means = np.mean(self._stats, axis=0) if self._stats else np.full(len(UPDATE_STATS), np.nan)
        self._stats = []
        lr = float(self.optimizer.param_groups[0]["lr"])
        return {"lr": lr, **{k: float(v) for k, v in zip(UPDATE_STATS, means)}}

    # -- (de)serialisation -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, dict]:
        """Everything needed to continue training exactly."""
        return {
            "agent": self.agent.state_dict(),
            "mixer": self.mixer.state_dict(),
            "target_agent": self.target_agent.state_dict(),
            "target_mixer": self.target_mixer.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.n_updates,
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
            self.n_updates = int(state.get("updates", 0))  # absent in checkpoints of older pamerge
        except (RuntimeError, KeyError) as err:
            raise ValueError(
                f"the checkpoint does not fit this configuration/algorithm: {err}"
            ) from None
