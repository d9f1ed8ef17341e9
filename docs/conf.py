"""Sphinx configuration: the docs site, built from docs/*.md and the package's docstrings.

Build (warnings are errors): ``python -m sphinx -W --keep-going -b html docs docs/_build/html``
(``tests/test_docs_site.py`` builds it).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "mami-drake"
author = "the mami-drake developers"
extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "pydrake_system",
    "plain_docstrings",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "figures/*.md"]
myst_heading_anchors = 4
myst_enable_extensions = ["dollarmath"]
autodoc_member_order = "bysource"
autodoc_typehints = "none"
autodoc_inherit_docstrings = False
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
html_theme = "alabaster"
html_static_path = []
# Links from a page to a file of the repository outside docs/ (../CHANGELOG.md, a module's
# source) are links on the repository's web view, not documents of this site: MyST reports each
# as a missing cross-reference. They are the only warning let through; tests/test_docs_site.py
# checks that each such link names a file that exists.
suppress_warnings = ["myst.xref_missing"]
nitpicky = False
