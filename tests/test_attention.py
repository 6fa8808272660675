"""Tests of pamerge.nn.attention: MultiHeadAttention against torch, and the partial-attention encoder."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pamerge.nn import (
    MultiHeadAttention,
    PartialAttentionEncoder,
    scaled_dot_product_attention,
    softmax_last,
    temporal_weights,
)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.mark.parametrize("d_model,n_heads", [(16, 2), (32, 4), (8, 1)])
def test_mha_equals_torch_given_same_weights(d_model: int, n_heads: int) -> None:
    ref = nn.MultiheadAttention(d_model, n_heads, batch_first=True)
    with torch.no_grad():  # non-zero biases so they are checked too
        ref.in_proj_bias.normal_()
        ref.out_proj.bias.normal_()
    ours = MultiHeadAttention(d_model, n_heads).load_from_torch(ref)
    x = torch.randn(5, 10, d_model)  # (B, T, D)
    z, attn = ours(x)
    z_ref, attn_ref = ref(x, x, x, need_weights=True, average_attn_weights=False)
    assert z.shape == (5, 10, d_model) and attn.shape == (5, n_heads, 10, 10)
    torch.testing.assert_close(z, z_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(attn, attn_ref, atol=1e-5, rtol=1e-5)


def test_to_torch_round_trip() -> None:
    ours = MultiHeadAttention(16, 4)
    ref = ours.to_torch()
    x = torch.randn(3, 7, 16)
    torch.testing.assert_close(ours(x)[0], ref(x, x, x)[0], atol=1e-5, rtol=1e-5)


def test_load_from_torch_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="mismatch"):
        MultiHeadAttention(16, 4).load_from_torch(nn.MultiheadAttention(16, 2))


def test_mha_rejects_bad_heads() -> None:
    with pytest.raises(ValueError, match="divide"):
        MultiHeadAttention(10, 3)


def test_attention_rows_sum_to_one() -> None:
    _, attn = MultiHeadAttention(16, 4)(torch.randn(4, 6, 16))
    assert (attn >= 0).all()
    torch.testing.assert_close(attn.sum(-1), torch.ones(4, 4, 6))


def test_mha_is_permutation_equivariant_in_time() -> None:
    mha = MultiHeadAttention(16, 2)
    x = torch.randn(3, 8, 16)
    perm = torch.randperm(8)
    z, attn = mha(x)
    z_p, attn_p = mha(x[:, perm])
    torch.testing.assert_close(z_p, z[:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(attn_p, attn[:, :, perm][:, :, :, perm], atol=1e-6, rtol=1e-5)


def test_scaled_dot_product_attention_matches_torch() -> None:
    q, k, v = (torch.randn(2, 3, 5, 4) for _ in range(3))
    z, _ = scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(
        z, nn.functional.scaled_dot_product_attention(q, k, v), atol=1e-5, rtol=1e-5
    )


def test_temporal_weights_increase_and_sum_to_one() -> None:
    alpha = temporal_weights(10)
    assert alpha.shape == (10,)
    assert torch.all(alpha[1:] > alpha[:-1])
    torch.testing.assert_close(alpha.sum(), torch.tensor(1.0))
    torch.testing.assert_close(alpha, torch.softmax(torch.linspace(0.5, 1.0, 10), 0))


def test_encoder_shapes_and_fixed_alpha() -> None:
    enc = PartialAttentionEncoder(window=9, d_model=16, n_heads=2, ffn_hidden=32)
    e, attn = enc(torch.randn(6, 10, 4))
    assert e.shape == (6, 16)
    assert attn is not None and attn.shape == (6, 2, 10, 10)
    assert "alpha" in dict(enc.named_buffers())
    assert all("alpha" not in name for name, _ in enc.named_parameters())


def test_encoder_rejects_wrong_window() -> None:
    enc = PartialAttentionEncoder(window=4, d_model=16, n_heads=2, ffn_hidden=32)
    with pytest.raises(ValueError, match=r"\(B, 5, 4\)"):
        enc(torch.randn(2, 10, 4))


def test_vqmix_encoder_has_no_attention_parameters() -> None:
    pa = PartialAttentionEncoder(window=9, d_model=16, n_heads=2, ffn_hidden=32)
    vq = PartialAttentionEncoder(window=9, d_model=16, n_heads=2, ffn_hidden=32, attention=False)
    assert not any(isinstance(m, MultiHeadAttention) for m in vq.modules())
    n_pa = sum(p.numel() for p in pa.parameters())
    n_vq = sum(p.numel() for p in vq.parameters())
    assert n_pa - n_vq == 4 * (16 * 16 + 16)  # W_Q, W_K, W_V, W_O with biases
    e, attn = vq(torch.randn(3, 10, 4))
    assert e.shape == (3, 16) and attn is None


def test_encoder_zero_history_is_finite() -> None:
    enc = PartialAttentionEncoder(window=9, d_model=16, n_heads=2, ffn_hidden=32)
    hist = torch.zeros(2, 10, 4)
    hist[1, 7:] = torch.tensor([120.0, 0.0, 9.0, -1.0])  # a vehicle that appeared 3 steps ago
    e, attn = enc(hist)
    assert torch.isfinite(e).all() and attn is not None and torch.isfinite(attn).all()
    e.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_softmax_last_matches_torch_and_is_stable() -> None:
    x = torch.randn(3, 4, 10) * 30
    torch.testing.assert_close(softmax_last(x), torch.softmax(x, -1))
    big = torch.tensor([[1e4, 1e4 - 1.0, -1e4]])
    torch.testing.assert_close(softmax_last(big), torch.softmax(big, -1))


def _perturbed(enc: PartialAttentionEncoder) -> PartialAttentionEncoder:
    """``enc`` with every parameter moved off its initial value (biases and norms included)."""
    with torch.no_grad():
        for p in enc.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return enc


def _histories(b: int = 40) -> torch.Tensor:
    """``(B, 10, 4)`` scaled histories with the cases the env produces: absent and partly absent rows."""
    hist = torch.randn(b, 10, 4) * torch.tensor([4.0, 0.5, 1.5, 0.5])
    hist[:3] = 0.0  # no vehicle at all
    hist[3:8, :6] = 0.0  # a vehicle that appeared 4 steps ago
    hist[8:10, :, 1] = 0.3  # a feature constant over the window
    return hist


@pytest.mark.parametrize("positional_encoding", [False, True])
@pytest.mark.parametrize("history_norm", ["row", "window"])
@pytest.mark.parametrize("attention", [True, False])
def test_encode_is_forward_without_the_weights_and_has_its_gradients(
    attention: bool, history_norm: str, positional_encoding: bool
) -> None:
    enc = _perturbed(
        PartialAttentionEncoder(
            9,
            16,
            4,
            24,
            attention,
            history_norm=history_norm,
            positional_encoding=positional_encoding,
        )
    )
    hist = _histories()
    ref = enc(hist)[0]
    fast = enc.encode(hist)
    assert fast.shape == (40, 16)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    params = list(enc.parameters())
    weights = torch.randn(40, 16)  # a loss that weighs every output differently
    g_ref = torch.autograd.grad((ref * weights).sum(), params, allow_unused=True)
    g_fast = torch.autograd.grad((fast * weights).sum(), params, allow_unused=True)
    scale = max(g.abs().max().item() for g in g_ref if g is not None)
    for (name, _), a, b in zip(enc.named_parameters(), g_ref, g_fast):
        if b is None:  # dropped from the fast path: K's bias, which a softmax over the keys ignores
            assert name == "mha.k_proj.bias" and a.abs().max() <= 1e-5 * scale, name
        else:
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5 * scale, msg=name)


def test_encode_rejects_wrong_window() -> None:
    enc = PartialAttentionEncoder(window=4, d_model=16, n_heads=2, ffn_hidden=32)
    with pytest.raises(ValueError, match=r"\(B, 5, 4\)"):
        enc.encode(torch.randn(2, 10, 4))
