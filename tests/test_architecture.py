"""The import rules of docs/ARCHITECTURE.md, read from the sources (module-level imports)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "btd_qp"
PLUGINS = ROOT / "constraints"

#: The solve layers, innermost first: a module may import only from its own layer or below.
LAYERS: list[set[str]] = [
    {"btd_qp.exceptions", "btd_qp._validation", "btd_qp.options", "btd_qp._accel"},
    {"btd_qp.bernstein", "btd_qp.trajectory"},
    {"btd_qp.problem", "btd_qp.kkt", "btd_qp.operator"},
    {"btd_qp.plugin", "btd_qp.qp"},
    {
        "btd_qp.backends",
        "btd_qp.backends.base",
        "btd_qp.backends._patterns",
        "btd_qp.backends.kkt_",
        "btd_qp.backends.cvxpy_",
        "btd_qp.backends.qpsolvers_",
        "btd_qp.backends.direct",
        "btd_qp.backends.reduced",
    },
    {"btd_qp.answer", "btd_qp.solve", "btd_qp.compiled"},
]
CORE = set().union(*LAYERS)
#: What a constraint plugin may import from btd-qp (the public contract).
PLUGIN_API = {"btd_qp.plugin", "btd_qp.exceptions", "btd_qp.bernstein", "btd_qp.trajectory"}


def _module_name(path: Path, root: Path, package: str) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts]) if parts else package


def _imports(path: Path, module: str, *, lazy: bool = False) -> set[str]:
    """Modules imported at module level (not under ``if TYPE_CHECKING``); with ``lazy``, the
    imports inside functions too."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_package = path.name == "__init__.py"
    out: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If):
                test = ast.unparse(node.test)
                if "TYPE_CHECKING" not in test:
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
            elif lazy and isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                visit([n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))])
            elif isinstance(node, ast.Import):
                out.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = module.split(".")
                    base = base if is_package else base[:-1]
                    base = base[: len(base) - node.level + 1]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                out.add(stem)
                out.update(f"{stem}.{a.name}" for a in node.names)

    visit(tree.body)
    return out


def _graph(*, lazy: bool = False) -> dict[str, set[str]]:
    modules = {
        _module_name(p, PACKAGE, "btd_qp"): p
        for p in PACKAGE.rglob("*.py")
        if "constraints" not in p.relative_to(PACKAGE).parts
    }
    return {m: {i for i in _imports(p, m, lazy=lazy) if i in modules} for m, p in modules.items()}


GRAPH = _graph()
#: With the imports made inside functions: a cycle hidden in a lazy import is still a cycle.
FULL_GRAPH = _graph(lazy=True)


@pytest.mark.parametrize("module", sorted(CORE & set(GRAPH)))
def test_the_solve_layers_import_only_inward(module: str) -> None:
    level = next(i for i, layer in enumerate(LAYERS) if module in layer)
    allowed = set().union(*LAYERS[: level + 1])
    outward = sorted(i for i in GRAPH[module] if i not in allowed)
    assert not outward, f"{module} imports {outward}"


def test_no_import_cycles() -> None:
    """Between modules, lazy imports included (a package's ``__init__`` re-exporting its own
    modules aside)."""

    def edges(m: str) -> set[str]:
        return {i for i in FULL_GRAPH[m] if not m.startswith(i + ".")}

    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def strong(v: str) -> None:  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges(v):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in FULL_GRAPH:
        if v not in index:
            strong(v)
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("path", sorted(PLUGINS.glob("*.py")), ids=lambda p: p.name)
def test_plugins_use_only_the_public_plugin_api(path: Path) -> None:
    module = _module_name(path, PLUGINS, "btd_qp.constraints")
    # the imports inside functions count too: a lazy ``from btd_qp import _accel`` is as
    # private as a module-level one
    used = {i for i in _imports(path, module, lazy=True) if i.startswith("btd_qp.")}
    private = sorted(
        i
        for i in used
        if not i.startswith("btd_qp.constraints")
        and i not in PLUGIN_API
        and not any(i.startswith(api + ".") for api in PLUGIN_API)
    )
    assert not private, f"{path.name} imports {private}"
