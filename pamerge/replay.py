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
from typing import TYPE_CHECKING

import numpy as np

from pamerge.config import ACCELERATIONS, N_FEATURES
from pamerge.observation import information_states
from pamerge.state import SlotState

if TYPE_CHECKING:
    from pamerge.runner import Step

__all__ = ["ReplayBuffer", "Batch", "MaskedBatch", "index_dtype"]


@dataclass
class Batch:
    """A sampled mini-batch; shapes use B = batch, N = agents."""

    obs: np.ndarray  # (B, N, obs_dim) float32
    actions: np.ndarray  # (B, N) int64
    alive: np.ndarray  # (B, N) bool: agents that acted
    reward: np.ndarray  # (B,) float32
    done: np.ndarray  # (B,) float32: 1 where the episode ended (no bootstrap)
    next_obs: np.ndarray  # (B, N, obs_dim) float32
    next_alive: np.ndarray  # (B, N) bool: agents still in the network after the step

    # Not a field (a Batch built by hand needs none): (B,) int, episodes between each sampled transition
    # and the newest episode in the replay, set by ReplayBuffer.sample; QMixLearner.update logs its mean.
    age = None


@dataclass
class MaskedBatch(Batch):
    """A :class:`Batch` from a buffer with the safety shield's masks (``masks=True``)."""

    next_allowed: np.ndarray  # (B, N, A) bool: the actions the shield allows in the next state


def index_dtype(count: int) -> np.dtype:
    """The smallest signed integer type holding ``-1 .. count - 1`` (slot numbers, action indices)."""
    for dt in (np.int8, np.int16, np.int32):
        if count - 1 <= np.iinfo(dt).max:
            return np.dtype(dt)
    return np.dtype(np.int64)


class ReplayBuffer:
    """A ring of records (see the module docstring). ``capacity`` counts records ~ transitions."""

    FIELDS = ("kin", "nbr", "alive", "actions", "reward", "done", "time", "episode")

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        window: int,
        n_actions: int = len(ACCELERATIONS),
        *,
        masks: bool = False,
    ) -> None:
        if capacity < 2:
            raise ValueError(f"capacity = {capacity} is invalid: must be >= 2")
        self.capacity, self.n, self.window, self.n_actions = capacity, n_agents, window, n_actions
        self.masks = bool(masks)
        if self.masks:
            # The safety shield's allowed actions of each record's state, one bit per action
            # (np.packbits: ceil(A / 8) bytes per agent, 2 for 9 actions); all ones = no restriction.
            self.FIELDS = (*ReplayBuffer.FIELDS, "allowed")
            self.allowed = np.full((capacity, n_agents, (n_actions + 7) // 8), 255, np.uint8)
        self.kin = np.zeros(
            (capacity, n_agents, N_FEATURES), np.float32
        )  # newest frame, zeros when absent
        # Slots and actions in the smallest integer type that holds them (int8 up to 128 vehicles).
        self.nbr = np.full(
            (capacity, n_agents, 2), -1, index_dtype(n_agents)
        )  # front, opposite slots
        self.alive = np.zeros((capacity, n_agents), bool)
        self.actions = np.zeros(
            (capacity, n_agents), index_dtype(n_actions)
        )  # action taken from this record
        self.reward = np.zeros(capacity, np.float32)  # reward that followed
        self.done = np.zeros(capacity, bool)  # the episode ended after it
        self.time = np.zeros(capacity, np.int32)  # simulation step of the frame
        self.episode = np.full(capacity, -1, np.int32)  # episode id, -1 = empty
        self.pos = 0  # next write index
        self.size = 0  # records held
        self._has_next = np.zeros(capacity, bool)  # transition j -> j+1 is complete

    # -- writing -----------------------------------------------------------------------------------
    def add(self, episode: int, tr: SlotState, allowed: np.ndarray | None = None) -> int:
        """Store the state ``tr`` (after a reset or a step) of episode ``episode``; returns its index.
        ``allowed`` ``(N, A)`` bool: the shield's actions in it (a buffer with ``masks``; None: all)."""
        j = self.pos
        if self.masks:
            self.allowed[j] = 255 if allowed is None else np.packbits(allowed, axis=-1)
        self.kin[j], self.alive[j], self.time[j], self.episode[j] = (
            tr.frame,
            tr.alive,
            tr.t,
            episode,
        )
        self.nbr[j, :, 0], self.nbr[j, :, 1] = tr.front, tr.opposite
        self.actions[j], self.reward[j], self.done[j] = 0, 0.0, False
        self._has_next[j] = False
        prev = (j - 1) % self.capacity
        if self.size and self.episode[prev] == episode:
            self._has_next[prev] = True
        self.pos = (j + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return j

    def add_step(
        self,
        episode: int,
        step: Step,
        index: int = -1,
        *,
        allowed: np.ndarray | None = None,
        next_allowed: np.ndarray | None = None,
    ) -> int:
        """Store one :class:`pamerge.runner.Step`: its state (unless ``index`` already holds it; -1: not
        yet), the joint action and what followed (``done`` = the env's ``terminated``: no bootstrap), and
        the next state. Returns the next state's record index, to pass with the following step.
        ``allowed`` / ``next_allowed``: the shield's ``(N, A)`` actions in the two states (see :meth:`add`)."""
        if index < 0:
            index = self.add(episode, step.state, allowed)
        self.set_outcome(index, np.maximum(step.actions, 0), step.next.reward, step.next.terminated)
        return self.add(episode, step.next, next_allowed)

    def set_outcome(self, index: int, actions: np.ndarray, reward: float, done: bool) -> None:
        """Attach to record ``index`` the joint action taken from it and what followed."""
        self.actions[index], self.reward[index], self.done[index] = actions, reward, done

    def records(self) -> dict[str, np.ndarray]:
        """The records held, oldest first, as arrays (the fields and ``has_next``): what :meth:`extend`
        appends to another buffer. Two-process training (:mod:`pamerge.parallel`) sends each episode's
        records this way from the acting process to the learning one."""
        order = (self.pos - self.size + np.arange(self.size)) % self.capacity
        return {
            "has_next": self._has_next[order],
            **{k: getattr(self, k)[order] for k in self.FIELDS},
        }

    def extend(self, records: dict[str, np.ndarray]) -> None:
        """Append ``records`` (from :meth:`records` of a buffer holding whole episodes, none of them
        already here) as :meth:`add` would have written them one by one."""
        m = len(records["episode"])
        if m > self.capacity:
            raise ValueError(f"{m} records do not fit a buffer of capacity {self.capacity}")
        if m == 0:
            return
        idx = (self.pos + np.arange(m)) % self.capacity
        for k in self.FIELDS:
            getattr(self, k)[idx] = records[k]
        self._has_next[idx] = records["has_next"]
        self.pos = int((self.pos + m) % self.capacity)
        self.size = min(self.size + m, self.capacity)

    # -- reading -----------------------------------------------------------------------------------
    @property
    def n_transitions(self) -> int:
        """Complete transitions available for sampling."""
        return int(np.count_nonzero(self._has_next[: self.size]))

    def _windows(self, idx: np.ndarray) -> np.ndarray:
        """``(B, N, T, F)`` kinematic windows ending at records ``idx``; zeros where no record exists."""
        t_len = self.window + 1
        back = (idx[:, None] - np.arange(t_len)[None, :]) % self.capacity  # (B, T) d records back
        offset = self.time[idx][:, None] - self.time[back]  # (B, T) steps back in time
        ok = (self.episode[back] == self.episode[idx][:, None]) & (offset >= 0) & (offset < t_len)
        # A record d back may be older than the one written at idx - d + 1 only within one episode;
        # also reject records written after idx (ring wrap): their time would be larger (offset < 0).
        rows = np.where(ok, t_len - 1 - offset, 0)  # (B, T) target row
        kin = np.zeros((len(idx), self.n, t_len, N_FEATURES), np.float32)  # (B, N, T, F)
        bi = np.broadcast_to(np.arange(len(idx))[:, None], back.shape)
        kin[bi[ok], :, rows[ok]] = self.kin[back[ok]]  # (M, N, F) frames
        return kin

    def observations(self, idx: np.ndarray) -> np.ndarray:
        """(B, N, obs_dim) information states of records ``idx``, exactly as the env produced them."""
        nbr = self.nbr[idx].astype(np.int64)  # (B, N, 2)
        return information_states(self._windows(idx), nbr[..., 0], nbr[..., 1])

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement (a :class:`MaskedBatch` from a buffer
        with ``masks``)."""
        candidates = np.flatnonzero(self._has_next[: self.size])
        if candidates.size == 0:
            raise ValueError("the replay holds no complete transition yet")
        idx = candidates[rng.integers(0, candidates.size, size=batch_size)]
        nxt = (idx + 1) % self.capacity
        fields = dict(
            obs=self.observations(idx),
            actions=self.actions[idx].astype(np.int64),
            alive=self.alive[idx],
            reward=self.reward[idx],
            done=self.done[idx].astype(np.float32),
            next_obs=self.observations(nxt),
            next_alive=self.alive[nxt],
        )
        if self.masks:
            batch: Batch = MaskedBatch(**fields, next_allowed=self.allowed_actions(nxt))
        else:
            batch = Batch(**fields)
        batch.age = self.episode[(self.pos - 1) % self.capacity] - self.episode[idx]  # (B,)
        return batch

    def rewards(self) -> np.ndarray:
        """The rewards of the complete transitions held (those :meth:`sample` draws from), unscaled."""
        return self.reward[np.flatnonzero(self._has_next[: self.size])]

    def allowed_actions(self, idx: np.ndarray) -> np.ndarray:
        """``(B, N, A)`` bool: the shield's allowed actions stored with records ``idx`` (``masks`` only)."""
        return np.unpackbits(self.allowed[idx], axis=-1, count=self.n_actions).astype(bool)

    # -- size and persistence ----------------------------------------------------------------------
    @staticmethod
    def record_bytes(n_agents: int, n_actions: int = len(ACCELERATIONS)) -> int:
        """Bytes one record takes in a buffer of ``n_agents`` slots (the arrays of ``__init__``), so
        that a capacity can be checked against memory before anything is allocated."""
        slot, act = index_dtype(n_agents).itemsize, index_dtype(n_actions).itemsize
        # kin float32 (N, 4), nbr (N, 2), alive (N,), actions (N,); reward, done, time, episode,
        # _has_next per record
        return n_agents * (4 * N_FEATURES + 2 * slot + 1 + act) + 4 + 1 + 4 + 4 + 1

    def bytes_per_transition(self) -> float:
        """Bytes of storage per record (= per transition)."""
        arrays = [getattr(self, k) for k in self.FIELDS] + [self._has_next]
        return sum(a.nbytes for a in arrays) / self.capacity

    def save(self, path: Path | str) -> None:
        """Write the buffer to ``path`` (an ``.npz``); use :func:`pamerge.train.atomic_write` for atomicity."""
        used = slice(0, self.size)
        np.savez(
            path,
            capacity=self.capacity,
            n=self.n,
            window=self.window,
            n_actions=self.n_actions,
            pos=self.pos,
            size=self.size,
            has_next=self._has_next[used],
            **{k: getattr(self, k)[used] for k in self.FIELDS},
        )

    @classmethod
    def load(cls, path: Path | str) -> ReplayBuffer:
        """Inverse of :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            n_actions = int(z["n_actions"]) if "n_actions" in z.files else len(ACCELERATIONS)
            buf = cls(
                int(z["capacity"]),
                int(z["n"]),
                int(z["window"]),
                n_actions,
                masks="allowed" in z.files,
            )
            size = int(z["size"])
            for k in buf.FIELDS:
                getattr(buf, k)[:size] = z[k]
            buf._has_next[:size] = z["has_next"]
            buf.pos, buf.size = int(z["pos"]), size
        return buf
