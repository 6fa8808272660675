"""Spatial partial attention: who each vehicle looks at, and its information state S_i(t).

Front vehicle f(i): the nearest vehicle ahead on i's own path. A merge-road vehicle's path runs
through the merge point onto highway lane 0, so before the merge its front vehicle is the next one on
the merge road, or, if none, the last one to have passed the merge point on lane 0.

Opposite vehicle o(i): only before the merge point, and only for the two streams that merge. For a
merge-road vehicle it is the lane-0 highway vehicle, not yet past the merge point, whose distance to the
merge point is closest to i's; for a lane-0 highway vehicle, the same on the merge road. Lane-1 vehicles
and vehicles past the merge have none.

Information state (paper eq. (10); F and O are eqs. (11)-(12)): ``S_i(t) = [S̄_i(t), vec(F_i(t)), vec(O_i(t))]`` with
``S̄ = (x, y, v, a)`` and F, O the neighbours' last w+1 kinematic states, oldest row first, row-major;
length ``4 + 8 (w + 1)``. Rows with no vehicle (none, or before it existed) are zeros.

Everything here is vectorised numpy over the N slots and knows nothing of the simulator.
"""

from __future__ import annotations

import numpy as np

from pamerge.config import N_FEATURES, obs_dim_for
from pamerge.sim import Snapshot

__all__ = ["NONE", "KinematicHistory", "neighbours", "information_states"]

NONE = -1
"""Slot value meaning "no vehicle" (-1: :func:`information_states` relies on it indexing a zero row)."""


class KinematicHistory:
    """The last ``w + 1`` kinematic states ``(x, y, v, a)`` of every slot: an ``(N, w+1, 4)`` array.

    Row ``-1`` is the newest. A slot's rows are zero before the vehicle existed and after it left.
    """

    def __init__(self, n: int, window: int) -> None:
        # One slot more than there are vehicles: slot N stays all zeros, the "no vehicle" that the
        # neighbour index NONE (-1) picks in :meth:`information_states`, without a copy per step.
        self._padded = np.zeros((n + 1, window + 1, N_FEATURES))  # (N + 1, T, F)
        self.data = self._padded[:n]
        """``(N, T, F)`` float64 windows (a view of the padded array; write into it, do not rebind)."""

    def reset(self) -> None:
        """Forget everything (all rows zero)."""
        self.data[:] = 0.0

    def push(self, snap: Snapshot) -> None:
        """Append the kinematic state of ``snap`` (zeros for absent slots), dropping the oldest row."""
        data = self.data
        data[:, :-1] = data[:, 1:]  # numpy copies overlapping slices correctly
        newest = data[:, -1]  # (N, F), a view
        newest[:, 0], newest[:, 1], newest[:, 2], newest[:, 3] = snap.x, snap.y, snap.v, snap.a
        newest[~snap.present] = 0.0

    def information_states(self, front: np.ndarray, opposite: np.ndarray) -> np.ndarray:
        """:func:`information_states` of the windows held now, bit for bit the same ``(N, obs_dim)``
        float32 array, gathered straight from the windows and their zero slot (the env's every step)."""
        n, t, f = self.data.shape
        # (N + 1, T*F), a view; row N, which index NONE picks, is zero
        rows = self._padded.reshape(n + 1, t * f)
        # own state S̄_i(t), vec(F_i(t)), vec(O_i(t)); the float32 cast is the one assignment would make
        return np.concatenate(
            [rows[:n, -f:], rows[front], rows[opposite]], axis=1, dtype=np.float32
        )


def neighbours(snap: Snapshot, merge_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Front and opposite slots of every slot: two ``(N,)`` int arrays, :data:`NONE` where there is none.

    ``merge_x`` is the merge point's path coordinate (``ScenarioConfig.merge_position``).
    Entries of absent slots are :data:`NONE`.
    """
    s, road, lane = snap.s, snap.road, snap.lane
    # An absent slot's s is NaN here: every comparison with NaN is False, so no test below can pass for
    # a pair with an absent vehicle; nor for i = j, where s_j - s_i = 0 is neither ahead nor another road.
    # (N, N) pair arrays have row i and column j: x broadcasts as x_j, x[:, None] as x_i.
    s_in = np.where(snap.present, s, np.nan)  # (N,) m
    ds = s_in - s_in[:, None]  # (N, N) s_j - s_i, m (NaN: absent)
    # j is ahead on i's path: same lane stream, further along, and on the same road unless j has merged
    # (is past the merge point).
    ahead = lane == lane[:, None]
    ahead &= (road == road[:, None]) | (s >= merge_x)
    ahead &= ds > 0
    gap = np.where(ahead, ds, np.inf)  # (N, N) m
    front = np.where(np.logical_or.reduce(ahead, axis=1), gap.argmin(axis=1), NONE)
    front = front.astype(np.int64, copy=False)
    # Opposite: both before the merge point on the two merging streams (lane 0 / merge road), other road.
    merging = (s_in < merge_x) & (lane == 0)  # (N,) present (s not NaN), not past
    if np.count_nonzero(merging) < 2:  # no pair, so nobody has an opposite vehicle
        return front, np.full(len(s), NONE, dtype=np.int64)
    opp = merging & merging[:, None]
    opp &= road != road[:, None]
    diff = np.where(opp, np.abs(ds), np.inf)  # |d_j - d_i|, d = distance to merge
    opposite = np.where(
        np.logical_or.reduce(opp, axis=1), diff.argmin(axis=1), NONE
    )  # ties -> lowest slot
    return front, opposite.astype(np.int64, copy=False)


def information_states(kin: np.ndarray, front: np.ndarray, opposite: np.ndarray) -> np.ndarray:
    """Information states from kinematic windows: the one builder, used by the replay (and, through
    :meth:`KinematicHistory.information_states`, which gathers the same array, by the env).

    ``kin``: ``(..., N, T, F)`` every slot's last ``T = w + 1`` kinematic states, oldest first (row
    ``-1`` is now), zeros where the vehicle was absent; ``front`` / ``opposite``: ``(..., N)`` slots,
    :data:`NONE` for none. Returns ``(..., N, 4 + 8T)`` float32 ``[S̄_i(t), vec(F_i(t)), vec(O_i(t))]``;
    a slot whose vehicle is absent (zero newest row, no neighbours) gets an all-zero row.
    """
    *lead, n, t, f = kin.shape
    if (
        not lead
    ):  # one time step (the env, every step): the same rows, gathered without a batch axis
        flat = kin.reshape(n, t * f)  # (N, T*F)
        rows = np.concatenate([flat, np.zeros((1, t * f), flat.dtype)])  # (N + 1, T*F), row N = 0
        # own state S̄_i(t), vec(F_i(t)), vec(O_i(t)); the float32 cast is the one assignment would make
        return np.concatenate([flat[:, -f:], rows[front], rows[opposite]], axis=1, dtype=np.float32)
    b = int(np.prod(lead, dtype=np.int64))
    flat = kin.reshape(b, n, t * f)  # (B, N, T*F)
    # One extra all-zero row at index N, which index NONE (= -1) picks: "no vehicle" needs no branch.
    rows = np.concatenate([flat, np.zeros((b, 1, t * f), flat.dtype)], axis=1)  # (B, N + 1, T*F)
    bi = np.arange(b)[:, None]  # (B, 1)
    obs = np.empty((b, n, obs_dim_for(t - 1)), dtype=np.float32)  # (B, N, 4 + 8T)
    obs[:, :, :f] = flat[:, :, -f:]  # own state S̄_i(t)
    obs[:, :, f : f + t * f] = rows[bi, front.reshape(b, n)]  # vec(F_i(t)), row-major
    obs[:, :, f + t * f :] = rows[bi, opposite.reshape(b, n)]  # vec(O_i(t))
    return obs.reshape(*lead, n, obs.shape[-1])
