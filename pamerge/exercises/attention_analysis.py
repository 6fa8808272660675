"""Lesson 09 (what the attention attends to): normalise a history per feature across the window.

The paper's encoder applies LayerNorm to each *row* ``(x, y, v, a)`` of a neighbour's history; the
``history_norm="window"`` option standardises each *feature* across the ``T`` steps instead. The student
writes ``my_window_normalise(hist (B, T, F), floor) -> (B, T, F)``: ``(hist - mean_T) / sqrt(var_T + floor^2)``
with the population variance over the time axis. :func:`check_window_normalise` compares it with
:func:`pamerge.nn.attention.window_normalise` and names the usual mistakes; an answer that calls
``window_normalise`` itself does not pass.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from pamerge.exercises._feedback import (
    Feedback,
    as_array,
    call,
    checker,
    failed,
    first_match,
    passed,
)
from pamerge.nn.attention import WINDOW_STD_FLOOR, window_normalise

__all__ = ["check_window_normalise"]

_FORBID = {window_normalise: "pamerge.nn.window_normalise"}


def _histories() -> Tensor:
    # (B, T, F) in scaled units: x grows along the road, y is constant (one lane), v and a vary a little.
    g = torch.Generator().manual_seed(9)
    b, t = 6, 10
    steps = torch.arange(t, dtype=torch.float32)[None, :]
    x = torch.rand(b, 1, generator=g) * 3 + 0.01 * steps * (5 + 10 * torch.rand(b, 1, generator=g))
    y = torch.full((b, t), 0.32)
    v = 1.0 + 0.05 * torch.randn(b, t, generator=g)
    a = 0.3 * torch.randn(b, t, generator=g)
    return torch.stack([x, y, v, a], dim=-1)


def _mistakes(hist: Tensor, floor: float) -> dict[str, np.ndarray]:
    # The usual mistakes, each the right computation with one thing changed.
    mean, var = hist.mean(1, keepdim=True), hist.var(1, unbiased=False, keepdim=True)
    row_mean, row_var = hist.mean(-1, keepdim=True), hist.var(-1, unbiased=False, keepdim=True)
    out = {
        "you standardised each row over its 4 features, which is the paper's row LayerNorm; standardise each "
        "feature over the T steps (dim=1)": (hist - row_mean) / torch.sqrt(row_var + floor**2),
        "the variance is the unbiased one (divided by T - 1); use the population variance (unbiased=False)": (
            hist - mean
        )
        / torch.sqrt(hist.var(1, unbiased=True, keepdim=True) + floor**2),
        "the floor is added to the standard deviation; it goes inside the square root: sqrt(var + floor**2)": (
            hist - mean
        )
        / (var.sqrt() + floor),
        "the floor is added without squaring it: sqrt(var + floor**2), not sqrt(var + floor)": (
            hist - mean
        )
        / torch.sqrt(var + floor),
        "the window mean is not subtracted": hist / torch.sqrt(var + floor**2),
    }
    return {k: v.numpy() for k, v in out.items()}


@checker(
    idea=(
        "the paper's LayerNorm standardises each row (one time step) across its 4 features; here each "
        "feature is standardised across the T steps of the window instead, as a statistician "
        "standardises a column -- and a feature that does not change over the window (y in one lane) "
        "must not divide by zero"
    ),
    steps=(
        "mean = hist.mean(dim=1, keepdim=True); var = hist.var(dim=1, unbiased=False, keepdim=True) "
        "(the population variance, both (B, 1, F)); return (hist - mean) / torch.sqrt(var + floor**2)"
    ),
)
def check_window_normalise(fn: Callable[[Tensor, float], Tensor]) -> Feedback:
    """Check ``fn(hist (B, T, F), floor) -> (B, T, F)`` on seeded histories with a constant feature."""
    hist, floor = _histories(), WINDOW_STD_FLOOR
    out, fb = call(fn, hist.clone(), floor, forbid=_FORBID)
    if fb is not None:
        return fb
    got = as_array(out)
    want = window_normalise(hist, floor)[0].numpy()
    if got.shape != want.shape:
        return failed(
            f"shape {got.shape}, expected (B, T, F) = {want.shape}: keep the time axis "
            f"(keepdim=True on the mean and the variance)"
        )
    if not np.isfinite(got).all():
        return failed(
            "the result holds NaN or inf: y is constant over the window, so its variance is 0; the "
            "floor keeps the division finite (sqrt(var + floor**2))"
        )
    if np.allclose(got, want, atol=1e-5):
        return passed(
            "each feature now has mean 0 over the window; the constant y stays 0; it matches "
            "pamerge.nn.attention.window_normalise."
        )
    with torch.no_grad():
        mistake = first_match(got, _mistakes(hist, floor), atol=1e-5)
    return failed("the normalised rows differ" + (f": {mistake}" if mistake else ""))
