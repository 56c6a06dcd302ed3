"""Package layout (metadata is in pyproject.toml).

The checkout keeps `agents/` and `dataset_tools/` at the top (the documented layout; `python -m
agents.evaluate` and `python -m dataset_tools.build` run from the repository root), but the wheel
installs them as `mg_env.agents` and `mg_env.dataset_tools`, so that no generic top-level
`agents` / `dataset_tools` package is put next to `mg_env` (a user may have their own `agents`).
Sub-packages are found, not listed, so a new folder with an __init__.py is shipped automatically.
"""
from setuptools import find_packages, setup

NESTED = {"agents": "mg_env.agents", "dataset_tools": "mg_env.dataset_tools"}  # folder -> installed name

packages = find_packages(include=["mg_env", "mg_env.*"])
for folder, name in NESTED.items():
    packages += [name + sub[len(folder):] for sub in find_packages(include=[folder, folder + ".*"])]

setup(packages=packages, package_dir={name: folder for folder, name in NESTED.items()})
