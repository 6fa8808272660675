"""Batched acting: K environments stepped in lockstep in K worker processes, one network forward per step.

``pamerge train --envs K`` (``train(..., envs=K)``), alone or with ``--parallel``. libsumo runs one
simulation per process, so each :class:`~pamerge.env.MergeEnv` lives in a worker process of its own
(:class:`VectorEnv`, started with ``spawn``). Each worker shares a block of memory with this process
(:func:`multiprocessing.sharedctypes.RawArray`, numpy views on both sides): this process writes the joint
action there, the worker the arrays of the :class:`~pamerge.state.SlotState` that followed (information
states, kinematics, neighbours, masks); the pipe carries only the control message and the step's scalars
(reward and its terms, the end flags, the agents' names), not the arrays, and no raw simulator snapshot
(learning never reads it). Per step this process runs **one** forward of the utility network for the alive
agents of all K envs together (the utility network is per agent, so the rows of all envs concatenate),
then the ε-greedy choice per env, under the safety shield when ``preset.safety.enabled``
(:meth:`EpsilonGreedyActor.choose <pamerge.qmix.EpsilonGreedyActor.choose>`). The K simulations step
concurrently while this process waits for them.

**The schedule** (fixed, so a seed and a K give exactly one run on one machine). Episodes are acted in
blocks of K consecutive episode indices, ``[0, K), [K, 2K), ...`` counted from the start of the run (the
last block is cut at the run's total):

* the K episodes of a block run together, episode ``b + i`` in env ``i``, all with the same weights; a
  block starts when the previous one has ended (an env whose episode ended early waits, idle, for the
  block's longest episode);
* episode ``e``'s scenario seed is :func:`~pamerge.seeds.episode_seed` (run seed, ``e``) and its ε is
  :func:`~pamerge.qmix.epsilon` (``e``), as for K = 1; exploration draws come from the run's generator
  ``default_rng(seed)``, env by env in index order at each step of the block;
* after a block, its episodes enter the replay in episode-index order, and each episode ``e`` is followed
  by its own updates -- as many as the sequential loop does for its env steps (one per
  ``update_every`` steps of the run's step count, counted in episode-index order, once
  ``learning_starts`` transitions are stored), at ``e``'s learning rate, then the targets' refresh when
  ``e`` is due -- sampling from the replay as it stands after ``e`` with its own generator
  (:func:`pamerge.parallel.sampling_rng`);
* without ``--parallel`` a block is acted with the weights after every update of the blocks before it;
  with ``--parallel`` the learning process does a block's updates while the next block is acted (as
  :mod:`pamerge.parallel` does episode by episode), so block ``j`` is acted with the weights after the
  updates of the blocks ``<= j - 2``;
* validation "after episode ``e``" checks the weights after the updates of episodes ``<= e``, as for
  K = 1; checkpoints are taken between blocks (after a block with an episode ``e`` where ``e + 1`` is a
  multiple of ``checkpoint_every``, and at the end), and ``--resume`` continues the run exactly.

How this differs from K = 1: the weights are fixed over a block of K episodes (the sequential loop
updates within an episode), updates sample whole episodes only, and replay sampling draws from its own
generator. The number of updates, batch size, learning rates and target refreshes per episode index are
the sequential loop's. ``config.json`` records ``"envs": K``; a run is resumed only with its own K. K = 1
is not this module: it is the sequential loop (or :mod:`pamerge.parallel`) exactly as before. A run
continued with more ``--episodes`` equals the longer uninterrupted run when the first total is a multiple
of K (else its last block was cut short).

A worker's failure reaches the caller as one :class:`EnvWorkerError` line naming the env, the episode and
its scenario seed; a worker that dies is reported the same way, never a hanging run. Workers ignore
Ctrl-C (the parent stops them, :func:`pamerge.interrupt.worker_init`), exit when the parent's end of
their pipe closes, and are stopped by :meth:`VectorEnv.close`.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pamerge.analysis import ENCODERS, EpisodeAttention, decision_entropies, neighbour_masks
from pamerge.config import RewardWeights, ScenarioConfig, obs_dim_for
from pamerge.decision import Decision
from pamerge.interrupt import worker_init
from pamerge.nn.agent import AgentQNetwork
from pamerge.qmix import EpsilonGreedyActor
from pamerge.replay import ReplayBuffer
from pamerge.runner import Step
from pamerge.state import SlotState

__all__ = ["ActedEpisode", "EnvWorkerError", "VectorEnv", "act_block", "check_envs"]


class EnvWorkerError(RuntimeError):
    """An env worker failed or died; the message names the env, the episode and its scenario seed."""


def check_envs(envs: object) -> int:
    """``envs`` (the number of environments acted in lockstep) as an int >= 1, else a ``ValueError``."""
    if isinstance(envs, bool) or not isinstance(envs, (int, np.integer)) or envs < 1:
        raise ValueError(f"envs = {envs!r:.40} is invalid: must be an integer >= 1 (--envs K)")
    return int(envs)


# -- the shared block: one per worker -------------------------------------------------------------
def _fields(n: int, obs_dim: int) -> list[tuple[str, Any, tuple[int, ...]]]:
    """The arrays of a worker's shared block: a SlotState's (``slots`` padded to N) and the actions."""
    return [
        ("frame", np.float64, (n, 4)),
        ("front", np.int64, (n,)),
        ("opposite", np.int64, (n,)),
        ("slots", np.int64, (n,)),
        ("actions", np.int64, (n,)),
        ("obs", np.float32, (n, obs_dim)),
        ("alive", np.bool_, (n,)),
        ("arrived", np.bool_, (n,)),
    ]


def _block_bytes(n: int, obs_dim: int) -> int:
    return sum(
        -(-np.dtype(t).itemsize * int(np.prod(sh)) // 8) * 8 for _, t, sh in _fields(n, obs_dim)
    )


def _views(buffer: Any, n: int, obs_dim: int) -> dict[str, np.ndarray]:
    """Numpy views of the block ``buffer`` (each field 8-byte aligned)."""
    raw = np.frombuffer(buffer, dtype=np.uint8)
    out, at = {}, 0
    for name, dtype, shape in _fields(n, obs_dim):
        size = np.dtype(dtype).itemsize * int(np.prod(shape))
        out[name] = raw[at : at + size].view(dtype).reshape(shape)
        at += -(-size // 8) * 8
    return out


_ARRAYS = ("frame", "front", "opposite", "alive", "obs", "arrived")
"""The SlotState fields that travel through the shared block (``slots`` too, with its length)."""


def _publish(state: SlotState, views: dict[str, np.ndarray]) -> tuple[Any, ...]:
    """Write ``state``'s arrays into the block; the rest of it, as the message that goes with them."""
    for name in _ARRAYS:
        views[name][...] = getattr(state, name)
    views["slots"][: len(state.slots)] = state.slots
    return (
        state.t,
        state.reward,
        tuple(state.terms.items()),
        state.collisions,
        state.terminated,
        state.truncated,
        state.agents,
        len(state.slots),
    )


def _collect(msg: tuple[Any, ...], views: dict[str, np.ndarray]) -> SlotState:
    """The SlotState of :func:`_publish`'s message and the block (copies: the block is reused)."""
    t, reward, terms, collisions, terminated, truncated, agents, n_slots = msg
    return SlotState(
        t=t,
        frame=views["frame"].copy(),
        front=views["front"].copy(),
        opposite=views["opposite"].copy(),
        alive=views["alive"].copy(),
        obs=views["obs"].copy(),
        reward=reward,
        terms=dict(terms),
        collisions=collisions,
        arrived=views["arrived"].copy(),
        terminated=terminated,
        truncated=truncated,
        snapshot=None,  # type: ignore[arg-type]  # raw simulator arrays stay in the worker
        agents=agents,
        slots=views["slots"][:n_slots].copy(),
    )


# -- the worker process ----------------------------------------------------------------------------
def _worker_main(
    conn: Any,
    index: int,
    scenario: ScenarioConfig,
    reward: RewardWeights,
    backend: str,
    seed: int,
    buffer: Any,
) -> None:
    """Serve ``("reset", episode, scenario_seed)``, ``("step",)`` (the actions in the shared block) and
    ``("stop",)``.

    Each answers ``("state", message, metrics or None)`` (:func:`_publish`; the episode's metrics once it
    is over) or ``("error", line)``; the first message sent is ``("ready",)`` or an error."""
    worker_init()
    where = f"env {index}"
    env = None
    try:
        from pamerge.env import MergeEnv

        env = MergeEnv(scenario, reward, backend, seed=seed)
        views = _views(buffer, scenario.n_vehicles, obs_dim_for(scenario.window))
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                return
            if msg[0] == "reset":
                _, episode, ep_seed = msg
                where = f"env {index}, episode {episode} (scenario seed {ep_seed})"
                env.reset(seed=ep_seed)
                state = env.last_state
            else:
                state = env.step_slots(views["actions"].copy())
            metrics = env.episode_metrics() if state.done else None
            conn.send(("state", _publish(state, views), metrics))
    except (EOFError, BrokenPipeError, KeyboardInterrupt, SystemExit):
        return  # the parent is gone or stopped this worker
    except BaseException as err:
        text = " ".join(str(err).split())[:300]
        try:
            conn.send(("error", f"{where}: {type(err).__name__}: {text}"))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if env is not None:
            env.close()


class VectorEnv:
    """K :class:`~pamerge.env.MergeEnv` of one scenario in K worker processes (module docstring).

    Send requests to several workers first, then collect their answers, so that the simulations step
    concurrently: :meth:`send_reset` / :meth:`send_step`, then :meth:`receive` per env. Use it as a
    context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        scenario: ScenarioConfig,
        reward: RewardWeights,
        backend: str,
        seed: int,
        n: int,
    ) -> None:
        self.n = check_envs(n)
        ctx = mp.get_context("spawn")
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        self._views: list[dict[str, np.ndarray]] = []
        n_slots, obs_dim = scenario.n_vehicles, obs_dim_for(scenario.window)
        try:
            for i in range(self.n):
                conn, child = ctx.Pipe()
                buffer = ctx.RawArray(
                    "b", _block_bytes(n_slots, obs_dim)
                )  # this env's shared block
                self._views.append(_views(buffer, n_slots, obs_dim))
                proc = ctx.Process(
                    target=_worker_main,
                    args=(child, i, scenario, reward, backend, seed, buffer),
                    daemon=True,  # dies with this process
                    name=f"pamerge-env-{i}",
                )
                proc.start()
                child.close()  # so that a dead worker reads as EOF here
                self._conns.append(conn)
                self._procs.append(proc)
            for i in range(self.n):
                self._receive(i, "ready")
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids, env by env (benchmarks read their CPU time)."""
        return [p.pid for p in self._procs]

    def send_reset(self, i: int, episode: int, seed: int) -> None:
        """Start episode ``episode`` (scenario ``seed``) in env ``i``."""
        self._send(i, ("reset", episode, seed))

    def send_step(self, i: int, actions: np.ndarray) -> None:
        """Step env ``i`` with ``(N,)`` actions (-1 for none)."""
        block = self._views[i]["actions"]
        if np.shape(actions) != block.shape:
            raise ValueError(
                f"actions of shape {np.shape(actions)} are invalid: env {i} needs {block.shape}, "
                f"one per vehicle slot"
            )
        block[...] = actions
        self._send(i, ("step",))

    def _send(self, i: int, msg: tuple[Any, ...]) -> None:
        try:
            self._conns[i].send(msg)
        except (BrokenPipeError, ConnectionError):
            self._procs[i].join(timeout=5)
            raise EnvWorkerError(
                f"env {i}'s worker process died (exit code {self._procs[i].exitcode})"
            ) from None

    def receive(self, i: int) -> tuple[SlotState, dict[str, float] | None]:
        """Env ``i``'s state after its last request, and the episode's metrics once it is over."""
        msg = self._receive(i, "state")
        return _collect(msg[1], self._views[i]), msg[2]

    def _receive(self, i: int, kind: str) -> tuple[Any, ...]:
        try:
            msg = self._conns[i].recv()
        except (EOFError, ConnectionError):
            self._procs[i].join(timeout=5)
            raise EnvWorkerError(
                f"env {i}'s worker process died (exit code {self._procs[i].exitcode})"
            ) from None
        if msg[0] == "error":
            if kind == "ready":
                raise EnvWorkerError(f"{msg[1]} (starting the env)")
            raise EnvWorkerError(msg[1])
        assert msg[0] == kind, (msg[0], kind)
        return msg

    def close(self) -> None:
        """Stop every worker (each closes its env); idempotent."""
        for conn in self._conns:
            try:
                conn.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join()
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

    def __enter__(self) -> VectorEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- acting a block of episodes --------------------------------------------------------------------
@dataclass
class ActedEpisode:
    """One episode of a block, acted: what the training loops store and log."""

    episode: int
    """Episode index in the run."""
    seed: int
    """Its scenario seed."""
    epsilon: float
    """The ε it was acted with."""
    records: dict[str, np.ndarray]
    """Its replay records (:meth:`ReplayBuffer.records <pamerge.replay.ReplayBuffer.records>`)."""
    steps: int
    """Env steps (transitions) it took."""
    metrics: dict[str, float]
    """:meth:`MergeEnv.episode_metrics <pamerge.env.MergeEnv.episode_metrics>` of it."""
    attention: dict[str, float]
    """:meth:`EpisodeAttention.result <pamerge.analysis.EpisodeAttention.result>` of it."""
    shield: dict[str, float]
    """Its shield columns (:meth:`EpsilonGreedyActor.shield_row`; empty without a shield)."""
    ended: float
    """``time.perf_counter()`` when it ended."""


def _bucket(m: int, cap: int) -> int:
    """Rows the forward runs for ``m`` alive agents: the next power of two (at least 2), at most ``cap``
    -- a few input shapes, so the agent network's per-shape trace is recorded a few times only."""
    return min(max(2, 1 << max(m - 1, 0).bit_length()), max(cap, m, 2))


def batched_values(
    agent: AgentQNetwork, states: Sequence[SlotState]
) -> tuple[list[np.ndarray], dict[str, np.ndarray] | None, list[np.ndarray]]:
    """**One** forward of ``agent`` over the alive agents of all ``states``: per state the online values
    ``(N, A)`` (zeros for absent slots); the attention of the alive agents, state after state
    (``(M, H, T, T)`` per encoder, or None without attention); per state its alive slots ``(M_i,)``."""
    n, o = states[0].obs.shape
    idx = [np.flatnonzero(s.alive) for s in states]
    m = sum(len(i) for i in idx)
    rows = np.zeros((_bucket(m, n * len(states)), o), np.float32)  # (M', O), zero rows pad
    if m:
        rows[:m] = np.concatenate([s.obs[i] for s, i in zip(states, idx)])
    q_rows, att_rows = agent.decide_with_attention(torch.from_numpy(rows))
    q_rows = q_rows.numpy()  # (M', A)
    att = None if att_rows is None else {k: v[:m].numpy() for k, v in att_rows.items()}
    qs = []
    start = 0
    for i in idx:
        q = np.zeros((n, q_rows.shape[1]), q_rows.dtype)
        q[i] = q_rows[start : start + len(i)]
        qs.append(q)
        start += len(i)
    return qs, att, idx


def _add_attention(
    focus: Sequence[EpisodeAttention],
    states: Sequence[SlotState],
    att: dict[str, np.ndarray] | None,
    idx: Sequence[np.ndarray],
) -> None:
    """Each episode's decisions of one step into its :class:`~pamerge.analysis.EpisodeAttention`, the
    entropies computed for all the envs at once: the rows of the alive agents (all the agents that act)
    with their masks, in slot order, are what :meth:`EpisodeAttention.add` reads of the full arrays."""
    if att is None:
        return
    masks = [neighbour_masks(s) for s in states]
    joint = {enc: np.concatenate([m[enc][i] for m, i in zip(masks, idx)]) for enc in ENCODERS}
    entropies = decision_entropies(att, joint)  # (M_enc,) per encoder, env after env
    start = dict.fromkeys(ENCODERS, 0)
    for f, m, i in zip(focus, masks, idx):
        own = {}
        for enc in ENCODERS:
            c = int(m[enc][i].sum())
            own[enc] = entropies[enc][start[enc] : start[enc] + c]
            start[enc] += c
        f.add_entropies(own)


def act_block(
    venv: VectorEnv,
    actors: Sequence[EpsilonGreedyActor],
    episodes: Sequence[tuple[int, int, float]],
    buffer: tuple[int, int, int, int, bool],
) -> list[ActedEpisode]:
    """Act the block ``episodes`` (``(index, scenario seed, ε)`` each, at most ``venv.n``; episode ``i``
    in env ``i`` with ``actors[i]``) in lockstep, one batched forward per step; returned in order.

    ``buffer``: ``(capacity, n_vehicles, window, n_actions, masks)`` of each episode's own replay (it must
    hold a whole episode). The actors share the learner and the run's generator."""
    k = len(episodes)
    if not 1 <= k <= venv.n:
        raise ValueError(f"a block of {k} episodes does not fit {venv.n} envs")
    agent = actors[0].learner.agent
    local = [ReplayBuffer(*buffer[:4], masks=buffer[4]) for _ in range(k)]
    focus = [EpisodeAttention() for _ in range(k)]
    index = [-1] * k  # each episode's next-state record index in its replay
    steps = [0] * k
    states: list[SlotState | None] = [None] * k
    done: list[ActedEpisode | None] = [None] * k

    def finish(i: int, metrics: dict[str, float]) -> None:
        ep, seed, eps = episodes[i]
        done[i] = ActedEpisode(
            ep,
            seed,
            eps,
            local[i].records(),
            steps[i],
            metrics,
            focus[i].result(),
            actors[i].shield_row(),
            time.perf_counter(),
        )

    for i, (ep, seed, eps) in enumerate(episodes):
        actors[i].epsilon = eps
        actors[i].begin_episode()
        venv.send_reset(i, ep, seed)
    for i in range(k):
        state, metrics = venv.receive(i)
        states[i] = state
        if state.done:  # every vehicle departs after max_steps: an episode of no steps
            finish(i, metrics or {})
    while True:
        live = [i for i in range(k) if done[i] is None]
        if not live:
            break
        now = [states[i] for i in live]
        qs, att, idx = batched_values(agent, now)
        decisions: dict[int, Decision] = {}
        for i, q in zip(live, qs):  # exploration draws env by env, in index order
            decisions[i] = actors[i].choose(states[i], q, None)
            venv.send_step(i, decisions[i].actions)
        _add_attention([focus[i] for i in live], now, att, idx)  # while the envs step
        for i in live:
            nxt, metrics = venv.receive(i)
            step = Step(states[i], decisions[i], nxt)
            index[i] = local[i].add_step(episodes[i][0], step, index[i], **actors[i].masks(step))
            steps[i] += 1
            states[i] = nxt
            if nxt.done:
                finish(i, metrics or {})
    return [d for d in done if d is not None]
