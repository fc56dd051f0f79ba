# conda users: conda env create -f environment.yml && conda activate geostyle_lab
# The same pins as `make`: every package but torch at the version of requirements-lock.txt (made by
# `make lock`), so a conda environment and a .venv run the suite with the same libraries.
# torch: the line below takes PyPI's build (CUDA on Linux x86_64); for a CPU-only build replace it
# with `--extra-index-url https://download.pytorch.org/whl/cpu` and `torch==2.13.0`.
name: geostyle_lab
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -r requirements-lock.txt
      - -e .
