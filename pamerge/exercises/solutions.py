"""Reference solutions of the course exercises. Try each exercise before reading its solution here.

The checkers in the lesson modules compare answers with the library, not with these functions, and
the notebooks do not show them: ``tests/test_notebook_solutions.py`` pastes each one into its
notebook's stub cell (the function renamed to the stub's ``my_...`` name) and runs the notebook, as a
student who solved everything in place would. So each solution uses only what its notebook imports
(``math``, ``numpy as np``, ``torch`` and the ``pamerge`` names the lesson names) and calls the other
exercises of its lesson by their solution names here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from pamerge.config import RewardWeights, ScenarioConfig
from pamerge.exercises.training import TrainingRun
from pamerge.nn import QMixer
from pamerge.observation import neighbours
from pamerge.qmix import QMixLearner, epsilon, learning_rate, target_update_due
from pamerge.replay import Batch
from pamerge.runner import rollout
from pamerge.seeds import episode_seed
from pamerge.sim import Snapshot
from pamerge.stats import confidence_interval

__all__ = [
    "information_states",
    "velocity_term",
    "attention",
    "encoder",
    "s_prime",
    "q_tot",
    "reward_by_hand",
    "qmix_loss",
    "train_episode",
    "paired_difference",
    "received_weights",
    "decision_step",
    "window_normalise",
    "safe_distance",
]


# --- lesson 01 ---------------------------------------------------------------------------------------
def information_states(snaps: list[Snapshot], cfg: ScenarioConfig) -> np.ndarray:
    """``(N, 4 + 8 (w + 1))``: every slot's ``[own (x, y, v, a), vec(F), vec(O)]`` from ``snaps`` (oldest
    first, the last one is now)."""
    n, t = cfg.n_vehicles, cfg.window + 1
    frames = [np.stack([s.x, s.y, s.v, s.a], axis=1) * s.present[:, None] for s in snaps[-t:]]
    frames = [np.zeros((n, 4))] * (t - len(frames)) + frames  # missing oldest rows: zeros
    hist = np.stack(frames, axis=1)  # (N, T, 4), oldest row first
    front, opposite = neighbours(snaps[-1], cfg.merge_position)  # (N,) slots now, -1 for none
    rows = np.concatenate([hist, np.zeros((1, t, 4))])  # row N is "no vehicle": index -1 picks it
    return np.concatenate(
        [hist[:, -1], rows[front].reshape(n, -1), rows[opposite].reshape(n, -1)], axis=1
    )


def velocity_term(snap: Snapshot, cfg: ScenarioConfig, weights: RewardWeights) -> float:
    """``-c6 Σ_i |v_i - v_desired| / v_desired`` over the vehicles present."""
    v = snap.v[snap.present]
    return -weights.velocity * float(np.abs(v - cfg.v_desired).sum()) / cfg.v_desired


# --- lesson 02 ---------------------------------------------------------------------------------------
def attention(x: Tensor, w: dict[str, Tensor], n_heads: int) -> tuple[Tensor, Tensor]:
    """``(z (B, T, D), attn (B, H, T, T))`` from a ``MultiHeadAttention``'s weights, all heads at once."""
    B, T, D = x.shape
    d = D // n_heads

    def heads(name: str) -> Tensor:
        y = x @ w[name + ".weight"].T + w[name + ".bias"]  # (B, T, D)
        return y.reshape(B, T, n_heads, d).transpose(1, 2)  # (B, H, T, d)

    q, k, v = heads("q_proj"), heads("k_proj"), heads("v_proj")
    attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1)  # (B, H, T, T)
    z = (attn @ v).transpose(1, 2).reshape(B, T, D)  # heads side by side again: (B, T, D)
    return z @ w["out_proj.weight"].T + w["out_proj.bias"], attn


def encoder(hist: Tensor, w: dict[str, Tensor], n_heads: int) -> Tensor:
    """``E' (B, D)`` of histories ``(B, T, 4)``: LN -> embed -> MHA -> alpha -> LN(E + FFN(E))."""

    def layer_norm(y: Tensor, name: str) -> Tensor:
        mean = y.mean(-1, keepdim=True)
        var = y.var(-1, unbiased=False, keepdim=True)  # LayerNorm divides by n, not n - 1
        return (y - mean) / torch.sqrt(var + 1e-5) * w[name + ".weight"] + w[name + ".bias"]

    T = hist.shape[1]
    x = layer_norm(hist, "input_norm") @ w["embed.weight"].T + w["embed.bias"]  # (B, T, D)
    mha = {k[len("mha.") :]: v for k, v in w.items() if k.startswith("mha.")}
    z = attention(x, mha, n_heads)[0]  # (B, T, D)
    alpha = torch.softmax(torch.linspace(0.5, 1.0, T), dim=0)  # (T,), newest weighs most
    e = torch.einsum("btd,t->bd", z, alpha)  # E = Z^T alpha: (B, D)
    f = (
        torch.relu(e @ w["ffn.0.weight"].T + w["ffn.0.bias"]) @ w["ffn.2.weight"].T
        + w["ffn.2.bias"]
    )
    return layer_norm(e + f, "output_norm")  # (B, D)


def s_prime(obs: Tensor, w: dict[str, Tensor], window: int, n_heads: int) -> Tensor:
    """``S' = [own, E'_F, E'_O]`` ``(B, 4 + 2D)`` of information states ``(B, 4 + 8 (w + 1))``."""
    T = window + 1
    rows = obs.unflatten(-1, (1 + 2 * T, 4)) * w["feature_scale"]  # (B, 1 + 2T, 4), scaled
    own, front, opposite = rows[:, 0], rows[:, 1 : 1 + T], rows[:, 1 + T :]

    def part(prefix: str) -> dict[str, Tensor]:
        return {k[len(prefix) :]: v for k, v in w.items() if k.startswith(prefix)}

    e_f = encoder(front, part("front."), n_heads)  # (B, D)
    e_o = encoder(opposite, part("opposite."), n_heads)  # (B, D)
    return torch.cat([own, e_f, e_o], dim=-1)


# --- lesson 03 ---------------------------------------------------------------------------------------
def q_tot(q: Tensor, state: Tensor, mixer: QMixer, mask: Tensor) -> Tensor:
    """``Q_tot (B,)`` from the hypernetworks: ``w_2^T ELU(W_1^T (q · mask) + b_1) + V``."""
    if mixer.state_scale is not None:
        state = state * mixer.state_scale  # (B, S): the fixed feature scaling of every (x, y, v, a)
    q = q * mask.to(q.dtype)  # (B, N): absent agents add nothing
    w1 = mixer.hyper_w1(state).abs().reshape(-1, mixer.n_agents, mixer.embed_dim)  # (B, N, E) >= 0
    b1 = mixer.hyper_b1(state)  # (B, E)
    w2 = mixer.hyper_w2(state).abs()  # (B, E) >= 0
    v = mixer.hyper_v(state).squeeze(-1)  # (B,)
    hidden = torch.nn.functional.elu((q.unsqueeze(1) @ w1).squeeze(1) + b1)  # (B, E)
    return (hidden * w2).sum(-1) + v


# --- lesson 04 ---------------------------------------------------------------------------------------
def reward_by_hand() -> tuple[float, float]:
    """``(velocity, r(t))`` for 9 m/s alone on the highway and 21 m/s alone on the merge road."""
    velocity = -3.0 * (abs(9.0 - 15.0) + abs(21.0 - 15.0)) / 15.0  # -c6 Σ |v_i - v_d| / v_d
    return velocity, 0.5 * 9.0 + 0.9 * 21.0 + velocity  # c2 v_highway + c3 v_merging + velocity


# --- lesson 05 ---------------------------------------------------------------------------------------
def qmix_loss(batch: Batch, learner: QMixLearner, reward_scale: float) -> Tensor:
    """The masked QMIX loss with the paper's or the double-Q target (``learner.train_cfg.double_q``)."""
    cfg = learner.train_cfg
    B = batch.obs.shape[0]
    obs, next_obs = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)  # (B, N, O)
    alive, next_alive = torch.from_numpy(batch.alive), torch.from_numpy(batch.next_alive)  # (B, N)
    actions = torch.from_numpy(batch.actions)  # (B, N)
    q = learner.agent(obs).gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # (B, N) Q_i(o_i, a_i)
    q_tot = learner.mixer(q, obs.reshape(B, -1), alive)  # (B,)
    with torch.no_grad():  # the target carries no gradient
        q_next = learner.target_agent(next_obs)  # (B, N, A) target network
        if cfg.double_q:  # the online network picks the action, the target network values it
            pick = learner.agent(next_obs).argmax(-1, keepdim=True)  # (B, N, 1)
            best = q_next.gather(-1, pick).squeeze(-1)  # (B, N)
        else:  # the paper: max over the target network's own values
            best = q_next.max(-1).values  # (B, N)
        next_tot = learner.target_mixer(best, next_obs.reshape(B, -1), next_alive)  # (B,)
        reward = torch.from_numpy(batch.reward) * reward_scale
        y = reward + cfg.gamma * (1.0 - torch.from_numpy(batch.done)) * next_tot  # (B,)
    return ((y - q_tot) ** 2).mean()


def train_episode(run: TrainingRun, ep: int) -> list[float]:
    """One episode of ``pamerge.train``'s loop on ``run``; returns the losses of its updates."""
    tc = run.train
    run.actor.epsilon = epsilon(ep, tc)
    run.learner.set_lr(learning_rate(ep, tc, run.episodes))
    losses: list[float] = []
    j = -1  # the replay index of the current state (-1: not stored yet)
    for step in rollout(run.env, run.actor, episode_seed(run.seed, ep)):
        j = run.replay.add_step(ep, step, j)
        run.total_steps += 1
        ready = run.replay.n_transitions >= max(tc.learning_starts, 1)
        if run.total_steps % tc.update_every == 0 and ready:
            batch = run.replay.sample(tc.batch_size, run.rng)
            losses.append(run.learner.update(batch, tc.reward_scale))
    if target_update_due(ep, tc):
        run.learner.update_target()
    return losses


# --- lesson 06 ---------------------------------------------------------------------------------------
def paired_difference(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """Mean of ``a - b`` per scenario and its 95% t half-width."""
    return confidence_interval(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))


# --- lesson 07 ---------------------------------------------------------------------------------------
def received_weights(att: np.ndarray) -> np.ndarray:
    """``(M, H, T, T) -> (M, T)``: the weight each key receives, averaged over heads and queries."""
    return np.asarray(att).mean(axis=(1, 2))


# --- lesson 08 ---------------------------------------------------------------------------------------
def decision_step(x: float, v: float, a: float, dt: float, substeps: int) -> tuple[float, float]:
    """One decision of highway-env's kinematics: ``substeps`` explicit-Euler sub-steps of ``dt / substeps`` s."""
    h = dt / substeps  # s
    for _ in range(substeps):
        x += v * h  # moves at the speed the sub-step starts with (m)
        v += a * h  # then changes the speed (m/s)
    return x, v


# --- lesson 09 ---------------------------------------------------------------------------------------
def window_normalise(hist: Tensor, floor: float) -> Tensor:
    """Each feature of ``hist`` ``(B, T, F)`` standardised over the T steps: ``(h - mean) / sqrt(var + floor^2)``."""
    mean = hist.mean(dim=1, keepdim=True)  # (B, 1, F)
    var = hist.var(dim=1, unbiased=False, keepdim=True)  # (B, 1, F), the population variance
    return (hist - mean) / torch.sqrt(var + floor**2)  # (B, T, F)


# --- lesson 11 ---------------------------------------------------------------------------------------
def safe_distance(
    v: np.ndarray,
    v_lead: np.ndarray,
    accel: np.ndarray,
    dt: float,
    v_max: float,
    ego_decel: float,
    lead_decel: float,
) -> np.ndarray:
    """The shortest bumper gap (m) from which the ego, holding ``accel`` for one step and then braking at
    ``ego_decel``, stops behind a leader braking at ``lead_decel`` from now on (elementwise)."""
    v1 = np.clip(v + accel * dt, 0.0, v_max)  # m/s, the ego's speed after the reaction step
    reaction = dt * (v + v1) / 2.0  # m covered while reacting (the speed changes linearly)
    ego_brake = v1**2 / (2.0 * ego_decel)  # m to a stop from v1
    lead_brake = v_lead**2 / (2.0 * lead_decel)  # m the leader covers braking as hard as it can
    return reaction + ego_brake - lead_brake
