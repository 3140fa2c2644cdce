"""The package's shape: no import cycles, no function-local imports of its own modules, and
each layer importing only the layers below it (DESIGN.md): the jitted core (the modules at
the top of `artjax/`, `methods/`, `nn/`) < the host side (`run/`) < the reproduction
(`paper/`) < the CLI."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.artjax.helpers import child_env

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "artjax"

# The layer of each subpackage; a module at the top of `artjax/` is core (0), but the CLI.
LAYERS = {"methods": 0, "nn": 0, "run": 1, "paper": 2}
CLI_LAYER = 3


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    found = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    assert len(found) > 30, found  # the walk found the package
    return found


def layer(name: str) -> int:
    parts = name.split(".")
    if name in ("artjax.cli", "artjax.__main__"):
        return CLI_LAYER
    return LAYERS.get(parts[1], 0) if len(parts) > 2 or parts[-1] in LAYERS else 0


def imports(path: Path, known: set[str]) -> list[tuple[str, bool, int]]:
    """`(module, local, line)` for every import of an artjax module in `path`; `local`:
    inside a function or class. `from artjax.x import y` counts as `artjax.x.y` when that is
    a module, else as `artjax.x`."""
    out = []
    tree = ast.parse(path.read_text())
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}

    def is_local(node) -> bool:
        while node in parents:
            node = parents[node]
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                return True
        return False

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known
                     else node.module for a in node.names]
        else:
            continue
        for n in names:
            if n.split(".")[0] in ("artjax", "envs"):
                out.append((n, is_local(node), node.lineno))
    return out


def test_a_module_imports_its_own_package_only_at_the_top():
    known = set(modules())
    local = [f"{module_name(p)}:{line} imports {m}" for name, p in modules().items()
             for m, is_local, line in imports(p, known) if is_local]
    assert not local, local


def test_no_import_cycles_and_each_layer_imports_only_those_below():
    known = set(modules())
    graph = {name: {m for m, _, _ in imports(p, known) if m in known and m != name}
             for name, p in modules().items()}
    upward = [f"{a} (layer {layer(a)}) imports {b} (layer {layer(b)})"
              for a, deps in graph.items() for b in deps
              if layer(b) > layer(a) and b != "artjax"]
    assert not upward, upward
    # a package's __init__ importing its own modules is not a cycle through them
    edges = {a: {b for b in deps if not a.startswith(b + ".")} for a, deps in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles
    assert "artjax.run.runner" in graph["artjax.run.teachers"]  # the graph has its edges


FIRST_IMPORTS = r"""
import importlib, sys
failed = []
for name in sys.argv[1:]:
    for m in [m for m in sys.modules if m == "artjax" or m.startswith("artjax.")]:
        del sys.modules[m]
    try:
        importlib.import_module(name)
    except Exception as e:
        failed.append(f"{name}: {type(e).__name__}: {e}")
print("\n".join(failed) or "ok")
"""


@pytest.mark.timeout(300)
def test_every_module_imports_first_in_a_fresh_package():
    """Each module imported before any other of the package (a cycle fails here)."""
    names = sorted(n for n in modules() if n != "artjax.__main__")
    res = subprocess.run([sys.executable, "-c", FIRST_IMPORTS, *names], capture_output=True,
                         text=True, cwd=ROOT, env=child_env(), timeout=280)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip() == "ok", res.stdout
