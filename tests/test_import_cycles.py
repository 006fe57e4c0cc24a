"""No module of the package imports one that imports it back, at the top or inside a function.

A cycle works until someone moves an import or calls things in another order; read from the source (``ast``), so a
lazy import inside a function counts like a top-level one.
"""

import ast
from pathlib import Path

import omnisat_train

ROOT = Path(omnisat_train.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.with_suffix("").relative_to(ROOT.parent).parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (``from pkg import name`` resolves to ``pkg.name`` if a module)."""
    modules = _modules()

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for mod, path in modules.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps |= {known(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                deps |= {known(f"{base}.{a.name}") or known(base) for a in node.names}
        graph[mod] = {d for d in deps if d and d != mod}
    return graph


def _cycle_from(start: str, graph: dict[str, set[str]]) -> list[str] | None:
    """A path start -> ... -> start, if any (depth-first)."""
    stack, seen = [(start, [start])], set()
    while stack:
        node, path = stack.pop()
        for nxt in sorted(graph[node]):
            if nxt == start:
                return [*path, start]
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, [*path, nxt]))
    return None


def test_the_graph_sees_lazy_and_relative_imports_and_finds_cycles():
    graph = _import_graph()
    assert "omnisat_train.tokenizer.fit" in graph["omnisat_train.tokenizer.omnisat"]  # relative, top level
    assert "omnisat_train.episodes.npz" in graph["omnisat_train.cli.dataset"]  # inside a function
    assert "omnisat_train.tokenizer.registry" in graph["omnisat_train.training.data"]
    assert _cycle_from("a", {"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle_from("a", {"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    graph = _import_graph()
    cycles = {" -> ".join(c) for m in graph if (c := _cycle_from(m, graph))}
    assert not cycles, "import cycles:\n" + "\n".join(sorted(cycles))
