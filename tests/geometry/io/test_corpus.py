"""Real broken and odd mesh files that nobody here wrote: Debian's ``assimp-testmodels`` corpus
(invalid files, UTF-16 text, point clouds, lines, concave polygons, binary and ASCII variants).

Every file goes through ``info`` and ``render``, and one file of each folder (every invalid one)
through a 2-iteration ``stylize``: each gives a valid result or one error line with exit code 2,
never a traceback. Skipped with a message when the corpus is not installed
(``apt-get install assimp-testmodels``; ``.ci/run`` tries it).
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from geostyle_lab.cli import main
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.references_io import render_references

CORPUS = Path(os.environ.get("GEOSTYLE_CORPUS", "/usr/share/assimp/models"))  # where Debian puts it
SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
FILES = (sorted(p for p in CORPUS.rglob("*") if p.suffix.lower() in SUFFIXES and p.is_file())
         if CORPUS.is_dir() else [])

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.skipif(not FILES, reason=f"corpus test skipped: no meshes under {CORPUS} "
                                         "(apt-get install assimp-testmodels)"),
]


def _selection() -> list[Path]:
    """Every invalid file, and the smallest file of each other folder."""
    by_folder: dict[Path, list[Path]] = {}
    for path in FILES:
        by_folder.setdefault(path.parent, []).append(path)
    picked = []
    for folder, paths in sorted(by_folder.items()):
        paths = sorted(paths, key=lambda p: (p.stat().st_size, p.name))
        picked += paths if folder.name == "invalid" else paths[:1]
    return picked


def _id(path: Path) -> str:
    return str(path.relative_to(CORPUS))


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    quiet = contextlib.redirect_stdout(io.StringIO())
    with quiet, contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(argv)
    return code, err.getvalue()


def result_or_one_line(code: int, err: str, command: str) -> bool:
    """True for a result (exit 0); for exit 2 exactly one error line; anything else fails."""
    assert "Traceback" not in err, err
    if code == 0:
        return True
    errors = [line for line in err.splitlines() if line.startswith(f"geostyle {command}: error: ")]
    assert code == 2 and len(errors) == 1, (code, err)
    return False


@pytest.fixture(scope="module")
def style_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus_style") / "table"
    render_references(load_sample("table_tall").mesh, n_views=2, out_dir=out, resolution=16)
    return out


@pytest.mark.parametrize("path", FILES, ids=_id)
def test_info_and_render(path, tmp_path):
    if result_or_one_line(*run_cli(["info", str(path)]), "info"):
        out = tmp_path / "render"
        code, err = run_cli(["render", str(path), "--out", str(out), "--views", "1", "--res", "16",
                             "--no-progress"])
        if result_or_one_line(code, err, "render"):
            assert (out / "view_000.png").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("path", _selection(), ids=_id)
def test_two_iterations_of_stylize(path, style_dir, tmp_path):
    out = tmp_path / "run"
    code, err = run_cli(["stylize", "--mesh", str(path), "--style", str(style_dir), "--out", str(out),
                         "--iters", "2", "--set", "resolution=16", "--set", "reference_resolution=16",
                         "--set", "views_per_iter=1",
                         "--set", "aux_samples=8", "--set", "turntable_frames=1", "--no-progress"])
    if result_or_one_line(code, err, "stylize"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = load_mesh(out / "stylized.obj")
        assert np.isfinite(result.vertices).all()
    else:
        assert not out.exists()  # a refused run leaves nothing behind
