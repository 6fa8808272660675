"""Lesson 11 (safety by construction): the car-following safe distance of the shield.

The student writes ``my_safe_distance(v, v_lead, accel, dt, v_max, ego_decel, lead_decel)``: the
shortest bumper gap (m) now from which the ego, holding ``accel`` for one decision step (its response
time) and then braking at ``ego_decel``, still stops behind a leader that brakes at ``lead_decel`` from
now on -- the "once both have stopped" half of :func:`pamerge.safety.rss_margin`, without the
``min_gap`` it must keep on top. :func:`check_safe_distance` compares it with :mod:`pamerge.safety` on
many states and names the usual mistakes (the reaction distance left out, the leader's braking ignored,
the ego's acceleration during the reaction step ignored); an answer that calls ``rss_margin`` or
``stopping_distance`` does not pass (``braking_distance``, the env's step-by-step stop, may be used).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pamerge.exercises._feedback import (
    Feedback,
    as_array,
    call,
    checker,
    failed,
    first_match,
    passed,
)
from pamerge.safety import Shield, braking_distance, rss_margin, stopping_distance

__all__ = ["check_safe_distance", "safe_distance_reference"]

_FORBID = {
    rss_margin: "pamerge.safety.rss_margin",
    stopping_distance: "pamerge.safety.stopping_distance",
    Shield.check: "pamerge.safety.Shield.check",
}

TOLERANCE = 0.01
"""m: an answer within this of the library passes. Braking continuously, ``v'^2 / (2 b_e)``, instead of
the env's step by step (:func:`pamerge.safety.braking_distance`) is at most ``b_e dt^2 / 8`` (7.5 mm
at 6 m/s^2 and 0.1 s) shorter, so both ways are accepted."""


def safe_distance_reference(
    v: np.ndarray,
    v_lead: np.ndarray,
    accel: np.ndarray,
    *,
    dt: float,
    v_max: float,
    ego_decel: float,
    lead_decel: float,
) -> np.ndarray:
    """The library's answer (m), elementwise: the gap at which :func:`pamerge.safety.rss_margin`'s
    "once both have stopped" room is exactly 0."""
    ego = stopping_distance(v, accel, dt=dt, v_max=v_max, ego_decel=ego_decel)
    return ego - np.asarray(v_lead, dtype=float) ** 2 / (2.0 * lead_decel)


def _states() -> tuple[np.ndarray, ...]:
    # Speeds across the whole range, a share at rest and at the cap, every action of the paper's set.
    rng = np.random.default_rng(11)
    n = 400
    v = rng.uniform(0.0, 30.0, n)
    v[:20], v[20:40] = 0.0, 30.0
    v[40:60] = rng.uniform(0.0, 0.5, 20)  # nearly stopped: a braking action ends at 0 m/s
    v_lead = rng.uniform(0.0, 30.0, n)
    acc = rng.choice(np.array([-6.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 6.0]), n)
    acc[:40] = 6.0  # from rest / at the cap
    return v, v_lead, acc


def _mistakes(v, v_lead, a, dt, v_max, b_e, b_l) -> list[tuple[str, np.ndarray]]:
    # The usual mistakes, each the right computation with one thing changed; each with the ego braking
    # step by step (as the env does) and continuously (v^2 / 2b), both of which are right otherwise.
    v1 = np.clip(v + a * dt, 0.0, v_max)
    raw = v + a * dt
    lead = v_lead**2 / (2.0 * b_l)
    react = dt * (v + v1) / 2.0
    out = []
    for brake in (lambda u: braking_distance(u, b_e, dt), lambda u: u * u / (2.0 * b_e)):
        out += [
            (
                "the reaction distance is left out: during the one step before it can brake the ego "
                "still covers ground",
                brake(v1) - lead,
            ),
            (
                "the leader's braking is ignored: it cannot stop on the spot, it covers "
                "v_lead^2 / (2 lead_decel) while braking, room the ego can use",
                react + brake(v1),
            ),
            (
                "the leader brakes at the ego's deceleration; the worst case is a leader braking as hard "
                "as any vehicle can, lead_decel",
                react + brake(v1) - v_lead**2 / (2.0 * b_e),
            ),
            (
                "the leader's braking distance is added; it is room the ego gains, so subtract it",
                react + brake(v1) + lead,
            ),
            (
                "the ego's acceleration during the reaction step is ignored: it holds accel for one "
                "step, so it brakes from v' = v + accel dt (clipped to [0, v_max]), not from v",
                dt * v + brake(v) - lead,
            ),
            (
                "the reaction distance uses the speed at the end of the step; the speed changes "
                "linearly over the step, so the distance is dt (v + v') / 2",
                dt * v1 + brake(v1) - lead,
            ),
            (
                "the reaction distance uses the speed at the start of the step; the speed changes "
                "linearly over the step, so the distance is dt (v + v') / 2",
                dt * v + brake(v1) - lead,
            ),
            (
                "the speed after the step is not clipped: it cannot go below 0 m/s or above v_max",
                dt * (v + raw) / 2.0 + brake(np.maximum(raw, 0.0)) - lead,
            ),
        ]
    return out


@checker(
    idea=(
        "split the worst case into what the ego covers and what the leader covers: the ego first holds "
        "accel for one step (it reacts one decision step late), then brakes as hard as it can count on; "
        "the leader brakes as hard as any vehicle can from now on. The gap must cover the difference"
    ),
    steps=(
        "v1 = np.clip(v + accel * dt, 0, v_max); reaction = dt * (v + v1) / 2; ego_brake = "
        "braking_distance(v1, ego_decel, dt) (or v1**2 / (2 * ego_decel)); lead_brake = v_lead**2 / "
        "(2 * lead_decel); return reaction + ego_brake - lead_brake"
    ),
)
def check_safe_distance(fn: Callable[..., np.ndarray]) -> Feedback:
    """Check ``fn(v, v_lead, accel, dt, v_max, ego_decel, lead_decel) -> (n,)`` on 400 seeded states."""
    v, v_lead, acc = _states()
    kw = dict(dt=0.1, v_max=30.0, ego_decel=6.0, lead_decel=9.0)
    out, fb = call(fn, v.copy(), v_lead.copy(), acc.copy(), *kw.values(), forbid=_FORBID)
    if fb is not None:
        return fb
    got = as_array(out)
    want = safe_distance_reference(v, v_lead, acc, **kw)
    if got.shape != want.shape:
        return failed(
            f"shape {got.shape}, expected one distance per state, {want.shape}: work elementwise "
            "(numpy arrays in, one array out; np.clip and np.maximum, not min/max)"
        )
    if not np.isfinite(got).all():
        return failed("the result holds NaN or inf; every state has a finite safe distance")
    err = np.abs(got - want)
    if err.max() <= TOLERANCE:
        return passed(
            f"it matches pamerge.safety on all {len(v)} states (within {err.max() * 1000:.1f} mm). "
            "Negative values are real: a leader much faster than the ego leaves room even at a gap of "
            "0, and the shield's min_gap comes on top."
        )
    n_off = int((err > TOLERANCE).sum())
    for message, value in _mistakes(v, v_lead, acc, *kw.values()):
        if first_match(got, {message: value}, rtol=0.0, atol=TOLERANCE):
            return failed(f"{n_off} of {len(v)} distances differ: {message}")
    worst = int(err.argmax())
    return failed(
        f"{n_off} of {len(v)} distances differ (e.g. v = {v[worst]:.2f} m/s, v_lead = "
        f"{v_lead[worst]:.2f} m/s, accel = {acc[worst]:g} m/s^2: {got[worst]:.3f} m, the shield "
        f"needs {want[worst]:.3f} m)"
    )
