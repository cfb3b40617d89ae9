"""The layering of `latentshield`, read from the source with `ast`.

Every import counts, at module level or inside a function (the lazy imports the CLI and the
optional dependencies use); those under ``if TYPE_CHECKING:`` count for the benchmark rule but
not for cycles, since they never run. An import names the module it loads:
``from latentshield.data import store`` the submodule ``latentshield.data.store``,
``from latentshield.data import EpisodeStore`` the package ``latentshield.data`` (its
``__init__.py``); the parent packages an import loads on the way are not counted, or every
package would be a cycle with its own submodules.

Two rules:

* no import cycles between modules;
* no module outside ``benchmarks/`` imports a benchmark's own folder
  (``latentshield.benchmarks.dubins…``): the rest of the library sees a benchmark through
  ``latentshield.benchmarks`` (the registry) only.

What breaks a rule today is listed below, so that a new violation fails and the lists only
shrink: an entry that no longer holds fails too, asking for it to be deleted.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "latentshield"
BENCHMARKS = f"{PACKAGE}.benchmarks"

# Import cycles that exist today: each entry is the set of modules of one cycle (a strongly
# connected component of the import graph). Shrink only.
ALLOWED_CYCLES: list[frozenset[str]] = []

# Imports of a benchmark's own folder from outside `benchmarks/`: none since the Benchmark
# interface (issue 15, point 1). Keep it empty: the rest of the library uses
# `latentshield.benchmarks` (the registry and `benchmarks.base.Benchmark`).
ALLOWED_BENCHMARK_IMPORTS: dict[str, set[str]] = {}


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the package."""
    modules = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(node: ast.AST, typing: bool) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import under `node`, at any depth; those in the body of ``if TYPE_CHECKING:``
    only with `typing`."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.Import | ast.ImportFrom):
            yield child
        elif isinstance(child, ast.If) and _is_type_checking(child.test) and not typing:
            for sub in child.orelse:
                yield from _import_nodes(ast.Module(body=[sub], type_ignores=[]), typing)
        else:
            yield from _import_nodes(child, typing)


def _owner(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of the dotted `name` that is a module of the package."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _imports(module: str, path: Path, modules: dict[str, Path], typing: bool) -> set[str]:
    """The package's modules that `module` imports (with `typing`, for type checkers too)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in _import_nodes(ast.parse(path.read_text(), filename=str(path)), typing):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            if node.level:
                anchor = module.split(".")
                anchor = anchor[:len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                     for alias in node.names]
        found.update(t for name in names if (t := _owner(name, modules)) is not None)
    found.discard(module)
    return found


def _graph(typing: bool = False) -> dict[str, set[str]]:
    """module -> the package's modules it imports when it runs (with `typing`: or when it is
    type-checked)."""
    modules = _modules()
    return {m: _imports(m, p, modules, typing) for m, p in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def _path(graph: dict[str, set[str]], component: frozenset[str]) -> str:
    """One shortest cycle through the first module of `component`, as ``a -> b -> … -> a``."""
    start = min(component)
    previous = {start: start}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & component):
                if w == start:
                    chain = [v]
                    while chain[-1] != start:
                        chain.append(previous[chain[-1]])
                    return " -> ".join([*reversed(chain), start])
                if w not in previous:
                    previous[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{sorted(component)} is not a cycle")


def _benchmark_folders(modules) -> set[str]:
    return {m for m, p in modules.items()
            if p.name == "__init__.py" and m.startswith(f"{BENCHMARKS}.")}


def _benchmark_imports(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """importer -> imported modules of a benchmark's own folder, for importers outside
    ``benchmarks/``."""
    folders = _benchmark_folders(_modules())
    found: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module == BENCHMARKS or module.startswith(f"{BENCHMARKS}."):
            continue
        hits = {t for t in targets
                if any(t == f or t.startswith(f"{f}.") for f in folders)}
        if hits:
            found[module] = hits
    return found


def test_cycles_of_a_hand_made_graph():
    # a -> b -> c -> a is a cycle, d only leads into it, e imports itself (not a cycle)
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "b"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [frozenset("abc")]
    assert _path(graph, frozenset("abc")) == "a -> b -> c -> a"
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_is_read():
    graph = _graph()
    assert "latentshield.cli" in graph and "latentshield.commands.common" in graph
    assert "latentshield.commands.common" in graph["latentshield.commands.data"]
    # a function-level import counts
    assert "latentshield.outputs" in graph["latentshield.commands.common"]


def test_no_import_cycles():
    graph = _graph()
    found = _cycles(graph)
    new = [c for c in found if c not in ALLOWED_CYCLES]
    gone = [c for c in ALLOWED_CYCLES if c not in found]
    messages = [f"import cycle between {sorted(c)}: {_path(graph, c)}" for c in new]
    messages += [f"the allowed cycle {sorted(c)} is gone: delete its entry from "
                 "ALLOWED_CYCLES in tests/test_layering.py" for c in gone]
    assert not messages, "\n".join(messages)


def test_only_benchmarks_import_a_benchmark_folder():
    found = _benchmark_imports(_graph(typing=True))
    messages = []
    for module in sorted(set(found) | set(ALLOWED_BENCHMARK_IMPORTS)):
        got, allowed = found.get(module, set()), ALLOWED_BENCHMARK_IMPORTS.get(module, set())
        messages += [f"{module} imports {t}, a benchmark's own folder: go through the "
                     f"registry ({BENCHMARKS})" for t in sorted(got - allowed)]
        messages += [f"{module} no longer imports {t}: delete it from "
                     "ALLOWED_BENCHMARK_IMPORTS in tests/test_layering.py"
                     for t in sorted(allowed - got)]
    assert not messages, "\n".join(messages)
