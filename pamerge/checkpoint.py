"""Checkpoints: written atomically, read back with ``torch.load(weights_only=True)``, checked.

Two kinds share one format (a dict of tensors and plain values):

* a *training checkpoint* (``checkpoint.pt``): the networks, target networks, optimiser, RNG states and
  loop counters, enough to resume a run exactly (the replay memory sits beside it in
  ``replay-e<episode>.npz``);
* a *policy* (``policy.pt``): the utility and mixer weights with the preset and algorithm, all that
  evaluation and recording need (a few hundred kB).
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable

import torch

from pamerge.algorithms import ALGOS

__all__ = ["FORMAT", "ALGOS", "CheckpointError", "atomic_write", "save_checkpoint", "load_checkpoint"]

FORMAT = "pamerge-qmix"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, tampered with, or does not fit."""


def atomic_write(path: Path | str, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``.

    A crash at any moment leaves either the old file or the new one, never half a file.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise OSError(f"cannot write {path}: {err.strerror}") from None
    os.close(fd)
    try:
        write(Path(tmp))
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; a run folder is meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_checkpoint(path: Path | str, payload: dict[str, Any]) -> None:
    """Atomically save ``payload`` (tensors, state dicts, str/int/float/bool/lists/dicts) with the format tag."""
    data = {"format": FORMAT, "version": VERSION, **payload}
    atomic_write(path, lambda tmp: torch.save(data, tmp))


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Load and check a checkpoint; any problem raises :class:`CheckpointError` with a clear message."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, RuntimeError, EOFError, OSError, ValueError, KeyError, AttributeError) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted and cannot be read "
                              f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    except Exception as err:  # pickle.UnpicklingError and friends
        if "unsupported global" in str(err).lower():  # the weights-only unpickler met a foreign object
            raise CheckpointError(f"checkpoint {path} holds data a pamerge checkpoint never contains "
                                  f"(references to code); refusing to load it") from None
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted and cannot be read "
                              f"({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a pamerge checkpoint (format tag missing)")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {data.get('version')}; this pamerge reads {VERSION}")
    for key in ("algo", "preset", "agent", "mixer"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}; it is incomplete")
    if data["algo"] not in ALGOS:
        raise CheckpointError(f"checkpoint {path} has algo {data['algo']!r}; known: {list(ALGOS)}")
    return data
