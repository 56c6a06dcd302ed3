"""Tools that build or extend the object library and the grasp dataset.

From a checkout: `python -m dataset_tools.import_mesh`, `python -m dataset_tools.build`. Installed
from the wheel, the same folder is the package `mg_env.dataset_tools` (`python -m
mg_env.dataset_tools.build`): the wheel puts no generic top-level name next to `mg_env`. Modules
in here import each other relatively, so either name works, but only one per process.
"""
import sys as _sys

_TWIN = {"dataset_tools": "mg_env.dataset_tools", "mg_env.dataset_tools": "dataset_tools"}.get(__name__)
if _TWIN in _sys.modules:
    raise ImportError(f"{__name__} imported while {_TWIN} is already loaded: the same files under two names "
                      "would give two copies of every module; use one name per process")
