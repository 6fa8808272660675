"""Tests of pamerge.nn.agent.AgentQNetwork (PA-QMIX and the VQMIX ablation)."""

from __future__ import annotations

import pytest
import torch

from pamerge.config import ModelConfig
from pamerge.nn import AgentQNetwork, MultiHeadAttention, obs_dim_for, split_information_state

MODEL = ModelConfig(d_model=16, n_heads=2, ffn_hidden=32, q_hidden=32)
WINDOW = 9
OBS_DIM = 4 + 8 * (WINDOW + 1)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _obs(*lead: int) -> torch.Tensor:
    """Random information states with realistic magnitudes: x ~ 0..400 m, v ~ 0..15 m/s."""
    rows = torch.rand(*lead, 1 + 2 * (WINDOW + 1), 4) * torch.tensor([400.0, 6.0, 15.0, 4.0])
    return rows.flatten(-2)


def test_obs_dim() -> None:
    assert obs_dim_for(9) == 84 == OBS_DIM


def test_split_layout_is_row_major_oldest_first() -> None:
    obs = torch.arange(OBS_DIM, dtype=torch.float32)
    own, front, opp = split_information_state(obs, WINDOW)
    assert own.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert front.shape == (10, 4) and front[0].tolist() == [4.0, 5.0, 6.0, 7.0]
    assert front[-1, -1].item() == 43.0 and opp[0, 0].item() == 44.0 and opp[-1, -1].item() == 83.0


@pytest.mark.parametrize("attention", [True, False])
def test_output_shapes_for_agents_axis(attention: bool) -> None:
    net = AgentQNetwork(MODEL, WINDOW, n_actions=9, attention=attention)
    q = net(_obs(5, 4))  # (B, N, obs_dim)
    assert q.shape == (5, 4, 9)
    assert net(_obs(7)).shape == (7, 9)
    assert net(_obs()).shape == (9,)


def test_embedding_size_is_4_plus_2_d_model() -> None:
    net = AgentQNetwork(MODEL, WINDOW)
    s_prime = net.embed(_obs(3, 2))
    assert s_prime.shape == (3, 2, 4 + 2 * MODEL.d_model) and net.embed_dim == 4 + 2 * MODEL.d_model


def test_own_state_is_scaled_into_s_prime() -> None:
    net = AgentQNetwork(MODEL, WINDOW)
    obs = _obs(2)
    own = net.embed(obs)[:, :4]
    torch.testing.assert_close(own, obs[:, :4] * torch.tensor(MODEL.feature_scale))
    assert "feature_scale" in dict(net.named_buffers())


def test_shared_weights_across_agents() -> None:
    net = AgentQNetwork(MODEL, WINDOW)
    obs = _obs(2, 3)
    q = net(obs)
    torch.testing.assert_close(q[:, 1], net(obs[:, 1]))


def test_last_attention_shapes() -> None:
    net = AgentQNetwork(MODEL, WINDOW)
    assert net.last_attention is None
    net(_obs(5, 4))
    att = net.last_attention
    assert att is not None and set(att) == {"front", "opposite"}
    for a in att.values():
        assert a.shape == (5, 4, MODEL.n_heads, 10, 10) and not a.requires_grad
        torch.testing.assert_close(a.sum(-1), torch.ones(5, 4, MODEL.n_heads, 10))


def test_vqmix_has_no_attention_parameters() -> None:
    pa = AgentQNetwork(MODEL, WINDOW)
    vq = AgentQNetwork(MODEL, WINDOW, attention=False)
    assert pa.attention and not vq.attention
    assert not any(isinstance(m, MultiHeadAttention) for m in vq.modules())
    assert not any("mha" in name for name, _ in vq.named_parameters())
    assert sum(p.numel() for p in vq.parameters()) < sum(p.numel() for p in pa.parameters())
    vq(_obs(2, 3))
    assert vq.last_attention is None


@pytest.mark.parametrize("attention", [True, False])
def test_all_zero_rows_give_no_nan(attention: bool) -> None:
    net = AgentQNetwork(MODEL, WINDOW, attention=attention)
    obs = _obs(4)
    obs[0] = 0.0  # an absent agent slot
    obs[1, 4:] = 0.0  # no front and no opposite vehicle
    obs[2, 4 + 40 :] = 0.0  # no opposite vehicle
    obs[3, 4 : 4 + 24] = 0.0  # front vehicle's first 6 rows did not exist yet
    q = net(obs)
    assert torch.isfinite(q).all()
    q.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_wrong_obs_dim_raises() -> None:
    with pytest.raises(ValueError, match="84"):
        AgentQNetwork(MODEL, WINDOW)(torch.zeros(2, 80))


@pytest.mark.parametrize(
    "options",
    [
        dict(),
        dict(history_features="relative"),
        dict(history_norm="window", positional_encoding=True),
    ],
)
@pytest.mark.parametrize("attention", [True, False])
def test_decide_gives_the_forwards_numbers_bit_for_bit_and_follows_weight_updates(
    options: dict, attention: bool
) -> None:
    torch.manual_seed(0)
    net = AgentQNetwork(
        ModelConfig(d_model=16, n_heads=2, ffn_hidden=16, q_hidden=16, **options),
        window=9,
        attention=attention,
    )
    for step in range(6):
        obs = torch.randn(8, obs_dim_for(9)) * 30
        obs[step % 8] = 0  # an absent slot: all-zero rows
        obs[(step + 3) % 8, 4:44] = 0  # no front vehicle
        fast = net.decide(obs)
        att = net.last_attention
        with torch.no_grad():
            slow = net(obs)
        assert torch.equal(fast, slow)
        if attention:
            assert torch.equal(att["front"], net.last_attention["front"])
            assert torch.equal(att["opposite"], net.last_attention["opposite"])
        else:
            assert att is None
        with torch.no_grad():  # a weight update in place (as load_state_dict does)
            for p in net.parameters():
                p.add_(0.01 * torch.randn_like(p))


@pytest.mark.parametrize(
    "options",
    [
        dict(),
        dict(history_features="relative"),
        dict(history_norm="window"),
        dict(history_norm="window", positional_encoding=True),
    ],
)
@pytest.mark.parametrize("attention", [True, False])
def test_values_are_the_forwards_and_leave_the_attention_weights(
    options: dict, attention: bool
) -> None:
    net = AgentQNetwork(
        ModelConfig(d_model=16, n_heads=2, ffn_hidden=16, q_hidden=16, **options),
        window=WINDOW,
        attention=attention,
    )
    obs = _obs(6, 3)  # (B, N, obs_dim)
    obs[0, 0] = 0.0  # an absent slot
    obs[1, 2, 4 : 4 + 40] = 0.0  # no front vehicle
    obs[2, 1, 4 + 40 :] = 0.0  # no opposite vehicle
    ref = net(obs)
    before = net.last_attention
    fast = net.values(obs)
    assert fast.shape == (6, 3, 9) and net.last_attention is before
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    params = [p for p in net.parameters()]
    g_ref = torch.autograd.grad(ref.square().sum(), params, allow_unused=True)
    g_fast = torch.autograd.grad(fast.square().sum(), params, allow_unused=True)
    scale = max(g.abs().max().item() for g in g_ref if g is not None)
    for a, b in zip(g_ref, g_fast):
        torch.testing.assert_close(
            b if b is not None else torch.zeros_like(a), a, rtol=1e-4, atol=1e-5 * scale
        )
    assert net.values(_obs(4)).shape == (4, 9)
