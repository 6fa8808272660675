"""`make site`: the course builds as a static web site from the committed notebooks and pages.

The build runs MkDocs (mkdocs-material + mkdocs-jupyter, from the ``dev`` extra) in ``--strict`` mode,
so a broken link between the Markdown pages fails here; the notebooks are converted with their
committed outputs, never executed. Skipped, with the reason, where the site packages are not installed.
"""

from __future__ import annotations

import html as html_lib
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

for module in ("mkdocs", "material", "mkdocs_jupyter"):
    pytest.importorskip(
        module,
        reason=f"{module} not installed: the site packages come with pip install -e '.[dev]'",
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def _notebooks() -> list[Path]:
    return sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def test_every_notebook_is_a_page_with_its_committed_outputs(site: Path) -> None:
    assert _notebooks()
    for nb in _notebooks():
        page = site / "notebooks" / f"{nb.stem}.html"
        assert page.is_file(), page
        html = page.read_text(encoding="utf-8")
        cells = json.loads(nb.read_text(encoding="utf-8"))["cells"]
        # the first line of the first committed stream output shows on the page, as committed
        streams = [
            "".join(o["text"]).strip().splitlines()[0]
            for c in cells
            if c["cell_type"] == "code"
            for o in c.get("outputs", [])
            if o.get("output_type") == "stream" and "".join(o["text"]).strip()
        ]
        if streams:
            first = re.sub(r"\s+", " ", streams[0]).strip()[:40]
            text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", "", html))
            assert first in html_lib.unescape(text), (nb.name, first)
        # the committed figures are embedded, nothing is recomputed
        n_png = sum(
            "image/png" in o.get("data", {})
            for c in cells
            if c["cell_type"] == "code"
            for o in c.get("outputs", [])
        )
        assert html.count("data:image/png;base64,") >= n_png, nb.name


def test_home_course_map_and_pages(site: Path) -> None:
    home = (site / "index.html").read_text(encoding="utf-8")
    assert "arXiv" in home and "2603.21810" in home
    assert "notebooks/README.html" in home or "notebooks/index.html" in home
    course_map = site / "notebooks" / "index.html"
    assert course_map.is_file()
    text = course_map.read_text(encoding="utf-8")
    for nb in _notebooks():
        assert f"{nb.stem}.html" in text or nb.name in text, nb.name
    for page in (REPO / "docs").glob("*.md"):
        assert (site / "docs" / f"{page.stem}.html").is_file(), page.name
    # the media the pages show are copied beside them
    assert (site / "notebooks" / "media" / "small_seeds.png").is_file()


def test_pages_fetch_no_fonts(site: Path) -> None:
    """theme.font is off: the pages use the system fonts and load nothing from a font service."""
    for page in site.rglob("*.html"):
        assert "fonts.googleapis" not in page.read_text(encoding="utf-8"), page


def test_notebook_pages_typeset_their_tex_without_a_cdn(site: Path) -> None:
    """The notebooks' equations are typeset by a MathJax copied beside the pages, not fetched."""
    for nb in _notebooks():
        html = (site / "notebooks" / f"{nb.stem}.html").read_text(encoding="utf-8")
        assert '<script src="../assets/mathjax/MathJax.js?config=' in html, nb.name
        assert not re.search(r"https?://[^\"'\s]*mathjax", html, re.I), nb.name
    if importlib.util.find_spec("jupyter_server_mathjax") is None:
        pytest.skip("jupyter-server-mathjax not installed: the pages show their TeX as text")
    mathjax = site / "assets" / "mathjax"
    assert (mathjax / "MathJax.js").is_file()
    assert (mathjax / "config" / "TeX-AMS-MML_HTMLorMML-full.js").is_file()
    assert (mathjax / "config" / "local" / "pamerge.js").is_file()
    assert (mathjax / "jax" / "output" / "HTML-CSS" / "fonts" / "STIX-Web").is_dir()
    assert any((mathjax / "fonts" / "HTML-CSS" / "STIX-Web" / "woff").rglob("*.woff"))
