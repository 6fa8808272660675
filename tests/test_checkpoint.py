"""Checkpoint files (pamerge.checkpoint): a checkpoint whose weights are not finite is refused when loaded,
naming the tensor (the CLI's one-line errors for bad checkpoint files are in test_cli_errors.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pamerge.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pamerge.pretrained import policy_path


@pytest.fixture(scope="module")
def nan_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped PA-QMIX policy with every float weight NaN, written as pamerge writes checkpoints."""
    data = load_checkpoint(policy_path("pa-qmix"))
    data["agent"] = {
        k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
        for k, v in data["agent"].items()
    }
    path = tmp_path_factory.mktemp("bad") / "nan.pt"
    save_checkpoint(path, {k: v for k, v in data.items() if k not in ("format", "version")})
    return path


def test_nan_checkpoint_is_refused_by_load(nan_policy: Path) -> None:
    with pytest.raises(CheckpointError, match=r"non-finite weights \(NaN or inf\) in agent\."):
        load_checkpoint(nan_policy)
