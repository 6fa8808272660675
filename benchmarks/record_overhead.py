"""What recording an episode costs: a 1000-step PA-QMIX episode with and without a rerun recording.

Three loops run the same scenario seed, side by side in one run:

* ``episode``: :func:`pamerge.runner.rollout` -- ``policy.act`` (the utility network on all N slots:
  Q-values and attention) and ``env.step_slots`` -- what evaluation does;
* ``trace``: the same through :func:`pamerge.record.trace_episode`, which also keeps what a recording
  shows (positions, neighbours, attention, Q-values, rewards) in memory;
* ``recording``: :func:`pamerge.record.record_episode`, the trace plus writing the ``.rrd`` file.

The default scenario is the paper's (16 vehicles departing over 100 s, 1000-step episodes) with
every vehicle on the highway at the same speed and, with ``--act keep`` (default), every agent
keeping its speed after the network has computed its Q-values and attention: nobody collides and the
episode runs its full 1000 steps, so the timings are of a known, full-length episode. ``--act greedy``
acts on the argmax instead (episodes may end early in a collision). Without ``--checkpoint`` the
network has the paper's sizes and fresh weights (the cost does not depend on the weights).

Timing on a shared machine is noisy: the loops run ``--repeats`` times, interleaved, and the table
keeps each loop's fastest run; CPU is this process's CPU time (rerun's writer threads included).
Torch runs on ``--threads`` threads (1: other load disturbs the small forward passes least).

Usage::

    python benchmarks/record_overhead.py
    python benchmarks/record_overhead.py --checkpoint runs/small/policy.pt --act greedy --p-ramp 0.5
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pamerge.benchtools import best_of, table
from pamerge.config import PRESETS, ScenarioConfig
from pamerge.decision import Decision
from pamerge.env import MergeEnv
from pamerge.nn import AgentQNetwork
from pamerge.policies import QMIXPolicy, load_policy
from pamerge.record import record_episode, trace_episode
from pamerge.runner import rollout
from pamerge.state import SlotState

__all__ = ["KeepSpeed", "Timing", "scenario_from_args", "main"]

KEEP_SPEED = 4  # index of 0 m/s^2 in the paper's action set


class KeepSpeed:
    """Runs the learned policy's network (Q-values and attention, as recorded), then keeps every speed."""

    controller = "rl"

    def __init__(self, inner: QMIXPolicy) -> None:
        self.inner, self.name, self.agent = inner, inner.name, inner.agent

    def act(self, state: SlotState) -> Decision:
        """What the policy decided (its Q-values and attention), with "keep the speed" for every agent."""
        decided = self.inner.act(state)
        return Decision(np.where(state.acting, KEEP_SPEED, -1), decided.q, decided.attention)


@dataclass(frozen=True)
class Timing:
    """One loop's fastest run."""

    name: str
    steps: int
    seconds: float
    cpu_seconds: float
    bytes: int = 0


def scenario_from_args(args: argparse.Namespace) -> ScenarioConfig:
    """The paper's scenario with the arrival process and speeds of the command line."""
    base = PRESETS["paper"].scenario
    return ScenarioConfig(
        n_vehicles=args.vehicles,
        depart_max=args.depart_max,
        p_ramp=args.p_ramp,
        v0_highway=(args.speed, args.speed),
        v0_ramp=(args.speed, args.speed),
        max_steps=args.max_steps,
        window=base.window,
    )


def _table(rows: Sequence[Timing]) -> str:
    base = rows[0]
    columns = [
        ("loop", "<10"),
        ("steps", ">6d"),
        ("s", ">7.2f"),
        ("ms/step", ">8.2f"),
        ("CPU ms/step", ">11.2f"),
        ("x episode", ">9.2f"),
        ("file MB", ">8.2f"),
        ("kB/step", ">8.1f"),
    ]
    return table(
        columns,
        [
            (
                r.name,
                r.steps,
                r.seconds,
                1e3 * r.seconds / r.steps,
                1e3 * r.cpu_seconds / r.steps,
                r.seconds / base.seconds,
                r.bytes / 1e6 if r.bytes else "-",
                r.bytes / 1e3 / r.steps if r.bytes else "-",
            )
            for r in rows
        ],
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="a policy.pt (default: a fresh network of the paper's sizes)",
    )
    parser.add_argument(
        "--act",
        choices=("keep", "greedy"),
        default="keep",
        help="keep: compute Q and attention, then keep every speed; greedy: act on the argmax",
    )
    parser.add_argument("--vehicles", type=int, default=16, help="N, vehicles = agents per episode")
    parser.add_argument(
        "--depart-max", type=float, default=100.0, help="departures Uniform[0, this] s"
    )
    parser.add_argument(
        "--p-ramp", type=float, default=0.0, help="share of vehicles on the merge road"
    )
    parser.add_argument(
        "--speed", type=float, default=6.0, help="initial speed of every vehicle, m/s"
    )
    parser.add_argument("--max-steps", type=int, default=1000, help="episode length")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument(
        "--repeats", type=int, default=3, help="interleaved runs per loop; the fastest is kept"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--backend", choices=("sumo", "highway"), default="sumo")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = scenario_from_args(args)
    if args.checkpoint is None:
        paper = PRESETS["paper"]
        policy = QMIXPolicy(AgentQNetwork(paper.model, cfg.window, cfg.n_actions), "pa-qmix", paper)
    else:
        policy = load_policy(args.checkpoint)
    actor = KeepSpeed(policy) if args.act == "keep" else policy
    env = MergeEnv(cfg, backend=args.backend, seed=args.seed)
    out_dir = Path(tempfile.mkdtemp(prefix="pamerge-record-bench-"))
    out = out_dir / "episode.rrd"

    def episode() -> tuple[int, int]:
        return sum(1 for _ in rollout(env, actor, args.seed)), 0

    def trace() -> tuple[int, int]:
        return trace_episode(actor, env, args.seed).steps, 0  # type: ignore[arg-type]

    def recording() -> tuple[int, int]:
        s = record_episode(actor, env, args.seed, out)  # type: ignore[arg-type]
        return s.steps, s.bytes

    print(
        f"scenario: N = {cfg.n_vehicles}, departures in [0, {cfg.depart_max:g}] s, p_ramp = {cfg.p_ramp:g}, "
        f"v0 = {args.speed:g} m/s, max_steps = {cfg.max_steps}; policy {policy.name} "
        f"({'checkpoint ' + str(args.checkpoint) if args.checkpoint else 'fresh paper-size network'}), "
        f"act = {args.act}; backend {args.backend}; torch threads {args.threads}; {args.repeats} repeats"
    )
    loops = {"episode": episode, "trace": trace, "recording": recording}
    best = {
        name: Timing(name, t.value[0], t.seconds, t.cpu_seconds, t.value[1])
        for name, t in best_of(loops, args.repeats).items()
    }
    env.close()
    out.unlink(missing_ok=True)
    out_dir.rmdir()
    print(_table([best[n] for n in loops]))
    ratio = best["recording"].seconds / best["episode"].seconds
    print(
        f"recording / episode = {ratio:.2f}x (target <= 2x); "
        f"{best['recording'].bytes / best['recording'].steps / 1e3:.1f} kB per step"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
