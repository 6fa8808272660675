"""Every bad input an outside check tried (issue 11): a clear one-line error, or the correct behaviour.

Bad-input cases are tables, one row per case: the environment and configs (``ValueError`` naming the
value), and the command line (exit status 2, one line ``pamerge: error: ...``, no traceback, and for a
bad ``--out`` nothing simulated first). Then the behaviours: the end of an episode, an atomic
``reset``, numeric infos, ``close()`` cleaning up, NaN checkpoints and resuming.
"""

from __future__ import annotations

import gc
import os
import pickle
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pamerge.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.evaluate import PolicySpec, evaluate
from pamerge.pretrained import policy_path
from pamerge.reward import TERMS

TINY = PRESETS["tiny"].scenario
KEEP = 4  # 0 m/s^2


@pytest.fixture(scope="module")
def env() -> MergeEnv:
    """One SUMO env for the table rows (libsumo runs one simulation per process)."""
    e = MergeEnv(TINY)
    yield e
    e.close()


# -- the environment and configs: one row per bad input ------------------------------------------------
def _step(actions: Any) -> Callable[[MergeEnv], Any]:
    return lambda e: e.step(actions)


def _act(value: Any) -> Callable[[MergeEnv], Any]:
    return lambda e: e.step({e.agents[0]: value})


ENV_CASES = [
    # (id, call on a freshly reset env, error, message it must contain)
    ("0-d float array 4.7", _act(np.array(4.7)), ValueError, "action array(4.7) for veh"),
    ("0-d float array -0.5", _act(np.array(-0.5)), ValueError, "action array(-0.5) for veh"),
    ("0-d float array 2.0", _act(np.array(2.0)), ValueError, "must be an integer in [0, 9)"),
    ("0-d bool array", _act(np.array(True)), ValueError, "action array(True) for veh"),
    ("numpy bool", _act(np.bool_(True)), ValueError, "must be an integer in [0, 9)"),
    ("numpy float", _act(np.float32(3.0)), ValueError, "must be an integer in [0, 9)"),
    (
        "actions a list",
        _step([4, 4]),
        ValueError,
        "actions must be a dict {agent: action index}, got list [4, 4]",
    ),
    (
        "actions None",
        _step(None),
        ValueError,
        "actions must be a dict {agent: action index}, got NoneType None",
    ),
    (
        "actions an int",
        _step(4),
        ValueError,
        "actions must be a dict {agent: action index}, got int 4",
    ),
    (
        "reset options a string",
        lambda e: e.reset(seed=0, options="vehicles"),
        ValueError,
        "options = 'vehicles' is invalid: must be None or a dict",
    ),
    (
        "reset vehicles junk",
        lambda e: e.reset(seed=9, options={"vehicles": "junk"}),
        ValueError,
        "options['vehicles'] = 'junk' is invalid: must be a list of pamerge.scenario.VehicleSpec",
    ),
    (
        "reset vehicles an int",
        lambda e: e.reset(seed=9, options={"vehicles": 5}),
        ValueError,
        "options['vehicles'] = 5 is invalid",
    ),
    (
        "reset seed -1",
        lambda e: e.reset(seed=-1),
        ValueError,
        "seed = -1 is invalid: must be an integer",
    ),
    ("reset seed 1.5", lambda e: e.reset(seed=1.5), ValueError, "seed = 1.5 is invalid"),
    (
        "agent_name out of range",
        lambda e: e.agent_name(4),
        ValueError,
        "slot = 4 is invalid: must be an integer in [-1, 4)",
    ),
    (
        "neighbour_names unknown",
        lambda e: e.neighbour_names("car1"),
        ValueError,
        "unknown agent 'car1'",
    ),
]


@pytest.mark.parametrize(
    "call, error, match", [c[1:] for c in ENV_CASES], ids=[c[0] for c in ENV_CASES]
)
def test_bad_env_input_is_refused_and_changes_nothing(
    env: MergeEnv, call: Callable, error: type, match: str
) -> None:
    env.reset(seed=3)
    before = (
        env.episode_seed,
        env.t,
        list(env.agents),
        env.last_state.obs.copy(),
        env.episode_metrics(),
    )
    last = env.last_state
    with pytest.raises(error) as info:
        call(env)
    assert match in str(info.value) and "\n" not in str(info.value)
    assert env.last_state is last
    assert (env.episode_seed, env.t, list(env.agents)) == before[:3]  # nothing moved, nothing reset
    np.testing.assert_array_equal(env.last_state.obs, before[3])
    assert env.episode_metrics() == before[4]
    env.step({a: KEEP for a in env.agents})  # and the episode goes on


BUILD_CASES = [
    (
        "a Preset as scenario",
        lambda: MergeEnv(PRESETS["tiny"]),
        "scenario = Preset is invalid: must be a pamerge.config.ScenarioConfig or None; a Preset holds both",
    ),
    (
        "a ScenarioConfig as reward",
        lambda: MergeEnv(TINY, ScenarioConfig()),
        "reward = ScenarioConfig is invalid: must be a pamerge.config.RewardWeights",
    ),
    (
        "seed -1",
        lambda: MergeEnv(TINY, seed=-1),
        "seed = -1 is invalid: must be an integer in [0, 2**64)",
    ),
    (
        "seed 1.5",
        lambda: MergeEnv(TINY, seed=1.5),
        "seed = 1.5 is invalid: must be an integer in [0, 2**64)",
    ),
    ("seed True", lambda: MergeEnv(TINY, seed=True), "seed = True is invalid"),
    (
        "pad_absent not a bool",
        lambda: MergeEnv(TINY, pad_absent="yes"),
        "pad_absent = 'yes' is invalid",
    ),
    (
        "accelerations strings",
        lambda: ScenarioConfig(accelerations=("a", "b")),
        "ScenarioConfig.accelerations = ('a', 'b') is invalid: must be a non-empty tuple of numbers",
    ),
    (
        "accelerations bools",
        lambda: ScenarioConfig(accelerations=(True, False)),
        "ScenarioConfig.accelerations = (True, False) is invalid",
    ),
    (
        "accelerations NaN",
        lambda: ScenarioConfig(accelerations=(0.0, float("nan"))),
        "must be a finite number",
    ),
    (
        "evaluate workers 0",
        lambda: evaluate([PolicySpec("idm")], PRESETS["tiny"], 4, workers=0),
        "workers = 0 is invalid: must be an integer >= 1",
    ),
    (
        "evaluate workers -3",
        lambda: evaluate([PolicySpec("idm")], PRESETS["tiny"], 4, workers=-3),
        "workers = -3 is invalid",
    ),
    (
        "evaluate episodes 2.5",
        lambda: evaluate([PolicySpec("idm")], PRESETS["tiny"], 2.5),
        "episodes = 2.5 is invalid",
    ),
]


@pytest.mark.parametrize(
    "build, match", [c[1:] for c in BUILD_CASES], ids=[c[0] for c in BUILD_CASES]
)
def test_bad_construction_is_refused_with_the_value_named(build: Callable, match: str) -> None:
    with pytest.raises(ValueError) as info:
        build()
    assert match in str(info.value)


# -- the command line: one row per bad input -----------------------------------------------------------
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


def test_nan_checkpoint_is_refused_by_load(files: dict) -> None:
    with pytest.raises(CheckpointError, match=r"non-finite weights \(NaN or inf\) in agent\."):
        load_checkpoint(files["nan"])


# -- the end of an episode -----------------------------------------------------------------------------
def test_step_after_the_end_raises_and_counts_nothing(env: MergeEnv) -> None:
    env.reset(seed=4)
    while env.agents:
        env.step({a: KEEP for a in env.agents})
    t, metrics = env.t, env.episode_metrics()
    for _ in range(3):
        with pytest.raises(RuntimeError, match=r"^episode over: call reset\(\)$"):
            env.step({})
        with pytest.raises(RuntimeError, match=r"^episode over: call reset\(\)$"):
            env.step_slots(np.full(TINY.n_vehicles, KEEP))
    assert env.t == t <= TINY.max_steps and env.episode_metrics() == metrics
    env.reset(seed=4)  # and reset() starts a new one
    env.step({a: KEEP for a in env.agents})


def test_reset_that_is_already_over_warns(spec: Callable) -> None:
    """max_steps (2 s) ends before the only vehicle departs (5 s): said at reset, and step() refuses."""
    e = MergeEnv(ScenarioConfig(n_vehicles=1, depart_max=2.0, max_steps=20))
    try:
        with pytest.warns(
            RuntimeWarning, match=r"episode is over at reset\(\).*first departure at 5 s"
        ):
            e.reset(seed=0, options={"vehicles": [spec(0, depart=5.0)]})
        assert e.agents == [] and e.t == 20
        with pytest.raises(RuntimeError, match="episode over"):
            e.step({})
    finally:
        e.close()


def test_a_refused_reset_does_not_advance_the_seed_sequence() -> None:
    a, b = MergeEnv(TINY, seed=5, backend="highway"), MergeEnv(TINY, seed=5, backend="highway")
    try:
        with pytest.raises(ValueError):
            a.reset(options={"vehicles": "junk"})
        a.reset()
        b.reset()
        assert a.episode_seed == b.episode_seed
    finally:
        a.close()
        b.close()


# -- infos, names, state -------------------------------------------------------------------------------
def test_infos_are_numbers_and_names_come_from_a_method(env: MergeEnv) -> None:
    _, infos = env.reset(seed=1)
    for _ in range(60):
        _, _, _, _, infos = env.step({a: KEEP for a in env.agents})
    for a, info in infos.items():
        assert set(info) == {"slot", "front", "opposite", "alive", *(f"r_{t}" for t in TERMS)}
        assert all(isinstance(v, (int, float)) for v in info.values())
        assert env.agent_name(info["slot"]) == a
        assert env.neighbour_names(a) == (
            env.agent_name(info["front"]),
            env.agent_name(info["opposite"]),
        )
    assert env.agent_name(-1) is None
    assert any(info["front"] >= 0 or info["opposite"] >= 0 for info in infos.values())
    assert env.state_space.contains(env.state())


# -- close() -------------------------------------------------------------------------------------------
def test_close_removes_the_sumo_folder_now_without_a_resource_warning() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        e = MergeEnv(TINY)
        folder = Path(e.sim._tmp.name)
        e.reset(seed=0)
        e.close()
        assert not folder.exists()
        e.reset(seed=0)  # a closed env can start again (a fresh folder) ...
        e.step({a: KEEP for a in e.agents})
        e.close()
        e.close()  # ... and closing twice is fine
        del e
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)]
