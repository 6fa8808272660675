"""A student who solves the exercises in place keeps ``make test`` green, and the committed notebooks do
not give the answers away.

Exercise stubs are the code cells tagged ``exercise``; each defines ``my_<name>`` (solved by pasting
``pamerge.exercises.solutions.<name>``'s source, renamed, the way a student types it in) or assigns
``my_... = None`` (solved with the function its ``solution:<name>`` tag names). The cells that run a
checker are marked ``# NBVAL_IGNORE_OUTPUT``, so "Correct" after solving does not differ from the
committed "Not yet". The solved copy must pass nbval against the committed outputs, and every check in
it must say Correct.
"""

from __future__ import annotations

import inspect
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pamerge.exercises import NOT_DONE, solutions

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
CHECK = re.compile(r"^print\((check_\w+)\((.*)\)\)\s*$", re.M)


def _cells(path: Path) -> list[dict]:
    return json.loads(path.read_text())["cells"]


def _source(cell: dict) -> str:
    return "".join(cell["source"])


def _is_exercise(cell: dict) -> bool:
    return cell["cell_type"] == "code" and "exercise" in cell["metadata"].get("tags", [])


NOTEBOOKS = [p for p in sorted(NOTEBOOK_DIR.glob("*.ipynb")) if any(map(_is_exercise, _cells(p)))]


def _checker(name: str):
    import pamerge.exercises as pkg

    for module in (
        "dec_pomdp",
        "attention",
        "qmix",
        "reward",
        "training",
        "evaluation",
        "recording",
        "highway",
        "attention_analysis",
        "safety",
    ):
        mod = __import__(f"{pkg.__name__}.{module}", fromlist=[name])
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AssertionError(f"no checker {name} in pamerge.exercises")


def solve(cells: list[dict]) -> list[dict]:
    """The notebook's cells with every stub replaced by its reference solution and every check
    asserting that it passes."""
    stubs = [_source(c) for c in cells if _is_exercise(c)]
    rename = {  # solution name -> the notebook's name for it, for solutions that call each other
        name[3:]: name for src in stubs for name in re.findall(r"^def (my_\w+)\(", src, re.M)
    }
    out = []
    for cell in cells:
        cell = json.loads(json.dumps(cell))
        src = _source(cell)
        if _is_exercise(cell):
            defs = re.findall(r"^def (my_\w+)\(", src, re.M)
            if defs:
                code = []
                for name in defs:
                    text = inspect.getsource(getattr(solutions, name[3:]))
                    for sol, mine in rename.items():
                        text = re.sub(rf"\b{sol}\b", mine, text)
                    code.append(text)
                # the future import keeps the solutions' annotations (Tensor, Batch, ...) unevaluated
                src = "from __future__ import annotations\n\n" + "\n\n".join(code)
            else:
                targets = re.findall(r"^(my_\w+)\s*=\s*None", src, re.M)
                (tag,) = [t for t in cell["metadata"]["tags"] if t.startswith("solution:")]
                fn = getattr(solutions, tag.split(":", 1)[1])
                src = inspect.getsource(fn) + f"\n\n{', '.join(targets)} = {fn.__name__}()\n"
            cell["source"] = src
        elif cell["cell_type"] == "code" and CHECK.search(src):
            src = CHECK.sub(r"_fb = \1(\2)\nprint(_fb)\nassert _fb.passed, str(_fb)", src)
            cell["source"] = src
        out.append(cell)
    return out


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebook_does_not_give_the_answers_away(path):
    cells = _cells(path)
    checks = [c for c in cells if c["cell_type"] == "code" and CHECK.search(_source(c))]
    assert len(checks) >= sum(map(_is_exercise, cells)), "every exercise has its check cell"
    for cell in cells:
        src = _source(cell)
        if cell["cell_type"] == "code":
            assert "solutions" not in src, (
                f"{path.name}: a cell uses the reference solutions:\n{src}"
            )
    for cell in checks:
        src = _source(cell)
        assert src.startswith("# NBVAL_IGNORE_OUTPUT"), f"{path.name}: mark the check cell\n{src}"
        text = "".join("".join(o.get("text", "")) for o in cell["outputs"])
        name = CHECK.search(src).group(1)
        assert text.startswith("Not yet: ") and NOT_DONE in text, f"{path.name}, {name}: {text!r}"
        steps = _checker(name).steps
        assert steps not in text, f"{path.name}, {name}: the committed output shows the steps"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_notebook_solved_in_place_passes_nbval(path, tmp_path):
    nb = json.loads(path.read_text())
    nb["cells"] = solve(nb["cells"])
    solved = tmp_path / path.name
    solved.write_text(json.dumps(nb, indent=1))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--nbval",
            "--nbval-current-env",
            "--nbval-sanitize-with",
            str(NOTEBOOK_DIR / "nbval_sanitize.cfg"),
            str(solved),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-2000:]


def test_solving_replaces_every_stub_and_asserts_every_check():
    for path in NOTEBOOKS:
        cells = solve(_cells(path))
        for cell in cells:
            src = _source(cell)
            assert "raise NotImplementedError  # your code here" not in src, path.name
            assert not re.search(r"^my_\w+\s*=\s*None", src, re.M), path.name
        assert any("assert _fb.passed" in _source(c) for c in cells), path.name
