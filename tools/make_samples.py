"""Write the shipped sample meshes (geostyle_lab/data/samples/<name>.npz) with the generator.

    .venv/bin/python tools/make_samples.py            # (re)write every named sample
    .venv/bin/python tools/make_samples.py --check    # exit 1 when a rebuild differs from the files

The files are what ``load_sample(name)`` returns for the preset parameters; they fix the
triangulation, which the booleans of another manifold3d release change. Build them with the
manifold3d release pinned in requirements-pins.in.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.samples import (
    SAMPLES_DIR,
    build_shape,
    list_samples,
    sample_parameters,
    save_shape_file,
)


def _same(a: Path, b: Path) -> bool:
    with np.load(a) as x, np.load(b) as y:
        return set(x.files) == set(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare rebuilds with the shipped files")
    parser.add_argument("--out", type=Path, default=SAMPLES_DIR)
    args = parser.parse_args(argv)
    out = Path(tempfile.mkdtemp()) if args.check else args.out
    out.mkdir(parents=True, exist_ok=True)
    differ = []
    for name in list_samples():
        params = sample_parameters(name)
        path = save_shape_file(out / f"{name}.npz", build_shape(name, **params), params)
        if args.check and not _same(path, SAMPLES_DIR / f"{name}.npz"):
            differ.append(name)
        print(f"{name}: {path} ({path.stat().st_size // 1024} KiB)")
    if differ:
        print(f"rebuilt samples differ from the shipped files: {', '.join(differ)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
