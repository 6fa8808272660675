"""Ctrl-C and SIGTERM stop every process a command started: real ``pamerge`` subprocesses are signalled
once their simulations run, and must exit with 130 / 143 in bounded time, say what they left, and leave
no process, no SUMO temporary folder and no result file behind. Then the helpers of
:mod:`pamerge.interrupt` one by one."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from pamerge.interrupt import Terminated, keep_handlers, signals_held, terminate_raises

MARK = "PAMERGE_SIGNAL_TEST"
"""An environment variable every process a command starts inherits: how the test finds them all (Ray's
daemons included, which leave the process group)."""
START_LIMIT = 240.0  # s until the command's simulations run (imports are slow on a loaded machine)
STOP_LIMIT = 60.0  # s from the signal to the exit: a bound against a hang, not a speed figure

needs_proc = pytest.mark.skipif(
    not Path("/proc/self/environ").exists(), reason="finds processes through /proc (Linux)"
)


def _marked(value: str) -> list[int]:
    """PIDs of the live processes whose environment holds ``MARK=value``."""
    found = []
    needle = f"{MARK}={value}".encode()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if needle in (d / "environ").read_bytes().split(b"\0"):
                found.append(int(d.name))
        except OSError:  # gone, or not ours
            pass
    return found


def _as_a_job() -> None:
    """In the command's process before it starts: SIGINT and SIGTERM at their defaults, as a shell with
    job control starts a job, even when the tests themselves run where SIGINT is ignored (a background
    job of a non-interactive shell, ``nohup make test &``: Python then keeps it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Command:
    """``python -m pamerge.cli ARGV`` (or ``python -c script ARGV``) in its own session, as a shell
    runs a job, with its own TMPDIR."""

    def __init__(self, argv: list[str], tmp_path: Path, *, script: str | None = None) -> None:
        # Short: Ray puts its sockets under TMPDIR, and a socket path has at most 107 bytes.
        self.tmp = Path(tempfile.mkdtemp(prefix="pm-sig-", dir="/tmp"))
        self.mark = uuid.uuid4().hex
        self.log = tmp_path / "stderr.txt"
        env = {**os.environ, "TMPDIR": str(self.tmp), MARK: self.mark, "OMP_NUM_THREADS": "1"}
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, *(["-c", script] if script else ["-m", "pamerge.cli"]), *argv],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=err,
                start_new_session=True,
                preexec_fn=_as_a_job,
            )

    def sumo_folders(self) -> list[Path]:
        return list(self.tmp.glob("pamerge-sumo-*"))

    def wait_until(self, ready, what: str) -> None:
        deadline = time.monotonic() + START_LIMIT
        while not ready():
            assert self.proc.poll() is None, f"ended before {what}: {self.log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, f"no {what} within {START_LIMIT} s"
            time.sleep(0.05)

    def stop(self, signum: int, *, group: bool) -> tuple[int, float, str]:
        """Send ``signum`` (to the whole process group, as a terminal's Ctrl-C does, or to the command
        only, as ``kill PID``); returns the exit status, the seconds it took and the error output."""
        t0 = time.monotonic()
        (os.killpg if group else os.kill)(self.proc.pid, signum)
        try:
            rc = self.proc.wait(timeout=STOP_LIMIT)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"still running {STOP_LIMIT} s after the signal (a hang)")
        return rc, time.monotonic() - t0, self.log.read_text()

    def left(self) -> list[int]:
        """The processes of this command still alive (waiting a little for ones exiting now)."""
        deadline = time.monotonic() + 5.0
        while _marked(self.mark) and time.monotonic() < deadline:
            time.sleep(0.1)
        return _marked(self.mark)

    def kill(self) -> None:
        for pid in _marked(self.mark):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture
def command(tmp_path: Path):
    made: list[Command] = []

    def start(argv: list[str], script: str | None = None) -> Command:
        made.append(Command(argv, tmp_path, script=script))
        return made[-1]

    yield start
    for c in made:  # whatever a failing test left
        c.kill()
        shutil.rmtree(c.tmp, ignore_errors=True)


def _assert_stopped_cleanly(c: Command, rc: int, err: str, status: int, out: Path) -> None:
    assert rc == status, err
    assert "Traceback" not in err, err
    assert c.left() == [], "processes of the command outlived it"
    assert c.sumo_folders() == [], "SUMO temporary folders left behind"
    assert not out.exists(), "a result file was written by an interrupted command"
    assert not list(out.parent.glob(f".{out.name}.*")), "a temporary result file was left"


@needs_proc
@pytest.mark.slow
@pytest.mark.parametrize(
    "signum, group, status, said",
    [
        (
            signal.SIGINT,
            True,
            130,
            "pamerge: interrupted; nothing written to",
        ),  # Ctrl-C in a terminal
        (
            signal.SIGTERM,
            False,
            143,
            "pamerge: terminated (SIGTERM); nothing written to",
        ),  # kill PID
        (
            signal.SIGTERM,
            True,
            143,
            "pamerge: terminated (SIGTERM); nothing written to",
        ),  # the group
    ],
    ids=["ctrl-c", "sigterm", "sigterm-group"],
)
def test_a_signal_stops_evaluate_and_its_workers(
    command, tmp_path: Path, signum: int, group: bool, status: int, said: str
) -> None:
    out = tmp_path / "result.json"
    c = command(
        ["evaluate", "--preset", "tiny", "--policy", "idm", "random", "--episodes", "200"]
        + ["--workers", "2", "--out", str(out)]
    )
    c.wait_until(lambda: len(c.sumo_folders()) >= 2, "simulation in both workers")
    time.sleep(0.5)
    rc, _, err = c.stop(signum, group=group)
    _assert_stopped_cleanly(c, rc, err, status, out)
    assert said in err and "written only once every episode has run" in err


@needs_proc
@pytest.mark.slow
def test_sigterm_stops_record_without_a_file(command, tmp_path: Path) -> None:
    out = tmp_path / "episode.rrd"
    c = command(
        ["record", "--policy", "idm", "--preset", "paper", "--seed", "1", "--out", str(out)]
    )
    c.wait_until(lambda: len(c.sumo_folders()) >= 1, "simulation")
    rc, _, err = c.stop(signal.SIGTERM, group=False)
    _assert_stopped_cleanly(c, rc, err, 143, out)
    assert f"pamerge: terminated (SIGTERM); nothing written to {out}" in err


@needs_proc
@pytest.mark.slow
def test_sigterm_stops_training_which_can_resume(command, tmp_path: Path) -> None:
    run = tmp_path / "run"
    c = command(["train", "--preset", "tiny", "--out", str(run), "--no-progress"])
    c.wait_until(lambda: len(c.sumo_folders()) >= 1, "simulation")
    rc, _, err = c.stop(signal.SIGTERM, group=False)
    assert rc == 143 and "Traceback" not in err, err
    assert "a training run can continue with --resume" in err
    assert c.left() == [] and c.sumo_folders() == []
    assert not (run / ".lock").exists()  # the run folder's lock goes with the run


@needs_proc
@pytest.mark.slow
@pytest.mark.parametrize(
    "signum, group, status, said",
    [
        (signal.SIGINT, True, 130, "pamerge: interrupted; run the same sweep again"),
        (signal.SIGTERM, False, 143, "pamerge: terminated (SIGTERM); run the same sweep again"),
    ],
    ids=["ctrl-c", "sigterm"],
)
def test_a_signal_stops_a_sweep_its_tasks_and_its_local_ray(
    command, tmp_path: Path, signum: int, group: bool, status: int, said: str
) -> None:
    pytest.importorskip("ray")
    c = command(
        ["sweep", "--preset", "tiny", "--algo", "vqmix", "--seeds", "0", "--num-cpus", "1"]
        + ["--eval-episodes", "0", "--out", str(tmp_path / "sweep")]
    )
    c.wait_until(lambda: len(c.sumo_folders()) >= 1, "a training task's simulation")
    rc, _, err = c.stop(signum, group=group)
    assert rc == status and "Traceback" not in err, err
    assert said in err
    assert c.left() == [], "Ray's processes outlived the sweep"
    assert c.sumo_folders() == [], "the training task did not close its simulation"


@needs_proc
@pytest.mark.slow
def test_ctrl_c_stops_a_sweeps_evaluation(command, tmp_path: Path) -> None:
    """The evaluation phase too (a trained run, then its evaluation, one task per policy): Ctrl-C stops
    the tasks with their simulations and Ray, and no evaluation.json is written."""
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    argv = ["sweep", "--preset", "tiny", "--algo", "vqmix", "--seeds", "0", "--num-cpus", "1"]
    argv += ["--baselines", "idm", "--out", str(out)]
    trained = subprocess.run(
        [sys.executable, "-m", "pamerge.cli", *argv, "--eval-episodes", "0"],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert trained.returncode == 0, trained.stderr[-2000:]
    c = command([*argv, "--eval-episodes", "500"])
    c.wait_until(lambda: len(c.sumo_folders()) >= 1, "an evaluation task's simulation")
    rc, _, err = c.stop(signal.SIGINT, group=True)
    assert rc == 130 and "Traceback" not in err, err
    assert "pamerge: interrupted; run the same sweep again" in err
    assert c.left() == [], "Ray's processes outlived the sweep"
    assert c.sumo_folders() == [], "the evaluation task did not close its simulation"
    assert not (out / "evaluation.json").exists()


SCRIPTS = {
    "evaluate": (
        "import sys\n"
        "from pamerge.config import PRESETS\n"
        "from pamerge.evaluate import PolicySpec, evaluate\n"
        "evaluate([PolicySpec('idm')], PRESETS['tiny'], 200, progress=False)\n"
    ),
    "record_episode": (
        "import sys\n"
        "from pamerge.config import PRESETS\n"
        "from pamerge.env import MergeEnv\n"
        "from pamerge.policies import make_policy\n"
        "from pamerge.record import record_episode\n"
        "p = PRESETS['paper']\n"
        "env = MergeEnv(p.scenario, p.reward, controller='idm')\n"
        # the env's SUMO folder exists from here on, before record_episode runs: a mark once it steps
        "env.snapshot_hooks.append(lambda s: open(sys.argv[1] + '.stepping', 'w').close())\n"
        "try:\n"
        "    record_episode(make_policy('idm'), env, 1, sys.argv[1])\n"
        "finally:\n"
        "    env.close()\n"
    ),
}


@needs_proc
@pytest.mark.slow
@pytest.mark.parametrize("what", sorted(SCRIPTS))
def test_sigterm_stops_the_library_calls_outside_the_cli(
    command, tmp_path: Path, what: str
) -> None:
    """A script calling evaluate() or record_episode() gets the same: envs closed, exit status 143."""
    out = tmp_path / "episode.rrd"
    c = command([str(out)], script=SCRIPTS[what])
    stepping = Path(f"{out}.stepping")  # (the record_episode script's mark: inside the call)
    c.wait_until(
        lambda: len(c.sumo_folders()) >= 1 and (what != "record_episode" or stepping.exists()),
        "simulation",
    )
    rc, _, err = c.stop(signal.SIGTERM, group=False)
    _assert_stopped_cleanly(c, rc, err, 143, out)


# -- the helpers ---------------------------------------------------------------------------------------
def test_terminate_raises_turns_sigterm_into_an_exit_with_143() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated) as info:
        with terminate_raises():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs before this ends
    assert info.value.code == 143 and isinstance(info.value, SystemExit)
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.fixture
def ctrl_c_raises():
    """Python's own SIGINT handler for the test, also where the tests run with SIGINT ignored."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_signals_held_delivers_a_signal_after_the_block(ctrl_c_raises) -> None:
    steps = []
    with pytest.raises(KeyboardInterrupt):
        with signals_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            steps.append("the block ran to its end")
    assert steps == ["the block ran to its end"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_keep_handlers_undoes_a_library_that_replaces_them() -> None:
    with terminate_raises():
        mine = signal.getsignal(signal.SIGTERM)
        with keep_handlers():
            signal.signal(signal.SIGTERM, lambda *a: sys.exit(15))  # what ray.init does
        assert signal.getsignal(signal.SIGTERM) is mine


@pytest.mark.parametrize(
    "signum, raised", [(signal.SIGTERM, Terminated), (signal.SIGINT, KeyboardInterrupt)]
)
def test_a_signal_swallowed_by_a_c_callback_is_delivered_after_it(signum, raised, capsys) -> None:
    """A handler's exception inside a callback from C (ctypes here; numba's llvmlite in real runs) cannot
    propagate: the signal is sent again once the callback has returned, and nothing is printed."""
    import ctypes

    callback = ctypes.CFUNCTYPE(None)(lambda: signal.raise_signal(signum))
    reached = False
    with pytest.raises(raised):
        with terminate_raises():
            callback()  # the handler raises in here; ctypes swallows it
            reached = True
            time.sleep(5.0)  # the signal again, within this
    assert reached
    assert "Traceback" not in capsys.readouterr().err
