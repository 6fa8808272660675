"""Training end to end on real SUMO: runs, resumes exactly after a kill, refuses bad checkpoints."""

import csv
import json
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from pamerge.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pamerge.config import PRESETS, Preset, ScenarioConfig
from pamerge.policies import load_policy
from pamerge.qmix import QMixLearner, update_due
from pamerge.train import CSV_COLUMNS, TrainingDiverged, train

TINY = PRESETS["tiny"]
FAST = Preset(
    name="test",
    scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80),
    model=TINY.model,
    train=replace(TINY.train, batch_size=16, learning_starts=16, update_every=2, validate_every=2),
)


def _rows(run: Path, name: str = "metrics.csv") -> list[dict]:
    """A run's CSV without its timing columns."""
    with open(run / name, newline="") as fh:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "seconds")}
            for r in csv.DictReader(fh)
        ]


def _same_weights(a: Path, b: Path) -> bool:
    x, y = load_checkpoint(a), load_checkpoint(b)
    return x["episodes"] == y["episodes"] and all(
        torch.equal(x["agent"][k], y["agent"][k]) for k in x["agent"]
    )


@pytest.mark.slow
def test_train_tiny_preset_end_to_end(tmp_path):
    run = train(TINY, "pa-qmix", 0, tmp_path / "run", progress=False)
    rows = _rows(run)
    assert len(rows) == TINY.train.episodes
    assert list(rows[0]) == [c for c in CSV_COLUMNS if c != "wall_time"]
    assert any(int(r["updates"]) > 0 for r in rows)
    front = [float(r["attention_entropy_front"]) for r in rows]  # relative entropy: 1 = uniform
    assert all(0.0 < e <= 1.0 for e in front if e == e) and any(e == e for e in front)
    for name in ("config.json", "checkpoint.pt", "policy.pt", "best.pt", "validation.csv"):
        assert (run / name).exists()
    checks = _rows(run, "validation.csv")  # tiny: a check after every episode, one scenario each
    assert [int(r["episode"]) for r in checks] == [1, 2, 3] and all(
        r["scenarios"] == "1" for r in checks
    )
    best = load_checkpoint(run / "best.pt")
    chosen = min(
        checks, key=lambda r: (float(r["collisions"]), -float(r["reward"]), int(r["episode"]))
    )
    assert (
        best["kind"] == "best"
        and best["episodes"] == int(chosen["episode"])
        and "collisions" in best["rule"]
    )
    assert load_checkpoint(run / "policy.pt")["kind"] == "final"
    assert load_policy(run / "best.pt").name == "pa-qmix"
    ck = torch.load(run / "checkpoint.pt", weights_only=True)  # loads with weights_only
    assert ck["episode"] == TINY.train.episodes
    policy = load_policy(run / "policy.pt")
    assert policy.name == "pa-qmix"


@pytest.mark.slow
def test_same_seed_same_run_and_kill_resume_continues_identically(tmp_path, kill_after_checkpoint):
    full = train(FAST, "vqmix", 3, tmp_path / "full", episodes=6, progress=False)
    # Kill a second run of the same configuration after its third checkpoint, then resume it.
    code = (
        "import sys; from dataclasses import replace; from pamerge.config import *; from pamerge.train import train\n"
        "T = PRESETS['tiny']\n"
        "P = Preset(name='test', scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80), model=T.model,"
        " train=replace(T.train, batch_size=16, learning_starts=16, update_every=2, validate_every=2))\n"
        "train(P, 'vqmix', 3, sys.argv[1], episodes=6, progress=False)\n"
    )
    part = tmp_path / "killed"
    killed_at = kill_after_checkpoint(code, part, 3)
    assert killed_at < 6, "the run finished before it could be killed; make the test run longer"
    train(FAST, "vqmix", 3, part, episodes=6, resume=True, progress=False)
    assert _rows(part) == _rows(full)
    assert (
        _rows(part, "validation.csv") == _rows(full, "validation.csv")
        and len(_rows(full, "validation.csv")) == 3
    )
    assert _same_weights(full / "policy.pt", part / "policy.pt")
    assert _same_weights(full / "best.pt", part / "best.pt")
    walls = [float(r["wall_time"]) for r in csv.DictReader(open(part / "metrics.csv"))]
    assert walls == sorted(walls)  # wall_time continues across the resume


@pytest.mark.slow
def test_another_seed_gives_another_run(tmp_path):
    a = train(FAST, "vqmix", 1, tmp_path / "a", episodes=2, progress=False)
    b = train(FAST, "vqmix", 2, tmp_path / "b", episodes=2, progress=False)
    assert _rows(a) != _rows(b)
    assert all(r["attention_entropy_front"] == "nan" for r in _rows(a))  # VQMIX has no attention


def test_truncated_and_tampered_checkpoints_are_refused(tmp_path):
    run = train(FAST, "pa-qmix", 0, tmp_path / "run", episodes=1, progress=False)
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_checkpoint(run / "checkpoint.pt")
    with pytest.raises(CheckpointError):
        train(FAST, "pa-qmix", 0, run, episodes=2, resume=True, progress=False)
    evil = tmp_path / "evil.pt"
    torch.save(
        {"format": "pamerge-qmix", "payload": subprocess.Popen}, evil
    )  # not loadable weights-only
    with pytest.raises(CheckpointError, match="refusing|corrupted"):
        load_checkpoint(evil)
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a pamerge checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_resume_refuses_another_configuration(tmp_path):
    # train() itself does every check the command line needs, before anything runs.
    run = train(FAST, "pa-qmix", 0, tmp_path / "run", episodes=1, progress=False)
    before = (run / "metrics.csv").read_text()
    with pytest.raises(
        CheckpointError, match=r"different run configuration \(seed: 0 there, 1 now\)"
    ):
        train(FAST, "pa-qmix", 1, run, episodes=2, resume=True, progress=False)
    changed = FAST.with_overrides(["model.history_norm=window", "train.lr=0.002"])
    with pytest.raises(CheckpointError) as err:
        train(changed, "pa-qmix", 0, run, episodes=2, resume=True, progress=False)
    assert str(err.value) == (
        f"--resume: the run in {run} was trained with a different 'test' preset; resume with the "
        f"same options: --set model.history_norm=row --set train.lr={FAST.train.lr}"
    )
    with pytest.raises(CheckpointError, match="trained without --parallel; resume it without"):
        train(FAST, "pa-qmix", 0, run, episodes=2, resume=True, progress=False, parallel=True)
    with pytest.raises(FileExistsError):
        train(FAST, "pa-qmix", 0, run, episodes=2, progress=False)
    assert (run / "metrics.csv").read_text() == before  # nothing ran


def test_the_update_condition_both_schedules_share():
    tc = FAST.train  # an update every 2 steps once 16 transitions are stored
    due = [t for t in range(1, 40) if update_due(t, t, tc)]
    assert due == list(range(16, 40, 2))
    assert not update_due(20, 15, tc) and update_due(20, 16, tc) and not update_due(21, 100, tc)
    no_start = replace(tc, learning_starts=0)
    assert update_due(2, 1, no_start) and not update_due(2, 0, no_start)  # at least one stored


@pytest.mark.slow
def test_resume_accepts_a_checkpoint_written_before_a_config_field_existed(tmp_path):
    # A run started by an older pamerge has no record of fields added since (here: a ModelConfig field);
    # they read back at their defaults, so the configuration is the same and the run resumes.
    run = train(FAST, "pa-qmix", 0, tmp_path / "run", episodes=1, progress=False)
    ck = load_checkpoint(run / "checkpoint.pt")
    del ck["config"]["preset"]["model"]["positional_encoding"]
    save_checkpoint(run / "checkpoint.pt", ck)
    train(FAST, "pa-qmix", 0, run, episodes=2, resume=True, progress=False)
    assert len(list(csv.DictReader(open(run / "metrics.csv")))) == 2
    # a recorded value that differs is still a different run
    ck = load_checkpoint(run / "checkpoint.pt")
    ck["config"]["preset"]["train"]["lr"] = 1.0
    save_checkpoint(run / "checkpoint.pt", ck)
    with pytest.raises(CheckpointError, match="different 'test' preset; .* --set train.lr=1.0$"):
        train(FAST, "pa-qmix", 0, run, episodes=3, resume=True, progress=False)


@pytest.mark.slow
def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(FAST, "pa-qmix", 0, run, episodes=2, progress=False)
    good = load_checkpoint(run / "checkpoint.pt")
    monkeypatch.setattr(QMixLearner, "update", lambda self, batch, scale=1.0: float("nan"))
    with pytest.raises(TrainingDiverged, match="NaN|nan") as err:
        train(FAST, "pa-qmix", 0, run, episodes=4, resume=True, progress=False)
    assert "checkpoint" in str(err.value)
    kept = load_checkpoint(run / "checkpoint.pt")
    assert kept["episode"] == good["episode"] == 2


def test_bad_arguments_are_clear(tmp_path):
    with pytest.raises(ValueError, match="algo"):
        train(FAST, "dqn", 0, tmp_path / "x")
    with pytest.raises(ValueError, match="seed"):
        train(FAST, "pa-qmix", -1, tmp_path / "x")


@pytest.fixture
def no_simulation(monkeypatch):
    """Arguments must be refused before any work: starting a simulation fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("a simulation started before the bad argument was reported")

    from pamerge.sumo import SumoSimulator

    monkeypatch.setattr(SumoSimulator, "start", refuse)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"episodes": 2.5}, "episodes = 2.5 is invalid: must be an integer >= 1 (the total)"),
        ({"episodes": True}, "episodes = True is invalid: must be an integer >= 1"),  # an int
        ({"episodes": 0}, "episodes = 0 is invalid"),
        ({"episodes": "3"}, "episodes = '3' is invalid"),
        ({"out": ""}, "out = '' is invalid: give a run folder"),
        ({"out": None}, "out = None is invalid: give a run folder"),
        ({"preset": 3}, "preset = 3 is invalid: give a Preset or a preset name, one of ["),
        ({"preset": "tinyy"}, "unknown preset 'tinyy'"),
        ({"preset": "tiny", "episodes": 2.5}, "episodes = 2.5 is invalid"),  # a name is a preset
        (
            {"preset": replace(FAST, train=replace(FAST.train, buffer_size=10**13))},
            "train.buffer_size = 10,000,000,000,000 is invalid: its replay memory would take "
            "689,178.7 GiB, more than this machine's",
        ),
        (
            {"preset": replace(FAST, train=replace(FAST.train, buffer_size=40)), "parallel": True},
            "train.buffer_size = 40 is invalid with parallel (--parallel): the replay must hold one "
            "whole episode, >= scenario.max_steps + 2 = 82 records",
        ),
    ],
)
def test_train_arguments_are_refused_before_any_work(tmp_path, no_simulation, kwargs, message):
    args = {"preset": FAST, "out": tmp_path / "run", "progress": False, **kwargs}
    preset, out = args.pop("preset"), args.pop("out")
    with pytest.raises(ValueError) as info:
        train(preset, "pa-qmix", 0, out, **args)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_two_trainings_never_write_one_run_folder(tmp_path, capsys):
    """A second ``pamerge train`` (fresh or --resume) into a folder a live training holds is refused
    naming the holder; the folder stays the first run's, and its lock goes with it."""
    import os
    import sys
    import time

    from pamerge.cli import main

    out = tmp_path / "run"
    argv = ["train", "--preset", "tiny", "--episodes", "3", "--out", str(out), "--no-progress"]
    first = subprocess.Popen(
        [sys.executable, "-m", "pamerge.cli", *argv, "--seed", "0"],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / ".lock").exists():
            assert first.poll() is None, first.stderr.read()
            assert time.monotonic() < deadline, "the first training never took the lock"
            time.sleep(0.02)
        for extra in (["--seed", "1"], ["--seed", "0", "--resume"]):
            assert main([*argv, *extra]) == 2
            err = capsys.readouterr().err
            assert f"is in use by another training run (pid {first.pid}, since " in err, err
        assert first.wait(timeout=300) == 0, first.stderr.read()
    finally:
        first.kill()
        first.wait()
    assert json.loads((out / "config.json").read_text())["seed"] == 0
    assert load_checkpoint(out / "policy.pt")["seed"] == 0
    assert not (out / ".lock").exists()


@pytest.fixture
def tiny_disk(tmp_path):
    """A real 8 MiB file system (tmpfs) to fill; skipped where none can be mounted (not root)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)], capture_output=True
    )
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.decode().strip()[:80]})")
    yield disk
    subprocess.run(["umount", str(disk)], check=False)


def _fill(disk: Path, leave: int) -> Path:
    """Fill ``disk`` but for about ``leave`` bytes; returns the filler file."""
    filler = disk / "filler"
    with open(filler, "wb") as fh:
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError:
            pass
    with open(filler, "r+b") as fh:
        fh.truncate(max(0, filler.stat().st_size - leave))
    return filler


@pytest.fixture(scope="module")
def two_and_three(tmp_path_factory):
    """A 2-episode run to continue, and the uninterrupted 3-episode run it must become."""
    root = tmp_path_factory.mktemp("disk-runs")
    full = train(FAST, "pa-qmix", 0, root / "full", episodes=3, progress=False)
    return train(FAST, "pa-qmix", 0, root / "run", episodes=2, progress=False), full


@pytest.mark.slow
@pytest.mark.parametrize("full_at", ["replay", "pt"])
def test_a_full_disk_is_named_and_keeps_the_last_checkpoint(two_and_three, tiny_disk, full_at):
    """The disk fills while the replay file is written (numpy's writer), or a .pt file (torch's)."""
    import shutil

    from pamerge.cli import error_line

    first, full = two_and_three
    run = tiny_disk / "run"
    shutil.copytree(first, run)
    kept = (run / "checkpoint.pt").read_bytes()
    named = load_checkpoint(run / "checkpoint.pt")["replay_file"]
    # room for the CSV rows; then for the next replay file too, not for a policy or a checkpoint
    room = 16384 + ((run / named).stat().st_size + 65536 if full_at == "pt" else 0)
    filler = _fill(tiny_disk, room)
    with pytest.raises(OSError) as info:
        train(FAST, "pa-qmix", 0, run, episodes=3, resume=True, progress=False)
    said = error_line(info.value)
    assert f"{run}/" in said and ": No space left on device (" in said, said
    assert "not written: what was there is kept" in said
    assert (".pt:" if full_at == "pt" else ".npz:") in said, said
    assert (run / "checkpoint.pt").read_bytes() == kept
    assert sorted(p.name for p in run.glob("replay-e*")) == [named]  # no orphaned replay file
    assert not list(run.glob(".*.tmp")) and not (run / ".lock").exists()
    filler.unlink()  # space freed: the run continues exactly
    train(FAST, "pa-qmix", 0, run, episodes=3, resume=True, progress=False)
    assert _rows(run) == _rows(full)
    assert _same_weights(run / "policy.pt", full / "policy.pt")


@pytest.mark.slow
def test_extending_a_run_whose_learning_rate_decays_says_it_is_not_an_uninterrupted_run(tmp_path):
    import warnings

    from pamerge.run_folder import RescheduledWarning

    decaying = replace(FAST, train=replace(FAST.train, lr_decay_to=0.5))
    run = train(decaying, "vqmix", 0, tmp_path / "run", episodes=2, progress=False)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        train(decaying, "vqmix", 0, run, episodes=2, resume=True, progress=False)  # its own total
    assert not [w for w in seen if issubclass(w.category, RescheduledWarning)]
    with pytest.warns(RescheduledWarning, match="2-episode run, the rest follow a 3-episode one"):
        train(decaying, "vqmix", 0, run, episodes=3, resume=True, progress=False)
    assert load_checkpoint(run / "checkpoint.pt")["episodes"] == 3
    # a constant learning rate has no schedule to break: extending is exact, and silent
    flat = train(FAST, "vqmix", 0, tmp_path / "flat", episodes=2, progress=False)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        train(FAST, "vqmix", 0, flat, episodes=3, resume=True, progress=False)
    assert not [w for w in seen if issubclass(w.category, RescheduledWarning)]
