"""Hand specs. `get_hand("allegro")` -> `HandSpec`; `register_hand(spec)` adds a new one."""
from __future__ import annotations

from .allegro import ALLEGRO
from .panda import PANDA
from .shadow import SHADOW
from .spec import FINGERS, DriveGains, HandSpec, package_dir

HANDS: dict[str, HandSpec] = {h.name: h for h in (ALLEGRO, SHADOW, PANDA)}
# The env's `hand` observation is the index of the hand in HANDS: a hand keeps its index forever
# (registration only appends), and the observation space is Discrete(MAX_HANDS) whatever is registered.
MAX_HANDS = 32


def get_hand(name: str | HandSpec) -> HandSpec:
    if isinstance(name, HandSpec):
        return name
    key = str(name).lower()
    if key not in HANDS:
        raise ValueError(f"unknown hand {name!r}; allowed: {', '.join(HANDS)}")
    return HANDS[key]


def register_hand(spec: HandSpec) -> HandSpec:
    """Make a new hand known by name (env ids are registered by `mg_env.register_envs`)."""
    if spec.name not in HANDS and len(HANDS) >= MAX_HANDS:
        raise ValueError(f"at most {MAX_HANDS} hands can be registered")
    HANDS[spec.name] = spec
    return spec


__all__ = ["HANDS", "MAX_HANDS", "FINGERS", "DriveGains", "HandSpec", "get_hand", "register_hand", "package_dir"]
