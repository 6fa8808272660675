"""`pamerge sweep` on a real local Ray: a 2-task tiny sweep, its folders and summary, skip and resume, the same
metrics as a plain `train` run, and the errors a user can make."""

from __future__ import annotations

import csv
import json
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from pamerge.cli import main
from pamerge.config import PRESETS
from pamerge.stats import seed_summary
from pamerge.sweep import (
    MAX_SEEDS,
    RunSpec,
    import_ray,
    parse_seeds,
    run_config,
    run_state,
    summary_markdown,
    sweep,
)
from pamerge.train import train

ray = pytest.importorskip("ray")  # in the dev install; `pip install 'pamerge[sweep]'` elsewhere
TINY = PRESETS["tiny"]


def _rows(run: Path) -> list[dict]:
    """A run's metrics.csv without its timing column."""
    with open(run / "metrics.csv", newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(fh)]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (starting one takes several seconds); sweep() uses it and leaves it up."""
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=128 * 2**20)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_tiny_sweep_trains_resumes_skips_and_matches_plain_train(local_ray, tmp_path):
    out = tmp_path / "sweep"
    # A killed task: vqmix seed 0 stopped after its 2nd checkpoint, before policy.pt (the tiny preset
    # checkpoints every episode). The sweep must resume it, and train pa-qmix seed 0 from scratch.
    train(TINY, "vqmix", 0, out / "vqmix" / "seed0", episodes=2, progress=False)
    (out / "vqmix" / "seed0" / "policy.pt").unlink()
    lines: list[str] = []
    result = sweep(
        TINY,
        ["pa-qmix", "vqmix"],
        [0],
        out,
        eval_episodes=2,
        baselines=["idm"],
        report=lines.append,
    )
    assert result["runs"] == {"pa-qmix/seed0": "new", "vqmix/seed0": "resume"}
    assert any("training 2/2 done" in line for line in lines) and any(
        "evaluation 3/3 done" in line for line in lines
    )
    for algo in ("pa-qmix", "vqmix"):
        run = out / algo / "seed0"
        for name in ("config.json", "metrics.csv", "checkpoint.pt", "policy.pt", "best.pt"):
            assert (run / name).exists(), f"{run / name} missing"
        assert len(_rows(run)) == TINY.train.episodes
    for name in ("evaluation.json", "summary.json", "summary.md", "seeds.png"):
        assert (out / name).exists()

    # The evaluation holds every run and baseline on the same 2 held-out scenarios; sources are relative.
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert sorted(evaluation["episodes"]) == ["idm", "pa-qmix", "vqmix"]
    assert {r["source"] for r in evaluation["episodes"]["pa-qmix"]} == {"pa-qmix/seed0/policy.pt"}
    assert [r["seed"] for r in evaluation["episodes"]["idm"]] == [10**9, 10**9 + 1]
    summary = json.loads((out / "summary.json").read_text())
    for label in ("pa-qmix", "vqmix", "idm"):
        s = summary["labels"][label]
        assert s["seeds"] == 1 and s["scenarios"] == 2
        rows = evaluation["episodes"][label]
        assert s["collisions"]["mean"] == pytest.approx(
            sum(r["collisions"] for r in rows) / len(rows)
        )
    assert summary["tests"]["pa-qmix vs vqmix"]["collisions"]["labellings"] == 2  # 1 seed a side
    assert "| pa-qmix | 1 | 2 |" in (out / "summary.md").read_text()

    # A Ray worker trains exactly what `pamerge train` trains in this process, and a resumed task
    # continues exactly as an uninterrupted run.
    for algo in ("pa-qmix", "vqmix"):
        plain = train(TINY, algo, 0, tmp_path / f"plain-{algo}", progress=False)
        assert _rows(out / algo / "seed0") == _rows(plain), algo

    # A second call finds both runs finished: nothing is trained again.
    before = (out / "pa-qmix" / "seed0" / "policy.pt").stat().st_mtime_ns
    again = sweep(TINY, ["pa-qmix", "vqmix"], [0], out, eval_episodes=0, report=lines.append)
    assert (
        again["runs"] == {"pa-qmix/seed0": "done", "vqmix/seed0": "done"} and again["train"] == {}
    )
    assert (out / "pa-qmix" / "seed0" / "policy.pt").stat().st_mtime_ns == before

    # A run whose config.json predates a config field (read back at its default) is the same run.
    cfg = json.loads((out / "pa-qmix" / "seed0" / "config.json").read_text())
    del cfg["preset"]["train"]["lr_decay_to"]
    (out / "pa-qmix" / "seed0" / "config.json").write_text(json.dumps(cfg))
    assert (
        run_state(
            RunSpec("pa-qmix", 0, out / "pa-qmix" / "seed0"),
            run_config(TINY, "pa-qmix", 0, "sumo"),
            TINY.train.episodes,
        )
        == "done"
    )

    # The same folder with another configuration is refused before anything runs.
    with pytest.raises(
        ValueError, match=r"another configuration \(preset.model.d_model: 16 there, 32 now"
    ):
        sweep(PRESETS["small"], ["pa-qmix"], [0], out, eval_episodes=0)
    with pytest.raises(ValueError, match="finished run of 3 episodes, the sweep asks for 5"):
        sweep(TINY, ["pa-qmix"], [0], out, episodes=5, eval_episodes=0)


def test_the_sweep_evaluation_merges_its_task_results_with_relative_sources(tmp_path):
    from pamerge.evaluate import PolicySpec, build_result, merge_results
    from pamerge.sweep import _evaluation

    specs = [PolicySpec(a, str(tmp_path / a / "seed0" / "policy.pt")) for a in ("pa-qmix", "vqmix")]
    specs.append(PolicySpec("idm"))
    parts = {
        spec.checkpoint or spec.name: build_result(
            [spec],
            TINY,
            "sumo",
            [10**9, 10**9 + 1],
            {
                spec.key: [
                    {"seed": s, "source": spec.checkpoint or spec.name, "collisions": k}
                    for s in (10**9, 10**9 + 1)
                ]
            },
        )
        for k, spec in enumerate(specs)
    }
    ev = _evaluation(parts, specs, tmp_path)
    assert list(ev["episodes"]) == ["pa-qmix", "vqmix", "idm"]
    assert {r["source"] for r in ev["episodes"]["vqmix"]} == {"vqmix/seed0/policy.pt"}
    assert [p["checkpoint"] for p in ev["config"]["policies"]] == [
        "pa-qmix/seed0/policy.pt",
        "vqmix/seed0/policy.pt",
        None,
    ]
    assert parts[specs[0].checkpoint]["episodes"]["pa-qmix"][0]["source"] == specs[0].checkpoint
    assert ev["summary"]["vqmix"]["collisions"]["mean"] == 1.0
    assert (
        ev["summary"]
        == merge_results(
            merge_results(parts[specs[0].checkpoint], parts[specs[1].checkpoint]), parts["idm"]
        )["summary"]
    )


def test_summary_markdown_reports_seeds_baselines_and_the_test():
    rows = {
        "pa-qmix": [
            {
                "source": f"pa-qmix/seed{k}/policy.pt",
                "seed": j,
                "collisions": c,
                "collision_free": 1 - c,
                "mean_speed": 20.0 + k,
                "reward": 100.0,
            }
            for k, c in enumerate((0.0, 0.5, 0.0))
            for j in range(2)
        ],
        "vqmix": [
            {
                "source": f"vqmix/seed{k}/policy.pt",
                "seed": j,
                "collisions": 1.0,
                "collision_free": 0.0,
                "mean_speed": 15.0,
                "reward": 50.0 + k,
            }
            for k in range(3)
            for j in range(2)
        ],
        "idm": [
            {
                "source": "idm",
                "seed": j,
                "collisions": 0.0,
                "collision_free": 1.0,
                "mean_speed": 12.0,
                "reward": 80.0,
            }
            for j in range(2)
        ],
    }
    metrics = ["collisions", "collision_free", "mean_speed", "reward"]
    text = summary_markdown(seed_summary({"episodes": rows}, metrics=metrics, n_boot=50), metrics)
    assert "| pa-qmix | 3 | 2 | 0.167 ± 0.717 |" in text  # t(2) = 4.303: 4.303 * 0.2887 / sqrt(3)
    assert "| idm | 1 | 2 | 0.000 [0.000, 0.000] |" in text
    assert "- pa-qmix collisions per seed (seed0, seed1, seed2): 0.000, 0.500, 0.000" in text
    assert "- collisions: diff -0.833" in text and "(exact, 20 labellings)" in text


def test_parse_seeds_counts_a_range_before_building_it():
    assert len(parse_seeds(f"0-{MAX_SEEDS - 1}")) == MAX_SEEDS
    with pytest.raises(ValueError, match=r"--seeds = '0-10000' is invalid: 10,001 seeds"):
        parse_seeds(f"0-{MAX_SEEDS}")
    with pytest.raises(ValueError, match="100,000,000 seeds, each a training run; a sweep takes"):
        parse_seeds("0-99999999")  # built the whole set first: MemoryError after 45 s


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"eval_episodes": 10**10}, "--eval-episodes = 10000000000 is invalid: must be an integer"),
        ({"eval_episodes": -1}, "--eval-episodes = -1 is invalid"),
        ({"eval_episodes": 2.5}, "--eval-episodes = 2.5 is invalid"),
    ],
)
def test_sweep_values_are_checked_before_ray_and_any_training(
    monkeypatch, tmp_path, kwargs, message
):
    def no_ray():
        raise AssertionError("Ray was started (and the runs trained) before the bad value was seen")

    monkeypatch.setattr("pamerge.sweep.import_ray", no_ray)
    with pytest.raises(ValueError, match=re.escape(message)):
        sweep(TINY, ["vqmix"], [0], tmp_path / "s", **kwargs)


def test_an_address_nobody_answers_at_fails_in_bounded_time_naming_it(tmp_path):
    """ray.init retried an address with nothing listening for ever; the sweep refuses it at once."""
    with socket.socket() as s:  # a port nothing listens on once this socket is closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    argv = ["sweep", "--preset", "tiny", "--seeds", "0", "--address", address]
    done = subprocess.run(
        [sys.executable, "-m", "pamerge.cli", *argv, "--out", str(tmp_path / "s")],
        capture_output=True,
        text=True,
        timeout=180,  # a bound against retrying for ever; most of it is importing torch and Ray
    )
    assert done.returncode == 2, done.stderr
    assert f"pamerge: error: --address = '{address}': no Ray cluster answers there" in done.stderr
    assert "Connection refused" in done.stderr and not (tmp_path / "s" / "vqmix").exists()


def test_parse_seeds_ranges_lists_and_errors():
    assert parse_seeds("0-9") == list(range(10))
    assert parse_seeds("0,2,5") == [0, 2, 5]
    assert parse_seeds("5, 0-2,2") == [0, 1, 2, 5]
    for bad in ("", "0-x", "5-2", "a", "1,,2", "-3"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0-x"], "--seeds = '0-x' is invalid"),
        (["--algo", "qmix"], "--algo = 'qmix' is invalid: choose from ['pa-qmix', 'vqmix']"),
        (["--baselines", "idm,idm-slow"], "--baselines = 'idm-slow' is invalid"),
        (["--checkpoint-kind", "last"], None),  # argparse's own choice error
        (["--eval-episodes", "-1"], "--eval-episodes = -1 is invalid"),
        (["--num-cpus", "0"], "--num-cpus = 0 is invalid"),
        (["--set", "train.lr=fast"], "--set train.lr='fast' is invalid: expected a number"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, message):
    try:
        code = main(
            ["sweep", "--preset", "tiny", "--seeds", "0", "--out", str(tmp_path / "s"), *args]
        )
    except SystemExit as exit_:  # argparse exits with status 2
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    if message:
        assert f"pamerge: error: {message}" in err


def test_missing_ray_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(RuntimeError, match=r"pip install 'pamerge\[sweep\]'"):
        import_ray()
    assert main(["sweep", "--preset", "tiny", "--seeds", "0", "--out", str(tmp_path / "s")]) == 2
    assert (
        "needs Ray, which is not installed: pip install 'pamerge[sweep]'" in capsys.readouterr().err
    )


@pytest.mark.slow
def test_a_sweep_trains_on_the_parallel_batched_schedule_as_train_does(local_ray, tmp_path):
    out = tmp_path / "sweep"
    result = sweep(TINY, ["vqmix"], [0], out, eval_episodes=0, parallel=True, envs=2, report=print)
    assert result["runs"] == {"vqmix/seed0": "new"}
    config = json.loads((out / "vqmix" / "seed0" / "config.json").read_text())
    assert config["schedule"] == "parallel" and config["envs"] == 2
    plain = train(TINY, "vqmix", 0, tmp_path / "plain", progress=False, parallel=True, envs=2)
    assert _rows(out / "vqmix" / "seed0") == _rows(plain)
    # The same folder on another schedule is refused before anything runs, naming the options.
    with pytest.raises(ValueError, match=r"another configuration .*--parallel/--envs"):
        sweep(TINY, ["vqmix"], [0], out, eval_episodes=0)
    with pytest.raises(ValueError, match=r"envs = 0 is invalid"):
        sweep(TINY, ["vqmix"], [0], out, eval_episodes=0, envs=0)
