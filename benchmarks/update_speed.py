"""One gradient update, the reference path against pamerge's, side by side: time, ratio, FLOP rate.

* **reference**: :meth:`QMixLearner.reference_loss <pamerge.qmix.QMixLearner.reference_loss>` (every
  network's ``forward`` on the ``(B, N)`` slots, the definition the fast path is tested against) with
  the multi-tensor (``foreach``) AdamW: the update before the fast path;
* **fast**: :meth:`QMixLearner.update <pamerge.qmix.QMixLearner.update>` as training runs it (the alive
  rows gathered once, ``AgentQNetwork.values``, the fused AdamW step);
* **compiled** (``--compile``): the same with ``TrainConfig.compile`` on; the compile time is reported
  (the first compile of a process with a cold cache costs most; later ones reuse its work).

``--steps`` adds the rungs between them, each with one more speed-up, and prints each one's own factor:
``rows`` (the loss on the alive rows gathered once, networks still through ``forward``), ``values``
(``AgentQNetwork.values`` instead, still ``foreach`` AdamW), then ``fast`` (the fused AdamW).

For each preset and algorithm the update is timed on two kinds of replay: ``random`` (random-policy
episodes, the alive counts of early training) and ``trained`` (a shipped trained policy acting with
epsilon 0.05, the alive counts of the late, dominant part of a run). Both learners start from the same
weights and see the same mini-batches; the loops alternate (reference, fast, ...) and each keeps its
fastest round of CPU time (``time.process_time``), so other load on the machine matters less.

The FLOP rate counts matrix-product FLOPs (``torch.utils.flop_counter``, forward and backward) of the
reference update, "the work", and divides them by each path's time (``%mm``: as a share of a plain
square float32 matmul of about the same FLOP count, timed in the same run); ``fast own %mm`` divides the
fast path's own, smaller, count instead.

    python benchmarks/update_speed.py [--preset small paper] [--algo pa-qmix vqmix]
        [--replay random trained] [--updates 10] [--rounds 3] [--compile] [--steps]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.benchtools import table
from pamerge.config import PRESETS, Preset, get_preset
from pamerge.env import MergeEnv
from pamerge.policies import RandomPolicy, load_policy
from pamerge.pretrained import run_dirs
from pamerge.qmix import EpsilonGreedyActor, QMixLearner
from pamerge.replay import Batch, ReplayBuffer
from pamerge.runner import rollout

__all__ = [
    "replay_batches",
    "ReferenceLearner",
    "RowsLearner",
    "ValuesLearner",
    "update_flops",
    "main",
]

REPLAYS = ("random", "trained")


def _foreach_adamw(learner: QMixLearner) -> QMixLearner:
    """``learner`` with the multi-tensor AdamW the fast path replaced (same hyperparameters)."""
    tc = learner.train_cfg
    learner.optimizer = torch.optim.AdamW(
        learner.params, lr=tc.lr, weight_decay=tc.weight_decay, foreach=True
    )
    return learner


class ReferenceLearner(QMixLearner):
    """:class:`QMixLearner` as it was before the fast path: the reference loss, ``foreach`` AdamW."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _foreach_adamw(self)

    def update(self, batch: Batch, reward_scale: float = 1.0) -> float:
        """One AdamW step on :meth:`reference_loss`."""
        return self._step(self.reference_loss(batch, reward_scale))


class RowsLearner(QMixLearner):
    """The fast loss's gathering (alive rows once, values scattered into slots), but every network
    through its ``forward``; ``foreach`` AdamW."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _foreach_adamw(self)
        self._values = lambda net, rows: net(rows)


class ValuesLearner(QMixLearner):
    """The fast loss (``AgentQNetwork.values`` on the gathered rows) with ``foreach`` AdamW."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        _foreach_adamw(self)


def replay_batches(
    preset: Preset, algo: str, replay: str, n_batches: int, transitions: int = 3000
) -> list[Batch]:
    """``n_batches`` mini-batches of the preset's size from a replay of real SUMO episodes: a random
    policy's (``replay="random"``) or a shipped trained ``algo`` policy's acting with epsilon 0.05."""
    sc, tc = preset.scenario, preset.train
    buffer = ReplayBuffer(transitions + 2 * sc.max_steps, sc.n_vehicles, sc.window, sc.n_actions)
    rng = np.random.default_rng(0)
    actor = None
    if replay == "trained":
        # The network is per agent, so the small preset's policy drives any scenario of its window.
        policy = load_policy(run_dirs(algo)[3] / "best.pt")
        learner = QMixLearner(sc, policy.preset.model, tc, attention=policy.agent.attention)
        learner.agent.load_state_dict(policy.agent.state_dict())
        actor = EpsilonGreedyActor(learner, rng, 0.05)
    env = MergeEnv(sc, preset.reward, seed=0)
    try:
        episode = 0
        while buffer.n_transitions < transitions:
            j = -1
            for step in rollout(env, actor or RandomPolicy(episode), episode):
                j = buffer.add_step(episode, step, j)
            episode += 1
    finally:
        env.close()
    return [buffer.sample(tc.batch_size, rng) for _ in range(n_batches)]


def update_flops(learner: QMixLearner, batch: Batch, reward_scale: float) -> int:
    """Matrix-product FLOPs of one ``learner.update(batch)`` (forward, backward), as torch counts them."""
    state = learner.state_dict()
    with FlopCounterMode(display=False) as counter:
        learner.update(batch, reward_scale)
    learner.load_state_dict(state)  # leave the learner as it was
    return counter.get_total_flops()


def _cpu_seconds(fn: Callable[[], object]) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def _all_cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the compiler's C++ builds run in those)."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _matmul_rate(flops: int, rounds: int) -> float:
    """FLOP/s of a square float32 matmul with about ``flops`` FLOPs (``2 s^3``), best of ``rounds``."""
    size = max(64, round((flops / 2) ** (1 / 3)))
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = min(_cpu_seconds(lambda: a @ b) for _ in range(max(3, rounds)))
    return 2 * size**3 / best


def _bench(
    preset_name: str, algo: str, replay: str, args: argparse.Namespace
) -> tuple[list[object], list[str]]:
    preset = get_preset(preset_name)
    sc, tc = preset.scenario, preset.train
    attention = get_algorithm(algo).attention
    batches = replay_batches(preset, algo, replay, args.updates, args.transitions)
    alive = float(np.mean([b.alive.sum(-1).mean() for b in batches]))

    def make(cls: type[QMixLearner], compiled: bool = False) -> QMixLearner:
        torch.manual_seed(0)
        train = dataclasses.replace(tc, compile=compiled)
        return cls(sc, preset.model, train, attention=attention)

    learners = {"reference": make(ReferenceLearner)}
    if args.steps:
        learners.update(rows=make(RowsLearner), values=make(ValuesLearner))
    learners["fast"] = make(QMixLearner)
    notes = []
    if args.compile:
        learners["compiled"] = make(QMixLearner, compiled=True)
        start = learners["compiled"].state_dict()
        wall, cpu = time.perf_counter(), _all_cpu_seconds()
        learners["compiled"].update(batches[0], tc.reward_scale)  # compiles forward and backward
        learners["compiled"].load_state_dict(start)  # back to the weights the others start from
        notes.append(
            f"{preset_name} {algo} {replay}: compiling took {time.perf_counter() - wall:.0f} s wall, "
            f"{_all_cpu_seconds() - cpu:.0f} s CPU (this process and the compiler's)"
        )
    work = update_flops(learners["reference"], batches[0], tc.reward_scale)
    own = update_flops(learners["fast"], batches[0], tc.reward_scale)
    rate = _matmul_rate(work, args.rounds)
    best = dict.fromkeys(learners, np.inf)
    for _ in range(args.rounds):
        for name, learner in learners.items():
            seconds = _cpu_seconds(
                lambda learner=learner: [learner.update(b, tc.reward_scale) for b in batches]
            )
            best[name] = min(best[name], seconds / len(batches))
    row: list[object] = [
        preset_name,
        algo,
        replay,
        f"{alive:.2f}",
        1e3 * best["reference"],
        1e3 * best["fast"],
        f"{best['reference'] / best['fast']:.2f}x",
    ]
    if args.compile:
        row += [1e3 * best["compiled"], f"{best['reference'] / best['compiled']:.2f}x"]
    row += [work / 1e6, f"{100 * work / best['reference'] / rate:.0f}%"]
    row += [
        f"{100 * work / best[name] / rate:.0f}%" for name in ("fast", "compiled") if name in best
    ]
    row += [f"{100 * own / best['fast'] / rate:.0f}%", rate / 1e9]
    if args.steps:
        names = list(learners)
        steps = ", ".join(
            f"{name} {1e3 * best[name]:.1f} ms ({best[prev] / best[name]:.2f}x)"
            for prev, name in zip(names, names[1:])
        )
        notes.append(
            f"{preset_name} {algo} {replay}: reference {1e3 * best['reference']:.1f} ms, {steps}"
        )
    return row, notes


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, run the benchmark and print the table. Returns the exit status."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").strip().splitlines()[0])
    ap.add_argument("--preset", nargs="+", default=["small", "paper"], choices=sorted(PRESETS))
    ap.add_argument("--algo", nargs="+", default=list(ALGOS), choices=ALGOS)
    ap.add_argument("--replay", nargs="+", default=list(REPLAYS), choices=REPLAYS)
    ap.add_argument("--updates", type=int, default=10, help="mini-batches timed per round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; the fastest is kept")
    ap.add_argument(
        "--transitions", type=int, default=3000, help="replay size the batches are drawn from"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    ap.add_argument(
        "--compile", action="store_true", help="also time TrainConfig.compile (compiles per row)"
    )
    ap.add_argument(
        "--steps", action="store_true", help="also time the rungs between and print each factor"
    )
    args = ap.parse_args(argv)
    if min(args.updates, args.rounds, args.transitions) < 1:
        raise SystemExit(
            f"--updates {args.updates}, --rounds {args.rounds} and --transitions "
            f"{args.transitions} must be >= 1"
        )
    torch.set_num_threads(args.threads)
    columns = [
        ("preset", "<7"),
        ("algo", "<8"),
        ("replay", "<8"),
        ("alive/sample", ">12"),
        ("reference ms", ">12.1f"),
        ("fast ms", ">8.1f"),
        ("speed-up", ">8"),
    ]
    if args.compile:
        columns += [("compiled ms", ">11.1f"), ("speed-up", ">8")]
    columns += [("work MFLOP", ">10.0f"), ("ref %mm", ">7"), ("fast %mm", ">8")]
    if args.compile:
        columns += [("compiled %mm", ">12")]
    columns += [("fast own %mm", ">12"), ("matmul GFLOP/s", ">14.1f")]
    rows, notes = [], []
    for preset_name in args.preset:
        for algo in args.algo:
            for replay in args.replay:
                row, note = _bench(preset_name, algo, replay, args)
                rows.append(row)
                notes += note
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); CPU ms per update, best of "
        f"{args.rounds} alternating rounds of {args.updates} updates; %mm: the reference update's FLOPs "
        f"per second of each path, against a plain matmul of that size"
    )
    print(table(columns, rows))
    for note in notes:
        print(note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
