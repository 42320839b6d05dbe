"""The vision pipeline's modules import one another without a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import colonypick.services.vision as vision

PREFIX = "colonypick.services.vision."


def _imports(path: Path) -> set[str]:
    """Sibling modules a file imports, at module level or inside functions."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module.startswith(PREFIX):
                out.add(node.module[len(PREFIX):].split(".")[0])
            elif node.module == PREFIX[:-1]:
                out.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name[len(PREFIX):].split(".")[0] for a in node.names
                       if a.name.startswith(PREFIX))
    return out


def test_no_module_of_the_vision_pipeline_imports_itself_back() -> None:
    folder = Path(vision.__file__).parent
    graph = {p.stem: _imports(p) for p in folder.glob("*.py")}
    assert {"preprocess", "runtime", "dish", "split", "measure", "picks"} <= set(graph)
    # the stages the Segmenter composes, and quantize no longer imported by the runtime
    assert {"preprocess", "runtime", "dish", "postprocess"} <= graph["inference"]
    assert "quantize" not in graph["runtime"] | graph["inference"]

    def cycle_from(node: str, path: list[str]) -> list[str] | None:
        for nxt in sorted(graph.get(node, ())):
            if nxt in path:
                return [*path[path.index(nxt):], nxt]
            found = cycle_from(nxt, [*path, nxt])
            if found:
                return found
        return None

    for start in graph:
        assert cycle_from(start, [start]) is None, f"import circle: {cycle_from(start, [start])}"
