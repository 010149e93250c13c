"""``btd_qp.sim`` has no import cycles (issue 12), counting imports under TYPE_CHECKING too."""

from __future__ import annotations

import ast
from pathlib import Path

import btd_qp.sim

SIM = Path(btd_qp.sim.__file__).parent


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in SIM.glob("*.py"):
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                deps.add(node.module.split(".")[0])
        graph[path.stem] = deps
    return graph


def test_no_module_of_sim_reaches_itself_through_its_imports():
    graph = _graph()
    assert graph["loop"] >= {"metrics", "robot"}  # the edges the cycle used to close

    def reachable(start: str) -> set[str]:
        seen: set[str] = set()
        todo = list(graph.get(start, ()))
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(graph.get(m, ()))
        return seen

    assert [m for m in graph if m in reachable(m)] == []
    assert "loop" not in reachable("metrics")
