"""Lesson 06 (evaluation): the paired difference of two policies and its 95% interval.

The student writes ``my_paired_difference(a (n,), b (n,)) -> (mean, half_width)``: per scenario the
difference ``a_k - b_k``, then the mean and the half-width of its 95% Student-t interval.
:func:`check_paired_difference` compares it with :func:`pamerge.stats.paired_difference` and names the
usual mistakes (the sign, an unpaired interval, ``ddof=0``, the normal quantile, a standard error or a
standard deviation for the half-width); an answer that calls ``paired_difference`` itself does not pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from pamerge.exercises._feedback import Feedback, call, checker, failed, first_match, passed
from pamerge.stats import confidence_interval, paired_difference

__all__ = ["check_paired_difference"]

_FORBID = {paired_difference: "pamerge.stats.paired_difference"}


@checker(
    idea=(
        "both policies drove the same scenarios, and some scenarios are simply easier for both: compare "
        "them scenario by scenario, so that what the scenarios share cancels, and give the 95% interval "
        "of the mean of those per-scenario numbers (Student's t, the sample standard deviation)"
    ),
    steps=(
        "d = np.asarray(a) - np.asarray(b); mean = d.mean(); half = t_{0.975, n-1} · "
        "d.std(ddof=1) / sqrt(n) with n = len(d); pamerge.stats.confidence_interval(d) returns "
        "(mean, half) in one call"
    ),
)
def check_paired_difference(
    fn: Callable[[Sequence[float], Sequence[float]], tuple[float, float]],
) -> Feedback:
    """Check ``fn(a, b) -> (mean, half)`` against ``pamerge.stats.paired_difference``."""
    rng = np.random.default_rng(6)
    # what both policies share: some traffic is easier (a wide spread), and a small true difference
    scenario = rng.normal(3000.0, 600.0, size=12)
    a = scenario + 300.0 + rng.normal(0.0, 80.0, size=12)
    b = scenario + rng.normal(0.0, 80.0, size=12)
    out, fb = call(fn, a.copy(), b.copy(), forbid=_FORBID)
    if fb is not None:
        return fb
    try:
        mean, half = (float(v) for v in out)
    except (TypeError, ValueError):
        return failed(f"return a pair (mean, half_width); got {out!r}")
    want_mean, want_half = paired_difference(a, b)
    if not np.isclose(mean, want_mean):
        note = " (the sign: the difference is a - b)" if np.isclose(mean, -want_mean) else ""
        return failed(f"mean = {mean:.2f}, expected {want_mean:.2f}{note}")
    if np.isclose(half, want_half):
        return passed(f"{mean:.1f} ± {half:.1f}, as pamerge.stats.paired_difference computes it.")
    d, n = a - b, len(a)
    _, half_a = confidence_interval(a)
    _, half_b = confidence_interval(b)
    mistakes = {
        "this is the unpaired interval of two independent means; pairing takes the interval of the "
        "per-scenario differences": math.hypot(half_a, half_b),
        "std with ddof=0: the sample standard deviation divides by n - 1": confidence_interval(d)[1]
        * math.sqrt((n - 1) / n),
        "1.96 is the normal quantile; with 12 scenarios use Student's t (2.201)": 1.96
        * d.std(ddof=1)
        / math.sqrt(n),
        "that is the standard error; the 95% half-width multiplies it by t": d.std(ddof=1)
        / math.sqrt(n),
        "that is the standard deviation of the differences; divide by sqrt(n) and multiply by t": (
            d.std(ddof=1)
        ),
    }
    mistake = first_match(np.asarray(half), mistakes)
    return failed(
        f"the mean is right, but the half-width {half:.2f} should be {want_half:.2f}"
        + (f": {mistake}" if mistake else "")
    )
