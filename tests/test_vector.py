"""Batched acting over K envs (pamerge.vector, train --envs K): one forward for every env's agents, a
fixed block schedule (reproducible, resumable exactly, refused with another K), one-line worker errors."""

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pamerge.analysis import EpisodeAttention, neighbour_masks
from pamerge.checkpoint import CheckpointError, load_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS, Preset, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.nn.agent import AgentQNetwork
from pamerge.train import train
from pamerge.vector import (
    EnvWorkerError,
    VectorEnv,
    _add_attention,
    batched_values,
    check_envs,
)

TINY = PRESETS["tiny"]
FAST = Preset(
    name="test",
    scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80),
    model=TINY.model,
    train=replace(TINY.train, batch_size=16, learning_starts=16, update_every=2, validate_every=2),
)


def _rows(run: Path, name: str = "metrics.csv") -> list[dict]:
    with open(run / name, newline="") as fh:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "seconds")}
            for r in csv.DictReader(fh)
        ]


def _same_weights(a: Path, b: Path) -> bool:
    wa, wb = load_checkpoint(a)["agent"], load_checkpoint(b)["agent"]
    return all(torch.equal(wa[k], wb[k]) for k in wa)


def test_batched_values_are_each_states_own_forward():
    sc = TINY.scenario
    torch.manual_seed(0)
    agent = AgentQNetwork(TINY.model, sc.window, sc.n_actions, attention=True)
    env = MergeEnv(sc, TINY.reward, seed=0)
    try:
        states = []
        for seed in (1, 2, 3):
            env.reset(seed=seed)
            for _ in range(12):  # a few steps in, so that several vehicles are on the road
                env.step_slots(np.where(env.last_state.alive, 4, -1))
            states.append(env.last_state)
    finally:
        env.close()
    assert sum(s.alive.sum() for s in states) >= 4
    qs, att, idx = batched_values(agent, states)
    start = 0
    for s, q, rows in zip(states, qs, idx):
        own_q, own_att = agent.decide_with_attention(torch.from_numpy(s.obs))
        alive = s.alive
        assert (rows == np.flatnonzero(alive)).all()
        np.testing.assert_allclose(q[alive], own_q.numpy()[alive], rtol=1e-5, atol=1e-6)
        assert (q[~alive] == 0).all()
        for k in ("front", "opposite"):
            mine = att[k][start : start + len(rows)]
            np.testing.assert_allclose(mine, own_att[k].numpy()[alive], atol=1e-6)
        start += len(rows)
    assert start == len(att["front"])
    # the episodes' attention entropies, computed for all envs at once, are each env's own
    joint = [EpisodeAttention() for _ in states]
    _add_attention(joint, states, att, idx)
    for s, f in zip(states, joint):
        own = EpisodeAttention()
        own.add(agent.decide_with_attention(torch.from_numpy(s.obs))[1], neighbour_masks(s))
        np.testing.assert_allclose(
            list(f.result().values()), list(own.result().values()), rtol=1e-6
        )


@pytest.mark.slow
def test_envs_run_resumes_exactly(tmp_path):
    full = train("tiny", "pa-qmix", 0, tmp_path / "full", episodes=4, progress=False, envs=2)
    part = train("tiny", "pa-qmix", 0, tmp_path / "part", episodes=2, progress=False, envs=2)
    train("tiny", "pa-qmix", 0, part, episodes=4, resume=True, progress=False, envs=2)
    assert _rows(part) == _rows(full) and len(_rows(full)) == 4
    assert _rows(part, "validation.csv") == _rows(full, "validation.csv")
    assert _same_weights(full / "policy.pt", part / "policy.pt")
    assert '"envs": 2' in (full / "config.json").read_text()
    with pytest.raises(CheckpointError, match="trained with --envs 2; resume it with --envs 2"):
        train("tiny", "pa-qmix", 0, full, episodes=5, resume=True, progress=False, envs=3)
    with pytest.raises(CheckpointError, match="trained with --envs 2; resume it with --envs 2"):
        train("tiny", "pa-qmix", 0, full, episodes=5, resume=True, progress=False)


@pytest.mark.slow
def test_parallel_envs_run_is_reproducible_resumes_exactly_and_does_the_sequential_updates(
    tmp_path,
):
    kw = {"progress": False, "parallel": True, "envs": 3}
    a = train(FAST, "pa-qmix", 1, tmp_path / "a", episodes=6, **kw)
    b = train(FAST, "pa-qmix", 1, tmp_path / "b", episodes=3, **kw)
    train(FAST, "pa-qmix", 1, b, episodes=6, resume=True, **kw)
    assert _rows(a) == _rows(b) and len(_rows(a)) == 6
    assert _rows(a, "validation.csv") == _rows(b, "validation.csv")
    assert [int(r["episode"]) for r in _rows(a, "validation.csv")] == [2, 4, 6]
    assert _same_weights(a / "policy.pt", b / "policy.pt")
    # as many updates as the sequential loop does for these env steps
    steps, tc = load_checkpoint(a / "checkpoint.pt")["total_steps"], FAST.train
    due = sum(1 for t in range(1, steps + 1) if t % tc.update_every == 0 and t >= 16)
    assert sum(int(r["updates"]) for r in _rows(a)) == due > 0
    # every episode's scenario is the one K = 1 plays: the seeds are a function of the index only
    seq = train(FAST, "pa-qmix", 1, tmp_path / "seq", episodes=6, progress=False)
    assert [r["episode_seed"] for r in _rows(a)] == [r["episode_seed"] for r in _rows(seq)]
    assert [r["epsilon"] for r in _rows(a)] == [r["epsilon"] for r in _rows(seq)]
    assert _rows(a) != _rows(seq)  # another schedule, another run


def test_a_worker_error_is_one_line_naming_env_and_episode():
    sc = TINY.scenario
    with VectorEnv(sc, TINY.reward, "sumo", 0, 2) as venv:
        venv.send_reset(1, 7, 12345)
        state, _ = venv.receive(1)
        with pytest.raises(ValueError, match="actions of shape"):
            venv.send_step(1, np.full(sc.n_vehicles + 3, 0))  # the wrong number of slots
        venv.send_step(1, np.full(sc.n_vehicles, 99))  # no such action: the env refuses it
        with pytest.raises(
            EnvWorkerError, match=r"^env 1, episode 7 \(scenario seed 12345\): "
        ) as e:
            venv.receive(1)
        assert "\n" not in str(e.value)
        venv._procs[0].kill()  # a worker that dies is reported, not waited for
        venv._procs[0].join()
        with pytest.raises(EnvWorkerError, match="env 0's worker process died"):
            venv.send_reset(0, 8, 1)
            venv.receive(0)


def test_envs_is_checked(capsys):
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="envs = .* is invalid: must be an integer >= 1"):
            check_envs(bad)
    assert main(["train", "--preset", "tiny", "--out", "x", "--envs", "0"]) != 0
    err = capsys.readouterr().err
    assert "envs = 0 is invalid" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_shielded_envs_run_records_the_shield(tmp_path):
    shielded = replace(FAST, safety=replace(FAST.safety, enabled=True))
    run = train(shielded, "pa-qmix", 2, tmp_path / "run", episodes=2, progress=False, envs=2)
    rows = _rows(run)
    assert len(rows) == 2 and all("shield_intervention_rate" in r for r in rows)
    assert all(0.0 <= float(r["shield_intervention_rate"]) <= 1.0 for r in rows)
