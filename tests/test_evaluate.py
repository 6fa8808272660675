"""Policies, held-out evaluation (the driver, its results and merging them), figures and the evaluate CLI."""

import json
import math

import pytest

from pamerge.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS, Preset, ScenarioConfig
from pamerge.evaluate import (
    EVAL_SEED_BASE,
    PolicySpec,
    build_result,
    checkpoint_specs,
    eval_seeds,
    evaluate,
    label_groups,
    merge_results,
    parse_checkpoint_arg,
    run_policies,
    summarise,
)
from pamerge.plots import evaluation_comparison, summary_table, training_curves
from pamerge.policies import make_policy
from pamerge.train import TRAIN_SEED_LIMIT, episode_seed, train

QUICK = Preset(
    name="quick",
    scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=60),
    model=PRESETS["tiny"].model,
    train=PRESETS["tiny"].train,
)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    run = train(
        QUICK, "pa-qmix", 0, tmp_path_factory.mktemp("run") / "run", episodes=1, progress=False
    )
    return run / "policy.pt"


def test_evaluation_seeds_are_disjoint_from_training_seeds():
    assert eval_seeds(3) == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1, EVAL_SEED_BASE + 2]
    assert all(
        episode_seed(s, e) < TRAIN_SEED_LIMIT <= EVAL_SEED_BASE for s in range(3) for e in range(50)
    )


def test_evaluate_policies_on_the_same_seeds(policy_file):
    specs = [PolicySpec("pa-qmix", str(policy_file)), PolicySpec("idm"), PolicySpec("random")]
    res = evaluate(specs, QUICK, 3, progress=False)
    assert set(res["summary"]) == {"pa-qmix", "idm", "random"}
    for label, rows in res["episodes"].items():
        assert [r["seed"] for r in rows] == eval_seeds(3)
        s = res["summary"][label]
        assert s["collisions"]["n"] == 3
        assert 0.0 <= s["collision_free"]["mean"] <= 1.0
        assert math.isfinite(s["reward"]["mean"]) and s["mean_speed"]["mean"] >= 0
    again = evaluate(specs[:1], QUICK, 3, progress=False)  # greedy policy: deterministic
    assert again["episodes"]["pa-qmix"] == res["episodes"]["pa-qmix"]


def _steps(env, spec, row) -> None:
    """An episode hook (module level: it must reach the worker processes)."""
    row["hooked"] = f"{spec.key}:{env.episode_metrics()['steps']}"


def test_the_driver_runs_every_spec_on_every_seed_and_calls_the_hook(policy_file):
    specs = [PolicySpec("idm"), PolicySpec("pa-qmix", str(policy_file)), PolicySpec("idm")]
    seeds = [EVAL_SEED_BASE + 4, EVAL_SEED_BASE + 1]
    rows = run_policies(specs, QUICK, seeds, on_episode=_steps, progress=False)
    assert list(rows) == ["idm", "pa-qmix"]
    assert [r["seed"] for r in rows["idm"]] == sorted(seeds * 2)  # sorted; both idm specs pooled
    for label, rs in rows.items():
        assert all(r["hooked"] == f"{label}:{r['steps']}" for r in rs)  # env still at its last step
    plain = evaluate(specs[:2], QUICK, 2, progress=False)["episodes"]["pa-qmix"]
    again = run_policies(specs[1:2], QUICK, eval_seeds(2), progress=False)["pa-qmix"]
    assert again == plain
    with pytest.raises(ValueError, match="at least one scenario seed"):
        run_policies(specs, QUICK, [], progress=False)
    with pytest.raises(ValueError, match="workers = 0 is invalid"):
        run_policies(specs, QUICK, seeds, workers=0, progress=False)
    with pytest.raises(ValueError, match="cannot be sent to worker processes"):
        run_policies(specs, QUICK, seeds, workers=2, on_episode=lambda e, s, r: None)


def _result(label: str, source: str, values: dict[int, float], **config) -> dict:
    rows = {label: [{"seed": s, "source": source, "collisions": v} for s, v in values.items()]}
    spec = PolicySpec(label, None if source == label else source)
    backend = config.pop("backend", "sumo")
    return build_result([spec], QUICK, backend, [1, 2], rows, **config)


def test_build_result_has_the_shipped_shape():
    from pamerge.pretrained import load_evaluation

    res = _result("idm", "idm", {1: 0, 2: 1}, criteria=("overlap", "overlap"))
    assert list(res) == ["config", "episodes", "summary"]
    assert list(res["config"]) == ["preset", "backend", "seeds", "policies", "criteria"]
    assert res["config"]["policies"] == [{"name": "idm", "checkpoint": None, "label": None}]
    assert res["config"]["criteria"] == ["overlap"] and res["config"]["seeds"] == [1, 2]
    assert res["summary"] == summarise(res["episodes"])
    shipped = load_evaluation()
    assert set(res["config"]) <= set(shipped["config"])
    assert set(shipped["config"]["policies"][0]) == set(res["config"]["policies"][0])


def test_merge_results_adds_other_policies_or_fills_columns():
    a = _result("pa-qmix", "a.pt", {2: 1, 1: 0})
    b = _result("pa-qmix", "b.pt", {1: 1, 2: 1})
    idm = _result("idm", "idm", {1: 0, 2: 0})
    both = merge_results(merge_results(a, b), idm)
    assert list(both["episodes"]) == ["pa-qmix", "idm"]
    assert [(r["seed"], r["source"]) for r in both["episodes"]["pa-qmix"]] == [
        (1, "a.pt"),
        (1, "b.pt"),
        (2, "a.pt"),
        (2, "b.pt"),
    ]  # by scenario, the first result's rows first
    assert [p["checkpoint"] for p in both["config"]["policies"]] == ["a.pt", "b.pt", None]
    assert both["summary"]["pa-qmix"]["collisions"]["n"] == 2  # scenarios, checkpoints averaged
    assert both["summary"] == summarise(both["episodes"])
    assert [r["seed"] for r in a["episodes"]["pa-qmix"]] == [2, 1]  # inputs unchanged
    with pytest.raises(ValueError, match="both results hold 'pa-qmix' seed 2 of a.pt"):
        merge_results(both, a)
    with pytest.raises(ValueError, match=r"differ in their backend \('sumo' and 'highway'\)"):
        merge_results(a, _result("idm", "idm", {1: 0, 2: 0}, backend="highway"))
    with pytest.raises(ValueError, match="differ in their criteria"):
        merge_results(a, _result("idm", "idm", {1: 0, 2: 0}, criteria=["mingap"]))

    rerun = _result("pa-qmix", "a.pt", {1: 3, 2: 4})
    filled = merge_results(a, rerun, columns={"collisions": "collisions_mingap"})
    assert filled["episodes"]["pa-qmix"] == [
        {"seed": 2, "source": "a.pt", "collisions": 1, "collisions_mingap": 4},
        {"seed": 1, "source": "a.pt", "collisions": 0, "collisions_mingap": 3},
    ]
    assert filled["config"] == a["config"]
    assert filled["summary"]["pa-qmix"]["collisions_mingap"]["mean"] == 3.5
    with pytest.raises(ValueError, match="'pa-qmix' seed 2 of a.pt is not in the second"):
        merge_results(a, _result("pa-qmix", "a.pt", {1: 3}), columns={"collisions": "c"})
    with pytest.raises(ValueError, match="holds episodes the first does not"):
        merge_results(a, merge_results(rerun, idm), columns={"collisions": "c"})


@pytest.mark.slow
def test_evaluate_in_two_worker_processes_gives_the_same_numbers(policy_file):
    specs = [PolicySpec("pa-qmix", str(policy_file)), PolicySpec("idm")]
    specs += [PolicySpec("idm-blind"), PolicySpec("random")]
    one = evaluate(specs, QUICK, 3, progress=False, on_episode=_steps)
    two = evaluate(specs, QUICK, 3, workers=2, progress=False, on_episode=_steps)
    assert one["episodes"] == two["episodes"] and "hooked" in one["episodes"]["idm"][0]
    assert set(one["episodes"]) == {"pa-qmix", "idm", "idm-blind", "random"}


def test_a_worker_error_reaches_the_caller_and_no_worker_is_left():
    """A worker's exception is raised in the parent; the other worker is stopped, not waited for."""
    import multiprocessing as mp

    from pamerge.evaluate import _map_in_workers

    good = ([PolicySpec("idm")], QUICK.to_dict(), "sumo", [EVAL_SEED_BASE] * 50, False, None)
    bad = ([PolicySpec("idm")], QUICK.to_dict(), "nope", [EVAL_SEED_BASE], False, None)
    with pytest.raises(ValueError, match="backend = 'nope' is invalid"):
        _map_in_workers([good, bad])
    assert mp.active_children() == []


def test_a_random_episode_depends_on_its_scenario_alone():
    """The random baseline draws each episode's actions from (its seed, the scenario seed): a scenario
    gives the same row whichever episodes ran before it in the process (a worker's share of them)."""
    seeds = eval_seeds(3)
    alone = run_policies([PolicySpec("random")], QUICK, seeds[2:], progress=False)["random"]
    after = run_policies([PolicySpec("random")], QUICK, seeds, progress=False)["random"]
    assert after[2] == alone[0]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"workers": 0}, "workers = 0 is invalid: must be an integer >= 1"),
        ({"workers": -3}, "workers = -3 is invalid"),
        ({"episodes": 2.5}, "episodes = 2.5 is invalid"),
        ({"episodes": 0}, "episodes = 0 is invalid: must be an integer in [1, 1,000,000,000]"),
        ({"episodes": 10**10}, "episodes = 10000000000 is invalid"),
    ],
)
def test_bad_counts_are_refused_with_the_value_named(kwargs, message):
    args = {"episodes": 4, **kwargs}
    with pytest.raises(ValueError) as info:
        evaluate([PolicySpec("idm")], PRESETS["tiny"], args.pop("episodes"), **args)
    assert message in str(info.value)


def test_policy_names_and_checkpoints_are_checked(policy_file, tmp_path):
    with pytest.raises(ValueError, match="invalid"):
        make_policy("dqn")
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_policy("pa-qmix")
    with pytest.raises(ValueError, match="holds a pa-qmix"):
        make_policy("vqmix", policy_file)
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupted"):
        make_policy("pa-qmix", tmp_path / "broken.pt")


@pytest.mark.slow
def test_figures_and_table(policy_file, tmp_path):
    res = evaluate(
        [PolicySpec("pa-qmix", str(policy_file)), PolicySpec("idm")], QUICK, 2, progress=False
    )
    evaluation_comparison(res, out=tmp_path / "eval")
    training_curves({"pa-qmix": [policy_file.parent]}, out=tmp_path / "curves")
    for stem in ("eval", "curves"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 1000
        assert (tmp_path / f"{stem}.svg").read_text().startswith("<?xml")
    two = training_curves({"pa-qmix": [policy_file.parent]}, panels=["reward", "collisions"])
    assert [ax.get_title() for ax in two.axes[:2]] == [
        "training: reward per episode",
        "training: collisions per episode",
    ]
    with pytest.raises(
        ValueError, match=r"panels = \['speed'\] is invalid: choose among \['reward', 'mean_speed'"
    ):
        training_curves({"pa-qmix": [policy_file.parent]}, panels=["speed"])
    table = summary_table(res)
    assert table.splitlines()[0].startswith("| policy | n | checkpoints | reward")
    assert "| idm | 2 |" in table


def test_evaluate_cli_writes_json_and_rejects_bad_input(policy_file, tmp_path, capsys):
    out = tmp_path / "res.json"
    assert (
        main(
            [
                "evaluate",
                "--policy",
                "idm",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())["summary"]["idm"]["reward"]["n"] == 1
    assert main(["evaluate", "--policy", "pa-qmix", "--out", str(out)]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_pooled_checkpoints_are_averaged_per_scenario(policy_file):
    spec = PolicySpec("pa-qmix", str(policy_file))
    res = evaluate([spec, spec], QUICK, 2, progress=False)
    s = res["summary"]["pa-qmix"]["reward"]
    assert (s["n"], s["episodes"]) == (2, 4)  # 2 scenarios, each run once per checkpoint
    single = evaluate([spec], QUICK, 2, progress=False)["summary"]["pa-qmix"]["reward"]
    assert s["mean"] == pytest.approx(single["mean"]) and s["ci95"] == pytest.approx(single["ci95"])
    assert all(r["source"] == str(policy_file) for r in res["episodes"]["pa-qmix"])


def test_validation_seeds_never_overlap_training_or_evaluation_seeds():
    from pamerge.seeds import SEED_LIMIT, VALIDATION_SEED_BASE, validation_seeds

    val = validation_seeds(1000)
    assert val[0] == VALIDATION_SEED_BASE and val[-1] < SEED_LIMIT and len(set(val)) == 1000
    # Training seeds are < TRAIN_SEED_LIMIT by construction (a modulo); evaluation seeds stop below the
    # validation range for any allowed number of episodes.
    assert (
        max(episode_seed(s, e) for s in range(5) for e in range(200))
        < TRAIN_SEED_LIMIT
        <= EVAL_SEED_BASE
    )
    assert eval_seeds(3)[-1] < VALIDATION_SEED_BASE
    with pytest.raises(
        ValueError, match="episodes"
    ):  # the largest evaluation would reach the validation range
        eval_seeds(VALIDATION_SEED_BASE - EVAL_SEED_BASE + 1)


def test_a_checkpoint_path_holding_an_equals_sign_is_read_whole(policy_file, tmp_path):
    odd = tmp_path / "lr=1e-3" / "policy.pt"
    odd.parent.mkdir()
    odd.write_bytes(policy_file.read_bytes())
    assert parse_checkpoint_arg(str(odd)) == (None, str(odd))  # an existing path wins
    assert parse_checkpoint_arg(f"seeds={odd}") == (
        "seeds",
        str(odd),
    )  # the label ends at the first =
    assert parse_checkpoint_arg(str(policy_file)) == (None, str(policy_file))
    with pytest.raises(CheckpointError) as info:
        parse_checkpoint_arg(f"{tmp_path}/a=b/policy.pt")
    assert f"neither {tmp_path}/a=b/policy.pt nor b/policy.pt (with label '{tmp_path}/a')" in str(
        info.value
    )
    with pytest.raises(ValueError, match="give PATH or LABEL=PATH"):
        parse_checkpoint_arg(f"={odd}")
    specs, preset = checkpoint_specs([str(odd), f"seeds={odd}"])
    assert [s.key for s in specs] == ["pa-qmix", "seeds"] and preset == QUICK


def test_a_label_labels_the_paths_after_it_in_its_option(policy_file, tmp_path):
    other = tmp_path / "other.pt"
    other.write_bytes(policy_file.read_bytes())
    a, b = str(policy_file), str(other)
    # --checkpoint final=A B --checkpoint A best=B A: a label ends with its option
    flat = label_groups([[f"final={a}", b], [a, f"best={b}", a]])
    assert flat == [f"final={a}", f"final={b}", a, f"best={b}", f"best={a}"]
    specs, _ = checkpoint_specs(flat)
    assert [s.key for s in specs] == ["final", "final", "pa-qmix", "best", "best"]
    with pytest.raises(CheckpointError, match="no such file"):  # a carried label does not hide it
        checkpoint_specs(label_groups([[f"final={a}", str(tmp_path / "missing.pt")]]))


def test_the_result_file_may_not_be_an_input_checkpoint(policy_file, tmp_path):
    with pytest.raises(ValueError) as info:
        checkpoint_specs([str(policy_file)], out=policy_file)
    assert "would overwrite it; give another file" in str(info.value)
    # the same file under another name too
    with pytest.raises(ValueError, match="would overwrite it"):
        checkpoint_specs([str(policy_file)], out=policy_file.parent / ".." / "run" / "policy.pt")
    assert checkpoint_specs([str(policy_file)], out=tmp_path / "res.json")[0]


def test_one_label_does_not_pool_checkpoints_of_different_presets(policy_file, tmp_path):
    data = load_checkpoint(policy_file)
    other = tmp_path / "tiny.pt"
    payload = {k: v for k, v in data.items() if k not in ("format", "version")}
    save_checkpoint(other, {**payload, "preset": PRESETS["tiny"].to_dict()})
    with pytest.raises(ValueError) as info:
        checkpoint_specs([str(policy_file), str(other)])
    assert (
        f"label 'pa-qmix' would pool checkpoints of different presets ('quick': {policy_file}; "
        f"'tiny': {other}); give each its own label (LABEL=PATH)" in str(info.value)
    )
    specs, _ = checkpoint_specs([str(policy_file), f"tiny={other}"])
    assert [s.key for s in specs] == ["pa-qmix", "tiny"]


def test_evaluate_takes_a_preset_name_and_refuses_what_is_not_a_spec():
    with pytest.raises(ValueError, match=r"specs\[0\] = 'idm' is invalid: give PolicySpec objects"):
        evaluate(["idm"], "tiny", 1)
    with pytest.raises(ValueError, match=r"preset = 3 is invalid: give a Preset or a preset name"):
        evaluate([PolicySpec("idm")], 3, 1)
    with pytest.raises(ValueError, match="unknown preset 'tinyy'"):
        evaluate([PolicySpec("idm")], "tinyy", 1)
    res = evaluate([PolicySpec("idm")], "tiny", 1, progress=False)
    assert res["summary"]["idm"]["reward"]["n"] == 1
