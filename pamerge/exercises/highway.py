"""Lesson 08 (highway-env): one decision of highway-env's own kinematics, by hand.

The student writes ``my_decision_step(x, v, a, dt, substeps) -> (x_new, v_new)``: a vehicle driving
straight along +x at speed ``v`` (m/s) holds the acceleration ``a`` (m/s^2) for one decision of ``dt``
seconds, which highway-env integrates in ``substeps`` sub-steps of ``Vehicle.step`` (explicit Euler: each
sub-step moves at the speed it starts with, then changes the speed). :func:`check_decision_step`
compares the answer with a real highway-env ``Vehicle`` stepped the same way, and recognises SUMO's
ballistic update, the semi-implicit order and a forgotten sub-step count; an answer that steps a
highway-env vehicle itself does not pass. The reference answer is
:func:`pamerge.exercises.solutions.decision_step` (:func:`solution_decision_step` here is its former
name, kept for one release); the checker does not use it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pamerge.exercises._feedback import Feedback, call, checker, failed, first_match, passed

__all__ = ["check_decision_step", "solution_decision_step", "highway_env_decision_step"]

# (x m, v m/s, a m/s^2, dt s, substeps): accelerating, braking, standing start, and a finer sub-step count.
CASES = (
    (5.0, 10.0, 3.0, 0.1, 3),
    (100.0, 25.0, -6.0, 0.1, 3),
    (0.0, 0.0, 2.0, 0.1, 3),
    (40.0, 12.0, 1.0, 0.1, 5),
)


def highway_env_decision_step(
    x: float, v: float, a: float, dt: float, substeps: int
) -> tuple[float, float]:
    """The truth: a highway-env ``Vehicle`` on a straight lane, ``act`` + ``step(dt / substeps)`` repeated."""
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([-1000.0, 0.0], [1000.0, 0.0]))
    veh = Vehicle(Road(network=net), [x, 0.0], 0.0, v)
    for _ in range(substeps):
        veh.act({"acceleration": a, "steering": 0.0})
        veh.step(dt / substeps)
    return float(veh.position[0]), float(veh.speed)


def solution_decision_step(
    x: float, v: float, a: float, dt: float, substeps: int
) -> tuple[float, float]:
    """The reference answer under its former name, kept for one release:
    :func:`pamerge.exercises.solutions.decision_step`."""
    from pamerge.exercises.solutions import decision_step  # solutions imports the lesson modules

    return decision_step(x, v, a, dt, substeps)


def _forbid() -> dict[Callable[..., object], str]:
    # highway-env is imported only when a check runs (as highway_env_decision_step does)
    from highway_env.vehicle.kinematics import Vehicle

    return {
        highway_env_decision_step: "pamerge.exercises.highway.highway_env_decision_step",
        Vehicle.step: "highway-env's Vehicle.step",
    }


def _mistakes(
    x: float, v: float, a: float, dt: float, substeps: int
) -> dict[str, tuple[float, float]]:
    h = dt / substeps
    semi_x, semi_v = x, v
    for _ in range(substeps):
        semi_v += a * h
        semi_x += semi_v * h
    return {
        "that is SUMO's ballistic update, x + v dt + a dt^2 / 2: exact for constant a, but highway-env's "
        "Vehicle.step is explicit Euler": (x + v * dt + a * dt * dt / 2, v + a * dt),
        "that is one Euler step over the whole dt: the decision is split into substeps sub-steps": (
            x + v * dt,
            v + a * dt,
        ),
        "the speed was updated before the position (semi-implicit Euler); Vehicle.step moves first, "
        "then changes the speed": (semi_x, semi_v),
    }


@checker(
    idea=(
        "highway-env does not integrate a decision in one go: Vehicle.step is called several times per "
        "decision, each time over an equal share of dt, and each call is the plainest (explicit) Euler "
        "step -- think about which speed the position update of a sub-step uses"
    ),
    steps=(
        "h = dt / substeps; repeat substeps times: x += v * h (the speed at the start of the "
        "sub-step), then v += a * h; return (x, v)"
    ),
)
def check_decision_step(
    fn: Callable[[float, float, float, float, int], tuple[float, float]],
) -> Feedback:
    """Check ``fn(x, v, a, dt, substeps) -> (x_new, v_new)`` against a real highway-env vehicle."""
    forbid = _forbid()
    for case in CASES:
        out, fb = call(fn, *case, forbid=forbid)
        if fb is not None:
            return fb
        try:
            got = np.array([float(out[0]), float(out[1])])
        except (TypeError, ValueError, IndexError):
            return failed(f"return a pair (x_new, v_new); got {out!r}")
        want = np.array(highway_env_decision_step(*case))
        if np.allclose(got, want, rtol=0.0, atol=1e-9):
            continue
        mistake = first_match(got, _mistakes(*case), rtol=0.0, atol=1e-9)
        x, v, a, dt, n = case
        return failed(
            f"for x = {x} m, v = {v} m/s, a = {a} m/s^2, dt = {dt} s, {n} sub-steps you return "
            f"({got[0]:.4f} m, {got[1]:.4f} m/s); highway-env gives ({want[0]:.4f} m, {want[1]:.4f} m/s)"
            + (f": {mistake}" if mistake else "")
        )
    return passed(
        f"your step matches highway-env's Vehicle.step on all {len(CASES)} cases, to 1e-9 m."
    )
