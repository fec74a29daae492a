"""Sphinx configuration of the slmpc documentation.

Build: ``pip install -e ".[docs]" && python -m sphinx -W -b html docs docs/_build/html``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# small matrices: a threaded BLAS only slows the gallery down; figures without a screen
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MUJOCO_GL", "egl")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

import slmpc  # noqa: E402

project = "slmpc"
author = "the slmpc authors"
copyright = "the slmpc authors, BSD-3-Clause"
release = version = slmpc.__version__

extensions = [
    "sphinx.ext.autodoc",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "slmpc_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "auto_examples/*.ipynb", "auto_examples/*.py",
                    "auto_examples/*.zip", "auto_examples/*.json", "auto_examples/*.md5",
                    "gallery", "user/generated", "reproduction/report.html"]
templates_path = []

# -- every reference must resolve ------------------------------------------------------------------
# every cross-reference must resolve (a stale name in a docstring fails the build); a name
# that is re-exported resolves to its home through slmpc_docs.resolve_alias.
nitpicky = True
nitpick_ignore_regex = [
    # base classes autodoc lists: the standard library's (no intersphinx offline) and
    # private mixins of slmpc
    ("py:class", r"(abc|enum|typing|collections|dataclasses)\..*"),
    ("py:class", r"slmpc(\.\w+)*\._\w+(\.\w+)*"),
    # types named in numpydoc "Parameters" / "Returns" lines and signatures outside slmpc:
    # there is no intersphinx (the build runs offline), so these are plain text
    ("py:.*", r"(numpy|np|scipy|matplotlib|optuna|dask|distributed|mujoco|pinocchio|casadi|pandas|typer|rich)"
              r"(\..*)?"),
]

# -- autodoc and numpydoc ----------------------------------------------------------------------------
autodoc_typehints = "none"          # types are in the numpydoc sections, with their dimensions
autodoc_member_order = "bysource"
autodoc_class_signature = "mixed"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks = set()

# -- Markdown (the errata page and the reproduction report) -----------------------------------------
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3

# -- gallery: every script runs at build time ----------------------------------------------------------
sphinx_gallery_conf = {
    "examples_dirs": "gallery",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r".*\.py",
    "abort_on_example_error": True,
    "image_scrapers": ("matplotlib",),
    "remove_config_comments": True,
    "download_all_examples": False,
    "reference_url": {},
    "show_memory": False,
    "write_computation_times": False,
}

# -- HTML ---------------------------------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"slmpc {release}"
html_static_path = []
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "navbar_align": "left",
    "footer_start": ["copyright"],
    "footer_end": ["sphinx-version"],
}
html_show_sourcelink = False
