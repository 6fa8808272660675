"""Compact replay memory for QMIX: per-step kinematics, not per-agent observations.

An information state repeats its neighbours' histories, so storing observations would cost
``N * (4 + 8(w+1))`` floats per step (2,688 bytes in float16 at the paper's scale, too much for 1e6
transitions). Instead each *record* stores one simulation step's newest kinematic frame ``(N, 4)``,
the neighbour slots ``(N, 2)`` and the alive mask; the ``(w+1)``-step windows are rebuilt at sampling
time from the preceding records of the same episode. This is exact because ``MergeEnv`` only skips
simulation steps (fast-forwards) while no vehicle is in the network, when every frame is zero.

A record also carries the action taken from it and the reward and episode end that followed; the
transition ``j -> j+1`` is valid when both records belong to the same episode. See
:meth:`ReplayBuffer.bytes_per_transition` for the footprint (about 330 bytes at N = 16).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ReplayBuffer", "Batch", "build_observations"]


@dataclass
class Batch:
    """A sampled mini-batch; shapes use B = batch, N = agents."""

    obs: np.ndarray        # (B, N, obs_dim) float32
    actions: np.ndarray    # (B, N) int64
    alive: np.ndarray      # (B, N) bool: agents that acted
    reward: np.ndarray     # (B,) float32
    done: np.ndarray       # (B,) float32: 1 where the episode ended (no bootstrap)
    next_obs: np.ndarray   # (B, N, obs_dim) float32
    next_alive: np.ndarray  # (B, N) bool: agents still in the network after the step


def build_observations(kin: np.ndarray, valid: np.ndarray, front: np.ndarray, opposite: np.ndarray) -> np.ndarray:
    """Information states from kinematic windows.

    ``kin``: (B, T, N, 4) frames oldest first (row T-1 is now); ``valid``: (B, T) rows that exist;
    ``front``/``opposite``: (B, N) slots, -1 for none. Returns (B, N, 4 + 8T) float32, the layout of
    :func:`pamerge.observation.information_states`.
    """
    b, t, n, f = kin.shape
    kin = np.where(valid[:, :, None, None], kin, 0.0)
    own = kin[:, -1]                                                   # (B, N, F)
    bi = np.arange(b)[:, None]                                         # (B, 1)
    by_slot = kin.transpose(0, 2, 1, 3)                                # (B, N, T, F)
    fh = np.where((front >= 0)[..., None, None], by_slot[bi, np.maximum(front, 0)], 0.0)     # (B, N, T, F)
    oh = np.where((opposite >= 0)[..., None, None], by_slot[bi, np.maximum(opposite, 0)], 0.0)
    return np.concatenate([own, fh.reshape(b, n, t * f), oh.reshape(b, n, t * f)], axis=2).astype(np.float32)


class ReplayBuffer:
    """A ring of records (see the module docstring). ``capacity`` counts records ~ transitions."""

    FIELDS = ("kin", "nbr", "alive", "actions", "reward", "done", "time", "episode")

    def __init__(self, capacity: int, n_agents: int, window: int) -> None:
        if capacity < 2:
            raise ValueError(f"capacity = {capacity} is invalid: must be >= 2")
        self.capacity, self.n, self.window = capacity, n_agents, window
        self.kin = np.zeros((capacity, n_agents, 4), np.float32)      # newest frame, zeros when absent
        self.nbr = np.full((capacity, n_agents, 2), -1, np.int8)       # front, opposite slots
        self.alive = np.zeros((capacity, n_agents), bool)
        self.actions = np.zeros((capacity, n_agents), np.int8)         # action taken from this record
        self.reward = np.zeros(capacity, np.float32)                   # reward that followed
        self.done = np.zeros(capacity, bool)                           # the episode ended after it
        self.time = np.zeros(capacity, np.int32)                       # simulation step of the frame
        self.episode = np.full(capacity, -1, np.int32)                 # episode id, -1 = empty
        self.pos = 0      # next write index
        self.size = 0     # records held
        self._has_next = np.zeros(capacity, bool)                      # transition j -> j+1 is complete

    # -- writing -----------------------------------------------------------------------------------
    def add_record(self, episode: int, time: int, kin: np.ndarray, front: np.ndarray, opposite: np.ndarray,
                   alive: np.ndarray) -> int:
        """Store the state after a reset or a step; returns its index."""
        j = self.pos
        self.kin[j], self.alive[j], self.time[j], self.episode[j] = kin, alive, time, episode
        self.nbr[j, :, 0], self.nbr[j, :, 1] = front, opposite
        self.actions[j], self.reward[j], self.done[j] = 0, 0.0, False
        self._has_next[j] = False
        prev = (j - 1) % self.capacity
        if self.size and self.episode[prev] == episode:
            self._has_next[prev] = True
        self.pos = (j + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return j

    def set_outcome(self, index: int, actions: np.ndarray, reward: float, done: bool) -> None:
        """Attach to record ``index`` the joint action taken from it and what followed."""
        self.actions[index], self.reward[index], self.done[index] = actions, reward, done

    # -- reading -----------------------------------------------------------------------------------
    @property
    def n_transitions(self) -> int:
        """Complete transitions available for sampling."""
        return int(np.count_nonzero(self._has_next[: self.size]))

    def _windows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, T, N, 4) kinematic windows ending at records ``idx`` and their (B, T) validity."""
        t_len = self.window + 1
        back = (idx[:, None] - np.arange(t_len)[None, :]) % self.capacity       # (B, T) d records back
        offset = self.time[idx][:, None] - self.time[back]                       # (B, T) steps back in time
        ok = (self.episode[back] == self.episode[idx][:, None]) & (offset >= 0) & (offset < t_len)
        # A record d back may be older than the one written at idx - d + 1 only within one episode;
        # also reject records written after idx (ring wrap): their time would be larger (offset < 0).
        rows = np.where(ok, t_len - 1 - offset, 0)                               # (B, T) target row
        kin = np.zeros((len(idx), t_len, self.n, 4), np.float32)
        valid = np.zeros((len(idx), t_len), bool)
        bi = np.broadcast_to(np.arange(len(idx))[:, None], back.shape)
        kin[bi[ok], rows[ok]] = self.kin[back[ok]]
        valid[bi[ok], rows[ok]] = True
        return kin, valid

    def observations(self, idx: np.ndarray) -> np.ndarray:
        """(B, N, obs_dim) information states of records ``idx``, exactly as the env produced them."""
        kin, valid = self._windows(idx)
        return build_observations(kin, valid, self.nbr[idx, :, 0].astype(np.int64), self.nbr[idx, :, 1].astype(np.int64))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        candidates = np.flatnonzero(self._has_next[: self.size])
        if candidates.size == 0:
            raise ValueError("the replay holds no complete transition yet")
        idx = candidates[rng.integers(0, candidates.size, size=batch_size)]
        nxt = (idx + 1) % self.capacity
        return Batch(obs=self.observations(idx), actions=self.actions[idx].astype(np.int64), alive=self.alive[idx],
                     reward=self.reward[idx], done=self.done[idx].astype(np.float32),
                     next_obs=self.observations(nxt), next_alive=self.alive[nxt])

    # -- size and persistence ----------------------------------------------------------------------
    def bytes_per_transition(self) -> float:
        """Bytes of storage per record (= per transition)."""
        arrays = [getattr(self, k) for k in self.FIELDS] + [self._has_next]
        return sum(a.nbytes for a in arrays) / self.capacity

    def save(self, path: Path | str) -> None:
        """Write the buffer to ``path`` (an ``.npz``); use :func:`pamerge.train.atomic_write` for atomicity."""
        used = slice(0, self.size)
        np.savez(path, capacity=self.capacity, n=self.n, window=self.window, pos=self.pos, size=self.size,
                 has_next=self._has_next[used], **{k: getattr(self, k)[used] for k in self.FIELDS})

    @classmethod
    def load(cls, path: Path | str) -> "ReplayBuffer":
        """Inverse of :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            buf = cls(int(z["capacity"]), int(z["n"]), int(z["window"]))
            size = int(z["size"])
            for k in cls.FIELDS:
                getattr(buf, k)[:size] = z[k]
            buf._has_next[:size] = z["has_next"]
            buf.pos, buf.size = int(z["pos"]), size
        return buf
