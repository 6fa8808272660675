"""Checkpoints: written atomically, read back with ``torch.load(weights_only=True)``, checked.

Two kinds share one format (a dict of tensors and plain values):

* a *training checkpoint* (``checkpoint.pt``): the networks, target networks, optimiser, RNG states and
  loop counters, enough to resume a run exactly (the replay memory sits beside it in
  ``replay-e<episode>.npz``);
* a *policy* (``policy.pt``, ``best.pt``): the utility and mixer weights with the preset and algorithm,
  all that evaluation and recording need (a few hundred kB).

What each holds, and the rest of a run folder, is :mod:`pamerge.run_folder`'s; this module is the file
format and safe writing. Importing it needs no torch (loading and saving do).
"""

from __future__ import annotations

import errno
import io
import math
import os
import pickletools
import re
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pamerge.algorithms import ALGOS

__all__ = [
    "FORMAT",
    "ALGOS",
    "CheckpointError",
    "atomic_write",
    "save_checkpoint",
    "load_checkpoint",
    "check_writable_dir",
    "check_writable_file",
]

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
    except OSError as err:  # named after the file meant, not the temporary one
        if err.errno == errno.ENOSPC:
            raise OSError(
                err.errno,
                f"No space left on device ({path.name} not written: what was there is kept; free "
                f"space and run again)",
                str(path),
            ) from None
        raise OSError(err.errno, err.strerror or str(err), str(path)) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _unwritable(path: Path, err: OSError) -> str:
    """Why ``path`` cannot be written, in words: the first existing ancestor that is a file, or the OS reason."""
    blocker = next((p for p in (path, *path.parents) if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        return f"{blocker} is a file, not a folder"
    return err.strerror or str(err)


def _probe(folder: Path, name: str, shown: Path) -> None:
    """Create ``folder`` (and its parents) and a file in it, or raise ``ValueError`` about ``shown``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".pamerge-", suffix=".probe", dir=folder)
    except OSError as err:
        raise ValueError(
            f"{name} = {str(shown)!r}: cannot write there ({_unwritable(folder, err)})"
        ) from None
    os.close(fd)
    os.unlink(probe)


def check_writable_dir(path: Path | str, name: str = "out") -> Path:
    """Make sure files can be written in folder ``path`` (creating it and its parents) before any work
    is done; ``ValueError`` naming ``name``, the path and the reason otherwise (also for ``""``, which
    ``Path`` would read as the current folder)."""
    if not str(path).strip():
        raise ValueError(f"{name} = {str(path)!r} is invalid: give a folder name")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} = {str(path)!r} is a file; give a folder")
    _probe(path, name, path)
    return path


def check_writable_file(path: Path | str, name: str = "out", suffix: str | None = None) -> Path:
    """Make sure file ``path`` can be written (its folder is created) before any work is done; ``ValueError``
    naming ``name`` otherwise: a directory, an unwritable folder, or a name not ending in ``suffix``."""
    if not str(path).strip():
        raise ValueError(f"{name} = {str(path)!r} is invalid: give a file name")
    path = Path(path)
    if suffix is not None and path.suffix != suffix:
        raise ValueError(f"{name} = {str(path)!r} is invalid: the file name must end in {suffix}")
    if path.is_dir():
        raise ValueError(f"{name} = {str(path)!r} is a directory; give a file name")
    _probe(path.parent, name, path)
    return path


def save_checkpoint(path: Path | str, payload: dict[str, Any]) -> None:
    """Atomically save ``payload`` (tensors, state dicts, str/int/float/bool/lists/dicts) with the format tag."""
    import torch  # here, not at import: atomic_write and the checks need no torch

    data = {"format": FORMAT, "version": VERSION, **payload}
    # Serialised in memory (a few MB), then written by Python: a full disk is then an OSError saying
    # so, where torch's own writer reports only "[enforce fail at inline_container.cc] unexpected pos".
    buffer = io.BytesIO()
    torch.save(data, buffer)
    atomic_write(path, lambda tmp: tmp.write_bytes(buffer.getbuffer()))


MAX_BYTES = 2 * 2**30
"""Largest checkpoint file read (2 GiB): a ``checkpoint.pt`` of the paper preset is about 3 MB (weights,
targets and optimiser state; the replay memory is a file of its own), so anything near this is no
pamerge checkpoint, and it is refused before a byte of it is unpickled."""
MAX_PICKLE_BYTES = 64 * 2**20
"""Largest pickle read inside a checkpoint (64 MiB): the pickle holds only the structure (names,
numbers, references to the tensor records), tens of kB for the presets shipped."""


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Load and check a checkpoint; any problem raises :class:`CheckpointError` with a clear message.

    Before ``torch.load`` unpickles anything: the file must be at most :data:`MAX_BYTES`, a complete
    zip archive (``torch.save``'s format) whose members all match their CRCs (a flipped byte in a
    weight would otherwise load silently and evaluate wrong numbers), with a pickle of at most
    :data:`MAX_PICKLE_BYTES`. After: the format tag and version, and every field of the right type.
    """
    import torch

    if not isinstance(path, (str, os.PathLike)) or not str(path).strip():
        raise CheckpointError(f"checkpoint = {path!r:.60} is invalid: give a path to a .pt file")
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(
            f"checkpoint {path} is a directory; give a policy.pt or checkpoint.pt file in it"
        )
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    _check_archive(path)
    try:
        # a foreign pickle's protocol warning would precede the one-line error
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        foreign = _code_references(path)
        # the weights-only unpickler met a foreign object
        if foreign or "unsupported global" in str(err).lower():
            what = f" ({', '.join(foreign[:3])})" if foreign else ""
            raise CheckpointError(
                f"checkpoint {path} holds references to code{what}, which a pamerge checkpoint "
                f"never contains; refusing to load it"
            ) from None
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupted and cannot be read "
            f"({type(err).__name__}{': ' + first[:120] if first else ''})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a pamerge checkpoint (format tag missing)")
    if data.get("version") != VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {data.get('version')}; this pamerge reads {VERSION}"
        )
    for key in ("algo", "preset", "agent", "mixer"):
        if key not in data:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}; it is incomplete")
    if not isinstance(data["algo"], str) or data["algo"] not in ALGOS:
        raise CheckpointError(
            f"checkpoint {path} has algo {data['algo']!r:.60}; known: {list(ALGOS)}"
        )
    _check_fields(path, data)
    for part in ("agent", "mixer"):
        bad = _non_finite(data[part])
        if bad:
            raise CheckpointError(
                f"checkpoint {path} has non-finite weights (NaN or inf) in {part}.{bad}; "
                f"it cannot drive a policy (was training diverging?)"
            )
    return data


def _check_archive(path: Path) -> None:
    """Refuse, reading no more than the zip directory and streaming the members through their CRCs,
    a file too large, not a complete zip archive (truncated, or not ``torch.save``'s format; a
    foreign pickle is named as such), or with a member whose bytes changed."""
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise CheckpointError(
            f"checkpoint {path} is {size / 2**30:.1f} GiB, more than any pamerge checkpoint (at "
            f"most {MAX_BYTES / 2**30:.0f} GiB; the paper preset's is about 3 MB); refusing to read it"
        )
    if not zipfile.is_zipfile(path):  # reads the end of the file only
        foreign = _code_references(path)
        if foreign:
            raise CheckpointError(
                f"checkpoint {path} holds references to code ({', '.join(foreign[:3])}), which a "
                f"pamerge checkpoint never contains; refusing to load it"
            )
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupted and cannot be read (not a complete "
            f"zip archive, which torch.save writes)"
        )
    try:
        with zipfile.ZipFile(path) as z:
            big = [i for i in z.infolist() if i.filename.endswith(".pkl")]
            big = [i for i in big if i.file_size > MAX_PICKLE_BYTES]
            if big:
                raise CheckpointError(
                    f"checkpoint {path} holds a pickle of {big[0].file_size:,} bytes "
                    f"({big[0].filename}); a pamerge checkpoint's is tens of kB (at most "
                    f"{MAX_PICKLE_BYTES:,} read); refusing to load it"
                )
            bad = z.testzip()  # every member through its CRC-32, in chunks
    except CheckpointError:
        raise
    except Exception as err:  # a damaged directory or member header
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupted and cannot be read "
            f"({type(err).__name__}: {' '.join(str(err).split())[:120]})"
        ) from None
    if bad is not None:
        raise CheckpointError(
            f"checkpoint {path} is corrupted: its record {bad} does not match its CRC-32 (bytes "
            f"changed since it was written); refusing to load it"
        )


_INT_FIELDS = ("episode", "episodes", "total_steps", "seed")
_DICT_FIELDS = ("learner", "config")
_OPTIONAL_DICT_FIELDS = ("best", "pending", "validation")


def _check_fields(path: Path, data: dict[str, Any]) -> None:
    """Every field the library reads must have its type: a wrong one (a string for the weights, a
    preset that is none) is refused here, naming the field, not met later as a ``TypeError``."""
    import torch

    from pamerge.config import Preset

    def refuse(field: str, value: Any, want: str) -> CheckpointError:
        return CheckpointError(
            f"checkpoint {path} has {field} = {_short(value)}, not {want}; it is damaged or was "
            f"not written by pamerge"
        )

    for part in ("agent", "mixer"):
        state = data[part]
        if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
        ):
            raise refuse(part, state, "a state dict (names to tensors)")
    if not isinstance(data["preset"], dict):
        raise refuse("preset", data["preset"], "a preset record")
    try:
        Preset.from_dict(data["preset"])
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        text = " ".join(str(err).split())[:160]
        raise CheckpointError(
            f"checkpoint {path} has a preset that does not rebuild ({type(err).__name__}: {text})"
        ) from None
    for key in _INT_FIELDS:
        if key in data and (isinstance(data[key], bool) or not isinstance(data[key], int)):
            raise refuse(key, data[key], "an integer")
    for key in _DICT_FIELDS:
        if key in data and not isinstance(data[key], dict):
            raise refuse(key, data[key], "a dict")
    for key in _OPTIONAL_DICT_FIELDS:
        if data.get(key) is not None and not isinstance(data[key], dict):
            raise refuse(key, data[key], "a dict or None")
    replay = data.get("replay_file")
    # a bare file name beside the checkpoint: never a path that would reach outside the run folder
    if replay is not None and (
        not isinstance(replay, str) or not re.fullmatch(r"replay-e\d+\.npz", replay)
    ):
        raise refuse("replay_file", replay, "a file name replay-e<episode>.npz")
    if "numpy_rng" in data and not isinstance(data["numpy_rng"], str):
        raise refuse("numpy_rng", data["numpy_rng"], "a JSON string")
    if "torch_rng" in data and not isinstance(data["torch_rng"], torch.Tensor):
        raise refuse("torch_rng", data["torch_rng"], "a tensor")


def _short(value: Any) -> str:
    """``repr(value)`` of a field, cut to 60 characters, its type named when cut."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:50]}... ({type(value).__name__})"


def _non_finite(state: Any) -> str | None:
    """The name of the first tensor in ``state`` (a state dict) holding NaN or inf, else None."""
    import torch

    if not isinstance(state, dict):
        return None
    for key, value in state.items():
        if (
            isinstance(value, torch.Tensor)
            and value.is_floating_point()
            and not bool(torch.isfinite(value).all())
        ):
            return str(key)
        if isinstance(value, float) and not math.isfinite(value):
            return str(key)
    return None


_SAFE_MODULES = ("torch", "collections", "_codecs")
"""Modules a ``torch.save`` of tensors and state dicts refers to; any other reference is code."""


def _code_references(path: Path) -> list[str]:
    """Globals (``module.name``) outside torch that the pickles in ``path`` refer to, read with
    :mod:`pickletools` (nothing is executed). Used to explain a refused file; [] if none or unreadable."""
    try:  # never the whole of a large file: the pickles of an archive, else the first bytes
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                names = [i.filename for i in z.infolist() if i.filename.endswith(".pkl")]
                if any(z.getinfo(n).file_size > MAX_PICKLE_BYTES for n in names):
                    return []
                raw = b"".join(z.read(n) for n in names)
        else:
            with open(path, "rb") as fh:
                raw = fh.read(MAX_PICKLE_BYTES)
    except (OSError, zipfile.BadZipFile, ValueError, RuntimeError, EOFError):
        return []
    found = []
    for name in _pickle_globals(raw):
        if name.split(".")[0] not in _SAFE_MODULES and name not in found:
            found.append(name)
    return found


def _pickle_globals(raw: bytes) -> Iterator[str]:
    """``module.name`` of every GLOBAL / STACK_GLOBAL in the (possibly several, concatenated) pickles in ``raw``."""
    stream = io.BytesIO(raw)
    while stream.tell() < len(raw):
        strings: list[str] = []
        try:
            for op, arg, _ in pickletools.genops(stream):
                if op.name == "GLOBAL":
                    yield str(arg).replace(" ", ".")
                elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                    yield f"{strings[-2]}.{strings[-1]}"
                elif isinstance(arg, str):
                    strings.append(arg)
        except Exception:
            return
