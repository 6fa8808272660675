"""Training throughput: environment steps/s and gradient updates/s during training, where the time goes,
peak memory, and the projected wall time of a full preset (default: the paper's 1000 episodes).

    python benchmarks/training_throughput.py [--preset paper] [--algo pa-qmix] [--steps 3000] [--threads 1]
        [--policy pamerge/pretrained/small/pa-qmix/seed3/best.pt] [--eps 0.05]

It runs the real training pieces (MergeEnv on libsumo, epsilon-greedy acting with the utility network,
replay, QMixLearner.update) for a fixed number of environment steps and times them separately:
environment (SUMO + information states), inference (the utility network's forward), replay writes,
replay sampling and the gradient update. The projection is
episodes x (steps per episode / env rate + updates per episode / update rate) + validation.

**Episode length decides the projection.** An untrained network with epsilon = 0.3 crashes early (about
a quarter of the steps of a trained run), so timing it projects a run far shorter than the real one.
``--policy`` loads a trained utility network (any shipped ``best.pt``/``policy.pt`` of the same
algorithm and model sizes: the network is per agent, so a ``small``-preset policy also drives the
``paper`` scenario) and ``--eps 0.05`` (the floor of every preset) makes the timed episodes those of the
late, dominant part of training. The printout says which episodes were timed.

It also projects ``pamerge train --parallel`` (:mod:`pamerge.parallel`): acting and validation in one
process, the updates in the other, overlapped, so a run takes ``episodes x max(acting, learning)`` per
episode (the transfers between the processes, a few ms per episode, are left out).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np
import torch

from pamerge.algorithms import ALGOS, get_algorithm
from pamerge.benchtools import peak_rss_mib
from pamerge.config import get_preset
from pamerge.env import MergeEnv
from pamerge.policies import load_policy
from pamerge.qmix import EpsilonGreedyActor, QMixLearner
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout


class _TimedActor:
    """Wraps the training actor and adds up the seconds spent choosing actions (the network's forward)."""

    def __init__(self, actor: EpsilonGreedyActor) -> None:
        self.actor, self.seconds = actor, 0.0
        self.name, self.controller = actor.name, actor.controller

    def act(self, state):
        t = time.perf_counter()
        out = self.actor.act(state)
        self.seconds += time.perf_counter() - t
        return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--algo", default="pa-qmix", choices=ALGOS)
    ap.add_argument("--steps", type=int, default=3000, help="environment steps to time")
    ap.add_argument("--updates", type=int, default=60, help="gradient updates to time")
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
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    p = get_preset(a.preset)
    sc, tc = p.scenario, p.train
    learner = QMixLearner(sc, p.model, tc, attention=get_algorithm(a.algo).attention)
    eps = a.eps if a.eps is not None else (0.05 if a.policy else 0.3)
    if a.policy:
        trained = load_policy(a.policy)
        if trained.name != a.algo:
            raise SystemExit(
                f"--policy {a.policy} is a {trained.name} policy; this benchmark times --algo {a.algo}"
            )
        try:
            learner.agent.load_state_dict(trained.agent.state_dict())
        except RuntimeError as err:
            raise SystemExit(
                f"--policy {a.policy}: its network does not fit preset {a.preset!r}'s model "
                f"({str(err).splitlines()[0]})"
            ) from None
    replay = ReplayBuffer(max(a.steps + 10, 1000), sc.n_vehicles, sc.window)
    env = MergeEnv(sc, p.reward, seed=0)
    rng = np.random.default_rng(0)

    # -- acting: env steps with network inference and replay writes, each timed ---------------------
    actor = _TimedActor(EpsilonGreedyActor(learner, rng, eps))
    steps, episodes, ep_lengths, present, write_s = 0, 0, [], [], 0.0
    t0 = time.perf_counter()
    while steps < a.steps:
        j = -1
        for step in rollout(env, actor, episodes):
            tw = time.perf_counter()
            j = replay.add_step(episodes, step, j)
            write_s += time.perf_counter() - tw
            present.append(int(step.next.alive.sum()))
            steps += 1
            if step.next.done:
                ep_lengths.append(step.next.t)
            elif steps >= a.steps:
                break
        episodes += 1
    act_s = time.perf_counter() - t0
    env.close()
    env_s = act_s - actor.seconds - write_s

    # -- learning: replay sampling and gradient updates on that replay, timed apart -----------------
    learner.update(replay.sample(tc.batch_size, rng))
    sample_s = upd_only_s = 0.0
    for _ in range(a.updates):
        ts = time.perf_counter()
        batch = replay.sample(tc.batch_size, rng)
        tu = time.perf_counter()
        learner.update(batch)
        sample_s += tu - ts
        upd_only_s += time.perf_counter() - tu
    upd_s = sample_s + upd_only_s

    env_rate, upd_rate = steps / act_s, a.updates / upd_s
    ep_len = float(np.mean(ep_lengths)) if ep_lengths else float(sc.max_steps)
    per_episode = ep_len / env_rate + (ep_len / tc.update_every) / upd_rate
    validation = (
        (tc.episodes // tc.validate_every) * tc.validation_episodes * ep_len / env_rate
        if tc.validate_every
        else 0.0
    )
    total = tc.episodes * per_episode + validation
    n_updates = tc.episodes * ep_len / tc.update_every
    shares = {
        "environment (SUMO + states)": env_s * tc.episodes * ep_len / steps,
        "inference (utility network)": actor.seconds * tc.episodes * ep_len / steps,
        "replay writes": write_s * tc.episodes * ep_len / steps,
        "replay sampling": sample_s / a.updates * n_updates,
        "gradient updates": upd_only_s / a.updates * n_updates,
        "validation (greedy episodes)": validation,
    }
    # --parallel (pamerge.parallel): acting and validation in one process, sampling + updates in the
    # other, overlapped episode by episode, so the slower side sets the pace.
    acting_ep = ep_len / env_rate + validation / tc.episodes
    learning_ep = (ep_len / tc.update_every) / upd_rate
    parallel_total = tc.episodes * max(acting_ep, learning_ep)
    peak = peak_rss_mib()
    timed = (
        f"trained utility network from {a.policy}, epsilon {eps:g}"
        if a.policy
        else f"untrained network, epsilon {eps:g}: episodes end early, so this UNDERSTATES a real run"
    )
    print(
        f"preset {a.preset}, {a.algo}, N = {sc.n_vehicles}, batch {tc.batch_size}, update every "
        f"{tc.update_every} steps, torch threads {a.threads}"
    )
    print(f"timed episodes: {timed}")
    print(
        f"{'env steps/s (acting, incl. inference)':42s} {env_rate:10.0f}   (mean {np.mean(present):.1f} agents present)"
    )
    print(f"{'gradient updates/s (incl. sampling)':42s} {upd_rate:10.2f}")
    print(
        f"{'mean episode length (steps)':42s} {ep_len:10.0f}   ({len(ep_lengths)} finished episodes, "
        f"max_steps {sc.max_steps})"
    )
    print(f"{'projected time per episode (s)':42s} {per_episode:10.1f}")
    print(
        f"{'projected wall time, ' + str(tc.episodes) + ' episodes (min)':42s} {total / 60:10.1f}   "
        f"(incl. validation)"
    )
    for name, sec in shares.items():
        print(f"  {name:40s} {sec / total:10.0%}")
    print(
        f"{'projected wall time, --parallel (min)':42s} {parallel_total / 60:10.1f}   "
        f"({'acting' if acting_ep >= learning_ep else 'learning'} sets the pace: acting {acting_ep:.1f} s, "
        f"learning {learning_ep:.1f} s per episode)"
    )
    print(
        f"{'replay bytes per transition':42s} {replay.bytes_per_transition():10.0f}   "
        f"({replay.bytes_per_transition() * tc.buffer_size / 1e9:.2f} GB at capacity {tc.buffer_size:,})"
    )
    print(f"{'peak RSS (MiB)':42s} {peak:10.0f}")

    return 0


if __name__ == "__main__":
    raise SystemExit(main())
