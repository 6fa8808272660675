"""Two-process training (pamerge.parallel): a fixed schedule, so a seed gives one run, resumable exactly."""

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pamerge.checkpoint import CheckpointError, load_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS, Preset, ScenarioConfig
from pamerge.policies import load_policy
from pamerge.train import train

TINY = PRESETS["tiny"]
FAST = Preset(
    name="test",
    scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80),
    model=TINY.model,
    train=replace(TINY.train, batch_size=16, learning_starts=16, update_every=2, validate_every=2),
)
FAST_CODE = (
    "import sys; from dataclasses import replace; from pamerge.config import *; from pamerge.train import train\n"
    "T = PRESETS['tiny']\n"
    "P = Preset(name='test', scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80), model=T.model,"
    " train=replace(T.train, batch_size=16, learning_starts=16, update_every=2, validate_every=2))\n"
    "train(P, 'pa-qmix', 3, sys.argv[1], episodes=6, progress=False, parallel=True)\n"
)


def _rows(run: Path, name: str = "metrics.csv") -> list[dict]:
    with open(run / name, newline="") as fh:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "seconds")}
            for r in csv.DictReader(fh)
        ]


def _weights(path: Path) -> dict:
    return load_checkpoint(path)["agent"]


@pytest.mark.slow
def test_parallel_run_is_reproducible_and_resumes_exactly_after_a_kill(
    tmp_path, kill_after_checkpoint
):
    full = train(FAST, "pa-qmix", 3, tmp_path / "full", episodes=6, progress=False, parallel=True)
    part = tmp_path / "killed"
    killed_at = kill_after_checkpoint(
        FAST_CODE, part, 3
    )  # the learning process is a daemon child: it goes too
    assert killed_at < 6, "the run finished before it could be killed; make the test run longer"
    train(FAST, "pa-qmix", 3, part, episodes=6, resume=True, progress=False, parallel=True)
    assert _rows(part) == _rows(full) and len(_rows(full)) == 6
    assert _rows(part, "validation.csv") == _rows(full, "validation.csv")
    assert [int(r["episode"]) for r in _rows(full, "validation.csv")] == [2, 4, 6]
    a, b = _weights(full / "policy.pt"), _weights(part / "policy.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert load_policy(full / "best.pt").name == "pa-qmix"


@pytest.mark.slow
def test_parallel_run_does_the_sequential_number_of_updates_and_is_recorded(tmp_path):
    run = train(FAST, "vqmix", 0, tmp_path / "run", episodes=3, progress=False, parallel=True)
    ck = load_checkpoint(run / "checkpoint.pt")
    steps, tc = ck["total_steps"], FAST.train
    due = sum(
        1 for t in range(1, steps + 1) if t % tc.update_every == 0 and t >= tc.learning_starts
    )
    assert sum(int(r["updates"]) for r in _rows(run)) == due > 0
    assert all(np.isfinite(float(r["loss"])) for r in _rows(run) if int(r["updates"]))
    assert load_checkpoint(run / "policy.pt")["schedule"] == "parallel"
    assert '"schedule": "parallel"' in (run / "config.json").read_text()


@pytest.mark.slow
def test_first_episode_is_the_sequential_one_when_no_update_falls_in_it(tmp_path):
    # Same initial weights and the same exploration stream: before any update both schedules act alike.
    late = replace(
        FAST,
        train=replace(
            FAST.train, learning_starts=10_000, buffer_size=10_001, validation_episodes=0
        ),
    )
    seq = train(late, "pa-qmix", 5, tmp_path / "seq", episodes=2, progress=False)
    par = train(late, "pa-qmix", 5, tmp_path / "par", episodes=2, progress=False, parallel=True)
    assert _rows(seq) == _rows(par)  # no update at all: the two runs are the same run


@pytest.mark.slow
def test_schedules_do_not_mix_on_resume(tmp_path, capsys):
    run = train(FAST, "pa-qmix", 0, tmp_path / "run", episodes=1, progress=False)
    with pytest.raises(CheckpointError, match="trained without --parallel; resume it without"):
        train(FAST, "pa-qmix", 0, run, episodes=2, resume=True, progress=False, parallel=True)
    out = tmp_path / "cli"
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "1",
                "--out",
                str(out),
                "--parallel",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "2",
                "--out",
                str(out),
                "--resume",
                "--no-progress",
            ]
        )
        != 0
    )
    assert "trained with --parallel; resume it with --parallel" in capsys.readouterr().err


# -- the learning process's failures reach the user as the sequential loop's do: one line -----------
FAST_SETS = [
    *("--set", "scenario.n_vehicles=3", "--set", "scenario.depart_max=4.0"),
    *("--set", "scenario.max_steps=80", "--set", "train.batch_size=16"),
    *("--set", "train.learning_starts=16", "--set", "train.update_every=2"),
]


def _train_argv(out: Path, episodes: int, *extra: str) -> list[str]:
    return [
        "train",
        "--preset",
        "tiny",
        *FAST_SETS,
        "--seed",
        "3",
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--parallel",
        "--no-progress",
        *extra,
    ]


@pytest.fixture(scope="module")
def parallel_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("parallel") / "run"
    assert main(_train_argv(out, 2)) == 0
    return out


def _flip_replay_record(folder: Path) -> None:
    """16 bytes flipped inside the replay's kinematics: its header reads, the record fails its CRC."""
    import struct
    import zipfile

    (replay,) = folder.glob("replay-e*.npz")
    with zipfile.ZipFile(replay) as z:
        info = z.getinfo("kin.npy")
    blob = bytearray(replay.read_bytes())
    name_len, extra_len = struct.unpack(
        "<HH", blob[info.header_offset + 26 : info.header_offset + 30]
    )
    start = info.header_offset + 30 + name_len + extra_len + info.file_size // 2
    for i in range(16):
        blob[start + i] ^= 0xFF
    replay.write_bytes(bytes(blob))


def _damage_checkpoint(change) -> callable:
    def damage(folder: Path) -> None:
        from pamerge.checkpoint import save_checkpoint

        ck = load_checkpoint(folder / "checkpoint.pt")
        change(ck)
        save_checkpoint(
            folder / "checkpoint.pt",
            {k: v for k, v in ck.items() if k not in ("format", "version")},
        )

    return damage


def _wrong_learner_shape(ck: dict) -> None:
    name = next(iter(ck["learner"]["agent"]))
    ck["learner"]["agent"][name] = torch.zeros(1)


def _garbage_sampling_rng(ck: dict) -> None:
    ck["sampling_rng"] = "not json"


LEARNER_FAILURES = [
    (
        "corrupted replay record",
        _flip_replay_record,
        "is truncated or corrupted (BadZipFile); the run cannot resume from it",
    ),
    (
        "pending records tampered",
        _damage_checkpoint(lambda ck: ck["pending"]["records"].pop("kin")),
        "checkpoint.pt holds a damaged pending episode (records [",
    ),
    (
        "learner state of another shape",
        _damage_checkpoint(_wrong_learner_shape),
        "the learning process could not start from the run's state (ValueError: the checkpoint "
        "does not fit this configuration/algorithm: Error(s) in loading state_dict",
    ),
    (
        "sampling generator garbage",
        _damage_checkpoint(_garbage_sampling_rng),
        "the learning process could not start from the run's state (JSONDecodeError: Expecting "
        "value: line 1 column 1 (char 0)); the checkpoint is damaged or does not fit",
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "damage, said", [c[1:] for c in LEARNER_FAILURES], ids=[c[0] for c in LEARNER_FAILURES]
)
def test_a_learning_process_failure_is_one_line_and_stops_it(
    parallel_run, tmp_path, capsys, damage, said
):
    import multiprocessing as mp
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(parallel_run, copy)
    damage(copy)
    assert main(_train_argv(copy, 3, "--resume")) == 2
    err = capsys.readouterr().err
    assert err.startswith("pamerge: error: ") and err.count("\n") == 1, err
    assert said in err and "Traceback" not in err, err
    assert mp.active_children() == []  # the learning process is gone
    assert not (copy / ".lock").exists()
