"""The lesson-08 checker: passes the right answer, names each usual mistake, survives broken answers."""

from __future__ import annotations

from pamerge.exercises import NOT_DONE, solutions
from pamerge.exercises._feedback import CALLED_LIBRARY
from pamerge.exercises.highway import (
    CASES,
    check_decision_step,
    highway_env_decision_step,
    solution_decision_step,
)


def test_solution_passes_and_matches_highway_env() -> None:
    fb = check_decision_step(solutions.decision_step)
    assert fb and str(fb).startswith("Correct")
    assert check_decision_step(
        solution_decision_step
    ).passed  # the former name, kept for one release
    for case in CASES:
        x, v = solutions.decision_step(*case)
        hx, hv = highway_env_decision_step(*case)
        assert abs(x - hx) < 1e-9 and abs(v - hv) < 1e-9


def test_ballistic_is_named_as_sumos_update() -> None:
    fb = check_decision_step(lambda x, v, a, dt, n: (x + v * dt + a * dt * dt / 2, v + a * dt))
    assert not fb and "ballistic" in str(fb) and "Hint:" in str(fb)


def test_one_step_and_semi_implicit_are_named() -> None:
    assert "one Euler step" in str(
        check_decision_step(lambda x, v, a, dt, n: (x + v * dt, v + a * dt))
    )

    def semi(x: float, v: float, a: float, dt: float, n: int) -> tuple[float, float]:
        for _ in range(n):
            v += a * dt / n
            x += v * dt / n
        return x, v

    assert "semi-implicit" in str(check_decision_step(semi))


def test_stub_wrong_shape_and_crash_are_reported() -> None:
    def stub(x: float, v: float, a: float, dt: float, n: int) -> tuple[float, float]:
        raise NotImplementedError

    assert NOT_DONE in str(check_decision_step(stub))
    assert "pair" in str(check_decision_step(lambda x, v, a, dt, n: 3.0))
    assert "ZeroDivisionError" in str(check_decision_step(lambda x, v, a, dt, n: (1 / 0, 0.0)))
    fb = check_decision_step(lambda x, v, a, dt, n: (x + 1.0, v))
    assert not fb and "highway-env gives" in str(fb)


def test_each_mistake_has_its_own_message() -> None:
    def semi(x: float, v: float, a: float, dt: float, n: int) -> tuple[float, float]:
        for _ in range(n):
            v += a * dt / n
            x += v * dt / n
        return x, v

    answers = {
        "ballistic": lambda x, v, a, dt, n: (x + v * dt + a * dt * dt / 2, v + a * dt),
        "one Euler step": lambda x, v, a, dt, n: (x + v * dt, v + a * dt),
        "semi-implicit": semi,
    }
    messages = {words: check_decision_step(fn).message for words, fn in answers.items()}
    for words, message in messages.items():
        assert words in message and all(w not in message for w in answers if w != words)


def test_stepping_a_highway_env_vehicle_is_not_an_answer() -> None:
    fb = check_decision_step(highway_env_decision_step)
    assert not fb and CALLED_LIBRARY in str(fb) and "highway_env_decision_step" in str(fb)

    def steps_a_vehicle(x: float, v: float, a: float, dt: float, n: int) -> tuple[float, float]:
        from highway_env.road.lane import StraightLane
        from highway_env.road.road import Road, RoadNetwork
        from highway_env.vehicle.kinematics import Vehicle

        net = RoadNetwork()
        net.add_lane("a", "b", StraightLane([-1000.0, 0.0], [1000.0, 0.0]))
        veh = Vehicle(Road(network=net), [x, 0.0], 0.0, v)
        for _ in range(n):
            veh.act({"acceleration": a, "steering": 0.0})
            veh.step(dt / n)
        return float(veh.position[0]), float(veh.speed)

    fb = check_decision_step(steps_a_vehicle)
    assert not fb and CALLED_LIBRARY in str(fb) and "Vehicle.step" in str(fb)
