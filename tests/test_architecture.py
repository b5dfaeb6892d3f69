"""The package's shape: no import circle, and the layers import downwards only.

Imports are read from the source (every ``import`` statement, at the top of a module or inside
a function: a circle through a function-level import is still a circle a reader must follow).
"""

from __future__ import annotations

import ast
from pathlib import Path

import mvs_cli

ROOT = Path(mvs_cli.__file__).parent

ABOVE_PIPELINE = ("mvs_cli.cli", "mvs_cli.batch", "mvs_cli.report", "mvs_cli.eval")
"""What may use the pipeline's runner and summary: the commands and what they report."""


def _modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> file, of every module of the package at ``root``."""
    out = {}
    for path in root.rglob("*.py"):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module ``name`` is, or is in (``mvs_cli.io.ply.read`` -> ``mvs_cli.io.ply``)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(modules: dict[str, Path] | None = None) -> dict[str, set[str]]:
    """Module -> the mvs_cli modules it imports."""
    modules = modules or _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*parts, base] if base else parts)
                # `from pkg import module` imports the module; `from module import name`, it
                targets = [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                found = _resolve(t, modules)
                if found is not None and found != name:
                    edges.add(found)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_walk_finds_a_circle_and_reads_relative_and_function_level_imports(tmp_path):
    pkg = tmp_path / "mvs_cli"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from mvs_cli.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from .c import x\n")
    (pkg / "sub" / "c.py").write_text("import mvs_cli.a\nx = 1\n")
    (pkg / "d.py").write_text("from mvs_cli.a import thing\n")
    modules = _modules(pkg)
    assert len(modules) == 6
    graph = import_graph(modules)
    assert graph["mvs_cli.sub.b"] == {"mvs_cli.sub.c"}  # relative, inside a function
    assert graph["mvs_cli.d"] == {"mvs_cli.a"}
    assert cycles(graph) == [["mvs_cli.a", "mvs_cli.sub.b", "mvs_cli.sub.c"]]


def test_no_import_circle_in_mvs_cli():
    graph = import_graph()
    assert len(graph) > 80 and graph["mvs_cli.pipeline.runner"] >= {"mvs_cli.stages.depth"}
    assert cycles(graph) == []


def test_nothing_below_the_pipeline_imports_it():
    graph = import_graph()
    pipeline = {m for m in graph if m == "mvs_cli.pipeline" or m.startswith("mvs_cli.pipeline.")}
    wrong = {}
    for module, imported in graph.items():
        uses = imported & pipeline
        if not uses or module in pipeline or module.startswith(ABOVE_PIPELINE):
            continue
        if module.startswith("mvs_cli.stages."):
            # a stage module declares itself with the lifecycle's types; the table is not its
            uses -= {"mvs_cli.pipeline.lifecycle"}
        if uses:
            wrong[module] = sorted(uses)
    assert wrong == {}


def test_the_lifecycle_knows_no_stage():
    graph = import_graph()
    lifecycle = graph["mvs_cli.pipeline.lifecycle"]
    assert not {m for m in lifecycle if m.startswith(("mvs_cli.stages", "mvs_cli.pipeline."))}
