"""The import graph reads as the data flow: the bpy-free core and io load neither bpy nor torch, no add-on
module imports the training side (models/, exporter/, tools/), and no two project modules import each other
(directly or round a longer circle), counting imports inside functions too."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("motionrefit_addon", "models", "exporter", "tools")


def test_core_and_io_load_neither_bpy_nor_torch():
    code = ("import importlib, pkgutil, sys\n"
            "import motionrefit_addon.core as core, motionrefit_addon.io as io\n"
            "names = [m.name for pkg in (core, io) for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.')]\n"
            "for name in names:\n"
            "    importlib.import_module(name)\n"
            "print(len(names), sorted(m for m in ('bpy', 'torch', 'models', 'exporter') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True).stdout
    count, loaded = out.split(" ", 1)
    assert int(count) >= 20 and loaded.strip() == "[]"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Project modules ``path`` imports anywhere in it (relative imports resolved; ``from X import y`` counts
    ``X.y`` when that is a module, else ``X``)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)
    return {m for m in found if m.split(".")[0] in PACKAGES}


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")]
    modules = {_module_name(p): p for p in files}
    graph = {}
    for mod, path in modules.items():
        # an import of a package's submodule also runs the package's __init__: that is not an edge back
        deps = {d for d in _imports(path) if d in modules and d != mod and not mod.startswith(d + ".")}
        graph[mod] = deps
    return graph


def test_no_add_on_module_imports_the_training_side():
    graph = _graph()
    offenders = {m: sorted(d for d in deps if not d.startswith("motionrefit_addon"))
                 for m, deps in graph.items() if m.startswith("motionrefit_addon")}
    assert {m: d for m, d in offenders.items() if d} == {}


def test_no_import_circles():
    graph = _graph()
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):                                   # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert cycles == []
