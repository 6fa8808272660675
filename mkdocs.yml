# The course as a static web site: `make site` writes site/ (gitignored). It is built from the
# committed notebooks (their committed outputs: nothing is executed) and the Markdown pages.
# docs/site_hooks.py collects the pages from where they live in the repository (README.md, docs/,
# notebooks/) and builds the navigation, so a new notebook or docs page appears without an edit here.
site_name: pamerge — PA-QMIX for safe highway merging
site_description: A course and toolkit that implements "Partial Attention in Deep Reinforcement Learning for Safe Multi-Agent Control"
docs_dir: docs
site_dir: site
use_directory_urls: false      # pages open from the file system too (file:///.../site/index.html)
strict: true
theme:
  name: material
  font: false                  # the system fonts: nothing fetched from a font service
  features:
    - navigation.sections
    - toc.follow
    - content.code.copy
extra_css:
  - docs/extra.css
hooks:
  - docs/site_hooks.py
plugins:
  - search
  - mkdocs-jupyter:
      execute: false           # the committed outputs, never re-run
      include_source: true     # a download button per notebook
      cache: false             # no .cache/ folder in the repository
      ignore_h1_titles: true   # the navigation's titles come from docs/site_hooks.py
      # MathJax copied beside the pages by docs/site_hooks.py (from jupyter-server-mathjax): no CDN
      custom_mathjax_url: "../assets/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full,Safe,local/pamerge"
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  anchors: warn
  unrecognized_links: warn
