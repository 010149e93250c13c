"""The README's Python examples run as written (they are the first code users copy)."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_python_blocks_run_in_order() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    assert len(blocks) >= 3
    import numpy as np

    namespace: dict[str, object] = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    # the quick start's deformation passes through its targets
    res = namespace["res"]
    np.testing.assert_allclose(
        res.trajectory(namespace["target_times"]), namespace["targets"], atol=1e-9
    )
    for block in blocks[1:]:
        exec(compile(block, "README.md", "exec"), namespace)
    # the plugin example: the true curvature respects the bound
    assert namespace["CurvatureBound"](0.5).violation(namespace["res"].trajectory) <= 1e-9
    # the CompiledDeformation example: compiled once, re-solved to the same optimum as a
    # fresh solve (interior-point tolerance), and the answer respects its plugins
    fast, out, afresh = namespace["fast"], namespace["out"], namespace["afresh"]
    assert fast.compilations == 1
    assert out.status == "optimal"
    np.testing.assert_allclose(out.displacements, afresh.displacements, rtol=0, atol=1e-6)
    for plugin in namespace["plugins"]:
        assert plugin.violation(out.trajectory) <= 1e-6
