"""The import graph: no module below the front ends imports the CLI layer; no cycle in guidance.

Every ``import`` of every module of the package is read with ``ast`` (top-level and inside
functions alike: a function-local import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import geostyle_lab

ROOT = Path(geostyle_lab.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The geostyle_lab modules ``path`` imports (``from pkg import name``: name too, if a module)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)
    modules = {_module_name(p) for p in ROOT.rglob("*.py")}
    return {m for m in found if m in modules and m != name}


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}


def _is_front_end(module: str) -> bool:
    return module in ("geostyle_lab.cli", "geostyle_lab.commands") or module.startswith(
        "geostyle_lab.commands."
    )


def test_only_the_cli_imports_the_commands():
    upward = sorted(
        f"{mod} imports {dep}"
        for mod, deps in _graph().items()
        if not _is_front_end(mod)
        for dep in deps
        if _is_front_end(dep)
    )
    assert upward == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_guidance_package_has_no_import_cycle():
    graph = _graph()
    # the package's __init__ re-exports its modules lazily; the cycle that matters is between modules
    sub = {
        m: {d for d in deps if d.startswith("geostyle_lab.guidance.") and d != "geostyle_lab.guidance"}
        for m, deps in graph.items()
        if m.startswith("geostyle_lab.guidance.")
    }
    assert _cycles(sub) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
