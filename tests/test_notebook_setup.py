"""Every notebook's setup cell writes into a temporary folder that is gone when the kernel stops."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "notebooks").glob("[0-9]*.py"))


def _setup_cell(script: Path) -> str:
    """The first code cell of a Jupytext percent script."""
    cells = script.read_text().split("\n# %%")
    code = [c for c in cells[1:] if not c.startswith(" [markdown]")]
    return code[0].split("\n", 1)[1]


def test_setup_cells_leave_no_temporary_folder(tmp_path: Path) -> None:
    # Every setup cell in one interpreter (as one kernel each would run them), each one's
    # folder kept alive until the interpreter exits, then checked to be gone.
    probe = ["kept, folders = [], []"]
    for script in SCRIPTS:
        probe += [
            _setup_cell(script),
            f"(OUT / 'probe.txt').write_text({script.name!r})",
            "kept.append(_OUT); folders.append(str(OUT))",
        ]
    probe.append("print('\\n'.join(folders))")
    env = {"MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp_path), "PATH": ""}
    proc = subprocess.run(
        [sys.executable, "-c", "\n".join(probe)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    folders = [Path(line) for line in proc.stdout.strip().splitlines()[-len(SCRIPTS) :]]
    assert len(SCRIPTS) >= 5 and len(set(folders)) == len(SCRIPTS)
    assert all(f.parent == tmp_path for f in folders)  # temporary folders, one per notebook
    assert not any(f.exists() for f in folders), "a notebook left its folder behind"
    assert list(tmp_path.iterdir()) == []
