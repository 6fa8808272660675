"""The run folder's layout (pamerge.run_folder): the configuration record and its one "same run" rule,
the CSVs, the checkpoint files and the resume checks. No simulation runs here; training writes and
resumes real folders in test_train.py and test_parallel.py."""

from __future__ import annotations

import json
import os
import socket
import subprocess

import numpy as np
import pytest
import torch

from pamerge.checkpoint import CheckpointError
from pamerge.config import PRESETS
from pamerge.replay import ReplayBuffer
from pamerge.run_folder import (
    DIAGNOSTIC_COLUMNS,
    LOCK,
    METRICS_COLUMNS,
    VALIDATION_COLUMNS,
    FolderInUse,
    RunConfig,
    checkpoint_payload,
    episode_row,
    locked,
    read_config,
    read_csv,
    read_metrics,
    read_validation,
    resume_from,
    save_replay,
    with_updates,
    write_checkpoint,
    write_config,
    write_csv,
    write_metrics,
)

TINY = PRESETS["tiny"]
RUN = RunConfig(TINY, "pa-qmix", 3, "sumo")


def test_the_record_is_config_json_and_reads_back(tmp_path):
    write_config(tmp_path, RUN)
    text = (tmp_path / "config.json").read_text()
    assert json.loads(text) == json.loads(
        json.dumps({"preset": TINY.to_dict(), "algo": "pa-qmix", "seed": 3, "backend": "sumo"})
    )  # the format runs have always had: no "schedule" for a sequential run
    assert RunConfig.from_json(read_config(tmp_path)) == RUN
    parallel = RunConfig(TINY, "pa-qmix", 3, "sumo", "parallel")
    assert parallel.to_json()["schedule"] == "parallel"
    assert read_config(tmp_path / "nowhere") is None
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="config.json cannot be read"):
        read_config(tmp_path)
    with pytest.raises(ValueError, match="schedule = 'both' is invalid"):
        RunConfig(TINY, "pa-qmix", 3, "sumo", "both")


def test_differences_compare_presets_as_presets():
    recorded = json.loads(json.dumps(RUN.to_json()))
    assert RUN.differences(recorded) == []
    del recorded["preset"]["model"]["positional_encoding"]  # written before the field existed
    assert RUN.differences(recorded) == []
    recorded["preset"]["model"]["d_model"] = 32
    recorded["seed"] = 4
    assert [tuple(d) for d in RUN.differences(recorded)] == [
        ("preset.model.d_model", 32, 16),
        ("seed", 4, 3),
    ]
    assert [
        d.key for d in RunConfig(TINY, "pa-qmix", 3, "sumo", "parallel").differences(RUN.to_json())
    ] == ["schedule"]


def test_resume_problem_names_what_would_rebuild_the_run(tmp_path):
    recorded = RUN.to_json()
    assert RUN.resume_problem(recorded, tmp_path) is None
    changed = RunConfig(
        TINY.with_overrides(["model.history_features=relative"]), "pa-qmix", 3, "sumo"
    )
    assert changed.resume_problem(recorded, tmp_path) == (
        f"--resume: the run in {tmp_path} was trained with a different 'tiny' preset; resume with "
        f"the same options: --set model.history_features=absolute"
    )
    scaled = RunConfig(TINY.with_overrides(["model.feature_scale=1,1,1,1"]), "pa-qmix", 3, "sumo")
    assert "--set model.feature_scale=0.01,0.1,0.1,0.2" in scaled.resume_problem(recorded, tmp_path)
    parallel = RunConfig(TINY, "pa-qmix", 3, "sumo", "parallel")
    assert parallel.resume_problem(recorded, tmp_path).endswith(
        "was trained without --parallel; resume it without --parallel"
    )
    assert RUN.resume_problem(parallel.to_json(), tmp_path).endswith(
        "was trained with --parallel; resume it with --parallel"
    )
    other = RunConfig(TINY, "vqmix", 3, "sumo").resume_problem(recorded, tmp_path)
    assert "different run configuration (algo: 'pa-qmix' there, 'vqmix' now)" in other
    assert "different run configuration" in RUN.resume_problem(None, tmp_path)


def test_csv_files_round_trip_and_read_as_arrays(tmp_path):
    row = with_updates(
        episode_row(
            0, 17, {"reward": 1.5}, {"attention_entropy_front": float("nan")}, 0.9, 1.23456
        ),
        [1.0, 2.0],
    )
    assert row["wall_time"] == 1.235 and row["loss"] == 1.5 and row["updates"] == 2
    assert np.isnan(with_updates(row, [])["loss"]) and with_updates(row, [])["updates"] == 0
    full = {c: row.get(c, "") for c in METRICS_COLUMNS}
    write_metrics(tmp_path, [full, {**full, "episode": 1}])
    assert [r["episode"] for r in read_csv(tmp_path / "metrics.csv")] == ["0", "1"]
    table = read_metrics(tmp_path)
    assert list(table) == list(METRICS_COLUMNS)  # the diagnostics of rows without them: NaN
    assert all(np.isnan(table[k]).all() for k in DIAGNOSTIC_COLUMNS)
    stats = {k: float(i) for i, k in enumerate(DIAGNOSTIC_COLUMNS)}
    assert {k: with_updates(row, [1.0], stats | {"other": 1.0})[k] for k in stats} == stats
    assert (
        table["episode"].tolist() == [0.0, 1.0] and np.isnan(table["attention_entropy_front"]).all()
    )
    assert np.isnan(table["collisions"]).all()  # an empty cell reads as NaN
    assert read_csv(tmp_path / "none.csv") == [] and read_validation(tmp_path) is None
    write_csv(tmp_path / "validation.csv", VALIDATION_COLUMNS, [])
    assert read_validation(tmp_path) is None  # a header and no check yet


def _checkpoint(folder, run, episode=2, **extra):
    net = torch.nn.Linear(2, 2)
    replay = f"replay-e{episode}.npz"
    sc, tc = run.preset.scenario, run.preset.train  # an empty replay of the run's shape
    save_replay(folder / replay, ReplayBuffer(tc.buffer_size, sc.n_vehicles, sc.window))
    payload = checkpoint_payload(
        run,
        episode=episode,
        episodes=run.preset.train.episodes,
        total_steps=40,
        agent=net,
        mixer=net,
        learner={},
        replay_file=replay,
        best=None,
        rng=np.random.default_rng(0),
        **extra,
    )
    write_checkpoint(folder, payload)


def test_resume_checks_the_folder_before_anything_runs(tmp_path):
    (tmp_path / "replay-e1.npz").write_bytes(b"old")
    _checkpoint(tmp_path, RUN)
    assert sorted(p.name for p in tmp_path.glob("replay-e*")) == ["replay-e2.npz"]  # old one pruned
    rows = [{"episode": e, "wall_time": 10.0 * e} for e in range(3)]
    write_csv(tmp_path / "metrics.csv", ("episode", "wall_time"), rows)
    write_csv(tmp_path / "validation.csv", ("episode",), [{"episode": 2}, {"episode": 3}])
    resumed = resume_from(tmp_path, RUN, 5)
    assert resumed.episode == 2 and resumed.total_steps == 40 and resumed.best is None
    assert [r["episode"] for r in resumed.rows] == ["0", "1"] and resumed.elapsed == 10.0
    assert [r["episode"] for r in resumed.validation_rows] == ["2"]
    rng = np.random.default_rng(99)
    resumed.restore_rngs(rng)
    assert rng.random() == np.random.default_rng(0).random()
    with pytest.raises(ValueError, match="episodes = 1 is invalid: .* already done 2 episodes"):
        resume_from(tmp_path, RUN, 1)
    with pytest.raises(CheckpointError, match="different run configuration"):
        resume_from(tmp_path, RunConfig(TINY, "pa-qmix", 4, "sumo"), 5)
    (tmp_path / "replay-e2.npz").unlink()
    with pytest.raises(CheckpointError, match="replay-e2.npz .named by checkpoint.pt. is missing"):
        resume_from(tmp_path, RUN, 5)
    with pytest.raises(CheckpointError, match="does not exist"):
        resume_from(tmp_path / "empty", RUN, 5)


def test_a_pending_episode_is_not_yet_a_row(tmp_path):
    # A two-process checkpoint holds the acted episode whose updates are still to come.
    parallel = RunConfig(TINY, "pa-qmix", 3, "sumo", "parallel")
    pending = {"episode": 1, "row": {"episode": 1, "wall_time": 12.5}}
    _checkpoint(tmp_path, parallel, pending=pending, sampling_rng="{}")
    write_csv(tmp_path / "metrics.csv", ("episode", "wall_time"), [{"episode": 0, "wall_time": 5}])
    resumed = resume_from(tmp_path, parallel, 4)
    assert [r["episode"] for r in resumed.rows] == ["0"] and resumed.elapsed == 12.5


def _lock_of(pid: int, host: str | None = None) -> str:
    return f"{pid}\n{host or socket.gethostname()}\n2026-12-18 10:00:00\n"


def test_the_lock_is_held_for_the_block_and_removed_after_it(tmp_path):
    with locked(tmp_path) as path:
        assert path == tmp_path / LOCK
        assert path.read_text().split("\n")[:2] == [str(os.getpid()), socket.gethostname()]
        with pytest.raises(FolderInUse) as info:  # a second holder, even this process
            with locked(tmp_path):
                pass
        assert f"is in use by another training run (pid {os.getpid()}, since " in str(info.value)
    assert not path.exists()
    with pytest.raises(KeyError), locked(tmp_path):  # an error in the block releases it too
        raise KeyError("x")
    assert list(tmp_path.iterdir()) == []


def test_a_live_holder_is_named_and_a_dead_ones_lock_is_taken_over(tmp_path):
    alive = subprocess.Popen(["sleep", "30"])
    try:
        (tmp_path / LOCK).write_text(_lock_of(alive.pid))
        with pytest.raises(FolderInUse) as info, locked(tmp_path):
            pass
        assert f"pid {alive.pid}, since 2026-12-18 10:00:00): wait for it to end" in str(info.value)
        assert "\n" not in str(info.value)
    finally:
        alive.kill()
        alive.wait()
    (tmp_path / LOCK).write_text(_lock_of(alive.pid))  # now a dead pid: a stale lock
    with locked(tmp_path) as path:
        assert path.read_text().startswith(f"{os.getpid()}\n")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / LOCK).write_text(_lock_of(os.getpid()))  # our own pid, reused: not ours, stale
    with locked(tmp_path):
        pass


def test_a_lock_from_another_host_or_unreadable_is_refused_saying_what_to_do(tmp_path):
    (tmp_path / LOCK).write_text(_lock_of(1, "elsewhere"))
    with pytest.raises(FolderInUse) as info, locked(tmp_path):
        pass
    assert "(pid 1 on host elsewhere, since" in str(info.value)
    assert f"if that process is gone, delete {tmp_path / LOCK}" in str(info.value)
    (tmp_path / LOCK).write_text("garbage")
    with pytest.raises(FolderInUse, match="has a lock file that cannot be read"), locked(tmp_path):
        pass
    assert (tmp_path / LOCK).read_text() == "garbage"  # left for the user to judge


def test_a_run_folder_without_the_diagnostic_columns_resumes_plots_and_loads(tmp_path):
    """metrics.csv of an older pamerge has no diagnostic columns: the run resumes (its old rows keep
    them empty), and its tables read, plot and load."""
    import csv

    from pamerge.plots import training_curves
    from pamerge.policies import load_policy
    from pamerge.run_folder import DIAGNOSTIC_COLUMNS, METRICS_COLUMNS, read_metrics
    from pamerge.train import train

    OLD_COLUMNS = [c for c in METRICS_COLUMNS if c not in DIAGNOSTIC_COLUMNS]  # before them
    run = train(PRESETS["tiny"], "pa-qmix", 0, tmp_path / "run", episodes=2, progress=False)
    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    with open(run / "metrics.csv", "w", newline="") as fh:  # as an older pamerge wrote it
        w = csv.DictWriter(fh, fieldnames=OLD_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    old = read_metrics(run)
    assert "td_error" not in old and len(old["episode"]) == 2
    train(PRESETS["tiny"], "pa-qmix", 0, run, episodes=3, resume=True, progress=False)
    table = read_metrics(run)
    assert list(table) == list(METRICS_COLUMNS)
    assert np.isnan(table["td_error"][:2]).all() and np.isfinite(table["td_error"][2])
    for k in OLD_COLUMNS:
        if k != "wall_time":
            np.testing.assert_array_equal(table[k][:2], old[k])
    training_curves({"pa-qmix": [run]})
    load_policy(run / "policy.pt")
