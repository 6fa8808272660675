"""Two-process training: acting in this process, learning in a second one, so that both cores work.

``pamerge train --parallel`` (``train(..., parallel=True)``). This process runs SUMO, the utility
network's forward for the ε-greedy actions, validation and all the files of the run; the learning
process (started with ``spawn``; it runs no simulation) holds the replay memory, the optimiser and the
target networks and does the gradient updates.

**The schedule** is fixed, so a seed still gives exactly one run on one machine. Episodes are pipelined
one apart:

* the updates that belong to episode ``e`` -- as many as the sequential loop does during it, one per
  ``update_every`` env steps once ``learning_starts`` transitions are stored -- run in the learning
  process while episode ``e + 1`` is acted, on the replay as it stands at the end of episode ``e``, at
  episode ``e``'s learning rate; the targets are refreshed after them when episode ``e`` is due;
* episode ``k`` is acted with the weights after the updates of episodes ``<= k - 2`` (episodes 0 and 1
  with the initial weights);
* validation "after episode ``e``" checks the weights after the updates of episodes ``<= e``, as the
  sequential loop does; it runs here while the learner works on the next episode's updates.

How this differs from the sequential loop's strict alternation (act 4 steps, update once): an update
samples from whole episodes (never from the part of an episode acted so far), the acting weights are
fixed within an episode and lag one to two episodes behind, and replay sampling draws from its own
random stream (``default_rng([seed, 1])``) while exploration keeps ``default_rng(seed)``. The number of
updates, their batch size, learning rates and target refreshes are the sequential loop's. A run folder
records the schedule in ``config.json`` (``"schedule": "parallel"``); ``--resume`` continues it exactly.

With ``--envs K`` (K > 1) the unit of the pipeline is a block of K episodes acted together in K env
processes (:mod:`pamerge.vector`, whose docstring gives the schedule): the learning process does the
updates of block ``j``, episode by episode, while block ``j + 1`` is acted, and a checkpoint holds the
acted block awaiting its updates (``pending_block``).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import pickle
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from pamerge.algorithms import get_algorithm
from pamerge.analysis import EpisodeAttention, neighbour_masks
from pamerge.checkpoint import CheckpointError, save_checkpoint
from pamerge.config import Preset
from pamerge.env import MergeEnv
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
    PARALLEL,
    POLICY,
    Resumed,
    RunConfig,
    checkpoint_payload,
    episode_row,
    load_replay,
    policy_payload,
    replay_name,
    save_replay,
    with_updates,
    write_checkpoint,
    write_metrics,
)
from pamerge.runner import rollout
from pamerge.safety import Shield
from pamerge.seeds import episode_seed
from pamerge.validation import Validator
from pamerge.vector import VectorEnv, act_block

__all__ = ["SCHEDULE", "sampling_rng", "train_parallel"]

SCHEDULE = PARALLEL
"""The value of ``config.json``'s ``"schedule"`` for a two-process run (sequential runs have no key)."""


def _to_checkpoint(pending: dict[str, Any] | None) -> dict[str, Any] | None:
    """The acted episode awaiting its updates, in types a weights-only checkpoint holds (tensors, floats)."""
    if pending is None:
        return None
    return {
        **pending,
        "records": {
            k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in pending["records"].items()
        },
        "row": {k: v.item() if isinstance(v, np.generic) else v for k, v in pending["row"].items()},
    }


def _from_checkpoint(
    pending: dict[str, Any] | None, preset: Preset, where: Path | str = CHECKPOINT
) -> dict[str, Any] | None:
    """Inverse of :func:`_to_checkpoint`, checked: records of ``preset``'s fleet, one length, and the
    counts and row the loop reads (else a :class:`~pamerge.checkpoint.CheckpointError` naming
    ``where``, the checkpoint, before the learning process would meet them)."""
    if pending is None:
        return None

    def damaged(what: str) -> CheckpointError:
        return CheckpointError(
            f"{where} holds a damaged pending episode ({what}); the run cannot resume from it"
        )

    if not isinstance(pending, dict) or not isinstance(pending.get("records"), dict):
        raise damaged("no records")
    for key in ("episode", "n_updates"):
        if isinstance(pending.get(key), bool) or not isinstance(pending.get(key), int):
            raise damaged(f"{key} = {pending.get(key)!r:.40} is not an integer")
    if not isinstance(pending.get("row"), dict) or "wall_time" not in pending["row"]:
        raise damaged("no metrics row")
    records = pending["records"]
    want = {"has_next", *ReplayBuffer.FIELDS}
    if set(records) != want or not all(isinstance(v, torch.Tensor) for v in records.values()):
        raise damaged(f"records {sorted(map(str, records))} are not the replay's {sorted(want)}")
    n = preset.scenario.n_vehicles
    lengths = {int(v.shape[0]) if v.dim() else -1 for v in records.values()}
    if len(lengths) != 1 or any(
        tuple(records[k].shape[1:2]) != (n,) for k in ("kin", "nbr", "alive", "actions")
    ):
        raise damaged(f"records of other lengths or fleets than {n} vehicles")
    return {**pending, "records": {k: v.numpy() for k, v in records.items()}}


def sampling_rng(seed: int) -> np.random.Generator:
    """The learning process's replay-sampling generator of training seed ``seed``."""
    return np.random.default_rng([seed, 1])


# -- the learning process --------------------------------------------------------------------------
def _learner_main(
    conn: Any, preset: Preset, attention: bool, seed: int, state: dict[str, Any]
) -> None:
    """Serve ``("learn", episode, records, n_updates, lr, refresh)``, ``("save", path)`` and ``("stop",)``."""
    try:
        torch.set_num_threads(1)
        sc, tc = preset.scenario, preset.train
        learner = QMixLearner(sc, preset.model, tc, attention=attention)
        learner.load_state_dict(state["learner"])
        rng = sampling_rng(seed)
        if state.get("rng"):
            rng.bit_generator.state = json.loads(state["rng"])
        replay = (
            load_replay(
                state["replay"]
            )  # a damaged file: the CheckpointError the sequential loop gives
            if state.get("replay")
            else ReplayBuffer(
                tc.buffer_size,
                sc.n_vehicles,
                sc.window,
                sc.n_actions,
                masks=preset.safety.enabled,  # the shield's allowed actions, as the actor sends them
            )
        )
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                return
            if msg[0] == "save":
                save_replay(msg[1], replay)
                conn.send(("saved", learner.state_dict(), json.dumps(rng.bit_generator.state)))
                continue
            _, episode, records, n_updates, lr, refresh = msg
            if records is not None:
                replay.extend(records)
            learner.set_lr(lr)
            losses: list[float] = []
            for _ in range(n_updates):
                loss = learner.update(replay.sample(tc.batch_size, rng), tc.reward_scale)
                if not np.isfinite(loss):
                    conn.send(("diverged", episode, loss))
                    return
                losses.append(loss)
            if refresh:
                learner.update_target()
            conn.send(
                (
                    "learned",
                    episode,
                    losses,
                    {"agent": learner.agent.state_dict(), "mixer": learner.mixer.state_dict()},
                    learner.take_stats(),  # the updates' diagnostics, for metrics.csv
                )
            )
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        return
    except BaseException as err:
        try:
            conn.send(("error", _sendable(err), traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass


def _sendable(err: BaseException) -> BaseException:
    """``err`` if it survives pickling unchanged (to be raised again in the acting process as the
    sequential loop would have raised it), else a ``RuntimeError`` saying what it was."""
    try:
        again = pickle.loads(pickle.dumps(err))
        if type(again) is type(err) and str(again) == str(err):
            return err
    except Exception:
        pass
    return RuntimeError(f"{type(err).__name__}: {err}")


class _RemoteTraceback(Exception):
    """The learning process's traceback, chained under the error it raised (``--debug`` shows it)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


# Raised again as they are (they name their file, as the sequential loop's do); any other failure of
# the learning process becomes a RuntimeError naming it: one line either way.
_AS_THEY_ARE = (CheckpointError, OSError)


class _LearningProcess:
    """The acting side's handle on the learning process: one request, one answer, in order."""

    def __init__(self, preset: Preset, attention: bool, seed: int, state: dict[str, Any]) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=_learner_main,
            args=(child, preset, attention, seed, state),
            daemon=True,
            name="pamerge-learner",
        )
        self.proc.start()
        child.close()
        try:
            self.receive("ready")
        except BaseException as err:
            self.close()  # it failed to start (e.g. on a damaged replay file): it must not linger
            if not isinstance(err, RuntimeError) or "died" not in str(err):
                raise
            raise RuntimeError(
                "the learning process could not start. A script that calls train(parallel=True) "
                'must do so under `if __name__ == "__main__":` (multiprocessing\'s spawn imports '
                "the script again in the new process)"
            ) from None

    def send(self, *msg: Any) -> None:
        self.conn.send(msg)

    def receive(self, kind: str) -> tuple[Any, ...]:
        """The next answer, which must be ``kind``; a failure of the learning process is raised here."""
        try:
            msg = self.conn.recv()
        except (EOFError, ConnectionError):
            raise RuntimeError(
                f"the learning process died (exit code {self.proc.exitcode}); the last "
                f"checkpoint is kept, continue with --resume"
            ) from None
        if msg[0] == "error":
            err, tb = msg[1], msg[2]
            if not isinstance(err, _AS_THEY_ARE):
                text = f"{type(err).__name__}: {' '.join(str(err).split())[:200]}"
                err = RuntimeError(
                    f"the learning process could not start from the run's state ({text}); the "
                    f"checkpoint is damaged or does not fit this configuration"
                    if kind == "ready"
                    else f"the learning process failed ({text}); the last checkpoint is kept, "
                    f"continue with --resume"
                )
            raise err from _RemoteTraceback(tb)
        if msg[0] == "diverged":
            raise TrainingDiverged(
                f"the loss became {msg[2]} in the updates of episode {msg[1]}; stopped. The "
                f"last good checkpoint is kept; try a lower lr or a reward_scale < 1"
            )
        assert msg[0] == kind, (msg[0], kind)
        return msg[1:]

    def close(self) -> None:
        try:
            self.conn.send(("stop",))
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join()
        self.conn.close()


# -- the acting process: the training loop ---------------------------------------------------------
def train_parallel(
    run: RunConfig, out: Path, total: int, *, resumed: Resumed | None, progress: bool
) -> None:
    """:func:`pamerge.train.train` with the two-process schedule (module docstring); arguments and the
    run folder checked there."""
    preset, algo, seed = run.preset, run.algo, run.seed
    attention = get_algorithm(algo).attention
    sc, tc = preset.scenario, preset.train
    # -- set up: networks, RNGs, the learning process's state (fresh, or from the last checkpoint) ---
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)  # exploration only; sampling is the learner's
    # The initial weights; then a mirror of the learning process's, taken after each episode's updates.
    learner = QMixLearner(sc, preset.model, tc, attention=attention)
    child_state: dict[str, Any] = {"learner": learner.state_dict()}
    start, total_steps, rows = 0, 0, []
    pending: list[dict[str, Any]] = []  # acted episodes awaiting their updates, in index order
    if resumed is not None:
        ck = resumed.checkpoint
        learner.agent.load_state_dict(ck["agent"])
        learner.mixer.load_state_dict(ck["mixer"])
        child_state = {
            "learner": ck["learner"],
            "rng": ck["sampling_rng"],
            "replay": str(resumed.replay_file),
        }
        resumed.restore_rngs(rng)
        start, total_steps, rows = resumed.episode, resumed.total_steps, resumed.rows
        # K = 1 checkpoints hold one pending episode (or None), K > 1 the block just acted (a list)
        held = ck.get("pending_block") if run.envs > 1 else [ck.get("pending")]
        if not isinstance(held, list):
            raise CheckpointError(f"{out / CHECKPOINT} holds no pending block; it is damaged")
        pending = [_from_checkpoint(p, preset, out / CHECKPOINT) for p in held if p is not None]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread per process: the two processes take the two cores
    env = MergeEnv(sc, preset.reward, run.backend, seed=seed)
    shield = Shield(sc, preset.safety) if preset.safety.enabled else None
    actors = [EpsilonGreedyActor(learner, rng, shield=shield) for _ in range(run.envs)]
    actor = actors[0]
    validator = Validator(out, run, env, learner, total, resumed)
    t_start = time.perf_counter() - (resumed.elapsed if resumed is not None else 0.0)
    desc = f"{algo} seed {seed} (parallel" + (f", envs {run.envs})" if run.envs > 1 else ")")
    bar = tqdm(total=total, initial=start, disable=not progress, desc=desc)
    proc = _LearningProcess(preset, attention, seed, child_state)
    venv = None

    def checkpoint(next_episode: int) -> None:
        name = replay_name(next_episode)
        proc.send("save", str(out / name))
        learner_state, sampling = proc.receive("saved")
        held = [_to_checkpoint(p) for p in pending]
        payload = checkpoint_payload(
            run,
            episode=next_episode,
            episodes=total,
            total_steps=total_steps,
            agent=learner.agent,
            mixer=learner.mixer,
            learner=learner_state,
            replay_file=name,
            best=validator.best,
            rng=rng,
            sampling_rng=sampling,
            **({"pending_block": held} if run.envs > 1 else {"pending": held[0] if held else None}),
        )
        write_checkpoint(out, payload, rows)  # metrics.csv, then checkpoint.pt

    def load(weights: dict[str, Any]) -> None:
        learner.agent.load_state_dict(weights["agent"])
        learner.mixer.load_state_dict(weights["mixer"])

    def validate(checks: list[tuple[int, dict[str, Any]]], last: dict[str, Any] | None) -> None:
        """The checks due (after episode ``e``: the weights after its updates), then the newest weights."""
        for done, weights in checks:
            if weights is not last:
                load(weights)
            validator.check(done)
        if checks and checks[-1][1] is not last and last is not None:
            load(last)

    k, inflight = start, []
    try:
        if run.envs > 1:
            venv = VectorEnv(sc, preset.reward, run.backend, seed, run.envs)
        while k < total or pending or inflight:
            # -- sync: take the weights of the finished updates, hand over the episodes just acted ----
            checks: list[tuple[int, dict[str, Any]]] = []
            last = None
            if inflight:
                for row in inflight:
                    episode, losses, weights, stats = proc.receive("learned")
                    rows.append(with_updates(row, losses, stats))
                    last = weights
                    if validator.due(episode + 1):
                        checks.append((episode + 1, weights))
                load(last)
                write_metrics(out, rows)
                inflight = []
            # The checkpoint is taken here, between two episodes' updates, also at the end (k == total): a run
            # continued with more --episodes is then the one an uninterrupted longer run would have been.
            crossed = any((p["episode"] + 1) % tc.checkpoint_every == 0 for p in pending)
            if pending and (crossed or k == total) and k > start:
                validate(checks, last)  # before the checkpoint, so that it holds the check
                checks = []
                checkpoint(k)
            for p in pending:
                proc.send(
                    "learn",
                    p["episode"],
                    p["records"],
                    p["n_updates"],
                    learning_rate(p["episode"], tc, total),
                    target_update_due(p["episode"], tc),
                )
            inflight, pending = [p["row"] for p in pending], []
            validate(checks, last)  # while the learner works
            if k >= total:
                continue
            # -- act one episode (K envs: one block of episodes) with the weights of now ---------------
            if venv is None:
                eps = actor.epsilon = epsilon(k, tc)
                ep_seed = episode_seed(seed, k)
                local = ReplayBuffer(
                    sc.max_steps + 2,
                    sc.n_vehicles,
                    sc.window,
                    sc.n_actions,
                    masks=shield is not None,
                )
                focus = EpisodeAttention()
                n_updates, j = 0, -1
                actor.begin_episode()
                for step in rollout(env, actor, ep_seed):
                    focus.add(step.decision.attention, neighbour_masks(step.state))
                    j = local.add_step(k, step, j, **actor.masks(step))
                    total_steps += 1
                    # The learner will hold every step acted so far: the sequential loop's count of
                    # stored transitions at this step.
                    if update_due(total_steps, total_steps, tc):
                        n_updates += 1
                m = env.episode_metrics()
                row = episode_row(k, ep_seed, m, focus.result(), eps, time.perf_counter() - t_start)
                row |= actor.shield_row()
                pending = [
                    {"episode": k, "records": local.records(), "n_updates": n_updates, "row": row}
                ]
                _show(bar, m, eps)
                k += 1
                continue
            block = [
                (e, episode_seed(seed, e), epsilon(e, tc))
                for e in range(k, min(k + run.envs, total))
            ]
            buffer = (sc.max_steps + 2, sc.n_vehicles, sc.window, sc.n_actions, shield is not None)
            acted = act_block(venv, actors, block, buffer)
            ended = max(a.ended for a in acted)  # a block's rows share its end: wall_time grows
            for a in acted:
                n_updates = 0
                for _ in range(a.steps):  # the run's step count, in episode-index order
                    total_steps += 1
                    if update_due(total_steps, total_steps, tc):
                        n_updates += 1
                wall = ended - t_start
                row = episode_row(a.episode, a.seed, a.metrics, a.attention, a.epsilon, wall)
                row |= a.shield
                pending.append(
                    {"episode": a.episode, "records": a.records, "n_updates": n_updates, "row": row}
                )
                _show(bar, a.metrics, a.epsilon)
            k += len(block)
    finally:
        if venv is not None:
            venv.close()
        proc.close()
        env.close()
        bar.close()
        torch.set_num_threads(threads)
    save_checkpoint(out / POLICY, policy_payload(run, learner.agent, learner.mixer, total, "final"))


def _show(bar: tqdm, m: dict[str, float], eps: float) -> None:
    """One episode acted, on the progress bar."""
    bar.update(1)
    bar.set_postfix(reward=f"{m['reward']:.0f}", collisions=m["collisions"], eps=f"{eps:.2f}")
