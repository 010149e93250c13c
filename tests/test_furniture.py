"""Project furniture a researcher checks first: version, licence, citation, changelog."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

import btd_qp
from btd_qp.cli import main

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_version_flag_prints_the_package_metadata_version(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    declared = PYPROJECT["project"]["version"]
    assert capsys.readouterr().out.strip() == f"btd-qp {declared}"
    # the three places a version lives agree: pyproject, the installed metadata, __version__
    assert metadata.version("btd-qp") == declared == btd_qp.__version__


def test_licence_file_is_the_declared_mit_licence() -> None:
    assert PYPROJECT["project"]["license"] == {"text": "MIT"}
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License")
    assert "WITHOUT WARRANTY OF ANY KIND" in text


def test_citation_file_cites_the_toolkit_and_the_paper() -> None:
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    # the fields the Citation File Format 1.2.0 requires
    for key in ("cff-version", "message", "title", "authors"):
        assert cff[key], key
    assert cff["cff-version"] == "1.2.0"
    assert cff["version"] == PYPROJECT["project"]["version"]
    assert cff["license"] == "MIT"
    (paper,) = cff["references"]
    assert paper["title"] == (
        "Real-time Bézier Trajectory Deformation for Potential Fields Planning Methods"
    )
    assert [a["family-names"] for a in paper["authors"]] == ["Hilario", "Montés", "Mora", "Falcó"]
    assert paper["year"] == 2011 and "IROS" in paper["collection-title"]


def test_changelog_has_an_unreleased_section_and_the_current_release() -> None:
    text = (ROOT / "CHANGELOG.md").read_text()
    headings = re.findall(r"^## \[([^\]]+)\]", text, re.M)
    assert headings[0] == "Unreleased"
    assert PYPROJECT["project"]["version"] in headings
