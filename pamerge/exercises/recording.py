"""Lesson 07 (recordings): the weight each past step receives, from recorded attention.

A recording holds, per decision, an encoder's attention as ``(H, T, T)`` = [head, query, key]. The
student writes ``my_received_weights(att (M, H, T, T)) -> (M, T)``: the weight each key (past step)
receives, averaged over heads and queries, so every row sums to 1 and uniform attention gives ``1/T``.
:func:`check_received_weights` checks it on synthetic attention and names the usual mistakes; an answer
that calls :func:`pamerge.analysis.received_weight` does not pass.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pamerge.analysis import received_weight
from pamerge.exercises._feedback import (
    Feedback,
    as_array,
    call,
    checker,
    failed,
    first_match,
    passed,
)

__all__ = ["check_received_weights", "received_weights_reference"]

_FORBID = {received_weight: "pamerge.analysis.received_weight"}


def received_weights_reference(att: np.ndarray) -> np.ndarray:
    """What the checker compares with: ``att.mean(axis=(1, 2))``, ``(M, H, T, T) -> (M, T)``."""
    return np.asarray(att, dtype=float).mean(axis=(1, 2))


def _synthetic_attention(
    rng: np.random.Generator, m: int = 6, h: int = 3, t: int = 5
) -> np.ndarray:
    # (M, H, T, T): rows are softmaxes of random scores, so each query row sums to 1 over the keys
    scores = rng.normal(0.0, 1.5, size=(m, h, t, t))
    e = np.exp(scores - scores.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


@checker(
    idea=(
        "each query's row of attention is a softmax over the keys, the past steps, so it already sums "
        "to 1; a past step's received weight is what it gets from every query of every head, on "
        "average: which axes does that average run over, and which one is left?"
    ),
    steps=(
        "att has axes (M, H, T_query, T_key): return att.mean(axis=(1, 2)), the mean over the heads "
        "(axis 1) and the queries (axis 2), keeping the keys (axis 3)"
    ),
)
def check_received_weights(fn: Callable[[np.ndarray], np.ndarray]) -> Feedback:
    """Check ``fn(att (M, H, T, T)) -> (M, T)`` on seeded synthetic attention."""
    att = _synthetic_attention(np.random.default_rng(7))
    out, fb = call(fn, att.copy(), forbid=_FORBID)
    if fb is not None:
        return fb
    got = as_array(out)
    want = received_weights_reference(att)
    if got.shape != want.shape:
        mistake = {
            (6, 5, 5): "only one axis was averaged (the result still has a query or head axis)",
            (6, 3, 5): "the heads (axis 1) are not averaged",
            (6, 3): "the keys were averaged away",
        }
        note = mistake.get(got.shape, "")
        return failed(
            f"shape {got.shape}, expected (M, T) = {want.shape}" + (f": {note}" if note else "")
        )
    if np.allclose(got, want):
        return passed("each past step's received weight matches, and every row sums to 1.")
    mistakes = {
        "you averaged over the keys: every query row of a softmax sums to 1, so that gives 1/T "
        "everywhere; average over the heads and the queries instead": att.mean(axis=(1, 3)),
        "a sum, not a mean: the rows should sum to 1": att.sum(axis=(1, 2)),
        "only the first head is used; average over all heads": att[:, 0].mean(axis=1),
        "only the newest query is used; average over all queries": att[:, :, -1].mean(axis=1),
    }
    mistake = first_match(got, mistakes)
    return failed("the received weights differ" + (f": {mistake}" if mistake else ""))
