"""QMIX learning maths: targets, loss, schedules, masks -- checked against hand-computed values."""

import csv
import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pamerge.config import PRESETS, ModelConfig, Preset, ScenarioConfig, TrainConfig
from pamerge.qmix import (
    QMixLearner,
    chosen_q,
    epsilon,
    epsilon_greedy,
    greedy_q,
    qmix_loss,
    target_update_due,
    td_target,
)
from pamerge.replay import Batch


def test_td_target_and_loss_by_hand():
    r = torch.tensor([1.0, -40.0, 2.0])
    done = torch.tensor([0.0, 1.0, 0.0])
    nxt = torch.tensor([10.0, 99.0, -5.0])
    y = td_target(r, done, nxt, gamma=0.9)
    assert torch.allclose(y, torch.tensor([1.0 + 9.0, -40.0, 2.0 - 4.5]))
    q = torch.tensor([8.0, -30.0, 0.0], requires_grad=True)
    loss = qmix_loss(q, y)
    assert loss.item() == pytest.approx(((10 - 8) ** 2 + (-40 + 30) ** 2 + (-2.5) ** 2) / 3)
    loss.backward()  # gradient flows to q only
    assert torch.allclose(q.grad, 2 * (q.detach() - y) / 3)


def test_chosen_and_greedy_q():
    q = torch.tensor([[[1.0, 5.0, 2.0], [0.0, -1.0, 3.0]]])  # (B=1, N=2, A=3)
    assert chosen_q(q, torch.tensor([[2, 0]])).tolist() == [[2.0, 0.0]]
    assert greedy_q(q).tolist() == [[5.0, 3.0]]
    online = torch.tensor(
        [[[9.0, 0.0, 0.0], [0.0, 9.0, 0.0]]]
    )  # double-Q: online picks, target evaluates
    assert greedy_q(q, online).tolist() == [[1.0, -1.0]]


def test_epsilon_schedule_is_the_papers():
    cfg = PRESETS["paper"].train
    assert epsilon(0, cfg) == 1.0
    assert epsilon(1, cfg) == pytest.approx(0.99)
    assert epsilon(10, cfg) == pytest.approx(0.99**10)
    assert epsilon(1000, cfg) == 0.05  # floor: 0.99^299 < 0.05
    first_floor = next(e for e in range(1000) if epsilon(e, cfg) == 0.05)
    assert 0.99**first_floor <= 0.05 < 0.99 ** (first_floor - 1)


def test_target_update_every_four_episodes():
    cfg = PRESETS["paper"].train
    assert [e for e in range(12) if target_update_due(e, cfg)] == [3, 7, 11]


def test_epsilon_greedy_masks_absent_agents():
    q = np.array([[0.0, 1.0], [5.0, 0.0], [0.0, 2.0]])
    alive = np.array([True, False, True])
    acts = epsilon_greedy(q, alive, 0.0, np.random.default_rng(0))
    assert acts.tolist() == [1, -1, 1]
    rng = np.random.default_rng(0)
    random_acts = np.stack([epsilon_greedy(q, alive, 1.0, rng) for _ in range(200)])
    assert set(random_acts[:, 0]) == {0, 1} and set(random_acts[:, 1]) == {-1}


def _learner(seed: int = 0, **train) -> QMixLearner:
    torch.manual_seed(seed)
    sc = ScenarioConfig(n_vehicles=3, window=2)
    model = ModelConfig(
        d_model=8, n_heads=2, ffn_hidden=8, q_hidden=8, mixer_embed=4, hypernet_hidden=8
    )
    return QMixLearner(sc, model, TrainConfig(batch_size=4, lr=1e-3, **train), attention=True)


def _batch(learner: QMixLearner, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    n, o = learner.scenario.n_vehicles, learner.scenario.obs_dim
    alive = np.array([[1, 1, 0], [1, 0, 1], [1, 1, 1], [0, 1, 1]], bool)
    return Batch(
        obs=rng.normal(size=(4, n, o)).astype(np.float32) * 10,
        actions=rng.integers(0, 9, (4, n)),
        alive=alive,
        reward=rng.normal(size=4).astype(np.float32),
        done=np.array([0, 0, 1, 0], np.float32),
        next_obs=rng.normal(size=(4, n, o)).astype(np.float32) * 10,
        next_alive=alive[::-1].copy(),
    )


def test_loss_matches_hand_assembled_formula():
    learner = _learner()
    batch = _batch(learner)
    loss = learner.loss(batch).item()
    # Assemble the same quantity directly from the networks.
    obs, nxt = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)
    alive, nalive = torch.from_numpy(batch.alive), torch.from_numpy(batch.next_alive)
    with torch.no_grad():
        q = (
            learner.agent(obs).gather(-1, torch.from_numpy(batch.actions)[..., None])[..., 0]
            * alive
        )
        q_tot = learner.mixer(q, obs.reshape(4, -1))
        q_next = learner.target_agent(nxt).max(-1).values * nalive
        y = torch.from_numpy(batch.reward) + 0.99 * (
            1 - torch.from_numpy(batch.done)
        ) * learner.target_mixer(q_next, nxt.reshape(4, -1))
    assert loss == pytest.approx(((y - q_tot) ** 2).mean().item(), rel=1e-5)


def test_absent_agents_change_nothing():
    learner = _learner()
    batch = _batch(learner)
    base = learner.loss(batch).item()
    poked = dataclasses.replace(
        batch, obs=batch.obs.copy(), next_obs=batch.next_obs.copy(), actions=batch.actions.copy()
    )
    # Change the actions of agents absent in their sample (agent 2 in sample 0, agent 1 in sample 1).
    poked.actions[0, 2] = (poked.actions[0, 2] + 4) % 9
    poked.actions[1, 1] = (poked.actions[1, 1] + 4) % 9
    assert learner.loss(poked).item() == pytest.approx(base, rel=1e-6)
    poked.actions[0, 0] = (poked.actions[0, 0] + 4) % 9  # an alive agent: the loss changes
    assert learner.loss(poked).item() != pytest.approx(base, rel=1e-6)


def test_update_lowers_the_loss_and_targets_follow_on_copy():
    learner = _learner()
    batch = _batch(learner)
    before = learner.loss(batch).item()
    for _ in range(20):
        learner.update(batch)
    assert learner.loss(batch).item() < before
    assert not torch.equal(learner.agent.q_head[0].weight, learner.target_agent.q_head[0].weight)
    learner.update_target()
    assert torch.equal(learner.agent.q_head[0].weight, learner.target_agent.q_head[0].weight)


def test_fused_adamw_step_is_the_per_parameter_loop():
    # QMixLearner uses AdamW(fused=True), one pass over all parameters; its arithmetic is the loop's.
    fast, loop = _learner(), _learner()
    loop.optimizer = torch.optim.AdamW(loop.params, lr=1e-3, weight_decay=0.01, foreach=False)
    assert fast.optimizer.defaults["fused"] is True
    for seed in range(12):
        batch = _batch(fast, seed)
        assert fast.update(batch) == pytest.approx(loop.update(batch), rel=1e-5)
    for a, b in zip(fast.params, loop.params):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def _random_batch(learner: QMixLearner, b: int, seed: int) -> Batch:
    """A batch of ``b`` random transitions with what real ones have: agents absent before, after or on
    both sides of the step, whole samples with nobody in the network, and episode ends."""
    rng = np.random.default_rng(seed)
    n, o = learner.scenario.n_vehicles, learner.scenario.obs_dim
    alive = rng.random((b, n)) < 0.5
    next_alive = alive & (rng.random((b, n)) < 0.8)  # some leave
    next_alive |= rng.random((b, n)) < 0.1  # some arrive
    alive[0], next_alive[1] = False, False  # an empty road before / after the step
    obs = rng.normal(size=(b, n, o)).astype(np.float32) * 30
    next_obs = rng.normal(size=(b, n, o)).astype(np.float32) * 30
    obs[~alive], next_obs[~next_alive] = 0.0, 0.0  # absent slots are all-zero rows
    return Batch(
        obs=obs,
        actions=np.where(alive, rng.integers(0, 9, (b, n)), 0),
        alive=alive,
        reward=rng.normal(size=b).astype(np.float32) * 10,
        done=(rng.random(b) < 0.2).astype(np.float32),
        next_obs=next_obs,
        next_alive=next_alive,
    )


def _gradients(learner: QMixLearner, loss: torch.Tensor) -> list[torch.Tensor]:
    grads = torch.autograd.grad(loss, learner.params, allow_unused=True)
    return [g if g is not None else torch.zeros_like(p) for g, p in zip(grads, learner.params)]


@pytest.mark.parametrize("double_q", [False, True])
@pytest.mark.parametrize("attention", [True, False])
def test_loss_and_gradients_equal_the_reference_path(attention: bool, double_q: bool):
    torch.manual_seed(0)
    sc = ScenarioConfig(n_vehicles=5, window=4)
    model = ModelConfig(
        d_model=16, n_heads=4, ffn_hidden=16, q_hidden=16, mixer_embed=8, hypernet_hidden=16
    )
    tc = TrainConfig(batch_size=32, lr=1e-3, double_q=double_q)
    learner = QMixLearner(sc, model, tc, attention=attention)
    for seed in range(3):  # weights away from their initial values, the target a step behind
        learner.update(_random_batch(learner, 32, 100 + seed), 0.1)
        if seed == 1:
            learner.update_target()
    for seed in range(4):
        batch = _random_batch(learner, 32, seed)
        fast, ref = learner.loss(batch, 0.1), learner.reference_loss(batch, 0.1)
        assert fast.item() == pytest.approx(ref.item(), rel=1e-6, abs=1e-7)
        g_fast, g_ref = _gradients(learner, fast), _gradients(learner, ref)
        scale = max(g.abs().max().item() for g in g_ref)
        for a, b in zip(g_fast, g_ref):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * scale)


def test_loss_with_nobody_alive_on_either_side_is_the_mixers_alone():
    learner = _learner()
    batch = _batch(learner)
    empty = dataclasses.replace(
        batch, alive=np.zeros_like(batch.alive), next_alive=np.zeros_like(batch.next_alive)
    )
    b = batch.obs.shape[0]
    zeros = torch.zeros(b, learner.scenario.n_vehicles)
    with torch.no_grad():
        q_tot = learner.mixer(zeros, torch.from_numpy(batch.obs).reshape(b, -1))
        next_tot = learner.target_mixer(zeros, torch.from_numpy(batch.next_obs).reshape(b, -1))
    y = td_target(torch.from_numpy(batch.reward), torch.from_numpy(batch.done), next_tot, 0.99)
    assert learner.loss(empty).item() == pytest.approx(qmix_loss(q_tot, y).item(), rel=1e-6)
    assert np.isfinite(learner.update(empty))


def test_state_dict_round_trip_and_mismatch_error():
    a, b = _learner(0), _learner(1)
    b.load_state_dict(a.state_dict())
    batch = _batch(a)
    assert a.loss(batch).item() == pytest.approx(b.loss(batch).item())
    other = QMixLearner(
        ScenarioConfig(n_vehicles=3, window=2),
        ModelConfig(d_model=16, n_heads=2),
        TrainConfig(),
        attention=True,
    )
    with pytest.raises(ValueError, match="does not fit"):
        other.load_state_dict(a.state_dict())


def test_learning_rate_schedule_is_linear_and_constant_by_default():
    from pamerge.qmix import learning_rate

    paper = TrainConfig()
    assert all(learning_rate(e, paper) == paper.lr for e in (0, 10, 999))  # the paper: constant
    cfg = TrainConfig(episodes=11, lr=1e-3, lr_decay_to=0.1)
    assert learning_rate(0, cfg) == pytest.approx(1e-3) and learning_rate(10, cfg) == pytest.approx(
        1e-4
    )
    assert learning_rate(5, cfg) == pytest.approx(0.55e-3) and learning_rate(
        50, cfg
    ) == pytest.approx(1e-4)
    assert learning_rate(10, cfg, episodes=21) == pytest.approx(0.55e-3)  # --episodes overrides
    with pytest.raises(ValueError, match="lr_decay_to"):
        TrainConfig(lr_decay_to=0.0)


def test_compile_that_fails_warns_once_and_runs_eagerly(monkeypatch):
    def broken(fn, *args, **kwargs):
        def call(*a, **k):
            raise RuntimeError("no C++ compiler found\nmore detail")

        return call

    monkeypatch.setattr(torch, "compile", broken)
    eager, compiled = _learner(), _learner(compile=True)
    with pytest.warns(
        RuntimeWarning, match=r"torch.compile failed \(RuntimeError: no C\+\+ compiler"
    ):
        first = compiled.update(_batch(compiled, 0))
    assert first == eager.update(_batch(eager, 0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        for seed in range(1, 4):
            assert compiled.update(_batch(compiled, seed)) == eager.update(_batch(eager, seed))


def _metrics(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as fh:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "seconds")}
            for r in csv.DictReader(fh)
        ]


@pytest.mark.slow
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("parallel", [False, True], ids=["sequential", "parallel"])
def test_the_same_seed_gives_the_same_run(tmp_path, parallel: bool, compiled: bool):
    from pamerge.train import train

    tiny = PRESETS["tiny"]
    preset = Preset(
        name="test",
        scenario=ScenarioConfig(n_vehicles=3, depart_max=4.0, max_steps=80),
        model=tiny.model,
        train=dataclasses.replace(
            tiny.train,
            batch_size=16,
            learning_starts=16,
            update_every=2,
            validate_every=2,
            compile=compiled,
        ),
    )
    runs = [
        train(
            preset,
            "pa-qmix",
            5,
            tmp_path / f"run{i}",
            episodes=3,
            progress=False,
            parallel=parallel,
        )
        for i in range(2)
    ]
    first, second = _metrics(runs[0]), _metrics(runs[1])
    assert len(first) == 3 and any(float(r["loss"]) > 0 for r in first)
    assert first == second


# -- the settling options and the update's diagnostics ----------------------------------------------
def _terms(learner: QMixLearner, batch: Batch, reward_scale: float = 1.0):
    """``(Q_tot, y)`` of ``batch`` through the loss's own path, no gradient kept."""
    from pamerge.qmix import _loss_inputs

    with torch.no_grad():
        return learner._terms(*_loss_inputs(batch, reward_scale))


def test_huber_td_loss_is_hubers_formula_and_mse_stays_the_default():
    q, y = torch.tensor([0.0, 1.0, -2.0, 5.0]), torch.tensor([0.5, -2.0, -2.0, 0.0])
    d, delta = (y - q).abs(), 1.5
    by_hand = torch.where(d <= delta, 0.5 * d**2, delta * (d - 0.5 * delta)).mean()
    assert qmix_loss(q, y, "huber", delta).item() == pytest.approx(by_hand.item())
    assert qmix_loss(q, y).item() == pytest.approx((d**2).mean().item())
    mse, huber = _learner(td_loss="mse"), _learner(td_loss="huber", huber_delta=0.5)
    batch = _batch(mse)
    q_tot, target = _terms(huber, batch)
    want = torch.nn.functional.huber_loss(q_tot, target, delta=0.5)
    assert huber.loss(batch).item() == pytest.approx(want.item(), rel=1e-6)
    assert huber.reference_loss(batch).item() == pytest.approx(want.item(), rel=1e-5)
    assert mse.loss(batch).item() == pytest.approx(((target - q_tot) ** 2).mean().item(), rel=1e-6)
    assert (target - q_tot).abs().max() > 0.5  # so the two losses differ on this batch
    assert huber.loss(batch).item() != pytest.approx(mse.loss(batch).item(), rel=1e-3)
    # The update steps on the Huber loss: equal to stepping on torch's huber_loss by hand.
    from pamerge.qmix import _loss_inputs

    manual = _learner(td_loss="huber", huber_delta=0.5)
    qt, yt = manual._terms(*_loss_inputs(batch, 1.0))
    manual.optimizer.zero_grad()
    torch.nn.functional.huber_loss(qt, yt.detach(), delta=0.5).backward()
    torch.nn.utils.clip_grad_norm_(manual.params, manual.train_cfg.grad_clip)
    for p in manual.params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    manual.optimizer.step()
    huber.update(batch)
    for a, b in zip(huber.params, manual.params):
        torch.testing.assert_close(a, b)


def test_target_refresh_counted_in_updates():
    learner = _learner(target_update_updates=3)
    cfg = learner.train_cfg
    assert not any(target_update_due(e, cfg) for e in range(20))  # the episode refresh is off
    default = TrainConfig()
    assert [target_update_due(e, default) for e in range(8)] == [False, False, False, True] * 2
    start = learner.target_agent.q_head[0].weight.clone()
    for k in range(1, 7):
        learner.update(_batch(learner, k))
        same = torch.equal(learner.target_agent.q_head[0].weight, learner.agent.q_head[0].weight)
        assert same == (k % 3 == 0), k  # refreshed after updates 3 and 6 only
        if k < 3:
            assert torch.equal(learner.target_agent.q_head[0].weight, start)
    assert learner.n_updates == 6
    # The count continues across a checkpoint, so a resumed run refreshes when the uninterrupted one does.
    again = _learner(1, target_update_updates=3)
    again.load_state_dict(learner.state_dict())
    assert again.n_updates == 6
    old = {k: v for k, v in learner.state_dict().items() if k != "updates"}  # an older checkpoint
    again.load_state_dict(old)
    assert again.n_updates == 0


def test_update_statistics_are_the_updates_own_numbers():
    from pamerge.qmix import UPDATE_STATS

    learner = _learner(grad_clip=1e-3)  # every update clipped
    twin = _learner(grad_clip=0.0)  # the same weights, never clipped
    batch = _batch(learner)
    batch.age = np.array([0, 1, 2, 5])
    q_tot, target = _terms(learner, batch, 0.5)
    learner.optimizer.zero_grad()
    loss = learner.loss(batch, 0.5)
    loss.backward()
    norm = torch.sqrt(sum((p.grad**2).sum() for p in learner.params if p.grad is not None))
    learner.optimizer.zero_grad(set_to_none=True)
    value = learner.update(batch, 0.5)
    twin.update(batch, 0.5)
    assert value == pytest.approx(loss.item(), rel=1e-6)
    stats = learner.take_stats()
    assert list(stats) == ["lr", *UPDATE_STATS]
    assert stats["lr"] == pytest.approx(1e-3)
    assert stats["td_error"] == pytest.approx((target - q_tot).abs().mean().item(), rel=1e-5)
    assert stats["q_tot"] == pytest.approx(q_tot.mean().item(), rel=1e-5)
    assert stats["q_target"] == pytest.approx(target.mean().item(), rel=1e-5)
    assert stats["grad_norm"] == pytest.approx(norm.item(), rel=1e-4)  # before clipping
    assert stats["clipped"] == 1.0 and stats["replay_age"] == 2.0
    unclipped = twin.take_stats()
    assert unclipped["clipped"] == 0.0
    assert unclipped["grad_norm"] == pytest.approx(norm.item(), rel=1e-4)  # clipping off: same norm
    assert unclipped["replay_age"] == 2.0
    # Taken means cleared: none since, NaN; the mean over several updates otherwise.
    assert all(np.isnan(v) for k, v in learner.take_stats().items() if k != "lr")
    learner.set_lr(2e-4)
    for seed in range(3):
        learner.update(_batch(learner, seed))
    three = learner.take_stats()
    assert three["lr"] == 2e-4 and np.isnan(three["replay_age"])  # hand-built batches: no age
    assert 0.0 <= three["clipped"] <= 1.0


def test_replay_sample_carries_the_transitions_age_in_episodes():
    from types import SimpleNamespace

    from pamerge.replay import ReplayBuffer

    buf = ReplayBuffer(64, 2, 1)
    for ep in range(3):
        for t in range(4):  # what ReplayBuffer.add reads of a SlotState
            state = SimpleNamespace(
                frame=np.zeros((2, 4)),
                alive=np.ones(2, bool),
                front=-np.ones(2, int),
                opposite=-np.ones(2, int),
                t=t,
            )
            buf.add(ep, state)
    batch = buf.sample(200, np.random.default_rng(0))
    assert set(batch.age.tolist()) == {0, 1, 2}  # the newest episode (2) is age 0
    assert "age" not in {
        f.name for f in dataclasses.fields(batch)
    }  # a plain Batch keeps its fields


def test_settling_options_are_validated():
    for bad, match in (
        (dict(td_loss="l1"), r"td_loss = 'l1' is invalid: choose one of \['mse', 'huber'\]"),
        (dict(huber_delta=0.0), "huber_delta = 0.0 is invalid: must be > 0"),
        (dict(target_update_updates=-1), "target_update_updates = -1 is invalid"),
        (dict(snapshot_every=2.5), "snapshot_every = 2.5 is invalid"),
    ):
        with pytest.raises(ValueError, match=match):
            TrainConfig(**bad)
    cfg = TrainConfig()
    assert (cfg.td_loss, cfg.target_update_updates, cfg.snapshot_every) == ("mse", 0, 0)
    for name in PRESETS:  # nothing shipped changes: every preset keeps the paper's loss and refresh
        tc = PRESETS[name].train
        assert (tc.td_loss, tc.target_update_updates, tc.snapshot_every) == ("mse", 0, 0)
