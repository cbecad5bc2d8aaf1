"""The package's imports have no circle: the registry sits above policies and learners, the checkpoints
module above the learners, and no module imports one that imports it back, at module level, inside a
function, or by a ``"cw_marl.module:function"`` string (the registry's lazy builders)."""

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cw_marl"
LAZY = re.compile(r"[\"'](cw_marl(?:\.\w+)+):\w+[\"']")


def modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        text = path.read_text()
        targets = [m.group(1) for m in LAZY.finditer(text)]
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                targets += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        # the package's __init__ re-exports lazily; an edge to it says nothing about layering
        graph[name] = {t for t in targets if t in mods and t not in (name, "cw_marl")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected group of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_circle():
    assert cycles(import_graph()) == []


def test_the_circle_finder_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]


def test_learners_and_policies_do_not_import_the_registry_or_the_checkpoints():
    graph = import_graph()
    low = [m for m in graph if m.startswith(("cw_marl.learners", "cw_marl.policies"))]
    assert low and all(not ({"cw_marl.registry", "cw_marl.checkpoints"} & graph[m]) for m in low)
