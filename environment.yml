# conda users: `conda env create -f environment.yml && conda activate pamerge`
# (the pip section installs the same pinned set as `make install`).
name: pamerge
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -e .[dev]
