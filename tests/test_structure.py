"""The package's shape: layers that import one way, no import cycles, modules that fit in a read, a trainer whose
``train()`` reads in a screen, and no references to files outside a user's checkout."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "omnisat_train"
#: The data flow, lowest first: a module may import its own layer and the layers below it, never above.
LAYERS = {
    "atomic": 0,
    "tokenizer": 1,
    "episodes": 1,
    "core": 2,
    "data": 3,
    "training": 4,
    "smoke": 5,
    "policy": 5,
    "serving": 6,
    "sim": 6,
    "cli": 7,
}
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(ROOT).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports() -> dict[str, set[str]]:
    """Every ``omnisat_train`` module each module imports, at module level or inside functions."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: resolve against this module's package
                    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                    base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t not in (name, "omnisat_train"):
                    graph[name].add(t)
    return graph


def test_no_import_cycles():
    graph = _imports()
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            assert state.get(n) != 1, "import cycle: " + " -> ".join([*stack[stack.index(n) :], n])
            if n not in state:
                visit(n, [*stack, n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_layers_import_downward_only():
    def layer(module: str) -> int:
        return LAYERS[module.split(".")[1]]

    upward = [f"{m} -> {n}" for m, deps in _imports().items() if m != "omnisat_train" for n in deps
              if layer(n) > layer(m)]  # fmt: skip
    assert not upward


def test_modules_fit_in_a_read():
    long = {
        str(p.relative_to(ROOT)): n
        for p in PKG.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_the_training_loop_reads_in_a_screen():
    from omnisat_train.training.trainer import Trainer

    lines = inspect.getsource(Trainer.train).splitlines()
    assert len(lines) <= 40, len(lines)


def test_no_references_outside_a_users_checkout():
    """Comments and docstrings state facts; they do not send a user to notes only the developers have."""
    bad = re.compile(r"\.\./shared|shared/notes|\bissue \d+\b", re.IGNORECASE)
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in PKG.rglob("*.py") for i, line in enumerate(p.read_text().splitlines(), 1)
            if bad.search(line)]  # fmt: skip
    assert not hits
