"""No import circles in ``geosem/`` and ``devices/`` (docs/contracts.md, "Module floors").

The graph is read from the source with ``ast``, without importing anything. An edge ``A -> B``
is any import of a first-party module ``B`` in ``A``: at module level **and inside functions**
(a lazy import that closes a circle is still a circle in the design; the four circles this test
was written against all went through function-level imports), plus
``importlib.import_module("literal")``. Not counted: imports under ``if TYPE_CHECKING:``
(types only), imports by a computed name, and the implicit import of a module's parent packages
(``import a.b.c`` is an edge to ``a.b.c``, not to ``a`` or ``a.b``). ``from a.b import c`` is an
edge to the module ``a.b.c`` when it exists, else to ``a.b``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geosem", "devices")


def _modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    out = {}
    for top in packages:
        for path in sorted((root / top).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _type_checking_only(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(tree: ast.Module, module: str, is_package: bool):
    """``(imported dotted name, line)`` of every import in ``tree`` (see the module docstring)."""
    package = module if is_package else module.rpartition(".")[0]
    skip: set[int] = set()
    for node in ast.walk(tree):
        if _type_checking_only(node):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno, ()
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            yield base, node.lineno, tuple(a.name for a in node.names)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            yield node.args[0].value, node.lineno, ()


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, dict[str, str]]:
    """``{module: {imported module: 'path:line' of the first such import}}`` (first-party only)."""
    mods = _modules(root, packages)

    def known(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, dict[str, str]] = {}
    for module, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges: dict[str, str] = {}
        for name, line, names in _imports(tree, module, path.name == "__init__.py"):
            targets = [f"{name}.{n}" if f"{name}.{n}" in mods else name for n in names] or [name]
            for target in targets:
                dep = known(target)
                if dep and dep != module:
                    edges.setdefault(dep, f"{path.relative_to(root)}:{line}")
        graph[module] = edges
    return graph


def cycles(graph: dict[str, dict[str, str]]) -> list[list[str]]:
    """One circle ``[a, b, ..., a]`` per strongly connected component of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan (the graph is a few hundred nodes: recursion is fine)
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
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for comp in comps:  # a shortest circle through the component's first module (BFS inside it)
        inside, start = set(comp), comp[0]
        prev: dict[str, str] = {}
        frontier, found = [start], None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w == start:
                        found = v
                        break
                    if w in inside and w not in prev and w != start:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = [found]
        while path[-1] != start:
            path.append(prev[path[-1]])
        out.append(path[::-1] + [start])
    return out


def describe(graph: dict[str, dict[str, str]], circle: list[str]) -> str:
    return "  " + "\n  ".join(f"{a} -> {b}   ({graph[a][b]})" for a, b in zip(circle, circle[1:]))


def test_geosem_and_devices_have_no_import_circles():
    graph = import_graph()
    assert {"geosem.config", "geosem.models.registry", "devices.resolve"} <= set(graph)
    assert "geosem.models.registry" in graph["geosem.models.fg2"]  # the graph does see imports
    assert "geosem.models.dinov2" in graph["geosem.models.encoders"]  # ... also inside functions
    found = cycles(graph)
    report = "\n\n".join(describe(graph, c) for c in found)
    assert not found, f"{len(found)} import circle(s); move the shared names down a floor:\n{report}"


def test_the_typed_config_imports_no_model_code():
    graph = import_graph()
    below = {"geosem.config", "geosem.data.config", "geosem.losses.config", "geosem.models.config",
             "geosem.train.config"}
    for module in below:
        reached, todo = set(), [module]
        while todo:
            for dep in graph[todo.pop()]:
                if dep not in reached:
                    reached.add(dep)
                    todo.append(dep)
        models = sorted(m for m in reached if m.startswith("geosem.models.") and m != "geosem.models.config")
        assert not models, f"{module} reaches {models}"


def test_a_circle_is_found_and_printed(tmp_path):
    """The checker itself: a circle through a lazy import, a relative import and a package."""
    pkg = tmp_path / "geosem"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .b import B\n")
    (pkg / "a.py").write_text("def f():\n    from geosem.sub import b\n")
    (pkg / "sub" / "b.py").write_text("from ..c import C\nB = 1\n")
    (pkg / "c.py").write_text(
        "import typing\nif typing.TYPE_CHECKING:\n    import geosem.d\nimport geosem.a\nC = 1\n")
    (pkg / "d.py").write_text("import geosem.c\n")
    graph = import_graph(tmp_path, ("geosem",))
    assert graph["geosem.sub"] == {"geosem.sub.b": "geosem/sub/__init__.py:1"}
    assert "geosem.d" not in graph["geosem.c"]  # TYPE_CHECKING only
    (circle,) = cycles(graph)
    assert circle == ["geosem.a", "geosem.sub.b", "geosem.c", "geosem.a"]
    text = describe(graph, circle)
    assert "geosem.a -> geosem.sub.b   (geosem/a.py:2)" in text and "(geosem/c.py:4)" in text
