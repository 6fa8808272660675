"""MkDocs hooks for `make site`: the pages are read from where they live in the repository.

The site mirrors the repository's paths (README.md is the home page, docs/results.md is
docs/results.html, notebooks/06_evaluation.ipynb is notebooks/06_evaluation.html), so every relative
link that works on the repository's own pages works on the site too. The navigation is built here
from what exists: a notebook or a docs page added later appears without editing mkdocs.yml.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import re
import shutil
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

REPO = Path(__file__).resolve().parent.parent

# Markdown pages outside docs/ that the site shows (the home page and the READMEs the pages link to).
EXTRA_PAGES = (
    "README.md",
    "notebooks/README.md",
    "pamerge/pretrained/README.md",
    "sumo_nets/merge/README.md",
)
# Order of the docs pages in the navigation; pages not named here follow, alphabetically.
DOCS_ORDER = (
    "course.md",
    "results.md",
    "definitions.md",
    "training.md",
    "highway-env.md",
    "attention.md",
    "performance.md",
    "cli.md",
    "torchrl.md",
)
MEDIA = ("*.png", "*.gif", "*.svg", "*.jpg")
# MathJax 2.7 for the notebooks' TeX, copied from the jupyter-server-mathjax package (the dev extra) so
# the pages typeset their equations with no CDN and no network; mkdocs.yml's custom_mathjax_url points
# the notebook pages (all in notebooks/) at MATHJAX_DIR. Only what TeX input and HTML-CSS output with
# the STIX-Web fonts need is copied (about 2.5 MB of the package's 12).
MATHJAX_DIR = "assets/mathjax"
MATHJAX_PARTS = (
    "LICENSE",
    "MathJax.js",
    "config",
    "extensions",
    "jax/input",
    "jax/element",
    "jax/output/HTML-CSS",
    "fonts/HTML-CSS/STIX-Web",
)
MATHJAX_SKIP = ("a11y",)  # the accessibility explorer: 3.7 MB, loaded only on request
# Loaded after the page's own MathJax configuration (custom_mathjax_url's config=...,local/pamerge):
# the package ships the STIX-Web web fonts only, so HTML-CSS is told to use them and nothing else.
MATHJAX_LOCAL_CONFIG = """MathJax.Hub.Config({
  "HTML-CSS": {availableFonts: [], preferredFont: null, webFont: "STIX-Web", imageFont: null}
});
MathJax.Ajax.loadComplete("[MathJax]/config/local/pamerge.js");
"""
log = logging.getLogger("mkdocs.hooks.site")
STYLES = ("docs/extra.css",)  # mkdocs.yml's extra_css


def _notebooks() -> list[str]:
    return sorted(
        p.relative_to(REPO).as_posix() for p in (REPO / "notebooks").glob("[0-9][0-9]_*.ipynb")
    )


def _docs() -> list[str]:
    found = {p.name for p in (REPO / "docs").glob("*.md")}
    ordered = [n for n in DOCS_ORDER if n in found] + sorted(found - set(DOCS_ORDER))
    return [f"docs/{n}" for n in ordered]


def _title(path: str) -> str:
    """The first Markdown heading of a page (the navigation's label)."""
    for line in (REPO / path).read_text(encoding="utf-8").splitlines():
        m = re.match(r"#\s+(.*)", line)
        if m:
            return re.sub(r"[`*]", "", m.group(1)).strip()
    return Path(path).stem


def _nb_title(path: str) -> str:
    """The notebook's first heading, its TeX made plain for the navigation ("$r(t)$" -> "r(t)")."""
    for cell in json.loads((REPO / path).read_text(encoding="utf-8"))["cells"]:
        if cell["cell_type"] == "markdown":
            m = re.match(r"#\s+(.*)", "".join(cell["source"]).strip())
            if m:
                return re.sub(r"[$`*]|\\(?=[a-zA-Z])", "", m.group(1)).strip()
    number, _, rest = Path(path).stem.partition("_")  # 06_evaluation -> "06 · evaluation"
    return f"{number} · {rest.replace('_', ' ')}"


def on_config(config):
    config.nav = [
        {"Home": "README.md"},
        {
            "The course": [{"Course map": "notebooks/README.md"}]
            + [{_nb_title(p): p} for p in _notebooks()]
        },
        {
            "Results and reference": [{_title(p): p} for p in _docs()]
            + [
                {"Shipped runs": "pamerge/pretrained/README.md"},
                {"The SUMO network": "sumo_nets/merge/README.md"},
            ]
        },
    ]
    return config


@event_priority(100)  # before mkdocs-jupyter's on_files, which turns the .ipynb files into pages
def on_files(files: Files, config) -> Files:
    """Replace what MkDocs found in docs/ by the repository's pages; keep the theme's own files."""
    docs_dir = Path(config.docs_dir).resolve()
    kept = [
        f
        for f in files
        if f.abs_src_path is None or docs_dir not in Path(f.abs_src_path).resolve().parents
    ]
    paths = list(EXTRA_PAGES) + _docs() + _notebooks() + list(STYLES)
    for pattern in MEDIA:
        paths += sorted(
            p.relative_to(REPO).as_posix() for p in (REPO / "notebooks" / "media").glob(pattern)
        )
    site = [
        File(
            p,
            src_dir=str(REPO),
            dest_dir=config.site_dir,
            use_directory_urls=config.use_directory_urls,
        )
        for p in paths
    ]
    return Files(kept + site)


def mathjax_source() -> Path | None:
    """The MathJax files of the installed jupyter-server-mathjax package, or None."""
    spec = importlib.util.find_spec("jupyter_server_mathjax")
    if spec is None or spec.origin is None:
        return None
    static = Path(spec.origin).parent / "static"
    return static if (static / "MathJax.js").is_file() else None


def on_post_build(config) -> None:
    """Copy MathJax beside the pages, so the notebooks' equations render offline."""
    src = mathjax_source()
    if src is None:
        log.info(
            "jupyter-server-mathjax is not installed: the notebook pages show their TeX as text"
        )
        return
    dest = Path(config.site_dir) / MATHJAX_DIR
    for part in MATHJAX_PARTS:
        if (src / part).is_dir():
            shutil.copytree(
                src / part,
                dest / part,
                dirs_exist_ok=True,
                ignore=shutil.ignore_patterns(*MATHJAX_SKIP),
            )
        else:
            (dest / part).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / part, dest / part)
    (dest / "config" / "local").mkdir(parents=True, exist_ok=True)
    (dest / "config" / "local" / "pamerge.js").write_text(MATHJAX_LOCAL_CONFIG, encoding="utf-8")
