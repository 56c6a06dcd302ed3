"""Package layout (metadata is in pyproject.toml).

Three import names, one per folder: `mg_env` (the env, its judge and the dataset format), `agents`
(grasp generators) and `dataset_tools` (synthesis and dataset builds), imported by the same names in
a checkout and from the wheel. The shipped data folder `assets/` (top level in the checkout) goes
into the wheel as `mg_env/assets`, where `mg_env.paths` finds it.
Sub-packages are found, not listed, so a new folder with an __init__.py is shipped automatically.
"""
from setuptools import find_packages, setup

DATA = {"mg_env.assets": "assets"}  # installed name -> checkout folder (data only, never imported)

packages = find_packages(include=["mg_env", "mg_env.*", "agents", "agents.*", "dataset_tools", "dataset_tools.*"])
setup(packages=packages + list(DATA), package_dir=dict(DATA),
      package_data={name: ["**/*.json"] for name in DATA})
