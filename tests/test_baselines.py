"""The IDM baselines named for what they model: idm, idm-blind, idm-fast (real SUMO and highway-env runs)."""

import json

import numpy as np
import pytest

from pamerge.cli import main
from pamerge.config import ACCELERATIONS, PRESETS, ScenarioConfig
from pamerge.evaluate import PolicySpec, evaluate
from pamerge.policies import (
    BASELINES,
    POLICY_NAMES,
    BlindIDMPolicy,
    IDMPolicy,
    RandomPolicy,
    idm_acceleration,
    make_env,
    make_policy,
)
from pamerge.sim import IDM_PARAMS
from pamerge.sumo.simulator import vehicle_types_xml

SMALL = PRESETS["small"]
TINY = PRESETS["tiny"]


def test_baseline_names_resolve_and_bad_names_are_refused():
    assert set(BASELINES) == {"idm", "idm-blind", "idm-fast", "random"} and set(BASELINES) <= set(
        POLICY_NAMES
    )
    kinds = {name: type(make_policy(name, scenario=SMALL.scenario)) for name in BASELINES}
    assert kinds == {
        "idm": IDMPolicy,
        "idm-blind": BlindIDMPolicy,
        "idm-fast": IDMPolicy,
        "random": RandomPolicy,
    }
    for name in BASELINES:
        assert make_policy(name).name == name
    assert (
        make_policy("idm-blind").controller == "rl" and make_policy("idm-fast").controller == "idm"
    )
    with pytest.raises(
        ValueError, match=r"policy = 'idm-slow' is invalid: choose one of .*'idm-blind'"
    ):
        make_policy("idm-slow")


def test_idm_acceleration_by_hand():
    p = IDM_PARAMS
    inf = np.array([np.inf])
    # Standing on a free road: the full acceleration; at the desired speed: none.
    assert idm_acceleration(np.array([0.0]), inf, np.array([0.0]), 15.0)[0] == pytest.approx(
        p.accel
    )
    assert idm_acceleration(np.array([15.0]), inf, np.array([15.0]), 15.0)[0] == pytest.approx(0.0)
    # Following at the same speed v with gap s: a = accel (1 - (v/v0)^4 - ((s0 + v T) / s)^2).
    v, s = 10.0, 30.0
    want = p.accel * (1 - (v / 15.0) ** 4 - ((p.min_gap + v * p.tau) / s) ** 2)
    assert idm_acceleration(np.array([v]), np.array([s]), np.array([v]), 15.0)[0] == pytest.approx(
        want
    )
    # Closing in on a slower leader brakes harder than following it at equal speed.
    closing = idm_acceleration(np.array([v]), np.array([s]), np.array([5.0]), 15.0)[0]
    assert closing < want


def test_blind_idm_acts_on_the_front_vehicle_only():
    """On a real step: the chosen action is the one nearest to the IDM acceleration from own speed and
    front vehicle, and neither changes when the opposite slots are hidden."""
    cfg = SMALL.scenario
    policy = make_policy("idm-blind", scenario=cfg)
    env = make_env(policy, cfg, SMALL.reward)
    try:
        env.reset(seed=1_000_000_005)
        state = env.last_state
        for _ in range(120):  # drive into the merge, where fronts and opposites exist
            state = env.step_slots(policy.act(state).actions)
        assert (state.front[state.slots] >= 0).any() and (state.opposite[state.slots] >= 0).any()
        acts = policy.act(state).actions
        i = next(int(k) for k in state.slots if state.front[k] >= 0)
        f = state.front[i]
        gap = np.linalg.norm(state.frame[f, :2] - state.frame[i, :2]) - cfg.vehicle_length
        acc = idm_acceleration(
            state.frame[i : i + 1, 2], np.array([gap]), state.frame[f : f + 1, 2], cfg.v_desired
        )[0]
        assert acts[i] == int(np.argmin(np.abs(np.asarray(ACCELERATIONS) - acc)))
        assert (acts[~state.acting] == -1).all() and (acts[state.acting] >= 0).all()
    finally:
        env.close()


@pytest.mark.slow
def test_idm_blind_crashes_where_stock_idm_does_not():
    """The small preset, 20 held-out scenarios: the blind IDM crashes in some, the stock IDM in none."""
    res = evaluate([PolicySpec("idm"), PolicySpec("idm-blind")], SMALL, 20, progress=False)
    blind = [r["collisions"] for r in res["episodes"]["idm-blind"]]
    stock = [r["collisions"] for r in res["episodes"]["idm"]]
    assert sum(c > 0 for c in blind) >= 1, blind
    assert sum(stock) == 0
    assert 0.0 < res["summary"]["idm-blind"]["collision_free"]["mean"] < 1.0


@pytest.mark.slow
def test_idm_fast_drives_faster_than_idm():
    assert 'maxSpeed="30.0"' in vehicle_types_xml(make_policy("idm-fast").scenario(SMALL.scenario))
    assert make_policy("idm").scenario(SMALL.scenario) == SMALL.scenario
    res = evaluate([PolicySpec("idm"), PolicySpec("idm-fast")], SMALL, 4, progress=False)
    slow, fast = (
        [r["mean_speed_highway"] for r in res["episodes"][k]] for k in ("idm", "idm-fast")
    )
    assert all(f > s + 2.0 for f, s in zip(fast, slow)), (slow, fast)
    assert max(slow) <= SMALL.scenario.v_desired < min(fast)


@pytest.mark.parametrize("backend", ["highway", "highway-native"])
def test_new_baselines_run_on_the_highway_backends(backend):
    res = evaluate(
        [PolicySpec("idm"), PolicySpec("idm-fast"), PolicySpec("idm-blind")],
        TINY,
        1,
        backend=backend,
        progress=False,
    )
    s = res["summary"]
    assert s["idm-fast"]["mean_speed_highway"]["mean"] > s["idm"]["mean_speed_highway"]["mean"]
    assert s["idm-blind"]["reward"]["n"] == 1
    assert "collisions_overlap" in s["idm"] and "collisions_mingap" not in s["idm"]  # overlaps only


def test_evaluate_cli_with_the_four_baselines_writes_the_collision_column_it_measured(
    tmp_path, capsys
):
    out = tmp_path / "x.json"
    assert (
        main(
            [
                "evaluate",
                "--policy",
                "idm",
                "idm-blind",
                "idm-fast",
                "random",
                "--preset",
                "tiny",
                "--episodes",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "collisions_overlap" in printed and "idm-blind" in printed
    data = json.loads(out.read_text())
    assert set(data["summary"]) == set(BASELINES)
    for label, summary in data["summary"].items():
        # by default SUMO measures the configured criterion only (exact episodes): overlaps
        assert {"collisions", "collisions_overlap"} <= set(
            summary
        ) and "collisions_mingap" not in summary
        for row in data["episodes"][label]:
            assert row["collisions_overlap"] == row["collisions"]
    assert main(["evaluate", "--policy", "idm-fastest", "--preset", "tiny", "--out", str(out)]) == 2
    assert "idm-fastest" in capsys.readouterr().err


def test_scenario_of_idm_fast_is_checked():
    with pytest.raises(ValueError, match="idm_desired_speed"):
        ScenarioConfig(idm_desired_speed=31.0)
