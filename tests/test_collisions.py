"""Collision causes (pamerge.collisions) on hand-made snapshots, on a real SUMO collision, and as an
evaluation hook (evaluate --causes, classify_rows)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from pamerge.collisions import CAUSES, classify_collisions, collision_pairs, count_causes
from pamerge.sim import ROAD_HIGHWAY, ROAD_RAMP, Snapshot

MERGE = 200.0
H, R = ROAD_HIGHWAY, ROAD_RAMP


def test_highway_rear_end(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = make_snapshot(
        3,
        x=[50.0, 45.5, 300.0],
        s=[50.0, 45.5, 300.0],
        road=[H, H, H],
        collided=[True, True, False],
        n_collisions=1,
    )
    assert collision_pairs(snap) == [(0, 1)]
    assert classify_collisions(snap, np.array([False, False, False]), MERGE) == ["highway rear-end"]


def test_merge_cut_in_and_hit_while_merging(make_snapshot: Callable[..., Snapshot]) -> None:
    # a ramp vehicle 8 m before the merge point touching a lane-0 vehicle
    snap = make_snapshot(
        2, x=[192.0, 190.0], y=[-1.0, 0.0], s=[192.0, 190.0], road=[R, H], collided=[True, True]
    )
    assert classify_collisions(snap, np.array([True, False]), MERGE) == ["merge"]
    # just merged (10 m past the point), hit from behind by a highway vehicle: still the merge
    snap = make_snapshot(2, x=[210.0, 205.5], s=[210.0, 205.5], road=[H, H], collided=[True, True])
    assert classify_collisions(snap, np.array([True, False]), MERGE) == ["merge"]
    # 60 m past the merge it is an ordinary rear-end
    snap = make_snapshot(2, x=[260.0, 255.5], s=[260.0, 255.5], road=[H, H], collided=[True, True])
    assert classify_collisions(snap, np.array([True, False]), MERGE) == ["highway rear-end"]


def test_merge_road_queue(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = make_snapshot(
        2, x=[180.0, 175.5], y=[-2.0, -2.5], s=[180.0, 175.5], road=[R, R], collided=[True, True]
    )
    assert classify_collisions(snap, np.array([True, True]), MERGE) == ["merge-road queue"]


def test_two_collisions_pair_by_distance(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = make_snapshot(
        4,
        x=[50.0, 190.0, 46.0, 186.0],
        y=[0.0, -1.0, 0.0, -2.0],
        s=[50.0, 190.0, 46.0, 186.0],
        road=[H, R, H, R],
        collided=[True] * 4,
        n_collisions=2,
    )
    assert collision_pairs(snap) == [(0, 2), (1, 3)]  # nearest first: 4 m, then 4.1 m
    causes = classify_collisions(snap, np.array([False, True, False, True]), MERGE)
    assert causes == ["highway rear-end", "merge-road queue"]
    assert count_causes([{"causes": causes}, {"causes": []}, {}]) == {
        "highway rear-end": 1,
        "merge": 0,
        "merge-road queue": 1,
    }
    assert set(count_causes([])) == set(CAUSES)


def test_no_collision_and_bad_shape(make_snapshot: Callable[..., Snapshot]) -> None:
    snap = make_snapshot(2, x=[1.0, 2.0])
    assert (
        collision_pairs(snap) == []
        and classify_collisions(snap, np.array([False, True]), MERGE) == []
    )
    with pytest.raises(ValueError, match="shape"):
        classify_collisions(snap, np.array([True]), MERGE)


@pytest.mark.parametrize("backend", ["sumo", "highway-native"])
def test_real_rear_end_is_classified(backend: str, spec: Callable[..., object]) -> None:
    from pamerge.collisions import episode_collision_causes
    from pamerge.config import ScenarioConfig
    from pamerge.env import MergeEnv

    env = MergeEnv(ScenarioConfig(n_vehicles=2, depart_max=10.0, max_steps=300), backend=backend)
    try:
        env.reset(
            seed=0, options={"vehicles": [spec(0, "HW", 0, 0.0, 5.0), spec(1, "HW", 0, 3.0, 25.0)]}
        )
        while env.agents:  # everyone keeps its speed: the fast one runs into the slow one
            env.step({a: 4 for a in env.agents})
        assert env.episode_metrics()["collisions"] >= 1
        assert episode_collision_causes(env) == ["highway rear-end"]
    finally:
        env.close()


def test_classify_rows_reruns_only_collided_episodes_and_checks_them() -> None:
    from pamerge.collisions import classify_rows, evaluate_with_causes
    from pamerge.config import get_preset
    from pamerge.evaluate import PolicySpec, evaluate
    from pamerge.policies import make_policy

    preset = get_preset("tiny")
    calls = []

    def spec_of(row: dict) -> PolicySpec:
        calls.append(row["seed"])
        return PolicySpec("idm-blind")

    out = classify_rows(
        [{"seed": 1, "collisions": 0, "source": "idm"}], preset, "highway-native", spec_of
    )
    assert out == [{"seed": 1, "collisions": 0, "source": "idm", "causes": []}] and calls == []

    # The causes of an evaluation's collided rows are those the evaluation with the hook gives.
    plain = evaluate([PolicySpec("idm-blind")], preset, 6, backend="highway-native", progress=False)
    rows = plain["episodes"]["idm-blind"]
    collided = [r for r in rows if r["collisions"] > 0]
    assert collided, "idm-blind collides on these scenarios"
    hooked = evaluate_with_causes([PolicySpec("idm-blind")], preset, 6, "highway-native", False)
    assert [
        {k: v for k, v in r.items() if k != "causes"} for r in hooked["episodes"]["idm-blind"]
    ] == rows
    assert classify_rows(rows, preset, "highway-native", spec_of) == hooked["episodes"]["idm-blind"]
    assert calls == [r["seed"] for r in collided] and all("causes" not in r for r in rows)
    assert hooked["causes"]["idm-blind"] == count_causes(hooked["episodes"]["idm-blind"])
    assert sum(hooked["causes"]["idm-blind"].values()) >= len(collided)

    wrong = dict(collided[0], collisions=collided[0]["collisions"] + 1)
    with pytest.raises(RuntimeError, match="not the same episode"):
        classify_rows([wrong], preset, "highway-native", spec_of)
    with pytest.raises(
        ValueError, match=r"spec_of\(row\) must return a PolicySpec .*; got IDMPolicy"
    ):
        classify_rows(collided, preset, "highway-native", lambda row: make_policy("idm"))


@pytest.mark.slow
def test_causes_combine_with_criteria_and_workers(tmp_path, capsys) -> None:
    import json

    from pamerge.cli import main
    from pamerge.config import get_preset
    from pamerge.evaluate import PolicySpec, evaluate

    out = tmp_path / "causes.json"
    args = ["--policy", "idm-blind", "--preset", "tiny", "--episodes", "4", "--out", str(out)]
    assert (
        main(["evaluate", "--causes", "--criteria", "overlap", "mingap", "--workers", "2", *args])
        == 0
    )
    assert "collision causes:" in capsys.readouterr().out
    res = json.loads(out.read_text())
    rows = res["episodes"]["idm-blind"]
    assert all(bool(r["causes"]) == (r["collisions"] > 0) for r in rows)
    assert any(r["causes"] for r in rows) and res["causes"]["idm-blind"] == count_causes(rows)
    same = evaluate(
        [PolicySpec("idm-blind")], get_preset("tiny"), 4, progress=False, criteria=["mingap"]
    )
    assert [{k: v for k, v in r.items() if k != "causes"} for r in rows] == same["episodes"][
        "idm-blind"
    ]  # in this process or two workers, with causes or without: the same episodes
    assert res["config"]["criteria"] == ["overlap", "mingap"]


def test_transfer_table_pools_labels_and_checks_scenarios() -> None:
    from pamerge.collisions import transfer_table
    from pamerge.evaluate import SUMMARY_METRICS

    def row(seed: int, collisions: int, causes: list[str]) -> dict:
        return {
            **dict.fromkeys(SUMMARY_METRICS, 1.0),
            "seed": seed,
            "collisions": collisions,
            "causes": causes,
            "source": "x",
        }

    rows = {
        "sumo": {"a": [row(1, 0, []), row(2, 1, ["merge"])]},
        "highway-native": {"a": [row(1, 1, ["highway rear-end"]), row(2, 0, [])]},
    }
    block = transfer_table(rows)
    assert block["seeds"] == [1, 2] and block["n"] == 2
    assert block["sumo"]["a"]["collisions"]["mean"] == 0.5
    assert (
        block["causes_sumo"]["a"]["merge"] == 1
        and block["causes_highway-native"]["a"]["highway rear-end"] == 1
    )
    rows["sumo"]["a"][0]["seed"] = 3
    with pytest.raises(ValueError, match="other scenarios"):
        transfer_table(rows)


def test_merge_headways_from_crossing_times(make_snapshot: Callable[..., Snapshot]) -> None:
    from pamerge.collisions import merge_headways

    # slot 0 on lane 0 crosses s = 200 at t = 0.5 s, ramp slot 1 at t = 1.25 s, lane-1 slot 2 never counts
    snaps = [
        make_snapshot(3, time=0.0, s=[195.0, 190.0, 199.0], lane=[0, 0, 1]),
        make_snapshot(3, time=1.0, s=[205.0, 198.0, 210.0], lane=[0, 0, 1]),
        make_snapshot(3, time=2.0, s=[215.0, 206.0, 220.0], lane=[0, 0, 1]),
    ]
    out = merge_headways(snaps, np.array([False, True, False]), MERGE)
    assert len(out) == 1 and out[0]["slot"] == 1
    assert out[0]["time"] == pytest.approx(1.25) and out[0]["ahead"] == pytest.approx(0.75)
    assert out[0]["behind"] == float("inf")
