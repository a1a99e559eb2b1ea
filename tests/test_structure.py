"""The house's structure (STYLE.md, "The house"): imports only downward, one package per stage.

Every module of ``kernels/`` and ``scaffold/`` is parsed with :mod:`ast`, imports inside
functions included (a deferred import still counts); imports under ``if TYPE_CHECKING:`` are left
out, since they never run. ``from a.b import c`` is an edge to the module ``a.b.c`` where that is
a module, else to ``a.b``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TOP_LEVEL = {"scaffold", "scaffold.__main__"}
"""The modules allowed directly in ``scaffold/``: the front door's ``__init__`` (its names are
imported on first use, by name) and ``__main__``."""

STAGES = [
    ("kernels",),
    ("scaffold.runtime",),
    ("scaffold",),
    ("scaffold.geometry",),
    ("scaffold.design",),
    ("scaffold.fields",),
    ("scaffold.meshing",),
    ("scaffold.generation",),
    ("scaffold.imaging",),
    ("scaffold.mapping",),
    ("scaffold.mechanics",),
    ("scaffold.printer",),
    ("scaffold.io",),
    ("scaffold.pipeline",),
    ("scaffold.api",),
    ("scaffold.cli",),
    ("scaffold.__main__",),
]
"""The floors in pipeline order: a module imports from its own stage or the ones before it."""


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted([*ROOT.glob("kernels/**/*.py"), *ROOT.glob("scaffold/**/*.py")]):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _known(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> list[tuple[str, int]]:
    """(imported module of this tree, line) for every import that runs."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []

    def visit(node):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit_one(sub)
                continue
            visit_one(child)

    def visit_one(node):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (hit := _known(alias.name)) is not None:
                    out.append((hit, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                full = f"{source}.{alias.name}"
                hit = full if full in MODULES else _known(source)
                if hit is not None:
                    out.append((hit, node.lineno))
        visit(node)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return [(m, line) for m, line in out if m != module]


GRAPH = {m: _imports(m) for m in MODULES}


def _stage(module: str) -> int:
    best = None
    for rank, prefixes in enumerate(STAGES):
        for p in prefixes:
            if module == p or module.startswith(p + ".") and p != "scaffold":
                if best is None or len(p) > best[1]:
                    best = (rank, len(p))
    assert best is not None, f"{module} is in no stage: add its package to STAGES"
    return best[0]


def _cycles() -> list[list[str]]:
    index, low, stack, on, found = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w, _ in GRAPH[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            strong(v)
    return found


def _where(a: str, b: str) -> str:
    lines = sorted(line for m, line in GRAPH[a] if m == b)
    return f"{MODULES[a].relative_to(ROOT)}:{lines[0]} imports {b}"


def test_the_import_graph_has_no_circle():
    circles = _cycles()
    detail = [
        "; ".join(_where(a, b) for a in comp for b in sorted({m for m, _ in GRAPH[a]}) if b in comp)
        for comp in circles
    ]
    assert not circles, "import circles:\n" + "\n".join(detail)


def test_kernels_import_nothing_of_scaffold():
    bad = [_where(a, b) for a in GRAPH if a.split(".")[0] == "kernels" for b, _ in GRAPH[a]
           if b.split(".")[0] == "scaffold"]  # fmt: skip
    assert not bad, bad


def test_every_module_sits_in_a_stage_package():
    loose = [m for m, p in MODULES.items()
             if m.startswith("scaffold") and m.count(".") < 2 and p.name != "__init__.py"
             and m not in TOP_LEVEL]  # fmt: skip
    assert not loose, f"modules directly in scaffold/ (put them in a stage's package): {loose}"
    for m, p in MODULES.items():
        if p.name == "__init__.py" and m.startswith("scaffold."):
            tree = ast.parse(p.read_text(encoding="utf-8"))
            assert ast.get_docstring(tree), f"{p.relative_to(ROOT)} says nothing of what it owns"


def test_stages_import_only_from_themselves_and_the_stages_before():
    upward = [_where(a, b) for a in GRAPH for b, _ in GRAPH[a] if _stage(b) > _stage(a)]
    assert not upward, "imports from a later stage:\n" + "\n".join(upward)


def test_the_front_door_imports_on_first_use_only():
    """``import scaffold`` stays cheap and below everything: its names come by name, on use."""
    assert GRAPH["scaffold"] == [], GRAPH["scaffold"]
