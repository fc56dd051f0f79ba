"""The import graph: no module below the front ends imports the CLI layer; no cycle anywhere;
imports at the top of each module, except the heavy optional libraries, imported lazily in one
place each (:data:`LAZY_IMPORTS`).

Every ``import`` of every module of the package is read with ``ast`` (top-level and inside
functions alike: a function-local import is still a dependency). The whole layer contract is
``[tool.importlinter]`` in pyproject.toml, checked by ``lint-imports`` (run here too).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import geostyle_lab

ROOT = Path(geostyle_lab.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


_MODULES = {_module_name(p) for p in ROOT.rglob("*.py")}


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
            subs = {f"{mod}.{a.name}" for a in node.names}
            found.update(subs)
            if not subs <= _MODULES:  # ``from pkg import name``: pkg itself only for a non-module name
                found.add(mod)
    return {m for m in found if m in _MODULES and m != name}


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


def test_the_method_does_not_know_the_run_and_the_run_not_the_front_ends():
    """``method/`` (the objective, the optimizers) imports nothing of ``run/``, and ``run/`` nothing
    of the front ends (cli, commands, batch, widgets, quality)."""
    front = ("geostyle_lab.cli", "geostyle_lab.commands", "geostyle_lab.batch", "geostyle_lab.widgets",
             "geostyle_lab.quality")
    graph = _graph()
    assert {"geostyle_lab.method.objective", "geostyle_lab.run.stylizer"} <= set(graph)
    upward = sorted(
        f"{mod} imports {dep}"
        for mod, deps in graph.items()
        for dep in deps
        if (mod.startswith("geostyle_lab.method") and dep.startswith("geostyle_lab.run"))
        or (mod.startswith("geostyle_lab.run") and dep.startswith(front))
    )
    assert upward == []


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_no_function_local_import_of_the_package():
    """Imports of the package's own modules stand at the top of each module."""
    local = []
    for path in sorted(ROOT.rglob("*.py")):
        for fn in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    names = (
                        [node.module or ""] if isinstance(node, ast.ImportFrom)
                        else [a.name for a in node.names] if isinstance(node, ast.Import) else []
                    )
                    if any(n.startswith("geostyle_lab") for n in names):
                        local.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert local == []


#: The heavy or optional libraries that are imported lazily, each inside a function of ONE module
#: (its named helper, e.g. ``hf.diffusers()``, ``ray_runner.import_ray()``): module -> that file.
#: Every other import stands at the top of its module.
LAZY_IMPORTS = {
    # the SDXL stack: seconds to import, used only by the SDXL backend, encoder fitting, LoRA training
    "diffusers": "guidance/hf.py",
    "transformers": "guidance/hf.py",
    "peft": "guidance/hf.py",
    "ray": "batch/ray_runner.py",  # the batch extra
    "pyvista": "widgets/views.py",  # the notebooks extra; VTK's window class is set before it
    "ipywidgets": "widgets/panels.py",  # the notebooks extra
    "IPython": "widgets/figures.py",  # comes with Jupyter; the widgets also run headless without it
    "matplotlib.pyplot": "widgets/figures.py",  # importing pyplot fixes the backend: after the check
}

#: Files whose function-local imports are moved on another branch of the same change (the
#: geometry package, config.py, metrics.py); checked once that branch is merged: then empty this.
_PENDING: tuple[str, ...] = ()


def _lazy_home(name: str) -> str | None:
    """The one file allowed to import ``name`` lazily (None: no file may)."""
    for module, home in LAZY_IMPORTS.items():
        if name == module or name.startswith(module + "."):
            return home
    return None


def _imported_names(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom):
        return ["." * node.level + (node.module or "")]
    return []


def _function_local_imports(root: Path) -> list[tuple[str, int, str]]:
    """``(file, line, module)`` of every import inside a function body under ``root``."""
    found = set()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        for fn in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    found.update((rel, node.lineno, name) for name in _imported_names(node))
    return sorted(found)


def _top_level_imports(root: Path) -> list[tuple[str, int, str]]:
    """``(file, line, module)`` of every import outside function bodies (module, class, if/try)."""
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        inside = {
            id(node)
            for fn in ast.walk(tree)
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
            for node in ast.walk(fn)
        }
        for node in ast.walk(tree):
            if id(node) not in inside:
                found.extend((rel, node.lineno, name) for name in _imported_names(node))
    return found


def _misplaced_imports(root: Path, pending: tuple[str, ...] = ()) -> list[str]:
    """One line per import in the wrong place: inside a function (unless it is an allowed lazy
    import in its one home), or an allowed lazy module imported at the top of a module."""
    wrong = []
    for rel, line, name in _function_local_imports(root):
        if rel.startswith(pending):
            continue
        home = _lazy_home(name)
        if home is None:
            wrong.append(f"{rel}:{line}: 'import {name}' inside a function; imports stand at the top of "
                         f"the module (only {', '.join(LAZY_IMPORTS)} are imported lazily)")
        elif rel != home:
            wrong.append(f"{rel}:{line}: 'import {name}' inside a function; {name.split('.')[0]} is "
                         f"imported lazily in one place only, {home}: call its helper there")
    for rel, line, name in _top_level_imports(root):
        home = _lazy_home(name)
        if home is not None and not rel.startswith(pending):
            wrong.append(f"{rel}:{line}: 'import {name}' at the top of the module; it is heavy or "
                         f"optional and imported lazily in one place only, {home}: call its helper there")
    return wrong


def test_imports_at_the_top_except_the_lazy_ones_in_one_place_each():
    """Standard-library and third-party imports stand at the top of each module; only the heavy
    or optional libraries of :data:`LAZY_IMPORTS` are imported inside a function, each in one file."""
    wrong = _misplaced_imports(ROOT, _PENDING)
    assert not wrong, "misplaced imports:\n" + "\n".join(wrong)


def test_lazy_import_homes_exist_and_import_their_module():
    """Each allowed lazy import is still made, in a named function of its file (a stale entry fails)."""
    made = {(rel, name.split(".")[0]) for rel, _, name in _function_local_imports(ROOT)}
    made |= {(rel, name) for rel, _, name in _function_local_imports(ROOT)}
    missing = [f"{home}: {module}" for module, home in LAZY_IMPORTS.items() if (home, module) not in made]
    assert missing == []


def test_misplaced_import_finder_finds_them(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "mod.py").write_text(
        "import json\nimport ray\n\n\ndef f():\n    import os\n    from pyvista import Plotter\n"
        "    import diffusers\n    return os\n"
    )
    (tmp_path / "guidance").mkdir()
    (tmp_path / "guidance" / "hf.py").write_text(  # the home of diffusers: allowed there
        "def diffusers():\n    import diffusers\n    return diffusers\n"
    )
    wrong = _misplaced_imports(tmp_path)
    where = [w.split(": ")[0] for w in wrong]
    assert where == ["pkg/mod.py:6", "pkg/mod.py:7", "pkg/mod.py:8", "pkg/mod.py:2"]
    assert "inside a function" in wrong[0] and "guidance/hf.py" in wrong[2] and "at the top" in wrong[3]


def test_import_contract_is_kept():
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    if lint is None:
        pytest.skip("import-linter is not installed (pip install -e '.[dev]')")
    done = subprocess.run([lint, "--no-cache"], capture_output=True, text=True, cwd=ROOT.parent)
    assert done.returncode == 0, done.stdout[-3000:]


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
