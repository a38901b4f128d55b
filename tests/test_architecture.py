"""The package's layering (docs/architecture.md): every import, at module level or inside a function,
points down or sideways within its own subpackage, and no set of modules imports itself round a
circle. Imports under ``if TYPE_CHECKING:`` are annotations, not imports, and are skipped."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "cf2loc_jax"

# Lowest first. A module may import its own layer's subpackage and any lower one.
LAYERS = [
    {"core"},
    {"floorplan"},
    {"data"},
    {"synthetic"},
    {"models"},
    {"weights"},
    {"localization"},
    {"evaluation"},
    {"training", "tracking"},
    {"studies"},
    {"bench", "<commands>"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
            for sub in node.body:
                lines.update(range(sub.lineno, sub.end_lineno + 1))
    return lines


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports (``from pkg import mod`` counts as importing ``mod``)."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target in modules:
                out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules)
    out.discard(name)
    return out


def _layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "core"  # the package's own __init__ imports nothing
    if (PKG / parts[1]).is_dir():
        return parts[1]
    return "<commands>"  # cf2loc_jax.train, .evaluate, .localize, ...: thin entry modules


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def test_every_subpackage_has_a_layer():
    subpackages = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert subpackages <= set(RANK), f"subpackages without a layer: {sorted(subpackages - set(RANK))}"


def test_no_upward_imports():
    bad = []
    for src, targets in _graph().items():
        for dst in targets:
            a, b = _layer(src), _layer(dst)
            if RANK[b] > RANK[a] or (RANK[b] == RANK[a] and a != b):
                bad.append(f"{src} ({a}) imports {dst} ({b})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_circles():
    graph = _graph()
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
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
                circles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, circles


def test_the_checker_sees_a_circle_and_an_upward_import(tmp_path, monkeypatch):
    """The rules bite: a planted upward import and a planted circle are both reported."""
    graph = {"cf2loc_jax.core.a": {"cf2loc_jax.models.b"}, "cf2loc_jax.models.b": {"cf2loc_jax.core.a"}}
    monkeypatch.setattr(__import__(__name__), "_graph", lambda: graph, raising=True)
    import pytest

    with pytest.raises(AssertionError, match="imports cf2loc_jax.models.b"):
        test_no_upward_imports()
    with pytest.raises(AssertionError, match="core.a"):
        test_no_import_circles()
