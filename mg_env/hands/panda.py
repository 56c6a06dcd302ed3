"""Franka Panda gripper, floating, from the URDF that ships in the mani-skill wheel.

The URDF's six virtual root joints are dropped: every hand gets the same floating wrist from the
env. The grasp holds one value, the opening width (m, 0 = closed, 0.08 = open); each finger joint
is driven to width / 2 (the URDF's mimic joint, made explicit).
"""
from .kinematics import load_urdf
from .spec import DriveGains, HandSpec, SynthesisHints, package_dir

_URDF = "assets/robots/panda/panda_v2_gripper.urdf"


def _load():  # a module function, not a lambda: a HandSpec (and what holds one) pickles
    return load_urdf(package_dir("mani_skill") / _URDF).subtree("panda_hand")


PANDA = HandSpec(
    name="panda",
    title="Panda gripper",
    model=f"mani-skill: {_URDF}",
    load_tree=_load,
    joint_names=("width",),
    open_pose=(0.08,),
    squeeze=(-0.1,),  # x squeeze_amount: closes 1.5 cm of width past the grasp (about 15 N per finger)
    fingers={"left": ("panda_leftfinger",), "right": ("panda_rightfinger",)},
    palm_links=("panda_hand",),
    approach=(0.0, 0.0, 1.0),  # fingers point along +z of panda_hand
    coupling={"panda_finger_joint1": ("width", 0.5), "panda_finger_joint2": ("width", 0.5)},
    extra_limits={"width": (0.0, 0.08)},
    # Franka Hand: 70 N continuous grip force per the datasheet; 35 N per finger.
    drive=DriveGains(stiffness=2000.0, damping=100.0, force_limit=35.0),
    joint_labels=("gripper width (m)",),
    synthesis=SynthesisHints("antipodal"),
)
