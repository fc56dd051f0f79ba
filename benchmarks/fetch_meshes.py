"""Fetch the public meshes of the real-mesh benchmark pairs from their Debian packages.

Downloads each package of ``geostyle_lab.quality.REAL_MESHES`` with ``apt-get download`` (no
root needed for the download itself), extracts the named file (from a tarball inside the
package where the path says ``a.tar.gz:b``) into ``quality.real_mesh_dir()``. The files are not
shipped with the kit; BENCHMARKS.md lists their sources and licences.

    python benchmarks/fetch_meshes.py [--dir DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from geostyle_lab.quality import REAL_MESHES, real_mesh_dir


def fetch(dest: Path) -> list[Path]:
    dest.mkdir(parents=True, exist_ok=True)
    wanted = {name: spec for name, spec in REAL_MESHES.items()
              if not (dest / Path(spec[1].split(":")[-1]).name).is_file()}
    packages = sorted({pkg for pkg, _ in wanted.values()})
    with tempfile.TemporaryDirectory() as tmp:
        for pkg in packages:
            subprocess.run(["apt-get", "download", pkg], cwd=tmp, check=True, capture_output=True)
            deb = next(Path(tmp).glob(f"{pkg}_*.deb"))
            subprocess.run(["dpkg-deb", "-x", str(deb), str(Path(tmp) / pkg)], check=True)
        for name, (pkg, member) in wanted.items():
            root = Path(tmp) / pkg
            if ":" in member:
                archive, inner = member.split(":", 1)
                with tarfile.open(root / archive) as tar:
                    src = tar.extractfile(inner)
                    if src is None:
                        raise FileNotFoundError(f"{pkg}: {member} not found")
                    (dest / Path(inner).name).write_bytes(src.read())
            else:
                shutil.copyfile(root / member, dest / Path(member).name)
            print(f"{name}: {dest / Path(member.split(':')[-1]).name} (from Debian's {pkg})")
    return [dest / Path(spec[1].split(":")[-1]).name for spec in REAL_MESHES.values()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=real_mesh_dir())
    args = parser.parse_args(argv)
    os.environ["GEOSTYLE_REAL_MESHES"] = str(args.dir)
    fetch(args.dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
