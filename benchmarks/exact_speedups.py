"""The exact speed-ups of training, each timed against what it replaces, side by side in one run, and
checked to give the same numbers bit for bit.

* **acting**: one decision of ``N`` agents, ``AgentQNetwork.forward`` (eager, under ``no_grad``) against
  ``AgentQNetwork.decide`` (a TorchScript trace of the same network, run under ``inference_mode``);
* **AdamW step**: ``QMixLearner.update`` with the per-parameter-loop AdamW against the multi-tensor
  (``foreach=True``) AdamW, on the same mini-batches of real transitions (pamerge now uses the fused
  AdamW, which is not bit-identical; ``benchmarks/update_speed.py`` times the whole update).

Timings are CPU seconds of this process (``time.process_time``), so other load on the machine matters
less; the loops alternate (A, B, A, B, ...) and the table keeps each one's fastest round.

    python benchmarks/exact_speedups.py [--preset paper] [--decisions 500] [--updates 20] [--rounds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence

import numpy as np
import torch

from pamerge.config import get_preset
from pamerge.env import MergeEnv
from pamerge.policies import RandomPolicy
from pamerge.qmix import QMixLearner
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout


def _cpu(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--decisions", type=int, default=500, help="decisions timed per round (acting)")
    ap.add_argument("--updates", type=int, default=20, help="gradient updates timed per round")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    p = get_preset(a.preset)
    sc, tc = p.scenario, dataclasses.replace(p.train, compile=False)  # exact speed-ups: eager only

    # Real information states and transitions: random-policy episodes on SUMO.
    replay = ReplayBuffer(50_000, sc.n_vehicles, sc.window, sc.n_actions)
    states: list[np.ndarray] = []
    env = MergeEnv(sc, p.reward, seed=0)
    try:
        episode = 0
        while replay.n_transitions < max(2000, tc.batch_size):
            j = -1
            for step in rollout(env, RandomPolicy(episode), episode):
                j = replay.add_step(episode, step, j)
                states.append(step.state.obs)
            episode += 1
    finally:
        env.close()
    rng = np.random.default_rng(0)
    obs = [torch.from_numpy(states[i]) for i in rng.integers(0, len(states), a.decisions)]
    batches = [replay.sample(tc.batch_size, rng) for _ in range(a.updates)]

    # -- acting: eager forward against the traced decide ------------------------------------------
    torch.manual_seed(0)
    learner = QMixLearner(sc, p.model, tc, attention=True)
    net = learner.agent
    with torch.no_grad():
        same = all(torch.equal(net(o), net.decide(o)) for o in obs)

    def eager() -> None:
        with torch.no_grad():
            for o in obs:
                net(o)

    def traced() -> None:
        for o in obs:
            net.decide(o)

    # -- AdamW: per-parameter loop against foreach, from the same start on the same batches --------
    def learner_with(foreach: bool) -> QMixLearner:
        torch.manual_seed(0)
        lr = QMixLearner(sc, p.model, tc, attention=True)
        lr.optimizer = torch.optim.AdamW(
            lr.params, lr=tc.lr, weight_decay=tc.weight_decay, foreach=foreach
        )
        return lr

    loop_l, multi_l = learner_with(False), learner_with(True)
    loop_losses = [loop_l.update(b, tc.reward_scale) for b in batches]
    multi_losses = [multi_l.update(b, tc.reward_scale) for b in batches]
    same_updates = loop_losses == multi_losses and all(
        torch.equal(x, y) for x, y in zip(loop_l.params, multi_l.params)
    )

    def updates(lr: QMixLearner):
        return lambda: [lr.update(b, tc.reward_scale) for b in batches]

    best = {"eager": np.inf, "traced": np.inf, "loop": np.inf, "foreach": np.inf}
    for _ in range(a.rounds):
        best["eager"] = min(best["eager"], _cpu(eager))
        best["traced"] = min(best["traced"], _cpu(traced))
        best["loop"] = min(best["loop"], _cpu(updates(loop_l)))
        best["foreach"] = min(best["foreach"], _cpu(updates(multi_l)))
    print(
        f"preset {a.preset}: N = {sc.n_vehicles}, batch {tc.batch_size}, torch threads 1, best of {a.rounds} "
        f"alternating rounds, CPU time"
    )
    print(f"{'acting: forward, eager (ms/decision)':44s} {best['eager'] / a.decisions * 1e3:8.3f}")
    print(
        f"{'acting: decide, traced (ms/decision)':44s} {best['traced'] / a.decisions * 1e3:8.3f}   "
        f"{best['eager'] / best['traced']:.2f}x, bit-identical: {same}"
    )
    print(f"{'update: AdamW per-parameter loop (ms)':44s} {best['loop'] / a.updates * 1e3:8.2f}")
    print(
        f"{'update: AdamW foreach (ms)':44s} {best['foreach'] / a.updates * 1e3:8.2f}   "
        f"{best['loop'] / best['foreach']:.2f}x, bit-identical: {same_updates}"
    )

    return 0


if __name__ == "__main__":
    raise SystemExit(main())
