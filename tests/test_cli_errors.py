"""The command line's errors (pamerge.cli): every bad value, unreadable checkpoint or unwritable ``--out``
ends with exit status 2 and one line ``pamerge: error: ...``, no traceback, and is found before any
simulation or training runs; ``--debug`` shows the traceback.

Bad inputs are tables, one row per case; then resuming a run with a bad request or a damaged file.
"""

from __future__ import annotations

import os
import pickle
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from pamerge.checkpoint import load_checkpoint, save_checkpoint
from pamerge.cli import main
from pamerge.pretrained import policy_path


def _unwritable_dir() -> Path | None:
    """An existing folder no one can write, not even root (sysfs); None where there is none."""
    for d in (Path("/sys/kernel"), Path("/sys")):
        if d.is_dir():
            try:
                fd, p = tempfile.mkstemp(dir=d)
            except OSError:
                return d
            os.close(fd)
            os.unlink(p)
    return None


UNWRITABLE = _unwritable_dir()
needs_unwritable = pytest.mark.skipif(
    UNWRITABLE is None, reason="no unwritable folder (sysfs) on this machine"
)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Bad inputs on disk: a plain file, a folder, a NaN policy, a pickle with an os.system payload."""
    root = tmp_path_factory.mktemp("bad")
    (root / "plain.txt").write_text("not a folder")
    (root / "folder").mkdir()
    (root / "folder.rrd").mkdir()
    data = load_checkpoint(policy_path("pa-qmix"))
    data["agent"] = {
        k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
        for k, v in data["agent"].items()
    }
    save_checkpoint(
        root / "nan.pt", {k: v for k, v in data.items() if k not in ("format", "version")}
    )

    class Payload:
        def __reduce__(self) -> tuple:
            return (os.system, ("echo pwned",))

    torch.save(
        {"agent": Payload()}, root / "payload_legacy.pt", _use_new_zipfile_serialization=False
    )
    with open(root / "payload_pickle.pt", "wb") as fh:
        pickle.dump({"agent": Payload()}, fh, protocol=2)
    return {
        "root": root,
        "file": root / "plain.txt",
        "dir": root / "folder",
        "nan": root / "nan.pt",
        "legacy": root / "payload_legacy.pt",
        "pickle": root / "payload_pickle.pt",
    }


def _ev(*extra: str) -> list[str]:
    return ["evaluate", "--preset", "tiny", "--policy", "idm", "--episodes", "2", *extra]


CLI_CASES = [
    # (id, argv from the fixture's files, text the one-line error must contain)
    (
        "train --out FILE/sub",
        lambda f: ["train", "--preset", "tiny", "--out", f"{f['file']}/sub"],
        "cannot write there (",
    ),
    (
        "train --out a file",
        lambda f: ["train", "--preset", "tiny", "--out", str(f["file"])],
        "is a file; give a folder",
    ),
    (
        "evaluate --out a directory",
        lambda f: _ev("--out", str(f["dir"])),
        "is a directory; give a file name",
    ),
    (
        "evaluate --out FILE/x.json",
        lambda f: _ev("--out", f"{f['file']}/x.json"),
        "is a file, not a folder",
    ),
    (
        "evaluate --workers 0",
        lambda f: _ev("--workers", "0", "--out", f"{f['root']}/w0.json"),
        "workers = 0 is invalid",
    ),
    (
        "evaluate --workers -3",
        lambda f: _ev("--workers", "-3", "--out", f"{f['root']}/w3.json"),
        "workers = -3 is invalid",
    ),
    (
        "evaluate --checkpoint DIR",
        lambda f: _ev("--checkpoint", str(f["dir"]), "--out", f"{f['root']}/d.json"),
        "is a directory; give a policy.pt or checkpoint.pt",
    ),
    (
        "evaluate --checkpoint missing",
        lambda f: _ev("--checkpoint", f"{f['root']}/none.pt", "--out", f"{f['root']}/m.json"),
        "does not exist",
    ),
    (
        "evaluate --checkpoint NaN weights",
        lambda f: _ev("--checkpoint", str(f["nan"]), "--out", f"{f['root']}/n.json"),
        "has non-finite weights (NaN or inf) in agent.",
    ),
    (
        "old-style pickle, os.system",
        lambda f: _ev("--checkpoint", str(f["legacy"]), "--out", f"{f['root']}/l.json"),
        "holds references to code (posix.system)",
    ),
    (
        "plain pickle, os.system",
        lambda f: _ev("--checkpoint", str(f["pickle"]), "--out", f"{f['root']}/p.json"),
        "holds references to code (posix.system)",
    ),
    (
        "demo --out a file",
        lambda f: ["demo", "--preset", "tiny", "--out", str(f["file"])],
        "is a file; give a folder",
    ),
    (  # was refused only after training both algorithms
        "demo --eval-episodes 0",
        lambda f: [
            "demo",
            "--preset",
            "tiny",
            "--eval-episodes",
            "0",
            "--out",
            f"{f['root']}/demo",
        ],
        "--eval-episodes = 0 is invalid: must be an integer in [1, 1,000,000,000]",
    ),
    (
        "evaluate --episodes 0",
        lambda f: (
            ["evaluate", "--preset", "tiny", "--policy", "idm", "--episodes", "0"]
            + ["--out", f"{f['root']}/e0.json"]
        ),
        "episodes = 0 is invalid",
    ),
    (
        "record --out a directory",
        lambda f: ["record", "--policy", "idm", "--preset", "tiny", "--out", f"{f['dir']}.rrd"],
        "is a directory; give a file name ending in .rrd",
    ),
]
UNWRITABLE_CASES = [
    (
        "train --out unwritable folder",
        lambda: ["train", "--preset", "tiny", "--out", str(UNWRITABLE)],
        "cannot write there",
    ),
    (
        "train --out under unwritable",
        lambda: ["train", "--preset", "tiny", "--out", f"{UNWRITABLE}/run"],
        "cannot write there",
    ),
    (
        "evaluate --out unwritable",
        lambda: _ev("--out", f"{UNWRITABLE}/r.json"),
        "cannot write there",
    ),
    (
        "record --out unwritable",
        lambda: ["record", "--policy", "idm", "--preset", "tiny", "--out", f"{UNWRITABLE}/e.rrd"],
        "cannot write there",
    ),
]


@pytest.fixture
def no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """A bad --out must be found before any episode: reaching a simulator start fails the test."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a simulation started before the bad input was reported")

    from pamerge.highway import HighwaySimulator
    from pamerge.sumo import SumoSimulator

    monkeypatch.setattr(SumoSimulator, "start", refuse)
    monkeypatch.setattr(HighwaySimulator, "start", refuse)


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("pamerge: error: ") and err.count("\n") == 1 and "Traceback" not in err, (
        err
    )
    return err


@pytest.mark.parametrize("argv, match", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input_is_one_line_exit_2(
    files: dict, argv: Callable, match: str, capsys: pytest.CaptureFixture, no_simulation: None
) -> None:
    assert match in _one_line_error(argv(files), capsys)


@needs_unwritable
@pytest.mark.parametrize(
    "argv, match", [c[1:] for c in UNWRITABLE_CASES], ids=[c[0] for c in UNWRITABLE_CASES]
)
def test_cli_unwritable_out_is_found_before_any_work(
    argv: Callable, match: str, capsys: pytest.CaptureFixture, no_simulation: None
) -> None:
    assert match in _one_line_error(argv(), capsys)


@pytest.mark.parametrize("where", ["before the command", "after it"])
def test_debug_shows_the_traceback(files: dict, where: str) -> None:
    argv = _ev("--workers", "0", "--out", f"{files['root']}/dbg.json")
    with pytest.raises(ValueError, match="workers = 0 is invalid"):
        main(["--debug", *argv] if where == "before the command" else [*argv, "--debug"])


def test_any_error_becomes_one_line() -> None:
    """What the CLI prints for an OSError that escapes a command (its file and reason), or a long message."""
    from pamerge.cli import error_line

    assert error_line(NotADirectoryError(20, "Not a directory", "a/b")) == "a/b: Not a directory"
    assert error_line(ValueError("two\nlines")) == "two lines"


# -- resuming a run ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 2-episode tiny run."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--episodes",
                "2",
                "--seed",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    return out


@pytest.mark.slow
def test_resume_with_fewer_episodes_than_done_is_refused(
    run: Path, capsys: pytest.CaptureFixture
) -> None:
    policy = (run / "policy.pt").read_bytes()
    err = _one_line_error(
        [
            "train",
            "--preset",
            "tiny",
            "--episodes",
            "1",
            "--seed",
            "1",
            "--out",
            str(run),
            "--resume",
            "--no-progress",
        ],
        capsys,
    )
    assert "episodes = 1 is invalid: the run in" in err and "already done 2 episodes" in err
    assert (run / "policy.pt").read_bytes() == policy  # not rewritten as a 1-episode policy


def test_resume_with_a_truncated_replay_file_is_one_line(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    (replay,) = copy.glob("replay-e*.npz")
    replay.write_bytes(replay.read_bytes()[: replay.stat().st_size // 2])
    err = _one_line_error(
        [
            "train",
            "--preset",
            "tiny",
            "--episodes",
            "3",
            "--seed",
            "1",
            "--out",
            str(copy),
            "--resume",
            "--no-progress",
        ],
        capsys,
    )
    assert f"replay file {replay} is truncated or corrupted" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--preset", "tiny", "--out", ""],
        ["evaluate", "--policy", "idm", "--out", " "],
        ["sweep", "--out", ""],
        ["demo", "--out", ""],
    ],
    ids=["train", "evaluate", "sweep", "demo"],
)
def test_an_empty_out_is_refused_not_read_as_the_current_folder(
    argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --out: " in err and "is invalid: give a file or folder name" in err, err
    assert list(tmp_path.iterdir()) == []  # nothing written where it ran


def test_evaluate_does_not_overwrite_its_input_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture, no_simulation: None
) -> None:
    ck = tmp_path / "run" / "policy.pt"
    ck.parent.mkdir()
    shutil.copy(policy_path("pa-qmix"), ck)
    before = ck.read_bytes()
    err = _one_line_error(
        ["evaluate", "--checkpoint", str(ck), "--episodes", "1", "--out", str(ck)], capsys
    )
    assert "would overwrite it; give another file" in err
    assert ck.read_bytes() == before


def test_evaluate_reads_a_checkpoint_path_with_an_equals_sign(
    tmp_path: Path, capsys: pytest.CaptureFixture, no_simulation: None
) -> None:
    """No simulation here: the path must be read whole before evaluation would start, so the
    refusal that stops it is the (deliberately) bad --criteria of a non-SUMO backend."""
    ck = tmp_path / "lr=1e-3" / "policy.pt"
    ck.parent.mkdir()
    shutil.copy(policy_path("pa-qmix"), ck)
    argv = ["evaluate", "--checkpoint", str(ck), "--backend", "highway", "--criteria", "mingap"]
    err = _one_line_error([*argv, "--out", str(tmp_path / "r.json")], capsys)
    assert "need backend 'sumo'" in err  # got past the checkpoint: it was found


def _resume(folder: Path, *extra: str) -> list[str]:
    return [
        "train",
        "--preset",
        "tiny",
        "--episodes",
        "3",
        "--seed",
        "1",
        "--out",
        str(folder),
        "--resume",
        "--no-progress",
        *extra,
    ]


def _huge_replay(folder: Path) -> None:
    """The replay file claiming a capacity of 10**13 records (hundreds of TiB were it allocated)."""
    import numpy as np

    (replay,) = folder.glob("replay-e*.npz")
    with np.load(replay) as z:
        arrays = {k: z[k] for k in z.files}
    with open(replay, "wb") as fh:
        np.savez(fh, **{**arrays, "capacity": np.array(10**13)})


def _other_seed_config(folder: Path) -> None:
    import json

    record = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**record, "seed": 0}))


DAMAGED_RUN_FILES = [
    # (id, what is done to a copy of the finished 2-episode run, text the one-line error must contain)
    (
        "metrics.csv deleted",
        lambda f: (f / "metrics.csv").unlink(),
        "metrics.csv does not hold episodes 0..1 (no file), which",
    ),
    (
        "metrics.csv cut mid-row",
        lambda f: (f / "metrics.csv").write_text((f / "metrics.csv").read_text()[:-40]),
        "metrics.csv is damaged (line 3 has too few fields)",
    ),
    (
        "metrics.csv garbage",
        lambda f: (f / "metrics.csv").write_bytes(b"\x00\xff garbage\n\x13\x37"),
        "metrics.csv is damaged (",
    ),
    (
        "metrics.csv a row short",
        lambda f: (f / "metrics.csv").write_text(
            "\n".join(
                line
                for i, line in enumerate((f / "metrics.csv").read_text().splitlines())
                if i != 1
            )
        ),
        "metrics.csv does not hold episodes 0..1 (1 rows)",
    ),
    (
        "validation.csv garbage",
        lambda f: (f / "validation.csv").write_text("a,b\n1,2\n"),
        "validation.csv is damaged (no column 'episode')",
    ),
    (
        "validation.csv deleted",
        lambda f: (f / "validation.csv").unlink(),
        "validation.csv lacks the validation check after episode 2 that",
    ),
    (
        "config.json garbage",
        lambda f: (f / "config.json").write_text("{not json"),
        "config.json cannot be read (",
    ),
    (
        "config.json of another run",
        _other_seed_config,
        "config.json does not match",
    ),
    (
        "replay capacity 1e13",
        _huge_replay,
        "claims capacity = 10,000,000,000,000, not the run's",
    ),
]


@pytest.mark.parametrize(
    "damage, match",
    [c[1:] for c in DAMAGED_RUN_FILES],
    ids=[c[0] for c in DAMAGED_RUN_FILES],
)
def test_resume_refuses_damaged_run_files_in_one_line(
    run: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    no_simulation: None,
    damage: Callable[[Path], None],
    match: str,
) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    damage(copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    err = _one_line_error(_resume(copy), capsys)
    assert match in err
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before  # nothing touched


def test_resume_rewrites_a_deleted_config_from_the_checkpoint(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    (copy / "config.json").unlink()
    assert main(_resume(copy)) == 0, capsys.readouterr().err
    assert (copy / "config.json").read_text() == (run / "config.json").read_text()
    assert len((copy / "metrics.csv").read_text().splitlines()) == 1 + 3
