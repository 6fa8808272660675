"""Training throughput: environment steps/s and gradient updates/s during training, peak memory, and the
projected wall time of a full preset (default: the paper's 1000 episodes of up to 1000 steps).

    python benchmarks/training_throughput.py [--preset paper] [--algo pa-qmix] [--steps 1500] [--threads 2]

It runs the real training pieces (MergeEnv on libsumo, ε-greedy acting with the utility network,
replay, QMixLearner.update) for a fixed number of environment steps and times acting and learning
separately, then projects: episodes × (steps per episode / env rate + updates per episode / update rate).
Steps per episode are measured from the run's own episodes (capped by max_steps).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.benchtools import peak_rss_mib
from pamerge.config import get_preset
from pamerge.env import MergeEnv
from pamerge.qmix import EpsilonGreedyActor, QMixLearner
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--algo", default="pa-qmix", choices=ALGOS)
    ap.add_argument("--steps", type=int, default=1500, help="environment steps to time")
    ap.add_argument("--updates", type=int, default=60, help="gradient updates to time")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--eps", type=float, default=0.3, help="exploration while timing")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    p = get_preset(a.preset)
    sc, tc = p.scenario, p.train
    learner = QMixLearner(sc, p.model, tc, attention=get_algorithm(a.algo).attention)
    replay = ReplayBuffer(max(a.steps + 10, 1000), sc.n_vehicles, sc.window)
    env = MergeEnv(sc, p.reward, seed=0)
    rng = np.random.default_rng(0)

    # -- acting: env steps with network inference and replay writes --------------------------------
    actor = EpsilonGreedyActor(learner, rng, a.eps)
    steps, episodes, ep_lengths, present = 0, 0, [], []
    t0 = time.perf_counter()
    while steps < a.steps:
        j = -1
        for step in rollout(env, actor, episodes):
            j = replay.add_step(episodes, step, j)
            present.append(int(step.next.alive.sum()))
            steps += 1
            if step.next.done:
                ep_lengths.append(step.next.t)
            elif steps >= a.steps:
                break
        episodes += 1
    act_s = time.perf_counter() - t0
    env.close()

    # -- learning: gradient updates on batches from that replay -------------------------------------
    learner.update(replay.sample(tc.batch_size, rng))
    t0 = time.perf_counter()
    for _ in range(a.updates):
        learner.update(replay.sample(tc.batch_size, rng))
    upd_s = time.perf_counter() - t0

    env_rate, upd_rate = steps / act_s, a.updates / upd_s
    ep_len = float(np.mean(ep_lengths)) if ep_lengths else float(sc.max_steps)
    per_episode = ep_len / env_rate + (ep_len / tc.update_every) / upd_rate
    peak = peak_rss_mib()
    print(f"preset {a.preset}, {a.algo}, N = {sc.n_vehicles}, batch {tc.batch_size}, update every "
          f"{tc.update_every} steps, torch threads {a.threads}")
    print(f"{'env steps/s (acting, incl. inference)':42s} {env_rate:10.0f}   (mean {np.mean(present):.1f} agents present)")
    print(f"{'gradient updates/s':42s} {upd_rate:10.2f}")
    print(f"{'mean episode length (steps)':42s} {ep_len:10.0f}   ({len(ep_lengths)} finished episodes)")
    print(f"{'projected time per episode (s)':42s} {per_episode:10.1f}")
    print(f"{'projected wall time, ' + str(tc.episodes) + ' episodes (min)':42s} {tc.episodes * per_episode / 60:10.1f}")
    print(f"{'replay bytes per transition':42s} {replay.bytes_per_transition():10.0f}   "
          f"({replay.bytes_per_transition() * tc.buffer_size / 1e9:.2f} GB at capacity {tc.buffer_size:,})")
    print(f"{'peak RSS (MiB)':42s} {peak:10.0f}")


if __name__ == "__main__":
    main()
