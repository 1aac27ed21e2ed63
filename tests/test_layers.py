"""Imports only go down (issue 26): the layer rules of docs/ARCHITECTURE.md, read from
the source, every import counted (those inside functions too)."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS = [
    {"liphys.errors"},
    {"liphys", "liphys.progress", "liphys.procs", "liphys.cameras", "liphys.lazy"},
    {"liphys.scenes", "liphys.ops", "liphys.killtest"},
    {"liphys.presets", "liphys.sph", "liphys.data"},
    {"liphys.models", "liphys.render", "liphys.generate"},
    {"liphys.store", "liphys.viz"},
    {"liphys.pretrained"},
    {"liphys.stages"},
    {"liphys.eval", "liphys.transfer"},
    {"liphys.demo"},
    {"liphys.cli"},
]
"""Low to high. A package imports only packages of lower layers (and its own modules)."""


def _modules() -> dict[str, Path]:
    out = {}
    for p in (SRC / "liphys").rglob("*.py"):
        parts = list(p.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _lazy_table(node) -> bool:
    """``_WHERE = {"Name": "liphys.module", ...}``: a package's lazily imported names."""
    return (
        isinstance(node, ast.Assign)
        and [getattr(t, "id", None) for t in node.targets] == ["_WHERE"]
        and isinstance(node.value, ast.Dict)
        and all(isinstance(v, ast.Constant) and isinstance(v.value, str) for v in node.value.values)
    )


def _graph() -> dict[str, set[str]]:
    mods = _modules()

    def known(name):  # the longest prefix that is a module
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    graph = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif _lazy_table(node):  # liphys.lazy: names imported on first use, by string
                names = [v.value for v in node.value.values]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                names = [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                if n.startswith("liphys"):
                    target = known(n)
                    if target and target != m:
                        graph[m].add(target)
    return graph


def _package(m: str) -> str:
    return ".".join(m.split(".")[:2])


def _layer(pkg: str) -> int:
    for i, layer in enumerate(LAYERS):
        if pkg in layer:
            return i
    raise AssertionError(f"{pkg} is in no layer of tests/test_layers.py: add it")


def test_packages_import_only_lower_layers():
    bad = []
    for m, targets in _graph().items():
        for t in targets:
            a, b = _package(m), _package(t)
            if a != b and _layer(b) >= _layer(a):
                bad.append(f"{m} imports {t}")
    assert not bad, "imports that go up or sideways:\n" + "\n".join(sorted(bad))


def test_no_import_circle_between_modules():
    graph = _graph()
    index, low, stack, on, circles = {}, {}, [], set(), []
    counter = [0]

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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
                circles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"
