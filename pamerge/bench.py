"""``pamerge bench NAME [ARGS]``: the benchmark scripts of ``benchmarks/``, found and run by name.

Each script is a plain file (``python benchmarks/env_throughput.py`` runs it too) with a
``main(argv) -> int``. The scripts sit beside ``pamerge/`` in a checkout and in ``<prefix>/share/pamerge/``
after ``pip install`` (:mod:`pamerge.shipped` finds them); they are not part of the importable package,
so :func:`run_benchmark` loads the file as a module and calls its ``main``.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

from pamerge.shipped import candidates, shipped_dir

__all__ = ["BENCHMARKS", "BENCH_DIR", "benchmark_path", "load_benchmark", "run_benchmark"]

BENCHMARKS = {
    "env": "env_throughput.py",
    "network": "network_throughput.py",
    "backends": "backend_throughput.py",
    "training": "training_throughput.py",
    "exact": "exact_speedups.py",
    "record": "record_overhead.py",
    "update": "update_speed.py",
    "torchrl": "torchrl_throughput.py",
}
"""``pamerge bench`` names and their scripts in ``benchmarks/``."""

BENCH_DIR = shipped_dir("benchmarks")
"""Where the scripts are: beside ``pamerge/`` in a checkout, ``<prefix>/share/pamerge/`` when installed."""


def benchmark_path(name: str) -> Path:
    """The script of benchmark ``name``; ``ValueError`` for an unknown name, ``FileNotFoundError``
    naming the places looked in if the script is not there."""
    if name not in BENCHMARKS:
        raise ValueError(f"benchmark = {name!r} is invalid: choose one of {sorted(BENCHMARKS)}")
    path = BENCH_DIR / BENCHMARKS[name]
    if not path.exists():
        raise FileNotFoundError(
            f"benchmark {path} not found; looked in "
            f"{', '.join(str(p) for p in candidates('benchmarks'))} (set PAMERGE_DATA to a "
            f"folder holding benchmarks/)"
        )
    return path


def load_benchmark(name: str) -> ModuleType:
    """The script of benchmark ``name`` as a module (``pamerge_bench_<name>``), without running it."""
    path = benchmark_path(name)
    module_name = f"pamerge_bench_{name}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load benchmark {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up while the script runs
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[module_name]
        raise
    return module


def run_benchmark(name: str, argv: Sequence[str] = ()) -> int:
    """Run benchmark ``name`` with the command-line arguments ``argv``; returns its exit status."""
    return int(load_benchmark(name).main(list(argv)) or 0)
