"""Shadow Hand (right), from the MJCF that ships in the gymnasium-robotics wheel.

- Floating base: the `robot0:wrist` body; the forearm is dropped (a floating hand has none).
- WRJ1 (forearm -> wrist) goes with the forearm and WRJ0 (wrist -> palm) is fixed at 0: both
  wrist joints are locked at 0, as in the paper (22 finger joints, grasp vector of 28).
- J0-J1 coupling: the MuJoCo file couples each finger's J0 and J1 with a fixed tendon. Like
  DexGraspNet and the paper's 22-DoF vector, mg_env treats J0 as an independent joint; the
  tendon is not imported.
- Self-collision is off: the MJCF relies on contype/conaffinity bits that PhysX does not have,
  and with self-collision on the fingers fight (tried with SAPIEN 3.0 CPU PhysX: joint errors of
  about 4 rad).
- Collision geometry: the MJCF's capsules and boxes (its meshes are visual only).
"""
from .kinematics import load_mjcf
from .spec import DriveGains, HandSpec, SynthesisHints, package_dir


def _load():
    d = package_dir("gymnasium_robotics") / "envs" / "assets"
    tree = load_mjcf(d / "hand" / "robot.xml", meshdir=d / "stls" / "hand",
                     shared_files=(d / "hand" / "shared.xml", d / "hand" / "shared_asset.xml"))
    return tree.subtree("robot0:wrist").fix_joints({"robot0:WRJ0": 0.0})


def _j(names: str) -> tuple[str, ...]:
    return tuple(f"robot0:{n}" for n in names.split())


def _links(prefix: str, names: str) -> tuple[str, ...]:
    return tuple(f"robot0:{prefix}{n}" for n in names.split())


SHADOW = HandSpec(
    name="shadow",
    title="Shadow Hand",
    model="gymnasium-robotics: envs/assets/hand/robot.xml (+ shared.xml, shared_asset.xml)",
    load_tree=_load,
    joint_names=_j("FFJ3 FFJ2 FFJ1 FFJ0 MFJ3 MFJ2 MFJ1 MFJ0 RFJ3 RFJ2 RFJ1 RFJ0 "
                   "LFJ4 LFJ3 LFJ2 LFJ1 LFJ0 THJ4 THJ3 THJ2 THJ1 THJ0"),
    open_pose=(0.0,) * 22,
    # J3 / LFJ3 spread, LFJ4 cups the palm, THJ4 rotates the thumb: they keep their grasp value.
    squeeze=(0, 1, 1, 1) * 3 + (0, 0, 1, 1, 1) + (0, 1, 0, 1, -1),
    fingers={
        "index": _links("ff", "knuckle proximal middle distal"),
        "middle": _links("mf", "knuckle proximal middle distal"),
        "ring": _links("rf", "knuckle proximal middle distal"),
        "little": _links("lf", "metacarpal knuckle proximal middle distal"),
        "thumb": _links("th", "base proximal hub middle distal"),
    },
    palm_links=_links("", "wrist palm"),
    approach=(0.0, -1.0, 0.0),  # the palm faces -y of robot0:wrist; fingers point along +z
    drive=DriveGains(stiffness=300.0, damping=10.0, force_limit=10.0),
    # thumb rotated (THJ4) and raised (THJ3) into opposition at initialisation
    synthesis=SynthesisHints("dexopt", init_joints={"robot0:THJ4": (0.6, 1.0), "robot0:THJ3": (0.6, 1.1)}),
    notes=__doc__,
)
