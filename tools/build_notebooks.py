"""Rebuild the tutorial notebooks from their plain-text sources and store their outputs.

The sources are jupytext percent-format scripts, ``notebooks/src/NN_name.py`` (one ``# %%`` cell
marker per cell, Markdown cells as ``# %% [markdown]`` comments); the ``notebooks/NN_name.ipynb``
files are build products, paired with them (``notebooks/jupytext.toml``), executed at CI size and
committed with their outputs and widget state::

    .venv/bin/python tools/build_notebooks.py               # all: execute and store outputs (make notebooks)
    .venv/bin/python tools/build_notebooks.py 03 06         # only the notebooks starting with 03, 06
    .venv/bin/python tools/build_notebooks.py --no-execute  # write without outputs
    .venv/bin/python tools/build_notebooks.py --check       # sources and .ipynb in sync? (no execution)
    .venv/bin/python tools/build_notebooks.py --list        # names, cell counts, checked cells

Execution runs each notebook with nbclient in ``notebooks/`` with ``GEOSTYLE_NB_SIZE=ci`` set
explicitly (the users' default is ``cpu``, the real run; the outputs stored are the CI-size ones
``pytest --nbval notebooks`` compares against) and stores the
widget state in the notebook metadata (``application/vnd.jupyter.widget-state+json``), so a
freshly opened notebook shows its panels as widgets before it is run. Rules checked (a violation
stops the build):

- at least one checked cell (``# NBVAL_CHECK_OUTPUT``) per notebook; checked cells print rounded
  numbers only (no progress bars, timings or addresses);
- code cells of at most ``MAX_CELL_LINES`` lines; sections numbered ``## 0.``, ``## 1.``, ...;
- a Markdown cell giving the full-size GPU command (a fenced block with ``geostyle`` in it), whose
  continued lines end in a single backslash;
- the method is cited as ``docs/method.md`` (a link), never as a document users do not have;
- stored outputs: no errors, no memory addresses or timings anywhere, at most ``MAX_BYTES`` per file.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

import jupytext
import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
SOURCE_DIR = NOTEBOOK_DIR / "src"
MAX_CELL_LINES = 20
MAX_BYTES = 2_000_000
CHECK = "# NBVAL_CHECK_OUTPUT"
KERNEL = {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"}
PAIRING = "ipynb,src//py:percent"
ADDRESS = re.compile(r"0x[0-9a-fA-F]{6,}")
TIMING = re.compile(r"\b\d+(\.\d+)? ?s\b|\bit/s\b|\bs/it\b|\[\d\d:\d\d<")


def sources() -> dict[str, Path]:
    """Notebook name -> its jupytext source, in order."""
    return {p.stem: p for p in sorted(SOURCE_DIR.glob("[0-9][0-9]_*.py"))}


def read_source(path: Path) -> nbformat.NotebookNode:
    nb = jupytext.read(path, fmt="py:percent")
    nb.metadata = {
        "kernelspec": KERNEL,
        "language_info": {"name": "python"},
        "jupytext": {"formats": PAIRING},
    }
    for cell in nb.cells:
        cell.metadata.pop("lines_to_next_cell", None)
    return nb


def check(name: str, cells: list) -> None:
    """The rules of the module docstring; raises SystemExit naming the notebook and the cell."""
    problems = []
    if not any(c.cell_type == "code" and CHECK in c.source for c in cells):
        problems.append("no checked cell (# NBVAL_CHECK_OUTPUT)")
    for i, c in enumerate(cells):
        n = len(c.source.splitlines())
        if c.cell_type == "code" and n > MAX_CELL_LINES:
            problems.append(f"cell {i}: {n} lines > {MAX_CELL_LINES}")
        if c.cell_type == "code" and CHECK in c.source and re.search(r"tqdm|time\.|progress=True", c.source):
            problems.append(f"cell {i}: checked cell shows progress or timings")
        if c.cell_type == "markdown":
            if "DESIGN.md" in c.source:
                problems.append(f"cell {i}: cites DESIGN.md (link docs/method.md instead)")
            for block in re.findall(r"```(?:bash|sh)?\n(.*?)```", c.source, flags=re.S):
                if re.search(r"\\\\\s*$", block, flags=re.M):
                    problems.append(f"cell {i}: a shell line ends in a double backslash")
    sections = [
        m.group(1)
        for c in cells
        if c.cell_type == "markdown"
        for m in re.finditer(r"^## (\d+)\.", c.source, flags=re.M)
    ]
    if sections != [str(k) for k in range(len(sections))] or not sections:
        problems.append(f"sections must be numbered ## 0., ## 1., ... in order, got {sections}")
    if not any(c.cell_type == "markdown" and "```" in c.source and "geostyle " in c.source for c in cells):
        problems.append("no Markdown cell with the full-size command (a fenced block with `geostyle ...`)")
    if not any(c.cell_type == "markdown" and "../docs/method.md" in c.source for c in cells):
        problems.append("no link to the method (../docs/method.md)")
    if problems:
        raise SystemExit(f"{name}: " + "; ".join(problems))


BASE64_RUN = re.compile(r"[A-Za-z0-9+/=]{40,}")


def output_text(out) -> str:
    """The text of an output (stream, text/plain, text/html without its embedded base64 data)."""
    data = out.get("data", {})
    html = BASE64_RUN.sub("", str(data.get("text/html", "")))
    return str(out.get("text", "")) + str(data.get("text/plain", "")) + html


def check_outputs(name: str, nb: nbformat.NotebookNode) -> None:
    """No errors; checked cells without stderr; no addresses or timings in any stored output."""
    for i, c in enumerate(nb.cells):
        if c.cell_type != "code":
            continue
        for out in c.get("outputs", []):
            if out.output_type == "error":
                raise SystemExit(f"{name}: cell {i} raised {out.ename}: {out.evalue}")
            text = output_text(out)
            if CHECK in c.source and out.get("name") == "stderr":
                raise SystemExit(f"{name}: checked cell {i} writes to stderr: {text[:200]!r}")
            plain = str(out.get("text", "")) + str(out.get("data", {}).get("text/plain", ""))
            if ADDRESS.search(text) or TIMING.search(plain):
                raise SystemExit(f"{name}: cell {i} stores an address or a timing: {plain[:200]!r}")


def execute(nb: nbformat.NotebookNode, timeout: int) -> None:
    from nbclient import NotebookClient

    os.environ["GEOSTYLE_NB_SIZE"] = "ci"  # the stored outputs are the CI-size ones nbval compares
    client = NotebookClient(
        nb,
        timeout=timeout,
        kernel_name="python3",
        record_timing=False,
        store_widget_state=True,
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    client.execute()
    for cell in nb.cells:  # nbclient's per-cell execution metadata holds timestamps
        cell.metadata.pop("execution", None)


def in_sync(name: str, path: Path) -> list[str]:
    """Differences between a source and its stored notebook (cell types and text)."""
    ipynb = NOTEBOOK_DIR / f"{name}.ipynb"
    if not ipynb.exists():
        return [f"{ipynb.relative_to(ROOT)} missing (run tools/build_notebooks.py {name[:2]})"]
    want = [(c.cell_type, c.source) for c in read_source(path).cells]
    have = [(c.cell_type, c.source) for c in nbformat.read(ipynb, as_version=4).cells]
    if want == have:
        return []
    for k, (w, h) in enumerate(zip(want, have)):
        if w != h:
            return [f"{name}: cell {k} differs from {path.relative_to(ROOT)}: {h[1][:60]!r}"]
    return [f"{name}: {len(have)} cells stored, {len(want)} in the source"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("only", nargs="*", help="build only the notebooks whose names start with these")
    parser.add_argument("--no-execute", action="store_true", help="write the notebooks without outputs")
    parser.add_argument("--check", action="store_true", help="check that sources and notebooks agree")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per cell (default 600)")
    parser.add_argument("--list", action="store_true", help="list the notebooks and exit")
    args = parser.parse_args(argv)
    known = sources()
    names = [n for n in known if not args.only or any(n.startswith(p) for p in args.only)]
    if not names:
        parser.error(f"no notebook matches {args.only}; known: {', '.join(known)}")
    if args.list:
        for n in names:
            cells = read_source(known[n]).cells
            print(f"{n}: {len(cells)} cells, {sum(CHECK in c.source for c in cells)} checked")
        return 0
    if args.check:
        problems = [p for n in names for p in in_sync(n, known[n])]
        for n in names:
            check(n, read_source(known[n]).cells)
        print("\n".join(problems) or f"{len(names)} notebooks in sync with notebooks/src/")
        return 1 if problems else 0
    for n in names:
        nb = read_source(known[n])
        check(n, nb.cells)
        t0 = time.perf_counter()
        if not args.no_execute:
            execute(nb, args.timeout)
            check_outputs(n, nb)
        path = NOTEBOOK_DIR / f"{n}.ipynb"
        nbformat.write(nb, path)
        size = path.stat().st_size
        print(f"{path.relative_to(ROOT)}: {time.perf_counter() - t0:.1f} s, {size / 1e6:.2f} MB", flush=True)
        if size > MAX_BYTES:
            raise SystemExit(
                f"{n}: {size / 1e6:.1f} MB > {MAX_BYTES / 1e6:.0f} MB (keep stored outputs small)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
