"""The lesson-11 exercise: the safe-distance checker accepts the right answer (braking step by step or
continuously), names each usual mistake, and refuses an answer that calls the library."""

from __future__ import annotations

import numpy as np
import pytest

from pamerge.exercises import NOT_DONE, solutions
from pamerge.exercises.safety import check_safe_distance, safe_distance_reference
from pamerge.safety import braking_distance, rss_margin


def test_the_reference_is_where_the_shields_room_runs_out() -> None:
    # At the reference gap the "once both have stopped" room of rss_margin is 0 (the leader slower
    # than the ego, so that half of the rule is the one that binds).
    v, v_lead, a = (
        np.array([12.0, 20.0, 0.3]),
        np.array([5.0, 10.0, 0.0]),
        np.array([2.0, -3.0, 6.0]),
    )
    kw = dict(dt=0.1, v_max=30.0, ego_decel=6.0, lead_decel=9.0)
    d = safe_distance_reference(v, v_lead, a, **kw)
    assert np.allclose(rss_margin(d, v, v_lead, a, **kw), 0.0, atol=1e-9)


def test_the_solution_and_the_step_by_step_braking_pass() -> None:
    assert check_safe_distance(solutions.safe_distance).passed

    def step_by_step(v, v_lead, accel, dt, v_max, ego_decel, lead_decel):
        v1 = np.clip(v + accel * dt, 0.0, v_max)
        return (
            dt * (v + v1) / 2 + braking_distance(v1, ego_decel, dt) - v_lead**2 / (2 * lead_decel)
        )

    assert check_safe_distance(step_by_step).passed


def _variant(kind: str):
    def fn(v, v_lead, accel, dt, v_max, ego_decel, lead_decel):
        v1 = np.clip(v + accel * dt, 0.0, v_max)
        react, lead = dt * (v + v1) / 2, v_lead**2 / (2 * lead_decel)
        if kind == "no reaction":
            return v1**2 / (2 * ego_decel) - lead
        if kind == "leader ignored":
            return react + v1**2 / (2 * ego_decel)
        if kind == "acceleration ignored":
            return dt * v + v**2 / (2 * ego_decel) - lead
        return react + v1**2 / (2 * ego_decel) - lead + 0.5  # off by half a metre

    return fn


@pytest.mark.parametrize(
    "kind, words",
    [
        ("no reaction", "reaction distance is left out"),
        ("leader ignored", "leader's braking is ignored"),
        ("acceleration ignored", "acceleration during the reaction step is ignored"),
        ("other", "distances differ (e.g."),
    ],
)
def test_the_usual_mistakes_are_named(kind: str, words: str) -> None:
    fb = check_safe_distance(_variant(kind))
    assert not fb.passed and words in str(fb), str(fb)


def test_a_stub_and_a_library_call_do_not_pass() -> None:
    def stub(*args):
        raise NotImplementedError

    assert NOT_DONE in str(check_safe_distance(stub))

    def cheat(v, v_lead, accel, dt, v_max, ego_decel, lead_decel):
        return -rss_margin(
            0.0, v, v_lead, accel, dt=dt, v_max=v_max, ego_decel=ego_decel, lead_decel=lead_decel
        )

    fb = check_safe_distance(cheat)
    assert not fb.passed and "rss_margin" in str(fb)
