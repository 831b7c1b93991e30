# Software environment of every rule, for `snakemake --sdm conda` (optional: the README's
# make targets use the project's .venv instead). Mirrors pyproject.toml.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - opencv-python-headless
      - av
      - numpy
      - open3d
      - gtsam
      - scipy
      - numba
      - pandas
      - pyyaml
      - jsonschema
      - motmetrics
      - matplotlib
      - tqdm
      - pyarrow
      - xarray
      - h5netcdf
      - -e ../..
