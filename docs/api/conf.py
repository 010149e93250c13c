"""Sphinx configuration of the btd-qp API reference (built from the docstrings).

Build: ``python -m sphinx -W --keep-going -b html docs/api docs/api/_build`` (warnings are
errors; ``tests/test_docs.py`` runs the same build into a temporary folder).
"""

from __future__ import annotations

import sys
import types
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # document this checkout, installed or not

import btd_qp  # noqa: E402

project = "btd-qp"
author = "btd-qp developers"
copyright = "2026, btd-qp developers"
release = version = btd_qp.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
]
# NumPy-style docstrings throughout (shapes, units, the paper's equation numbers).
numpydoc_show_class_members = False  # autodoc lists the members; no autosummary tables
numpydoc_xref_param_type = False  # "ndarray, shape (m, 2) [m]" stays text, not a broken link
numpydoc_class_members_toctree = False
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the docstrings state types with shapes and units
autodoc_mock_imports = ["irsim"]  # the optional simulator: document btd_qp.irsim without it
add_module_names = False
python_use_unqualified_type_names = True
nitpicky = False

templates_path: list[str] = []
exclude_patterns = ["_build"]
html_theme = "alabaster"
html_theme_options = {"description": "Bézier Trajectory Deformation as convex optimisation"}
html_static_path: list[str] = []


def _skip_type_aliases(app, what, name, obj, skip, options):
    """Leave out aliases such as ``Room = tuple[float, ...]``: autodoc cannot format them."""
    if isinstance(obj, types.GenericAlias | typing._GenericAlias):  # type: ignore[attr-defined]
        return True
    return None


def setup(app):
    app.connect("autodoc-skip-member", _skip_type_aliases)
