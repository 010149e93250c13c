"""The project's promises about itself: README commands, CI script, packaging."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "README must start with a bash block of the two commands"
    return [line.split("#")[0].strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_starts_with_the_two_commands() -> None:
    first_lines = (ROOT / "README.md").read_text().splitlines()[:6]
    assert any("btd-qp demo" in line for line in first_lines)
    assert any("pytest" in line for line in first_lines)
    demo, tests = _readme_commands()[:2]
    assert demo.startswith("pip install") and demo.endswith("btd-qp demo")
    assert tests.startswith("pip install") and "pytest" in tests


def test_ci_runs_exactly_the_readme_test_command() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    test_command = _readme_commands()[1]
    assert test_command in ci.splitlines()


def test_console_script_and_entry_points_are_declared() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["btd-qp"] == "btd_qp.cli:main"
    eps = meta["project"]["entry-points"]["btd_qp.constraints"]
    import btd_qp.constraints as constraints

    for name, target in eps.items():
        module, attr = target.split(":")
        assert module == "btd_qp.constraints"
        assert hasattr(constraints, attr), f"entry point {name} -> {target} does not resolve"


def test_package_is_typed() -> None:
    assert (ROOT / "btd_qp" / "py.typed").exists()
    assert (ROOT / "constraints" / "py.typed").exists()


def test_notebooks_and_their_percent_scripts_agree() -> None:
    """Every notebook is paired with a Jupytext percent script holding the same cells."""
    jupytext = __import__("pytest").importorskip("jupytext")
    notebooks = sorted((ROOT / "notebooks").glob("[0-9]*.ipynb"))
    scripts = sorted((ROOT / "notebooks").glob("[0-9]*.py"))
    assert notebooks, "no notebooks found"
    assert [p.stem for p in notebooks] == [p.stem for p in scripts], "unpaired notebook"
    for nb_path, py_path in zip(notebooks, scripts, strict=True):
        stored = jupytext.read(nb_path)
        script = jupytext.read(py_path)
        got = [(c.cell_type, c.source.strip()) for c in stored.cells]
        want = [(c.cell_type, c.source.strip()) for c in script.cells]
        assert got == want, f"{nb_path.name} differs from {py_path.name}: run jupytext --sync"
        assert all(not c.get("outputs") for c in stored.cells if c.cell_type == "code"), (
            f"{nb_path.name} is stored with outputs"
        )
