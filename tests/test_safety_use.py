"""The shield in use: evaluation, recording and training with ``--shield`` (the rule itself: test_safety.py)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pamerge.checkpoint import load_checkpoint
from pamerge.cli import main
from pamerge.config import PRESETS, Preset, SafetyConfig, ScenarioConfig, get_preset
from pamerge.evaluate import PolicySpec, evaluate, run_policies
from pamerge.policies import load_policy, make_env
from pamerge.pretrained import policy_path
from pamerge.qmix import QMixLearner, epsilon_greedy, greedy_q
from pamerge.record import read_entities
from pamerge.replay import ReplayBuffer
from pamerge.runner import rollout
from pamerge.safety import Shield, ShieldedDecision, ShieldedPolicy, shielded
from pamerge.train import train
from pamerge.validation import Validator

TINY = get_preset("tiny")
SHIELD = replace(TINY, safety=SafetyConfig(enabled=True))
SHIELD_KEYS = {"shield_intervention_rate", "shield_fallbacks"}
FAST = Preset(
    name="test",
    scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80),
    model=TINY.model,
    train=replace(
        PRESETS["tiny"].train, batch_size=16, learning_starts=16, update_every=2, validate_every=2
    ),
    safety=SafetyConfig(enabled=True),
)


# -- evaluation ------------------------------------------------------------------------------------
def test_evaluation_with_the_shield_adds_its_counts_and_is_safe() -> None:
    specs = [PolicySpec("random"), PolicySpec("idm-blind"), PolicySpec("idm")]
    result = evaluate(specs, SHIELD, 3, progress=False)
    assert result["config"]["preset"]["safety"]["enabled"] is True
    for label in ("random", "idm-blind"):
        rows = result["episodes"][label]
        assert all(SHIELD_KEYS <= set(r) for r in rows)
        assert sum(r["collisions"] for r in rows) == 0
        assert sum(r["shield_interventions"] for r in rows) > 0  # random wants unsafe actions
        assert SHIELD_KEYS <= set(result["summary"][label])
    # IDM is driven by the simulator: nothing to shield, no counts
    assert not any(k.startswith("shield_") for r in result["episodes"]["idm"] for k in r)
    assert not SHIELD_KEYS & set(result["summary"]["idm"])
    # without the shield: no shield fields anywhere (the rows of today)
    off = evaluate(specs[:1], TINY, 1, progress=False)
    assert not any(k.startswith("shield_") for r in off["episodes"]["random"] for k in r)
    assert not SHIELD_KEYS & set(off["summary"]["random"])


@pytest.mark.slow
def test_shielded_evaluation_in_workers_is_the_same_as_in_one_process() -> None:
    specs = [PolicySpec("idm-blind")]
    seeds = [1_000_000, 1_000_001]
    one = run_policies(specs, SHIELD, seeds, progress=False)
    two = run_policies(specs, SHIELD, seeds, workers=2, progress=False)
    assert one == two and SHIELD_KEYS <= set(one["idm-blind"][0])


def test_cli_evaluate_shield_on_highway_native_and_criteria(tmp_path: Path, capsys) -> None:
    out = tmp_path / "e.json"
    args = ["evaluate", "--policy", "random", "--preset", "tiny", "--episodes", "1"]
    assert main([*args, "--shield", "--backend", "highway-native", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["backend"] == "highway-native"
    assert SHIELD_KEYS <= set(res["episodes"]["random"][0])
    assert "shield_intervention_rate" in capsys.readouterr().out  # the printed table shows it
    assert main([*args, "--shield", "--criteria", "overlap", "mingap", "--out", str(out)]) == 0
    row = json.loads(out.read_text())["episodes"]["random"][0]
    assert SHIELD_KEYS <= set(row) and "collisions_mingap" in row
    capsys.readouterr()
    # --shield off: the preset's safety section is off even for a policy whose preset had it on
    assert main([*args, "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["preset"]["safety"]["enabled"] is False
    assert not SHIELD_KEYS & set(res["episodes"]["random"][0])
    assert "shield_intervention_rate" not in capsys.readouterr().out


# -- the decision a shielded policy returns, and recordings -----------------------------------------
def test_shielded_learned_policy_keeps_q_and_attention() -> None:
    inner = load_policy(policy_path("pa-qmix").parent / "best.pt")
    policy = shielded(inner)
    preset = inner.preset
    env = make_env(policy, preset.scenario, preset.reward)
    try:
        seen = 0
        for step in rollout(env, policy, 1_000_003):
            d = step.decision
            assert isinstance(d, ShieldedDecision)
            plain = inner.act(step.state)  # the same network on the same state: the same numbers
            np.testing.assert_array_equal(d.q, plain.q)
            np.testing.assert_array_equal(d.wanted, plain.actions)
            assert set(d.attention) == set(plain.attention)
            seen += int(d.changed.sum())
            if step.state.t > 400:
                break
    finally:
        env.close()
    assert seen > 0  # this scenario has the unshielded policy crash: the shield steps in


@pytest.mark.parametrize("backend", ["sumo", "highway-native"])
def test_cli_record_shield_logs_what_was_wanted(tmp_path: Path, capsys, backend: str) -> None:
    out = tmp_path / "r.rrd"
    code = main(
        [
            "record",
            "--policy",
            "random",
            "--shield",
            "--preset",
            "tiny",
            "--seed",
            "3",
            "--backend",
            backend,
            "--out",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert code == 0 and "random-shield" in printed and "0 collision(s)" in printed
    assert any(e.endswith("/wanted") for e in read_entities(out))  # random wants unsafe actions


def test_record_trace_holds_wanted_and_applied(tmp_path: Path) -> None:
    from pamerge.record import record_episode

    policy = shielded(_Throttle(), TINY.scenario)
    env = make_env(policy, TINY.scenario, TINY.reward)
    try:
        s = record_episode(policy, env, 1, tmp_path / "t.rrd")  # a seed where throttle is unsafe
    finally:
        env.close()
    tr = s.trace
    assert tr.wanted is not None and tr.wanted.shape == tr.action.shape
    changed = (tr.wanted != tr.action) & (tr.wanted >= 0)
    assert (
        changed.any() and (tr.wanted[tr.alive[:-1]] == len(TINY.scenario.accelerations) - 1).all()
    )
    entities = read_entities(tmp_path / "t.rrd")
    agents = {tr.names[i] for i in np.flatnonzero(changed.any(0))}
    assert {f"/agents/{a}/wanted" for a in agents} <= set(entities)


class _Throttle:
    """Full throttle for every agent: the shield alone keeps it from crashing."""

    name, controller = "throttle", "rl"

    def act(self, state):
        return np.where(state.acting, len(TINY.scenario.accelerations) - 1, -1)

    def scenario(self, cfg):
        return cfg


# -- training: the masked target, exploration among safe actions, the replay's bits ------------------
def _brute_masked_max(q: torch.Tensor, allowed: torch.Tensor, online: torch.Tensor | None):
    b, n, a = q.shape
    out = torch.empty(b, n)
    for i in range(b):
        for j in range(n):
            ok = [k for k in range(a) if allowed[i, j, k]] or list(range(a))
            if online is None:
                out[i, j] = max(q[i, j, k] for k in ok)
            else:
                best = max(ok, key=lambda k: online[i, j, k])
                out[i, j] = q[i, j, best]
    return out


def test_masked_td_target_equals_a_brute_force_masked_max() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.randn(7, 5, 9, generator=g)
    online = torch.randn(7, 5, 9, generator=g)
    allowed = torch.rand(7, 5, 9, generator=g) < 0.4
    allowed[0, 0] = False  # a row allowing nothing counts as allowing all
    for o in (None, online):
        torch.testing.assert_close(greedy_q(q, o, allowed), _brute_masked_max(q, allowed, o))
    all_ok = torch.ones_like(allowed)
    torch.testing.assert_close(greedy_q(q, online, all_ok), greedy_q(q, online))


def test_masked_loss_uses_the_next_states_allowed_actions() -> None:
    sc = FAST.scenario
    learner = QMixLearner(sc, FAST.model, FAST.train, attention=True)
    rng = np.random.default_rng(0)
    b, n, d, a = 6, sc.n_vehicles, sc.obs_dim, sc.n_actions
    from pamerge.replay import Batch, MaskedBatch

    batch = MaskedBatch(
        obs=rng.normal(size=(b, n, d)).astype(np.float32),
        actions=rng.integers(0, a, size=(b, n)),
        alive=np.ones((b, n), bool),
        reward=rng.normal(size=b).astype(np.float32),
        done=np.zeros(b, np.float32),
        next_obs=rng.normal(size=(b, n, d)).astype(np.float32),
        next_alive=np.ones((b, n), bool),
        next_allowed=rng.random((b, n, a)) < 0.5,
    )
    with torch.no_grad():
        masked = learner.loss(batch)
        # by hand: the target's per-agent max over the allowed actions, mixed by the target mixer
        nq = learner.target_agent(torch.from_numpy(batch.next_obs))
        best = _brute_masked_max(nq, torch.from_numpy(batch.next_allowed), None)
        nxt = learner.target_mixer(
            best, torch.from_numpy(batch.next_obs).reshape(b, -1), torch.ones(b, n, dtype=bool)
        )
        y = torch.from_numpy(batch.reward) + FAST.train.gamma * nxt
        q = learner.agent(torch.from_numpy(batch.obs)).gather(
            -1, torch.from_numpy(batch.actions).unsqueeze(-1)
        )
        q_tot = learner.mixer(
            q.squeeze(-1), torch.from_numpy(batch.obs).reshape(b, -1), torch.ones(b, n, dtype=bool)
        )
        torch.testing.assert_close(masked, ((y - q_tot) ** 2).mean())
        torch.testing.assert_close(masked, learner.reference_loss(batch))  # the fast path masks too
        plain = Batch(**{f: getattr(batch, f) for f in Batch.__dataclass_fields__})
        assert not torch.isclose(masked, learner.loss(plain))


def test_epsilon_greedy_draws_and_exploits_among_allowed_actions() -> None:
    rng = np.random.default_rng(1)
    n, a = 400, 9
    q = rng.normal(size=(n, a))
    allowed = rng.random((n, a)) < 0.3
    allowed[np.arange(n), rng.integers(0, a, n)] = True
    alive = np.ones(n, bool)
    for eps in (0.0, 1.0):
        act = epsilon_greedy(q, alive, eps, rng, allowed)
        assert allowed[np.arange(n), act].all()
    greedy = epsilon_greedy(q, alive, 0.0, rng, allowed)
    np.testing.assert_array_equal(greedy, np.where(allowed, q, -np.inf).argmax(-1))
    # uniform among the allowed: one row allowing {2, 5, 7}, many draws
    row = np.zeros((3000, a), bool)
    row[:, [2, 5, 7]] = True
    draws = epsilon_greedy(np.zeros((3000, a)), np.ones(3000, bool), 1.0, rng, row)
    counts = np.bincount(draws, minlength=a)
    assert set(np.flatnonzero(counts)) == {2, 5, 7} and counts[[2, 5, 7]].min() > 850


def test_replay_stores_the_allowed_actions_as_bits(tmp_path: Path) -> None:
    sc = TINY.scenario
    shield = Shield(sc)
    env = make_env(_Throttle(), sc, TINY.reward)
    buf = ReplayBuffer(500, sc.n_vehicles, sc.window, sc.n_actions, masks=True)
    plain = ReplayBuffer(500, sc.n_vehicles, sc.window, sc.n_actions)
    assert buf.allowed.dtype == np.uint8 and buf.allowed.shape[-1] == 2  # 9 actions: 2 bytes
    assert buf.bytes_per_transition() == plain.bytes_per_transition() + 2 * sc.n_vehicles
    stored = {}
    try:
        j = k = -1
        for step in rollout(env, shield_policy := shielded(_Throttle(), sc), 1):
            masks = {
                "allowed": shield.allowed(step.state.obs),
                "next": shield.allowed(step.next.obs),
            }
            j = buf.add_step(0, step, j, allowed=masks["allowed"], next_allowed=masks["next"])
            k = plain.add_step(0, step, k)
            stored[j] = masks["next"]
    finally:
        env.close()
    assert shield_policy.stats.interventions > 0
    idx = np.array(sorted(stored)[:-1]) - 1  # transitions idx -> idx + 1
    np.testing.assert_array_equal(
        buf.allowed_actions(idx + 1), np.stack([stored[i + 1] for i in idx])
    )
    assert not buf.allowed_actions(idx + 1).all()  # the shield ruled actions out
    batch = buf.sample(32, np.random.default_rng(0))
    assert batch.next_allowed.shape == (32, sc.n_vehicles, sc.n_actions)
    assert not hasattr(plain.sample(32, np.random.default_rng(0)), "next_allowed")
    buf.save(tmp_path / "r.npz")
    back = ReplayBuffer.load(tmp_path / "r.npz")
    assert back.masks and np.array_equal(back.allowed[: back.size], buf.allowed[: buf.size])
    plain.save(tmp_path / "p.npz")
    assert not ReplayBuffer.load(tmp_path / "p.npz").masks


def _rows(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(fh)]


@pytest.mark.slow
def test_shielded_training_records_the_shield_trains_and_resumes(tmp_path: Path) -> None:
    full = train(FAST, "pa-qmix", 0, tmp_path / "full", episodes=4, progress=False)
    part = train(FAST, "pa-qmix", 0, tmp_path / "part", episodes=2, progress=False)
    train(FAST, "pa-qmix", 0, part, episodes=4, resume=True, progress=False)
    rows = _rows(full)
    assert rows == _rows(part) and len(rows) == 4
    assert SHIELD_KEYS <= set(rows[0]) and int(rows[-1]["updates"]) > 0
    assert all(float(r["loss"]) == float(r["loss"]) for r in rows[1:])  # finite losses
    config = json.loads((full / "config.json").read_text())
    assert config["preset"]["safety"]["enabled"] is True
    a, b = load_checkpoint(full / "policy.pt"), load_checkpoint(part / "policy.pt")
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    ck = load_checkpoint(full / "checkpoint.pt")
    assert ReplayBuffer.load(full / ck["replay_file"]).masks
    # the parallel schedule runs shielded too
    par = train(FAST, "vqmix", 0, tmp_path / "par", episodes=3, progress=False, parallel=True)
    assert SHIELD_KEYS <= set(_rows(par)[0])
    # without the shield: no shield columns
    off = train(
        replace(FAST, safety=SafetyConfig()),
        "pa-qmix",
        0,
        tmp_path / "off",
        episodes=1,
        progress=False,
    )
    assert not SHIELD_KEYS & set(_rows(off)[0])


def test_validation_of_a_shielded_run_is_shielded(tmp_path: Path) -> None:
    from pamerge.env import MergeEnv
    from pamerge.run_folder import SEQUENTIAL, RunConfig

    learner = QMixLearner(FAST.scenario, FAST.model, FAST.train, attention=False)
    env = MergeEnv(FAST.scenario, FAST.reward)
    try:
        on = Validator(
            tmp_path, RunConfig(FAST, "vqmix", 0, "sumo", SEQUENTIAL), env, learner, 2, None
        )
        plain = replace(FAST, safety=SafetyConfig())
        off = Validator(
            tmp_path, RunConfig(plain, "vqmix", 0, "sumo", SEQUENTIAL), env, learner, 2, None
        )
    finally:
        env.close()
    assert isinstance(on.greedy, ShieldedPolicy) and not isinstance(off.greedy, ShieldedPolicy)
