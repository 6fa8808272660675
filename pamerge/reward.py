"""The paper's reward: 8 named terms (Table III coefficients), summed into one team reward r(t).

Global terms (the whole traffic):

* ``collision`` = -c1 · N_collision(t)
* ``flow_highway`` = c2 · mean speed on the highway (m/s), ``flow_merging`` = c3 · mean speed on the
  merge road (a mean over no vehicle is 0)
* ``waiting`` = -c4 · T_waiting(t): vehicle-seconds spent below ``v_min`` during this step
  (number of such vehicles · Δt; summed over an episode this is the cumulative waiting time)
* ``goal`` = c5 · N_goal(t): vehicles that reached the end of the highway during this step

Individual terms, summed over the agents (the vehicles the policy drives):

* ``velocity`` = -c6 · Σ |v_i - v_desired| / v_desired
* ``efficiency`` = -c7 · Σ Fuel_i(t), fuel in mg/s as SUMO reports it
* ``comfort`` = -c8 · Σ |a_i(t)|, m/s^2
"""

from __future__ import annotations

import numpy as np

from pamerge.config import RewardWeights, ScenarioConfig
from pamerge.sim import ROAD_HIGHWAY, ROAD_RAMP, Snapshot

__all__ = ["TERMS", "reward_terms", "total_reward"]

TERMS: tuple[str, ...] = ("collision", "flow_highway", "flow_merging", "waiting", "goal", "velocity",
                          "efficiency", "comfort")
"""The names of the 8 terms, in the order of the paper's coefficients c1..c8."""


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if values.size else 0.0


def reward_terms(snap: Snapshot, agents: np.ndarray, cfg: ScenarioConfig, w: RewardWeights) -> dict[str, float]:
    """The 8 weighted terms after one step; ``agents`` is an ``(N,)`` bool mask of the driven vehicles.

    Vehicles that arrived during the step count in ``goal`` only; absent slots count nowhere.
    """
    p = snap.present
    mine = p & agents
    v = snap.v
    return {
        "collision": -w.collision * snap.n_collisions,
        "flow_highway": w.flow_highway * _mean(v[p & (snap.road == ROAD_HIGHWAY)]),
        "flow_merging": w.flow_merging * _mean(v[p & (snap.road == ROAD_RAMP)]),
        "waiting": -w.waiting * cfg.step_length * int(np.count_nonzero(p & (v < cfg.v_min))),
        "goal": w.goal * int(np.count_nonzero(snap.arrived)),
        "velocity": -w.velocity * float(np.sum(np.abs(v[mine] - cfg.v_desired)) / cfg.v_desired),
        "efficiency": -w.efficiency * float(np.sum(snap.fuel[mine])),
        "comfort": -w.comfort * float(np.sum(np.abs(snap.a[mine]))),
    }


def total_reward(terms: dict[str, float]) -> float:
    """r(t): the sum of the terms."""
    return float(sum(terms[k] for k in TERMS))
