"""The API reference (docs/api, Sphinx + numpydoc) builds with warnings as errors.

Skipped only where the ``docs`` extra is missing; the ``test`` extra includes it, so CI
builds the reference on every run.
"""

from __future__ import annotations

import pkgutil
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_api_reference_builds_without_warnings_and_covers_the_public_api(tmp_path) -> None:
    pytest.importorskip("sphinx", reason="the docs extra is not installed")
    pytest.importorskip("numpydoc", reason="the docs extra is not installed")
    out = tmp_path / "html"
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
         "-d", str(tmp_path / "doctrees"), str(ROOT / "docs" / "api"), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # numpydoc reports unknown docstring sections as Python warnings, not Sphinx warnings
    assert "Warning" not in proc.stderr, proc.stderr

    import btd_qp
    import btd_qp.constraints
    import btd_qp.pfp
    import btd_qp.sim

    index = (out / "genindex.html").read_text()
    anchors = set(re.findall(r'href="[^"]*#([\w.]+)"', index))
    for module in (btd_qp, btd_qp.constraints, btd_qp.pfp, btd_qp.sim):
        public = [
            n
            for n in module.__all__
            if not n.startswith("_")
            and n != "exceptions"
            and not isinstance(getattr(module, n), types.GenericAlias)  # aliases: see conf.py
        ]
        missing = [n for n in public if not any(a.endswith("." + n) for a in anchors)]
        assert not missing, f"{module.__name__}: not in the API reference: {missing}"
    # every public module has its section (add new ones to docs/api/*.rst)
    modindex = (out / "py-modindex.html").read_text()
    documented = set(re.findall(r'<code class="xref">([\w.]+)</code>', modindex))
    public = [
        m.name
        for m in pkgutil.walk_packages(btd_qp.__path__, "btd_qp.")
        if not any(part.startswith("_") or part.endswith("_") for part in m.name.split("."))
        and m.name.rsplit(".", 1)[-1] not in ("cli", "demo", "montecarlo_cli")
    ]
    assert not sorted(set(public) - documented), "modules missing from docs/api/*.rst"
