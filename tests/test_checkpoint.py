"""Checkpoint files (pamerge.checkpoint): a checkpoint whose weights are not finite, whose bytes changed
(the zip's CRCs), whose fields have the wrong type, or which is far too large is refused when loaded,
naming what is wrong, before torch unpickles anything big (the CLI's one-line errors for bad checkpoint
files are in test_cli_errors.py)."""

from __future__ import annotations

import struct
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import pytest
import torch

import pamerge.checkpoint as checkpoint
from pamerge.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pamerge.config import PRESETS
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


def _payload() -> dict[str, Any]:
    data = load_checkpoint(policy_path("pa-qmix"))
    return {k: v for k, v in data.items() if k not in ("format", "version")}


def _record_offset(path: Path, suffix: str) -> tuple[int, int]:
    """Where the bytes of the zip record ending in ``suffix`` start in ``path``, and how many."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith(suffix))
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        header = fh.read(30)
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def test_a_flipped_byte_in_a_weight_is_refused_not_evaluated(tmp_path: Path) -> None:
    path = tmp_path / "policy.pt"
    data = _payload()
    save_checkpoint(path, data)
    # the record of agent.front.embed.weight: the tensor torch stored under that key's storage
    key = next(k for k in data["agent"] if k.endswith("embed.weight"))
    storage = data["agent"][key].untyped_storage()
    with zipfile.ZipFile(path) as z:  # the record whose bytes are this tensor's
        raw = storage.cpu().tobytes() if hasattr(storage, "tobytes") else bytes(storage)
        name = next(i.filename for i in z.infolist() if z.read(i.filename) == raw)
    start, size = _record_offset(path, name)
    blob = bytearray(path.read_bytes())
    for i in range(16):  # 16 bytes flipped in the middle of the weight
        blob[start + size // 2 + i] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert f"checkpoint {path} is corrupted: its record {name} does not match its CRC-32" in str(
        info.value
    )


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("agent", "weights", "has agent = 'weights', not a state dict (names to tensors)"),
        ("agent", [1, 2], "has agent = [1, 2], not a state dict"),
        ("mixer", {"w": 3}, "has mixer = {'w': 3}, not a state dict"),
        ("preset", "tiny", "has preset = 'tiny', not a preset record"),
        ("preset", None, "has preset = None, not a preset record"),
        ("episodes", "3", "has episodes = '3', not an integer"),
        ("episodes", True, "has episodes = True, not an integer"),
        ("replay_file", "../../etc/x.npz", "has replay_file = '../../etc/x.npz', not a file name"),
        ("best", [0], "has best = [0], not a dict or None"),
    ],
)
def test_fields_of_the_wrong_type_are_refused_naming_the_field(
    tmp_path: Path, field: str, value: Any, message: str
) -> None:
    path = tmp_path / "bad.pt"
    save_checkpoint(path, {**_payload(), field: value})
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_preset_field_of_the_wrong_type_is_refused(tmp_path: Path) -> None:
    preset = PRESETS["small"].to_dict()
    preset["scenario"] = {**preset["scenario"], "n_vehicles": "16"}
    path = tmp_path / "bad.pt"
    save_checkpoint(path, {**_payload(), "preset": preset})
    with pytest.raises(CheckpointError, match="has a preset that does not rebuild"):
        load_checkpoint(path)


def test_a_huge_or_non_zip_file_is_refused_without_reading_it(tmp_path: Path) -> None:
    """A 1 GiB file of zeros (sparse: no disk) is refused in a process whose peak memory stays far below
    its size; a 3 GiB one for its size; a pickle above the limit inside an archive for its own."""
    zeros, huge = tmp_path / "zeros.pt", tmp_path / "huge.pt"
    with open(zeros, "wb") as fh:
        fh.truncate(2**30)
    with open(huge, "wb") as fh:
        fh.truncate(3 * 2**30)
    script = (
        "import resource, sys\n"
        "from pamerge.checkpoint import CheckpointError, load_checkpoint\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"
        "    load_checkpoint(sys.argv[1])\n"
        "except CheckpointError as err:\n"
        "    print(err)\n"
        "grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before\n"
        "print(grew // 1024)\n"  # MiB (ru_maxrss is in kiB on Linux)
    )
    for path, said in (
        (zeros, "is truncated or corrupted and cannot be read (not a complete zip archive"),
        (huge, "is 3.0 GiB, more than any pamerge checkpoint (at most 2 GiB"),
    ):
        run = subprocess.run(
            [sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=120
        )
        message, grew = run.stdout.strip().splitlines()
        assert said in message, run.stdout + run.stderr
        assert int(grew) < 64, f"{grew} MiB more memory to refuse {path.name}"


def test_a_pickle_above_the_limit_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(checkpoint, "MAX_PICKLE_BYTES", 1000)
    with pytest.raises(CheckpointError, match=r"holds a pickle of [\d,]+ bytes \(.*data.pkl\)"):
        load_checkpoint(policy_path("pa-qmix"))


def test_a_write_failing_for_space_names_the_file_and_keeps_the_old_one(tmp_path: Path) -> None:
    """Where no small file system can be mounted (test_train.py fills a real one): the writer fails
    as a full disk makes it fail, half-way through."""
    import errno

    path = tmp_path / "metrics.csv"
    path.write_text("old")

    def half_then_full(tmp: Path) -> None:
        tmp.write_text("half a fi")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as info:
        checkpoint.atomic_write(path, half_then_full)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert info.value.strerror.startswith("No space left on device (metrics.csv not written")
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]
