"""Where the project's shipped data lies (`assets/`: contact candidates, phrasings).

In a checkout it is the top-level folder beside `mg_env/`; the wheel puts the same folder inside
the package (`mg_env/assets`, see setup.py), so one function finds it either way.
"""
from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def shipped_dir(name: str) -> Path:
    """The shipped folder `name` (e.g. "assets"): inside the installed package, else the checkout's."""
    for candidate in (_PACKAGE / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"shipped folder {name!r} is neither in {_PACKAGE} nor in {_PACKAGE.parent}: "
                            "a broken install (reinstall mg_env)")


def asset_path(*parts: str) -> Path:
    """A path under `assets/`, e.g. asset_path("phrasings", "en.json")."""
    return shipped_dir("assets").joinpath(*parts)
