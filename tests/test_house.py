"""The house (docs/guide.md, "Map of the house"): imports run one way, with no cycle.

Every import of a package module counts, wherever it stands (module level, inside a function,
under ``TYPE_CHECKING``). The layers are those of the map; within a layer, modules may import
each other as long as there is no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "clfgmr"

#: Lowest layer first. A module may import modules of its own layer or of lower ones.
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"errors", "_sym", "_checks", "_typing", "_version", "_files", "_integrity", "_threads", "_jit", "state", "data",
               "result"}),
    frozenset({"demos", "gmr", "clf", "warp"}),
    frozenset({"field", "modulation", "integrate", "terms"}),
    frozenset({"model"}),
    frozenset({"fit"}),
    frozenset({"modelfile", "_records", "metrics", "simulate", "codegen", "_csource", "_cgated", "plot", "certify", "estimator",
               "selection", "zones"}),
    frozenset({"vessel"}),
    frozenset({"cli"}),
    frozenset({"__init__", "__main__"}),  # the package front and `python -m clfgmr`
)


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = PACKAGE) -> tuple[dict[str, set[str]], dict[str, list[tuple[str, int]]]]:
    """Edges between the package's modules, and the imports of package modules that stand
    inside a function (module -> [(imported, line)])."""
    modules = {_module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    nested: dict[str, list[tuple[str, int]]] = {m: [] for m in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        in_function: set[int] = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                in_function.update(id(n) for n in ast.walk(node) if n is not node)
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = base[: len(base) - (node.level - 1)]
                    target = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
                targets = subs + ([target] if len(subs) < len(node.names) and target in modules else [])
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name in modules]
            for t in targets:
                if t != name:
                    graph[name].add(t)
                    if id(node) in in_function:
                        nested[name].append((t, node.lineno))
    return graph, nested


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path ``[a, b, ..., a]``, or None (iterative DFS)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    for start in sorted(graph):
        if state.get(start):
            continue
        stack: list[tuple[str, list[str]]] = [(start, sorted(graph[start]))]
        path = [start]
        state[start] = 1
        while stack:
            node, todo = stack[-1]
            if not todo:
                state[node] = 2
                stack.pop()
                path.pop()
                continue
            nxt = todo.pop()
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append((nxt, sorted(graph.get(nxt, ()))))
    return None


def _layer(module: str) -> int:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else "__init__"
    for i, layer in enumerate(LAYERS):
        if top in layer:
            return i
    raise AssertionError(f"{module} is in no layer of the map: add it to docs/guide.md and LAYERS")


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"a2"}, "a2": {"a2x"}, "a2x": {"a2"}}) == ["a2", "a2x", "a2"]


def test_the_graph_sees_imports_in_functions_and_relative_ones(tmp_path):
    pkg = tmp_path / "clfgmr"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("from . import b\n")
    (pkg / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..a import f\n")
    graph, nested = import_graph(pkg)
    assert graph["clfgmr.a"] == {"clfgmr.sub.b"} and nested["clfgmr.a"] == [("clfgmr.sub.b", 2)]
    assert graph["clfgmr.sub.b"] == {"clfgmr.a"} and graph["clfgmr.sub"] == {"clfgmr.sub.b"}
    assert find_cycle(graph) == ["clfgmr.a", "clfgmr.sub.b", "clfgmr.a"]


def test_no_import_cycle():
    graph, _ = import_graph()
    assert len(graph) > 30  # the whole package was read
    assert find_cycle(graph) is None


def test_imports_run_down_the_layers():
    graph, _ = import_graph()
    upward = [(a, b) for a, targets in graph.items() for b in targets if _layer(b) > _layer(a)]
    assert not upward, f"imports against the arrows of the house: {upward}"


def test_nothing_imports_the_cli():
    graph, _ = import_graph()
    importers = {a for a, targets in graph.items() if any(t == "clfgmr.cli" or t.startswith("clfgmr.cli.")
                                                          for t in targets)}
    assert "clfgmr.__main__" in importers
    assert importers <= {m for m in graph if m.startswith("clfgmr.cli")} | {"clfgmr.__main__"}


def test_no_function_imports_a_package_module():
    _, nested = import_graph()
    found = {m: lines for m, lines in nested.items() if lines}
    assert not found, f"imports of package modules inside functions (move them to the top): {found}"
