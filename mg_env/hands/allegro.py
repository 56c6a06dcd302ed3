"""Allegro Hand (right), from the URDF that ships in the mani-skill wheel."""
from .kinematics import load_urdf
from .spec import DriveGains, HandSpec, SynthesisHints, package_dir

_URDF = "assets/robots/allegro/allegro_hand_right.urdf"
_J = [f"joint_{i}.0" for i in range(16)]


def _finger(first: int) -> tuple[str, ...]:
    return tuple(f"link_{i}.0" for i in range(first, first + 4)) + (f"link_{first + 3}.0_tip",)


def _load():  # a module function, not a lambda: a HandSpec (and what holds one) pickles
    return load_urdf(package_dir("mani_skill") / _URDF)


ALLEGRO = HandSpec(
    name="allegro",
    title="Allegro Hand",
    model=f"mani-skill: {_URDF}",
    load_tree=_load,
    joint_names=tuple(_J),
    # index, middle, ring: [abduction, 3 x flexion]; thumb: [opposition, abduction-ish, 2 x flexion]
    open_pose=(0.0, 0.0, 0.0, 0.0) * 3 + (0.3, 0.0, 0.0, 0.0),
    squeeze=(0.0, 1.0, 1.0, 1.0) * 3 + (0.0, 1.0, 1.0, 1.0),
    fingers={"index": _finger(0), "middle": _finger(4), "ring": _finger(8), "thumb": _finger(12)},
    palm_links=("base_link",),
    approach=(1.0, 0.0, 0.0),  # the palm faces +x of base_link; fingers point along +z
    drive=DriveGains(stiffness=300.0, damping=10.0, force_limit=10.0),  # URDF effort limit 10
    # thumb turned into opposition (joint_12) and abducted (joint_13) at initialisation
    synthesis=SynthesisHints("dexopt", init_joints={"joint_12.0": (0.9, 1.4), "joint_13.0": (0.2, 0.8)}),
)
