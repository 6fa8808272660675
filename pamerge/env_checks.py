"""Checks of what a user hands :class:`~pamerge.env.MergeEnv`: constructor arguments, hand-built
vehicles, actions as a PettingZoo dict or a slot array. Each bad value gets a ``ValueError`` that names
it and says what is allowed, before the env changes any state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pamerge.config import PRESETS, Preset, RewardWeights, ScenarioConfig
from pamerge.scenario import VehicleSpec
from pamerge.seeds import check_seed

__all__ = [
    "short",
    "action_index",
    "check_init",
    "check_simulator",
    "check_vehicles",
    "dict_actions",
    "slot_actions",
    "SIMULATOR_METHODS",
]


def short(value: Any) -> str:
    """``repr(value)``, cut to 60 characters (for error messages)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def action_index(act: Any, n: int, agent: str) -> int:
    """One agent's action as an index in ``[0, n)``: Python or numpy integers (0-d arrays included),
    never floats or bools (``4.7`` or ``True`` would otherwise be truncated silently)."""
    given = act
    if isinstance(act, np.ndarray) and act.shape == ():
        act = act[()]  # the numpy scalar, whose type tells int from float and bool
    if (
        isinstance(act, (bool, np.bool_))
        or not isinstance(act, (int, np.integer))
        or not 0 <= act < n
    ):
        raise ValueError(
            f"action {short(given)} for {agent} is invalid: must be an integer in [0, {n})"
        )
    return int(act)


def check_init(scenario: Any, reward: Any, seed: Any, pad_absent: Any, preset: Any = None) -> None:
    """Clear errors for arguments of the wrong kind (a Preset where a ScenarioConfig belongs, ...)."""
    for name, value, kind in (
        ("scenario", scenario, ScenarioConfig),
        ("reward", reward, RewardWeights),
    ):
        if value is not None and not isinstance(value, kind):
            hint = (
                "; a Preset holds both: MergeEnv(preset=preset) or MergeEnv(preset='name')"
                if hasattr(value, "scenario")
                else ""
            )
            raise ValueError(
                f"{name} = {type(value).__name__} is invalid: must be a "
                f"pamerge.config.{kind.__name__} or None{hint}"
            )
    if seed is not None:
        check_seed(seed, "seed")
    if preset is not None:
        if not isinstance(preset, (str, Preset)) or (
            isinstance(preset, str) and preset not in PRESETS
        ):
            raise ValueError(
                f"preset = {short(preset)} is invalid: must be one of {sorted(PRESETS)}, a "
                f"pamerge.config.Preset or None"
            )
        given = [n for n, v in (("scenario", scenario), ("reward", reward)) if v is not None]
        if given:
            raise ValueError(
                f"preset and {' and '.join(given)} are both given: the preset sets the scenario and "
                f"the reward weights; pass one or the other"
            )
    if not isinstance(pad_absent, bool):
        raise ValueError(f"pad_absent = {pad_absent!r} is invalid: must be True or False")


SIMULATOR_METHODS = ("start", "step", "lane_shapes", "close")
"""The methods of the :class:`pamerge.sim.Simulator` protocol, checked when a simulator is passed in."""


def check_simulator(simulator: Any) -> None:
    """A ready simulator for ``MergeEnv(simulator=...)``: one with every method of the protocol."""
    missing = [m for m in SIMULATOR_METHODS if not callable(getattr(simulator, m, None))]
    if missing:
        raise ValueError(
            f"simulator = {short(simulator)} is invalid: a pamerge.sim.Simulator has the methods "
            f"{', '.join(SIMULATOR_METHODS)}; it lacks {', '.join(missing)}"
        )


def check_vehicles(cfg: ScenarioConfig, vehicles: Any) -> list[VehicleSpec]:
    """Hand-built vehicles for ``reset(options={"vehicles": ...})``: one valid spec per slot."""
    if not isinstance(vehicles, (list, tuple)) or not all(
        isinstance(v, VehicleSpec) for v in vehicles
    ):
        raise ValueError(
            f"options['vehicles'] = {short(vehicles)} is invalid: must be a list of "
            f"pamerge.scenario.VehicleSpec"
        )
    for v in vehicles:  # types first: SUMO would refuse them mid-start (depart=inf, lane=1.5)
        for name in ("slot", "lane"):
            value = getattr(v, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{v}: {name} = {short(value)} is invalid: must be an integer")
        for name in ("depart", "speed", "length"):
            value = getattr(v, name)
            if (
                isinstance(value, (bool, np.bool_))
                or not isinstance(value, (int, float, np.integer, np.floating))
                or not math.isfinite(value)
            ):
                raise ValueError(
                    f"{v}: {name} = {short(value)} is invalid: must be a finite number"
                )
    specs = sorted(vehicles, key=lambda v: v.slot)
    if [v.slot for v in specs] != list(range(cfg.n_vehicles)):
        raise ValueError(
            f"options['vehicles'] must hold one VehicleSpec per slot 0..{cfg.n_vehicles - 1} "
            f"(ScenarioConfig.n_vehicles), got slots {[v.slot for v in specs]}"
        )
    for v in specs:
        lanes = cfg.highway_lanes if v.route == "HW" else 1
        if v.route not in ("HW", "M") or not 0 <= v.lane < lanes:
            raise ValueError(
                f"{v}: route must be 'HW' (lane 0..{cfg.highway_lanes - 1}) or 'M' (lane 0)"
            )
        if not (0.0 <= v.depart and 0.0 <= v.speed <= cfg.v_max and v.length == cfg.vehicle_length):
            raise ValueError(
                f"{v}: needs depart >= 0 s, speed in [0, v_max = {cfg.v_max}] m/s and "
                f"length = ScenarioConfig.vehicle_length = {cfg.vehicle_length} m"
            )
    return specs


def dict_actions(
    actions: Any,
    cfg: ScenarioConfig,
    controller: str,
    agents: Sequence[str],
    *,
    slot: Mapping[str, int] | None = None,
) -> np.ndarray | None:
    """A PettingZoo actions dict as an ``(N,)`` slot array (-1: no command); checks every entry.
    ``agents`` are all possible agents, by slot; ``slot`` may pass their ``{agent: slot}`` map, built
    once by the caller (the env), instead of here at every call."""
    if slot is None:
        slot = {a: i for i, a in enumerate(agents)}
    if not isinstance(actions, dict):
        raise ValueError(
            f"actions must be a dict {{agent: action index}}, got {type(actions).__name__} "
            f"{actions!r:.60}"
        )
    if controller == "idm":
        if actions:
            raise ValueError(
                "controller='idm' drives every vehicle itself: pass an empty actions dict"
            )
        return None
    n = cfg.n_actions
    out = np.full(cfg.n_vehicles, -1, dtype=np.int64)
    for agent, act in actions.items():
        if agent not in slot:
            raise ValueError(f"unknown agent {agent!r}; agents are {agents[0]}..{agents[-1]}")
        if not (
            type(act) is int and 0 <= act < n
        ):  # the common case, checked first because it is cheap
            act = action_index(act, n, agent)
        out[slot[agent]] = act
    return out


def slot_actions(actions: Any, cfg: ScenarioConfig, controller: str) -> np.ndarray | None:
    """Validate a :meth:`step_slots` input: ``None`` or an ``(N,)`` integer array in ``[-1, n_actions)``."""
    if actions is None:
        return None
    arr = np.asarray(actions)
    n, n_slots = cfg.n_actions, cfg.n_vehicles
    if arr.shape != (n_slots,) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"actions must be an ({n_slots},) integer array (one action index per slot, -1 for "
            f"none); got shape {arr.shape} dtype {arr.dtype}"
        )
    if (
        arr.min() < -1 or arr.max() >= n
    ):  # (N,), N >= 1; no -1 literal: unsigned arrays are valid too
        raise ValueError(
            f"actions {arr.tolist()} are invalid: each must be -1 (none) or in [0, {n})"
        )
    if controller == "idm":
        if (arr >= 0).any():
            raise ValueError(
                "controller='idm' drives every vehicle itself: pass actions=None (or all -1)"
            )
        return None
    return arr
