# conda users: conda env create -f environment.yml && conda activate geostyle_lab
# Mirrors the dependencies of pyproject.toml (keep the two in sync).
name: geostyle_lab
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pip
  - pytorch>=2.1
  - numpy>=1.24
  - scipy>=1.10
  - kornia>=0.7
  - trimesh>=4.0
  - pillow>=10
  - imageio>=2.30
  - matplotlib>=3.7
  - tqdm>=4.60
  - pyyaml>=6
  - safetensors>=0.4
  - diffusers>=0.30
  - transformers>=4.40
  - peft>=0.12
  - accelerate>=0.30
  - jupyterlab>=4
  - ipywidgets>=8
  - ipykernel>=6
  - pyvista>=0.43
  - pytest>=8
  - nbval>=0.11
  - ruff>=0.5
  - pip:
      - manifold3d>=2.4
      - cholespy>=1.0
      - ray>=2.9
      - -e .
