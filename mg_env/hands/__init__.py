"""Hand specs. `get_hand("allegro")` -> `HandSpec`; `register_hand(spec)` adds a new one."""
from __future__ import annotations

from .allegro import ALLEGRO
from .panda import PANDA
from .shadow import SHADOW
from .spec import FINGERS, DriveGains, HandSpec, package_dir

HANDS: dict[str, HandSpec] = {h.name: h for h in (ALLEGRO, SHADOW, PANDA)}


def get_hand(name: str | HandSpec) -> HandSpec:
    if isinstance(name, HandSpec):
        return name
    key = str(name).lower()
    if key not in HANDS:
        raise ValueError(f"unknown hand {name!r}; allowed: {', '.join(HANDS)}")
    return HANDS[key]


def register_hand(spec: HandSpec) -> HandSpec:
    """Make a new hand known by name (env ids are registered by `mg_env.register_envs`)."""
    HANDS[spec.name] = spec
    return spec


__all__ = ["HANDS", "FINGERS", "DriveGains", "HandSpec", "get_hand", "register_hand", "package_dir"]
