"""Sphinx configuration of the sb3-mbrl documentation (``sphinx-build -W -b html docs docs/_build/html``)."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

with open(os.path.join(os.path.dirname(__file__), "..", "sb3_mbrl", "version.txt")) as file_handler:
    release = file_handler.read().strip()

project = "sb3-mbrl"
author = "sb3-mbrl developers"
copyright = "2026, sb3-mbrl developers"  # noqa: A001
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
master_doc = "index"
exclude_patterns = ["_build"]
myst_heading_anchors = 3
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
autoclass_content = "class"
# inherited docstrings are Gymnasium's and SB3's (their own sites document them, in their own markup)
autodoc_inherit_docstrings = False
# the pages link to files of the repository (scripts, results) that are not part of the site
suppress_warnings = ["myst.xref_missing"]
nitpicky = False

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-mbrl {release}"
