# Conda environment for pcm-lite, CPU only. From a clone of the repository:
#   conda env create -f environment.yml && conda activate pcm-lite
# Everything comes from conda-forge, which publishes CPU builds of PyTorch as `pytorch-cpu` (the `pytorch`
# channel and its `cpuonly` package get no new releases). torchdiffeq >= 0.2.3 is on PyPI only, so pip installs
# it, with the package itself. The dependency list matches pyproject.toml (tests/test_install.py checks it).
# The website's tools: `pip install -e ".[site]"` in this environment.
name: pcm-lite
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - numpy>=1.24
  - pytorch-cpu>=2.1
  - matplotlib>=3.7
  - tqdm>=4.60
  - nbformat>=5.7
  - jupyterlab>=4
  - ipykernel>=6
  - papermill>=2.4
  - jupytext>=1.16
  - filelock>=3.9
  - pytest>=7
  - nbval>=0.10
  - nbclient>=0.7
  - ruff>=0.4
  - nbgrader>=0.9,<0.10
  - pip:
      - torchdiffeq>=0.2.3
      - -e ".[dev]"
