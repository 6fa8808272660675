"""Training throughput: environment steps/s and gradient updates/s during training, where the time goes,
peak memory, and the projected wall time of a full preset (default: the paper's 1000 episodes), for the
previous update and the current one side by side.

    python benchmarks/training_throughput.py [--preset paper [small tiny]] [--algo pa-qmix] [--steps 3000]
        [--updates 60] [--rounds 3] [--threads 1]
        [--policy pamerge/pretrained/small/pa-qmix/seed3/best.pt] [--eps 0.05]

It runs the real training pieces (MergeEnv on libsumo, epsilon-greedy acting with the utility network,
replay, QMixLearner.update) for a fixed number of environment steps and times them separately:
environment (SUMO + information states), inference (the utility network's forward), replay writes,
replay sampling and the gradient update. The projection is
episodes x (steps per episode / env rate + updates per episode / update rate) + validation.

**Previous and current update, side by side.** The gradient updates are timed for two learners on the
same mini-batches, alternating round by round (each keeps its fastest round): ``previous``, the update
before the cheaper one (:class:`ReferenceLearner` of ``benchmarks/update_speed.py``: every network's
``forward`` on all ``(B, N)`` slots and the multi-tensor AdamW), and ``current``, ``QMixLearner.update``
as training runs it (with ``torch.compile`` where the preset sets ``TrainConfig.compile``; its compile
time is measured and added to the run once). The acting side is the same code for both and is timed
once. All times are CPU seconds of this process (``time.process_time``; libsumo runs in it), so the
projection is that of a quiet core even when the machine is shared.

**Episode length decides the projection.** An untrained network with epsilon = 0.3 crashes early (about
a quarter of the steps of a trained run), so timing it projects a run far shorter than the real one.
``--policy`` loads a trained utility network (any shipped ``best.pt``/``policy.pt`` of the same
algorithm: the network is per agent, so a ``small``-preset policy also drives the ``paper`` and ``tiny``
scenarios; it acts with its own model sizes) and ``--eps 0.05`` (the floor of every preset) makes the
timed episodes those of the late, dominant part of training. The printout says which episodes were timed.

It also projects ``pamerge train --parallel`` (:mod:`pamerge.parallel`): acting and validation in one
process, the updates in the other, overlapped, so a run takes ``episodes x max(acting, learning)`` per
episode (the transfers between the processes, a few ms per episode, are left out).

**Batched acting, ``--envs K``** (:mod:`pamerge.vector`; ``--envs 1 2 4 8`` times each K): the same
epsilon-greedy acting in blocks of K episodes in K env processes, one batched forward per step, the
K values timed side by side in alternating rounds (one set of worker processes per K, kept across rounds).
Its CPU seconds are this process's (the forward, the transfers, the replay writes) plus the workers'
(``/proc/PID/stat``), so ``env steps/s per acting CPU second`` projects the acting side on one quiet
core; wall-clock steps/s are printed beside (both cores, and whatever else the machine runs). "Idle env
slots" is the share of a block's K x (longest episode) steps in which an env had finished its episode
and waited for the block's longest one. The projections on 2 cores, per episode, with ``a`` the acting
side's CPU seconds (all its processes), ``m`` this process's share of it (one process: at most one core)
and ``l`` the learning's: ``--envs K`` alone ``max(m, a / 2) + l`` (the workers step on both cores, then
the updates run), ``--parallel --envs K`` ``max(l, m, (a + l) / 2)`` (both sides share the two cores;
the learning process is one thread).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import time
from collections.abc import Sequence

import numpy as np
import torch

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.bench import load_benchmark
from pamerge.benchtools import peak_rss_mib, table
from pamerge.config import PRESETS, Preset, get_preset
from pamerge.env import MergeEnv
from pamerge.policies import load_policy
from pamerge.qmix import EpsilonGreedyActor, QMixLearner
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout
from pamerge.vector import VectorEnv, act_block

LEARNERS = ("previous", "current")
"""The two updates timed side by side (see the module docstring)."""


class _TimedActor:
    """Wraps the training actor and adds up the CPU seconds spent choosing actions (the network's forward)."""

    def __init__(self, actor: EpsilonGreedyActor) -> None:
        self.actor, self.seconds = actor, 0.0
        self.name, self.controller = actor.name, actor.controller

    def act(self, state):
        t = time.process_time()
        out = self.actor.act(state)
        self.seconds += time.process_time() - t
        return out


@dataclasses.dataclass
class Acting:
    """What the acting loop measured: CPU seconds by part, episode lengths and the replay it filled."""

    steps: int
    seconds: float
    inference_s: float
    write_s: float
    ep_lengths: list[int]
    present: list[int]
    replay: ReplayBuffer

    @property
    def env_s(self) -> float:
        """SUMO and the information states: the acting time less inference and replay writes."""
        return self.seconds - self.inference_s - self.write_s

    @property
    def rate(self) -> float:
        """Environment steps per CPU second, inference and replay writes included."""
        return self.steps / self.seconds


@dataclasses.dataclass
class Projection:
    """One learner's projected run (seconds); ``compile_s`` is paid once per run."""

    update_s: float
    sample_s: float
    compile_s: float
    per_episode: float
    total: float
    acting_ep: float
    learning_ep: float
    parallel_total: float

    @property
    def pace(self) -> str:
        """Which side sets the pace of ``--parallel``."""
        return "acting" if self.acting_ep >= self.learning_ep else "learning"


def _all_cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the compiler's C++ builds run in those)."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _actor_learner(preset: Preset, algo: str, policy: str | None) -> QMixLearner:
    """The learner whose utility network acts: the preset's (untrained) or ``policy``'s, at its own sizes."""
    sc, tc = preset.scenario, preset.train
    if not policy:
        return QMixLearner(sc, preset.model, tc, attention=get_algorithm(algo).attention)
    trained = load_policy(policy)
    if trained.name != algo:
        raise SystemExit(
            f"--policy {policy} is a {trained.name} policy; this benchmark times --algo {algo}"
        )
    learner = QMixLearner(sc, trained.preset.model, tc, attention=trained.agent.attention)
    learner.agent.load_state_dict(trained.agent.state_dict())
    return learner


def act(preset: Preset, learner: QMixLearner, eps: float, steps: int) -> Acting:
    """``steps`` environment steps of epsilon-greedy acting into a fresh replay, each part timed."""
    sc = preset.scenario
    replay = ReplayBuffer(max(steps + 10, 1000), sc.n_vehicles, sc.window)
    env = MergeEnv(sc, preset.reward, seed=0)
    actor = _TimedActor(EpsilonGreedyActor(learner, np.random.default_rng(0), eps))
    done, episodes, ep_lengths, present, write_s = 0, 0, [], [], 0.0
    t0 = time.process_time()
    try:
        while done < steps:
            j = -1
            for step in rollout(env, actor, episodes):
                tw = time.process_time()
                j = replay.add_step(episodes, step, j)
                write_s += time.process_time() - tw
                present.append(int(step.next.alive.sum()))
                done += 1
                if step.next.done:
                    ep_lengths.append(step.next.t)
                elif done >= steps:
                    break
            episodes += 1
    finally:
        env.close()
    return Acting(
        done, time.process_time() - t0, actor.seconds, write_s, ep_lengths, present, replay
    )


@dataclasses.dataclass
class EnvsActing:
    """What acting with K envs measured (CPU seconds of this process and of the workers, wall seconds)."""

    k: int
    steps: int
    main_s: float
    worker_s: float
    wall_s: float
    ep_lengths: list[int]
    idle: float

    @property
    def cpu_rate(self) -> float:
        """Environment steps per CPU second of the acting side (this process and its K workers)."""
        return self.steps / (self.main_s + self.worker_s)


def _proc_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def act_envs(
    preset: Preset,
    learner: QMixLearner,
    eps: float,
    steps: int,
    venv: VectorEnv,
    first_episode: int,
    into: EnvsActing,
) -> int:
    """Blocks of ``venv.n`` episodes (scenario seeds ``first_episode, ...``) acted in lockstep until
    ``steps`` env steps are done, added to ``into``; returns the next episode number."""
    sc = preset.scenario
    k = venv.n
    rng = np.random.default_rng(first_episode)
    actors = [EpsilonGreedyActor(learner, rng, eps) for _ in range(k)]
    buffer = (sc.max_steps + 2, sc.n_vehicles, sc.window, sc.n_actions, False)
    workers = sum(_proc_cpu_seconds(p) for p in venv.pids)
    cpu, wall, done, ep = time.process_time(), time.perf_counter(), 0, first_episode
    slots = idle = 0
    while done < steps:
        acted = act_block(venv, actors, [(ep + i, ep + i, eps) for i in range(k)], buffer)
        lengths = [a.steps for a in acted]
        done += sum(lengths)
        slots += k * max(lengths)
        idle += k * max(lengths) - sum(lengths)
        into.ep_lengths += lengths
        ep += k
    into.main_s += time.process_time() - cpu
    into.wall_s += time.perf_counter() - wall
    into.worker_s += sum(_proc_cpu_seconds(p) for p in venv.pids) - workers
    into.steps += done
    into.idle = (into.idle * (into.steps - done) + idle / max(slots, 1) * done) / into.steps
    return ep


def time_envs(
    preset: Preset, learner: QMixLearner, eps: float, steps: int, ks: Sequence[int], rounds: int
) -> tuple[Acting, dict[int, EnvsActing]]:
    """Today's in-process acting (:func:`act`, K = 1) and :func:`act_envs` for each K in ``ks``,
    ``steps`` env steps each, in ``rounds`` alternating rounds (K = 1 first in each)."""
    sc = preset.scenario
    venvs = {}
    out = {k: EnvsActing(k, 0, 0.0, 0.0, 0.0, [], 0.0) for k in ks}
    ones: list[Acting] = []
    try:
        for k in ks:
            venvs[k] = VectorEnv(sc, preset.reward, "sumo", 0, k)
            _warm_up(venvs[k], learner, sc.n_vehicles)
        nxt = dict.fromkeys(ks, 0)
        for _ in range(rounds):
            ones.append(act(preset, learner, eps, steps // rounds))
            for k in ks:
                nxt[k] = act_envs(preset, learner, eps, steps // rounds, venvs[k], nxt[k], out[k])
    finally:
        for v in venvs.values():
            v.close()
    one = Acting(
        sum(a.steps for a in ones),
        sum(a.seconds for a in ones),
        sum(a.inference_s for a in ones),
        sum(a.write_s for a in ones),
        [n for a in ones for n in a.ep_lengths],
        [n for a in ones for n in a.present],
        ones[-1].replay,
    )
    return one, out


def _warm_up(venv: VectorEnv, learner: QMixLearner, n: int) -> None:
    """Outside the timing: each worker's first steps (numba loads its compiled kernels) and the agent
    network's trace of every row count a batched forward uses (:func:`pamerge.vector.batched_values`)."""
    for i in range(venv.n):
        venv.send_reset(i, 0, 10**6 + i)
        venv.receive(i)
        for _ in range(3):
            venv.send_step(i, np.full(n, -1))
            venv.receive(i)
    obs_dim = learner.agent.obs_dim
    rows = 2
    while True:
        learner.agent.decide_with_attention(torch.zeros(min(rows, n * venv.n), obs_dim))
        if rows >= n * venv.n:
            break
        rows *= 2


def envs_projection(
    preset: Preset, acting: Acting, envs: EnvsActing, cur: Projection
) -> tuple[float, float, str]:
    """Projected runs (s) with ``--envs K`` and ``--parallel --envs K`` from the measured rates (module
    docstring), and which side sets the pace of the second."""
    tc = preset.train
    ep_len = (
        float(np.mean(acting.ep_lengths)) if acting.ep_lengths else float(preset.scenario.max_steps)
    )
    validation = cur.acting_ep - ep_len / acting.rate  # per episode, in this process
    a = ep_len / envs.cpu_rate + validation
    m = ep_len * envs.main_s / envs.steps + validation
    learn = cur.learning_ep
    seq = tc.episodes * (max(m, a / 2) + learn) + cur.compile_s
    par_ep = max(learn, m, (a + learn) / 2)
    pace = "learning" if par_ep == learn else ("acting (this process)" if par_ep == m else "both")
    return seq, tc.episodes * par_ep + cur.compile_s, pace


def time_updates(
    preset: Preset, algo: str, replay: ReplayBuffer, updates: int, rounds: int
) -> tuple[dict[str, float], float, float]:
    """CPU seconds per update of each of :data:`LEARNERS` (best of ``rounds`` alternating rounds of
    ``updates`` mini-batches, the same batches and initial weights for both), CPU seconds per replay
    sample, and the current learner's compile time (0 unless the preset compiles: the CPU seconds, the
    compiler's subprocesses included, of its first update, which compiles the forward and the backward)."""
    sc, tc = preset.scenario, preset.train
    attention = get_algorithm(algo).attention
    reference = load_benchmark("update").ReferenceLearner

    def make(cls: type[QMixLearner], train: object) -> QMixLearner:
        torch.manual_seed(0)  # the same initial weights for both
        return cls(sc, preset.model, train, attention=attention)

    learners = {
        "previous": make(reference, dataclasses.replace(tc, compile=False)),
        "current": make(QMixLearner, tc),
    }
    rng = np.random.default_rng(0)
    start = time.process_time()
    batches = [replay.sample(tc.batch_size, rng) for _ in range(updates)]
    sample_s = (time.process_time() - start) / updates
    compile_s = 0.0
    for (
        name,
        learner,
    ) in learners.items():  # warm-up; compiles the current one's update if it compiles
        cpu = _all_cpu_seconds()
        learner.update(batches[0], tc.reward_scale)
        if name == "current" and tc.compile:
            compile_s = _all_cpu_seconds() - cpu
    best = dict.fromkeys(learners, np.inf)
    for _ in range(rounds):
        for name, learner in learners.items():
            start = time.process_time()
            for batch in batches:
                learner.update(batch, tc.reward_scale)
            best[name] = min(best[name], (time.process_time() - start) / updates)
    return best, sample_s, compile_s


def project(
    preset: Preset, acting: Acting, update_s: float, sample_s: float, compile_s: float
) -> Projection:
    """A full run of ``preset`` from the measured rates, sequential and ``--parallel``."""
    sc, tc = preset.scenario, preset.train
    ep_len = float(np.mean(acting.ep_lengths)) if acting.ep_lengths else float(sc.max_steps)
    per_update = update_s + sample_s
    per_episode = ep_len / acting.rate + (ep_len / tc.update_every) * per_update
    validation = (
        (tc.episodes // tc.validate_every) * tc.validation_episodes * ep_len / acting.rate
        if tc.validate_every
        else 0.0
    )
    # --parallel (pamerge.parallel): acting and validation in one process, sampling + updates in the
    # other, overlapped episode by episode, so the slower side sets the pace.
    acting_ep = ep_len / acting.rate + validation / tc.episodes
    learning_ep = (ep_len / tc.update_every) * per_update
    return Projection(
        update_s=update_s,
        sample_s=sample_s,
        compile_s=compile_s,
        per_episode=per_episode,
        total=tc.episodes * per_episode + validation + compile_s,
        acting_ep=acting_ep,
        learning_ep=learning_ep,
        parallel_total=tc.episodes * max(acting_ep, learning_ep) + compile_s,
    )


def _report(
    name: str, preset: Preset, args: argparse.Namespace, acting: Acting, proj: dict
) -> None:
    """The per-preset block: rates, the current learner's split of the time, both projections."""
    sc, tc = preset.scenario, preset.train
    eps = args.eps if args.eps is not None else (0.05 if args.policy else 0.3)
    timed = (
        f"trained utility network from {args.policy}, epsilon {eps:g}"
        if args.policy
        else f"untrained network, epsilon {eps:g}: episodes end early, so this UNDERSTATES a real run"
    )
    ep_len = float(np.mean(acting.ep_lengths)) if acting.ep_lengths else float(sc.max_steps)
    cur = proj["current"]
    print(
        f"preset {name}, {args.algo}, N = {sc.n_vehicles}, batch {tc.batch_size}, update every "
        f"{tc.update_every} steps, torch threads {args.threads}, compile {tc.compile}"
    )
    print(f"timed episodes: {timed}")
    print(
        f"{'env steps/s (acting, incl. inference)':42s} {acting.rate:10.0f}   "
        f"(mean {np.mean(acting.present):.1f} agents present)"
    )
    for learner in LEARNERS:
        p = proj[learner]
        print(
            f"{'gradient updates/s (incl. sampling), ' + learner:42s} "
            f"{1 / (p.update_s + p.sample_s):10.2f}   ({1e3 * p.update_s:.1f} ms per update)"
        )
    if cur.compile_s:
        print(f"{'compiling the current update (CPU s, once)':42s} {cur.compile_s:10.1f}")
    print(
        f"{'mean episode length (steps)':42s} {ep_len:10.0f}   ({len(acting.ep_lengths)} finished "
        f"episodes, max_steps {sc.max_steps})"
    )
    print(f"{'projected time per episode (s)':42s} {cur.per_episode:10.1f}")
    print(
        f"{'projected wall time, ' + str(tc.episodes) + ' episodes (min)':42s} {cur.total / 60:10.1f}   "
        f"(incl. validation; the current update)"
    )
    scale = tc.episodes * ep_len / acting.steps
    n_updates = tc.episodes * ep_len / tc.update_every
    validation = cur.total - tc.episodes * cur.per_episode - cur.compile_s
    shares = {
        "environment (SUMO + states)": acting.env_s * scale,
        "inference (utility network)": acting.inference_s * scale,
        "replay writes": acting.write_s * scale,
        "replay sampling": cur.sample_s * n_updates,
        "gradient updates": cur.update_s * n_updates + cur.compile_s,
        "validation (greedy episodes)": validation,
    }
    for part, sec in shares.items():
        print(f"  {part:40s} {sec / cur.total:10.0%}")
    print(
        f"{'projected wall time, --parallel (min)':42s} {cur.parallel_total / 60:10.1f}   "
        f"({cur.pace} sets the pace: acting {cur.acting_ep:.1f} s, learning {cur.learning_ep:.1f} s "
        f"per episode)"
    )
    print(
        f"{'replay bytes per transition':42s} {acting.replay.bytes_per_transition():10.0f}   "
        f"({acting.replay.bytes_per_transition() * tc.buffer_size / 1e9:.2f} GB at capacity "
        f"{tc.buffer_size:,})"
    )


def _report_envs(
    name: str, preset: Preset, acting: Acting, envs: dict[int, EnvsActing], cur: Projection
) -> list[list[object]]:
    """The ``--envs K`` rows of one preset, K = 1 (today's in-process acting) first."""
    rows: list[list[object]] = [
        [
            name,
            1,
            acting.rate,
            float("nan"),
            "100%",
            "-",
            cur.total / 60,
            cur.parallel_total / 60,
            cur.pace,
        ]
    ]
    for k, e in envs.items():
        seq, par, pace = envs_projection(preset, acting, e, cur)
        rows.append(
            [
                name,
                k,
                e.cpu_rate,
                e.steps / e.wall_s,
                f"{e.main_s / (e.main_s + e.worker_s):.0%}",
                f"{e.idle:.0%}",
                seq / 60,
                par / 60,
                pace,
            ]
        )
    return rows


def projection_rows(name: str, preset: Preset, proj: dict) -> list[list[object]]:
    """The side-by-side rows of one preset: sequential and ``--parallel``, previous beside current."""
    prev, cur = proj["previous"], proj["current"]
    episodes = preset.train.episodes
    rows = []
    for mode, p_total, c_total, c_pace in (
        ("sequential", prev.total, cur.total, "-"),
        ("--parallel", prev.parallel_total, cur.parallel_total, f"{prev.pace} / {cur.pace}"),
    ):
        rows.append(
            [
                name,
                mode,
                episodes,
                p_total / episodes,
                c_total / episodes,
                p_total / 60,
                c_total / 60,
                f"{p_total / c_total:.2f}x",
                c_pace,
            ]
        )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--preset", nargs="+", default=["paper"], choices=sorted(PRESETS))
    ap.add_argument("--algo", default="pa-qmix", choices=ALGOS)
    ap.add_argument("--steps", type=int, default=3000, help="environment steps to time")
    ap.add_argument(
        "--updates", type=int, default=60, help="gradient updates per round and learner"
    )
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; the fastest is kept")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--eps",
        type=float,
        default=None,
        help="exploration while timing (default: 0.05 with --policy, else 0.3)",
    )
    ap.add_argument(
        "--policy",
        default=None,
        help="a trained policy.pt/best.pt whose utility network acts (trained-length episodes)",
    )
    ap.add_argument(
        "--envs",
        type=int,
        nargs="+",
        default=[],
        metavar="K",
        help="also time batched acting over K envs (pamerge.vector) and project --envs K, e.g. 2 4 8",
    )
    a = ap.parse_args(argv)
    if a.envs and min(a.envs) < 1:
        raise SystemExit(f"--envs {' '.join(map(str, a.envs))}: every K must be >= 1")
    if min(a.steps, a.updates, a.rounds) < 1:
        raise SystemExit(
            f"--steps {a.steps}, --updates {a.updates} and --rounds {a.rounds} must be >= 1"
        )
    torch.set_num_threads(a.threads)
    eps = a.eps if a.eps is not None else (0.05 if a.policy else 0.3)
    rows: list[list[object]] = []
    env_rows: list[list[object]] = []
    for name in a.preset:
        preset = get_preset(name)
        acting = act(preset, _actor_learner(preset, a.algo, a.policy), eps, a.steps)
        update_s, sample_s, compile_s = time_updates(
            preset, a.algo, acting.replay, a.updates, a.rounds
        )
        proj = {
            learner: project(
                preset,
                acting,
                update_s[learner],
                sample_s,
                compile_s if learner == "current" else 0.0,
            )
            for learner in LEARNERS
        }
        _report(name, preset, a, acting, proj)
        rows += projection_rows(name, preset, proj)
        if a.envs:
            learner = _actor_learner(preset, a.algo, a.policy)
            one, envs = time_envs(preset, learner, eps, a.steps, a.envs, a.rounds)
            cur = proj["current"]
            cur_one = project(preset, one, cur.update_s, cur.sample_s, cur.compile_s)
            env_rows += _report_envs(name, preset, one, envs, cur_one)
        print()
    print(
        f"side by side: previous update (reference loss, multi-tensor AdamW) and current, one run, "
        f"CPU seconds, {a.algo}"
    )
    columns = [
        ("preset", "<7"),
        ("schedule", "<11"),
        ("episodes", ">8"),
        ("s/episode previous", ">18.2f"),
        ("s/episode current", ">17.2f"),
        ("run previous (min)", ">18.1f"),
        ("run current (min)", ">17.1f"),
        ("speed-up", ">8"),
        ("pace (previous / current)", "<25"),
    ]
    print(table(columns, rows))
    if env_rows:
        print(
            f"\nbatched acting (--envs K), the current update, {a.algo}; K = 1 is today's in-process "
            "loop, timed again in the same alternating rounds as the K > 1 (its projections: "
            "sequential / --parallel)"
        )
        env_columns = [
            ("preset", "<7"),
            ("K", ">3"),
            ("steps/s per acting CPU s", ">24.0f"),
            ("wall steps/s", ">12.0f"),
            ("this process", ">12"),
            ("idle env slots", ">14"),
            ("--envs K (min)", ">14.1f"),
            ("--parallel --envs K (min)", ">25.1f"),
            ("pace (--parallel)", "<22"),
        ]
        print(table(env_columns, env_rows))
    print(f"{'peak RSS (MiB)':42s} {peak_rss_mib():10.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
