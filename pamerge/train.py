"""Train PA-QMIX or VQMIX on the merge: ``pamerge train --preset small --algo pa-qmix --seed 0 --out runs/x``.

:func:`train` checks its arguments and the run folder (for ``resume=True``: that the folder's run is
this configuration, schedule included), then runs one of two schedules: the sequential loop below, or
acting and learning in two processes (:mod:`pamerge.parallel`), each of them also with K environments
acted in lockstep (``--envs K``, :mod:`pamerge.vector`, whose docstring gives that schedule; the
sequential one is :func:`_train_blocks` here). The sequential loop reads top to bottom: set up (or
resume), then for each episode act ε-greedily, store the transitions, update every ``update_every``
steps (:func:`~pamerge.qmix.update_due`), refresh the targets every ``target_update_episodes`` episodes,
log a row of ``metrics.csv``, validate (keeping ``best.pt``) and checkpoint every ``checkpoint_every`` episodes.

With ``preset.safety.enabled`` (``pamerge train --shield``) the agents act under the safety shield
(:mod:`pamerge.safety`): the ε-greedy choice is made among the actions it allows, the replay stores each
state's allowed actions as bits, the TD target's max over the next state is taken over those only
(:func:`pamerge.qmix.greedy_q`), validation runs the greedy policy shielded, and ``metrics.csv`` gains
:data:`~pamerge.run_folder.SHIELD_COLUMNS`.

What the run folder holds (``config.json``, ``metrics.csv``, ``validation.csv``, ``checkpoint.pt`` +
replay, ``best.pt``, ``policy.pt``) is :mod:`pamerge.run_folder`'s.

Episodes run through :func:`pamerge.runner.rollout`; the env decides when an episode ends and whether
it bootstraps. Episode scenario seeds come from :func:`pamerge.seeds.episode_seed`, in
``[0, TRAIN_SEED_LIMIT)``; evaluation uses seeds above it, so it never sees a training scenario.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from pamerge.algorithms import get_algorithm
from pamerge.analysis import EpisodeAttention, neighbour_masks
from pamerge.checkpoint import check_writable_dir, save_checkpoint
from pamerge.config import PRESETS, Preset, get_preset
from pamerge.env import MergeEnv
from pamerge.env_checks import short
from pamerge.parallel import sampling_rng, train_parallel
from pamerge.qmix import (
    EpsilonGreedyActor,
    QMixLearner,
    TrainingDiverged,
    epsilon,
    learning_rate,
    target_update_due,
    update_due,
)
from pamerge.replay import ReplayBuffer
from pamerge.run_folder import (
    CHECKPOINT,
    METRICS_COLUMNS,
    PARALLEL,
    POLICY,
    SEQUENTIAL,
    Resumed,
    RunConfig,
    checkpoint_payload,
    episode_row,
    load_replay,
    locked,
    policy_payload,
    replay_name,
    resume_from,
    save_replay,
    with_updates,
    write_checkpoint,
    write_config,
    write_metrics,
)
from pamerge.runner import rollout
from pamerge.safety import Shield
from pamerge.seeds import TRAIN_SEED_LIMIT, check_seed, episode_seed
from pamerge.validation import Validator
from pamerge.vector import VectorEnv, act_block, check_envs

__all__ = ["train", "episode_seed", "TRAIN_SEED_LIMIT", "TrainingDiverged", "CSV_COLUMNS"]

CSV_COLUMNS = METRICS_COLUMNS
"""Columns of ``metrics.csv`` (:data:`pamerge.run_folder.METRICS_COLUMNS`, kept here under this name)."""


def train(
    preset: Preset | str,
    algo: str,
    seed: int,
    out: Path | str,
    *,
    backend: str = "sumo",
    resume: bool = False,
    episodes: int | None = None,
    progress: bool = True,
    parallel: bool = False,
    envs: int = 1,
) -> Path:
    """Train and return the run folder. ``preset``: a :class:`~pamerge.config.Preset` or a preset name;
    ``episodes`` (an integer) overrides ``preset.train.episodes`` (total, not extra).

    ``resume=True`` continues the run in ``out`` from its last checkpoint: the continuation is the one an
    uninterrupted run would have produced. It is refused, before anything runs, unless the folder's run
    has this preset, algorithm, seed, backend and schedule (the error names the ``--set`` options that
    would rebuild its preset) and at most ``episodes`` episodes done. Raises :class:`TrainingDiverged`
    on a NaN loss. ``parallel=True`` acts in this process and learns in a second one, on the fixed
    schedule of :mod:`pamerge.parallel` (another run than the sequential one of the same seed, as
    reproducible). ``envs=K > 1`` acts K episodes at a time in K env processes with one batched forward
    per step, on the block schedule of :mod:`pamerge.vector` (another run again; resumed only with the
    same ``envs``).
    """
    preset = _check_preset(preset)
    get_algorithm(algo)
    envs = check_envs(envs)
    run = RunConfig(
        preset, algo, check_seed(seed), backend, PARALLEL if parallel else SEQUENTIAL, envs
    )
    total = _check_episodes(episodes if episodes is not None else preset.train.episodes)
    out = _check_out(out)
    _check_replay_fits(preset)
    if parallel or envs > 1:
        _check_parallel(preset, "parallel (--parallel)" if parallel else "envs > 1 (--envs)")
    if not resume or out.is_dir():  # before any simulation: a bad --out fails now, not later
        check_writable_dir(out)
    # One training per run folder at a time, for the whole run (two would mix their files).
    with locked(out) if out.is_dir() else contextlib.nullcontext():
        if not resume and (out / CHECKPOINT).exists():
            raise FileExistsError(
                f"{out} already holds a run; pass resume=True (--resume) or choose a new --out"
            )
        resumed = resume_from(out, run, total) if resume else None
        if resumed is None:
            out.mkdir(parents=True, exist_ok=True)
            write_config(out, run)
        if parallel:
            loop = train_parallel
        else:
            loop = _train_blocks if envs > 1 else _train_sequential
        loop(run, out, total, resumed=resumed, progress=progress)
    return out


def _check_preset(preset: object) -> Preset:
    """``preset`` as a :class:`~pamerge.config.Preset`: a Preset, or the name of one (as ``make_env``)."""
    if isinstance(preset, str):
        return get_preset(preset)
    if not isinstance(preset, Preset):
        raise ValueError(
            f"preset = {short(preset)} is invalid: give a Preset or a preset name, one of "
            f"{sorted(PRESETS)}"
        )
    return preset


def _check_episodes(total: object) -> int:
    """The run's total episode count: an int >= 1 (not a float, and not a bool, which is an int)."""
    if isinstance(total, bool) or not isinstance(total, (int, np.integer)) or total < 1:
        raise ValueError(
            f"episodes = {short(total)} is invalid: must be an integer >= 1 (the total)"
        )
    return int(total)


def _check_out(out: object) -> Path:
    """The run folder as a Path; an empty name (which would mean the current folder) is refused."""
    if not isinstance(out, (str, Path)) or not str(out).strip():
        raise ValueError(f"out = {short(out)} is invalid: give a run folder, e.g. runs/x")
    return Path(out)


def _check_replay_fits(preset: Preset) -> None:
    """The replay memory (``train.buffer_size`` records) must fit this machine's memory: refused here,
    naming the size, rather than a ``MemoryError`` at allocation (or an out-of-memory kill when an
    over-committed buffer fills, hours into the run)."""
    sc, tc = preset.scenario, preset.train
    need = tc.buffer_size * ReplayBuffer.record_bytes(sc.n_vehicles, sc.n_actions)
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have:
        raise ValueError(
            f"train.buffer_size = {tc.buffer_size:,} is invalid: its replay memory would take "
            f"{need / 2**30:,.1f} GiB, more than this machine's {have / 2**30:,.1f} GiB"
        )


def _check_parallel(preset: Preset, option: str = "parallel (--parallel)") -> None:
    """The two-process and the block schedules hand the replay one whole episode at a time: it must hold
    one (the sequential loop's ring takes any ``buffer_size``, overwriting within an episode)."""
    sc, tc = preset.scenario, preset.train
    if tc.buffer_size < sc.max_steps + 2:
        raise ValueError(
            f"train.buffer_size = {tc.buffer_size} is invalid with {option}: the replay "
            f"must hold one whole episode, >= scenario.max_steps + 2 = {sc.max_steps + 2} records"
        )


def _diverged(loss: float, where: str, out: Path) -> TrainingDiverged:
    """The error for a non-finite loss ``where`` (e.g. "at episode 3, step 812"), naming the checkpoint kept."""
    ckpt = out / CHECKPOINT
    kept = ckpt if ckpt.exists() else "(none written yet)"
    return TrainingDiverged(
        f"the loss became {loss} {where}; stopped. The last good checkpoint is kept in {kept}; try a "
        f"lower lr or a reward_scale < 1"
    )


def _checkpoint(
    out: Path,
    run: RunConfig,
    next_episode: int,
    total: int,
    total_steps: int,
    learner: QMixLearner,
    replay: ReplayBuffer,
    validator: Validator,
    rng: np.random.Generator,
    rows: list[dict],
    **extra: object,
) -> None:
    """An in-process loop's checkpoint before ``next_episode``: the replay file, then metrics.csv and
    checkpoint.pt (:func:`~pamerge.run_folder.write_checkpoint`); ``extra``: more payload fields."""
    name = replay_name(next_episode)
    save_replay(out / name, replay)
    payload = checkpoint_payload(
        run,
        episode=next_episode,
        episodes=total,
        total_steps=total_steps,
        agent=learner.agent,
        mixer=learner.mixer,
        learner=learner.state_dict(),
        replay_file=name,
        best=validator.best,
        rng=rng,
        **extra,
    )
    write_checkpoint(out, payload, rows)  # metrics.csv, then checkpoint.pt


def _train_sequential(
    run: RunConfig, out: Path, total: int, *, resumed: Resumed | None, progress: bool
) -> None:
    """The sequential loop of :func:`train` (arguments checked there): act, store, update in turn."""
    preset, algo, seed = run.preset, run.algo, run.seed
    sc, tc = preset.scenario, preset.train
    # -- set up: networks, replay, RNGs (fresh, or restored from the last checkpoint) ---------------
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)  # exploration and replay sampling
    learner = QMixLearner(sc, preset.model, tc, attention=get_algorithm(algo).attention)
    shield = Shield(sc, preset.safety) if preset.safety.enabled else None
    replay = ReplayBuffer(
        tc.buffer_size, sc.n_vehicles, sc.window, sc.n_actions, masks=shield is not None
    )
    start, total_steps, rows = 0, 0, []
    if resumed is not None:
        learner.load_state_dict(resumed.checkpoint["learner"])
        replay = load_replay(resumed.replay_file)
        resumed.restore_rngs(rng)
        start, total_steps, rows = resumed.episode, resumed.total_steps, resumed.rows
    env = MergeEnv(sc, preset.reward, run.backend, seed=seed)
    actor = EpsilonGreedyActor(learner, rng, shield=shield)
    validator = Validator(out, run, env, learner, total, resumed)
    # wall_time continues across a resume
    t_start = time.perf_counter() - (resumed.elapsed if resumed is not None else 0.0)

    def checkpoint(next_episode: int) -> None:
        _checkpoint(
            out, run, next_episode, total, total_steps, learner, replay, validator, rng, rows
        )

    # One torch thread: the networks are small (a second thread does not pay on 2 cores), and a fixed
    # thread count makes a seed give the same numbers on every machine (reductions depend on it).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    bar = tqdm(
        range(start, total),
        initial=start,
        total=total,
        disable=not progress,
        desc=f"{algo} seed {seed}",
    )
    try:
        for ep in bar:
            # -- one episode ------------------------------------------------------------------------
            eps = actor.epsilon = epsilon(ep, tc)
            learner.set_lr(learning_rate(ep, tc, total))
            ep_seed = episode_seed(seed, ep)
            losses: list[float] = []
            focus = EpisodeAttention()
            j = -1
            actor.begin_episode()
            for step in rollout(env, actor, ep_seed):
                focus.add(step.decision.attention, neighbour_masks(step.state))
                # Terminal (no bootstrap) or truncated (time limit: bootstrap) is the env's decision.
                j = replay.add_step(ep, step, j, **actor.masks(step))
                total_steps += 1
                # -- learn ------------------------------------------------------------------------
                if update_due(total_steps, replay.n_transitions, tc):
                    loss = learner.update(replay.sample(tc.batch_size, rng), tc.reward_scale)
                    if not np.isfinite(loss):
                        raise _diverged(loss, f"at episode {ep}, step {total_steps}", out)
                    losses.append(loss)
            # -- end of episode: targets, log, validation, checkpoint -------------------------------
            if target_update_due(ep, tc):
                learner.update_target()
            m = env.episode_metrics()
            row = episode_row(ep, ep_seed, m, focus.result(), eps, time.perf_counter() - t_start)
            rows.append(with_updates(row | actor.shield_row(), losses, learner.take_stats()))
            bar.set_postfix(
                reward=f"{m['reward']:.0f}", collisions=m["collisions"], eps=f"{eps:.2f}"
            )
            if validator.due(ep + 1):  # the greedy policy on fixed scenarios; keep the best
                validator.check(ep + 1)
            if (ep + 1) % tc.checkpoint_every == 0 or ep + 1 == total:
                checkpoint(ep + 1)
            else:
                write_metrics(out, rows)
    finally:
        env.close()
        bar.close()
        torch.set_num_threads(threads)
    payload = policy_payload(run, learner.agent, learner.mixer, total, "final")
    save_checkpoint(out / POLICY, payload)


def _train_blocks(
    run: RunConfig, out: Path, total: int, *, resumed: Resumed | None, progress: bool
) -> None:
    """:func:`train` with K envs in lockstep and no second process: blocks of K episodes acted with the
    same weights, then each episode's updates in index order (:mod:`pamerge.vector`'s schedule)."""
    preset, algo, seed, k_envs = run.preset, run.algo, run.seed, run.envs
    sc, tc = preset.scenario, preset.train
    # -- set up: networks, replay, RNGs (fresh, or restored from the last checkpoint) ---------------
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)  # exploration
    sampling = sampling_rng(seed)  # replay sampling
    learner = QMixLearner(sc, preset.model, tc, attention=get_algorithm(algo).attention)
    shield = Shield(sc, preset.safety) if preset.safety.enabled else None
    replay = ReplayBuffer(
        tc.buffer_size, sc.n_vehicles, sc.window, sc.n_actions, masks=shield is not None
    )
    start, total_steps, rows = 0, 0, []
    if resumed is not None:
        learner.load_state_dict(resumed.checkpoint["learner"])
        replay = load_replay(resumed.replay_file)
        resumed.restore_rngs(rng)
        sampling.bit_generator.state = json.loads(resumed.checkpoint["sampling_rng"])
        start, total_steps, rows = resumed.episode, resumed.total_steps, resumed.rows
    env = MergeEnv(sc, preset.reward, run.backend, seed=seed)  # validation's
    actors = [EpsilonGreedyActor(learner, rng, shield=shield) for _ in range(k_envs)]
    validator = Validator(out, run, env, learner, total, resumed)
    buffer = (sc.max_steps + 2, sc.n_vehicles, sc.window, sc.n_actions, shield is not None)
    t_start = time.perf_counter() - (resumed.elapsed if resumed is not None else 0.0)

    def checkpoint(next_episode: int) -> None:
        _checkpoint(
            out,
            run,
            next_episode,
            total,
            total_steps,
            learner,
            replay,
            validator,
            rng,
            rows,
            sampling_rng=json.dumps(sampling.bit_generator.state),
        )

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the sequential loop: one torch thread
    bar = tqdm(
        total=total, initial=start, disable=not progress, desc=f"{algo} seed {seed} (envs {k_envs})"
    )
    venv = None
    try:
        venv = VectorEnv(sc, preset.reward, run.backend, seed, k_envs)
        for b0 in range(start, total, k_envs):
            # -- one block: K episodes in lockstep, the same weights --------------------------------
            block = [
                (e, episode_seed(seed, e), epsilon(e, tc))
                for e in range(b0, min(b0 + k_envs, total))
            ]
            acted = act_block(venv, actors, block, buffer)
            # -- its episodes in index order: store, learn, log, validate ---------------------------
            for a in acted:
                replay.extend(a.records)
                learner.set_lr(learning_rate(a.episode, tc, total))
                losses: list[float] = []
                for _ in range(a.steps):
                    total_steps += 1
                    if update_due(total_steps, total_steps, tc):
                        loss = learner.update(
                            replay.sample(tc.batch_size, sampling), tc.reward_scale
                        )
                        if not np.isfinite(loss):
                            where = f"in the updates of episode {a.episode}"
                            raise _diverged(loss, where, out)
                        losses.append(loss)
                if target_update_due(a.episode, tc):
                    learner.update_target()
                m = a.metrics
                wall = time.perf_counter() - t_start
                row = episode_row(a.episode, a.seed, m, a.attention, a.epsilon, wall)
                rows.append(with_updates(row | a.shield, losses, learner.take_stats()))
                bar.update(1)
                bar.set_postfix(
                    reward=f"{m['reward']:.0f}", collisions=m["collisions"], eps=f"{a.epsilon:.2f}"
                )
                if validator.due(a.episode + 1):
                    validator.check(a.episode + 1)
            end = acted[-1].episode + 1
            if any((a.episode + 1) % tc.checkpoint_every == 0 for a in acted) or end == total:
                checkpoint(end)
            else:
                write_metrics(out, rows)
    finally:
        if venv is not None:
            venv.close()
        env.close()
        bar.close()
        torch.set_num_threads(threads)
    payload = policy_payload(run, learner.agent, learner.mixer, total, "final")
    save_checkpoint(out / POLICY, payload)
