"""The package's import graph: no circle anywhere, and no service importing another.

Every import counts, at module level or inside a function: a lazy import still ties two modules
together, and a circle of them is a module that cannot be read or tested on its own.
"""

from __future__ import annotations

import ast
from pathlib import Path

from colonypick.schemas.keys import SERVICES

ROOT = Path(__file__).resolve().parents[2]
# folder -> the module prefix it installs as (pyproject.toml's package-dir)
FOLDERS = {"colonypick": "colonypick", "schemas": "colonypick.schemas",
           "services": "colonypick.services"}


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for folder, prefix in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([prefix, *parts])] = path
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()

    def resolve(name: str) -> str | None:
        # `from a.b import c` may name a module a.b.c or a name inside a.b
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, path in modules.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [f"{node.module}.{a.name}" for a in node.names]
            for n in names:
                target = resolve(n)
                if target is not None and target != mod:
                    edges.add(target)
        graph[mod] = edges
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_graph_is_read_from_the_tree() -> None:
    graph = _graph()
    assert len(graph) > 80
    assert "colonypick.services.common.bus" in graph["colonypick.station"]


def test_no_module_imports_itself_back_through_others() -> None:
    assert _cycle(_graph()) is None, f"import circle: {' -> '.join(_cycle(_graph()) or [])}"


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_service_imports_another_service() -> None:
    # a service reaches another only over the bus; the shared framework is services/common
    for mod, edges in _graph().items():
        parts = mod.split(".")
        if parts[:2] != ["colonypick", "services"] or len(parts) < 3 or parts[2] == "common":
            continue
        for target in edges:
            tparts = target.split(".")
            if tparts[:2] == ["colonypick", "services"] and len(tparts) > 2:
                assert tparts[2] in (parts[2], "common"), f"{mod} imports {target}"


def test_services_holds_only_the_processes_and_their_framework() -> None:
    folders = {p.name for p in (ROOT / "services").iterdir()
               if p.is_dir() and (p / "__init__.py").exists()}
    assert folders == {*SERVICES, "common"}
    for name in SERVICES:
        assert (ROOT / "services" / name / "service.py").is_file(), name
