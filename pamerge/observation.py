"""Spatial partial attention: who each vehicle looks at, and its information state S_i(t).

Front vehicle f(i): the nearest vehicle ahead on i's own path. A merge-road vehicle's path runs
through the merge point onto highway lane 0, so before the merge its front vehicle is the next one on
the merge road, or, if none, the last one to have passed the merge point on lane 0.

Opposite vehicle o(i): only before the merge point, and only for the two streams that merge. For a
merge-road vehicle it is the lane-0 highway vehicle, not yet past the merge point, whose distance to the
merge point is closest to i's; for a lane-0 highway vehicle, the same on the merge road. Lane-1 vehicles
and vehicles past the merge have none.

Information state (paper, eq. agent_state): ``S_i(t) = [S̄_i(t), vec(F_i(t)), vec(O_i(t))]`` with
``S̄ = (x, y, v, a)`` and F, O the neighbours' last w+1 kinematic states, oldest row first, row-major;
length ``4 + 8 (w + 1)``. Rows with no vehicle (none, or before it existed) are zeros.

Everything here is vectorised numpy over the N slots and knows nothing of the simulator.
"""

from __future__ import annotations

import numpy as np

from pamerge.sim import Snapshot

__all__ = ["NONE", "KinematicHistory", "neighbours", "information_states"]

NONE = -1
"""Slot value meaning "no vehicle"."""


class KinematicHistory:
    """The last ``w + 1`` kinematic states ``(x, y, v, a)`` of every slot: an ``(N, w+1, 4)`` array.

    Row ``-1`` is the newest. A slot's rows are zero before the vehicle existed and after it left.
    """

    def __init__(self, n: int, window: int) -> None:
        self.data = np.zeros((n, window + 1, 4))  # (N, T, F)

    def reset(self) -> None:
        """Forget everything (all rows zero)."""
        self.data[:] = 0.0

    def push(self, snap: Snapshot) -> None:
        """Append the kinematic state of ``snap`` (zeros for absent slots), dropping the oldest row."""
        self.data[:, :-1] = self.data[:, 1:]
        newest = np.stack([snap.x, snap.y, snap.v, snap.a], axis=1)  # (N, F)
        self.data[:, -1] = np.where(snap.present[:, None], newest, 0.0)


def neighbours(snap: Snapshot, merge_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Front and opposite slots of every slot: two ``(N,)`` int arrays, :data:`NONE` where there is none.

    ``merge_x`` is the merge point's path coordinate (``ScenarioConfig.merge_position``).
    Entries of absent slots are :data:`NONE`.
    """
    p, s, road, lane = snap.present, snap.s, snap.road, snap.lane
    past = s >= merge_x                                             # (N,) past the merge point
    pair = p[:, None] & p[None, :] & ~np.eye(len(s), dtype=bool)    # (N, N) i, j both present, i != j
    # j is ahead on i's path: same lane stream, further along, and on the same road unless j has merged.
    ahead = pair & (lane[:, None] == lane[None, :]) & (s[None, :] > s[:, None]) \
        & (past[None, :] | (road[None, :] == road[:, None]))
    gap = np.where(ahead, s[None, :] - s[:, None], np.inf)          # (N, N) m
    front = np.where(ahead.any(axis=1), gap.argmin(axis=1), NONE)
    # Opposite: both before the merge point on the two merging streams (lane 0 / merge road), other road.
    merging = p & ~past & (lane == 0)
    opp = merging[:, None] & merging[None, :] & (road[:, None] != road[None, :])
    diff = np.where(opp, np.abs(s[None, :] - s[:, None]), np.inf)  # |d_j - d_i|, d = distance to merge
    opposite = np.where(opp.any(axis=1), diff.argmin(axis=1), NONE)  # ties -> lowest slot
    return front.astype(np.int64), opposite.astype(np.int64)


def information_states(snap: Snapshot, history: KinematicHistory, front: np.ndarray,
                       opposite: np.ndarray) -> np.ndarray:
    """``(N, 4 + 8(w+1))`` float32 information states; rows of absent slots are all zeros."""
    hist = history.data                                              # (N, T, F)
    n, t, f = hist.shape
    own = np.stack([snap.x, snap.y, snap.v, snap.a], axis=1)         # (N, F)
    zeros = np.zeros((t, f))
    fh = np.where((front >= 0)[:, None, None], hist[np.maximum(front, 0)], zeros)      # (N, T, F)
    oh = np.where((opposite >= 0)[:, None, None], hist[np.maximum(opposite, 0)], zeros)  # (N, T, F)
    obs = np.concatenate([own, fh.reshape(n, t * f), oh.reshape(n, t * f)], axis=1)   # (N, 4 + 8T)
    obs[~snap.present] = 0.0
    return obs.astype(np.float32)
