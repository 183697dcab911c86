"""The package structure: data flows one way (clothsim -> dataset -> models -> pipeline), and no module imports
itself back through others. Every import counts: at module level, inside a function, or under TYPE_CHECKING."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("clothsim", "dataset", "models", "pipeline")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, name: str, modules: set[str]) -> set[str]:
    """The project modules that `path` (the module `name`) imports anywhere in its source. `from pkg import x`
    imports the module pkg.x where there is one, else pkg itself (its __init__)."""
    found = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from .x import y
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
    return {m for m in found if m in modules and m != name}


def import_graph(packages=LAYERS) -> dict[str, set[str]]:
    files = [f for package in packages for f in sorted((ROOT / package).rglob("*.py"))]
    modules = {module_name(f) for f in files}
    return {module_name(f): imported_modules(f, module_name(f), modules) for f in files}


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected set of two or more modules (Tarjan), each sorted: modules that import each other."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return circles


def test_no_module_imports_itself_back():
    assert import_circles(import_graph()) == []


def test_a_lower_layer_never_imports_a_higher_one():
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    upward = sorted(f"{module} imports {dep}" for module, deps in import_graph().items() for dep in deps
                    if rank[dep.split(".")[0]] > rank[module.split(".")[0]])
    assert upward == []


def test_the_checker_sees_every_kind_of_import_and_finds_a_circle(tmp_path):
    # The checker itself: imports under TYPE_CHECKING and inside functions count; a two-module circle is found.
    graph = {"pipeline.a": {"pipeline.b"}, "pipeline.b": {"pipeline.a"}, "pipeline.c": {"pipeline.a"}}
    assert import_circles(graph) == [["pipeline.a", "pipeline.b"]]
    module = tmp_path / "m.py"
    module.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pipeline.run import x\n"
                      "def f():\n    from clothsim import kernels\n    import dataset.split\n")
    known = {"pipeline.run", "clothsim", "clothsim.kernels", "dataset.split", "pipeline.m"}
    assert imported_modules(module, "pipeline.m", known) == {"pipeline.run", "clothsim.kernels", "dataset.split"}


def test_the_product_never_imports_the_benchmarks_studies_or_tools():
    # bench/, experiments/ and tools/ stand on the product (the layers and cli.py), never under it: a wheel of the
    # product holds none of them.
    outside = ("bench", "experiments", "tools")
    files = [f for package in LAYERS for f in sorted((ROOT / package).rglob("*.py"))] + [ROOT / "cli.py"]
    found = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            found += [f"{path.relative_to(ROOT)} imports {name}" for name in names if name.split(".")[0] in outside]
    assert found == []
