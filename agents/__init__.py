"""Grasp generators that call env.step(grasp)."""
import sys as _sys

# The wheel installs this folder as mg_env.agents (see setup.py); a checkout runs it as agents. One name per
# process, or every module (and the agent registry) would exist twice.
_TWIN = {"agents": "mg_env.agents", "mg_env.agents": "agents"}.get(__name__)
if _TWIN in _sys.modules:
    raise ImportError(f"{__name__} imported while {_TWIN} is already loaded; use one name per process")
