"""The shipped evidence of the shield: the shielded runs under pamerge/pretrained/small/shielded/, their
held-out evaluation, the shipped unshielded policies evaluated under the shield, and the shielded rows of
the transfer table. Every file is read as shipped; nothing is re-run here except one scenario."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import pytest

from pamerge.config import SafetyConfig, get_preset
from pamerge.evaluate import PolicySpec, evaluate
from pamerge.pretrained import PRETRAINED_DIR, load_cross_simulator

SHIELDED = PRETRAINED_DIR / "small" / "shielded"


def _load(name: str) -> dict:
    return json.loads((SHIELDED / name).read_text())


def test_shielded_runs_ship_their_record_and_were_trained_with_todays_rule() -> None:
    runs = sorted(SHIELDED.glob("*/seed*"))
    assert {r.parent.name for r in runs} == {"pa-qmix", "vqmix"} and len(runs) >= 4
    for run in runs:
        names = {p.name for p in run.iterdir()}
        assert {"policy.pt", "best.pt", "metrics.csv", "validation.csv", "config.json"} <= names, (
            run
        )
        assert "checkpoint.pt" not in names and not any("replay" in n for n in names), run
        safety = json.loads((run / "config.json").read_text())["preset"]["safety"]
        # today's default rule (a record made before creep_speed existed reads back with it off)
        rule = asdict(SafetyConfig(enabled=True))
        assert {**rule, **safety} == rule and set(rule) - set(safety) <= {"creep_speed"}, run


def test_shielded_evaluations_have_no_collision() -> None:
    trained, under = _load("evaluation.json"), _load("shipped_under_shield.json")
    assert set(trained["episodes"]) == {"pa-qmix-shielded", "vqmix-shielded"}
    assert {"pa-qmix", "vqmix", "idm-blind", "random"} <= set(under["episodes"])
    for result in (trained, under):
        assert result["config"]["preset"]["safety"]["enabled"]
        for label, rows in result["episodes"].items():
            assert sum(r["collisions"] for r in rows) == 0, label
            assert len(rows) % 100 == 0 and "shield_intervention_rate" in rows[0], label
    # ten seeds of the shipped policies, each on the same 100 held-out scenarios
    assert len({r["source"] for r in under["episodes"]["pa-qmix"]}) == 10


@pytest.mark.slow
def test_a_shipped_row_is_what_the_evaluation_gives_today() -> None:
    """The first shipped-under-shield row of idm-blind re-runs to the same numbers (deterministic)."""
    under = _load("shipped_under_shield.json")
    row = under["episodes"]["idm-blind"][0]
    small = get_preset("small")
    preset = replace(small, safety=SafetyConfig(enabled=True))
    again = evaluate([PolicySpec("idm-blind")], preset, 1, progress=False)["episodes"]["idm-blind"][
        0
    ]
    assert again["seed"] == row["seed"]
    for key in ("reward", "mean_speed", "collisions", "shield_interventions", "shield_fallbacks"):
        assert again[key] == pytest.approx(row[key], rel=1e-9), key


def test_transfer_table_has_shielded_rows_on_the_same_scenarios() -> None:
    block = load_cross_simulator()["transfer_shielded"]
    under = _load("shipped_under_shield.json")
    for sim in ("sumo", "highway-native"):
        assert set(block[sim]) == {"pa-qmix", "vqmix", "idm-blind", "random"}
        for label, s in block[sim].items():
            assert s["collisions"]["mean"] == 0.0, (sim, label)
        assert block[f"episodes_{sim}"]["pa-qmix"] == 10 * block["n"]
    first = under["config"]["seeds"][0]
    rows = [r for r in under["episodes"]["pa-qmix"] if r["seed"] < first + block["n"]]
    assert len(rows) == block["episodes_sumo"]["pa-qmix"]
    # the file's other blocks are still there
    assert {"transfer", "sumo", "highway", "highway-native"} <= set(load_cross_simulator())


PAPER_SHIELDED = PRETRAINED_DIR / "paper" / "shielded"


def test_paper_shielded_evaluations_share_their_scenarios_and_have_no_collision() -> None:
    """At the paper preset: the runs trained with the shield, the shipped fast runs under the shield and
    the same policies and the baselines without it, all on the same held-out scenarios."""
    files = {
        n: json.loads((PAPER_SHIELDED / f"{n}.json").read_text())
        for n in ("evaluation", "shipped_under_shield", "without_shield")
    }
    assert len({json.dumps(r["config"]["seeds"]) for r in files.values()}) == 1
    for name, result in files.items():
        assert result["config"]["preset"]["name"] == "paper", name
        shielded = name != "without_shield"
        assert result["config"]["preset"]["safety"]["enabled"] == shielded, name
        for label, rows in result["episodes"].items():
            assert len(rows) % 100 == 0, (name, label)
            if shielded:
                assert sum(r["collisions"] for r in rows) == 0, (name, label)
    assert {"idm", "idm-fast", "idm-blind", "pa-qmix", "vqmix"} <= set(
        files["without_shield"]["episodes"]
    )
    for run in sorted(PAPER_SHIELDED.glob("*/seed*")):
        assert json.loads((run / "config.json").read_text())["preset"]["safety"]["enabled"], run
