"""Package layout (metadata is in pyproject.toml).

Three import names, one per folder: `mg_env` (the env, its judge and the dataset format), `agents`
(grasp generators) and `dataset_tools` (synthesis and dataset builds), imported by the same names in
a checkout and from the wheel. The shipped data folders go into the wheel inside the packages, where
`mg_env.paths` (and `agents.base.CHECKPOINT_DIR`) find them: `assets/` (pinned geometry, contact
candidates, phrasings; 4.8 MB) as `mg_env/assets`, `datasets/` (v1 and v0h; 6 MB) as `mg_env/_datasets`,
and the default checkpoints in `agents/checkpoints/` (32 MB) as package data of `agents`.
Sub-packages are found, not listed, so a new folder with an __init__.py is shipped automatically.
"""
from setuptools import find_packages, setup

DATA = {"mg_env.assets": "assets", "mg_env._datasets": "datasets"}  # installed name -> checkout folder (data only)
# conversations.jsonl of v1 is regenerated on first load (not in git); lock files are a build's own;
# assets/real/ holds the real objects derived in a checkout (upstream meshes: not ours to redistribute)
EXCLUDE = {"mg_env._datasets": ["*/conversations.jsonl", "*/.lock"], "mg_env.assets": ["real/*"]}

packages = find_packages(include=["mg_env", "mg_env.*", "agents", "agents.*", "dataset_tools", "dataset_tools.*"])
setup(packages=packages + list(DATA), package_dir=dict(DATA),
      package_data={**{name: ["**/*"] for name in DATA}, "agents": ["checkpoints/**/*"]},
      exclude_package_data=EXCLUDE)
