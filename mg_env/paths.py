"""Where the project's shipped data lies (`assets/`: pinned geometry, contact candidates, phrasings;
`datasets/`: the shipped datasets).

In a checkout they are top-level folders beside `mg_env/`; the wheel puts them inside the package
(`mg_env/assets`, `mg_env/_datasets`, see setup.py), so one function finds them either way.
"""
from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
WHEEL_NAMES = {"datasets": "_datasets"}  # where setup.py puts a folder inside the wheel, when not by its own name


def shipped_dir(name: str) -> Path:
    """The shipped folder `name` ("assets", "datasets"): inside the installed package, else the checkout's."""
    for candidate in (_PACKAGE / WHEEL_NAMES.get(name, name), _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"shipped folder {name!r} is neither in {_PACKAGE} nor in {_PACKAGE.parent}: "
                            "a broken install (reinstall mg_env)")


def asset_path(*parts: str) -> Path:
    """A path under `assets/`, e.g. asset_path("phrasings", "en.json")."""
    return shipped_dir("assets").joinpath(*parts)
