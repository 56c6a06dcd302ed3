"""mg_env: multi-hand, language-guided robot grasping on SAPIEN.

Importing mg_env registers the gymnasium ids (cheap: no mesh or physics work happens here).
"""
from .grasp import Grasp
from .hands import HANDS, HandSpec, get_hand, register_hand
from .physics import PhysicsConfig
from .envs import env_id, make_vec, register_envs

register_envs()


def __getattr__(name: str):
    if name == "MultiGraspEnv":  # imports SAPIEN: only on demand
        from .envs.grasp_env import MultiGraspEnv

        return MultiGraspEnv
    raise AttributeError(name)

__all__ = ["Grasp", "HANDS", "HandSpec", "MultiGraspEnv", "PhysicsConfig", "env_id", "get_hand",
           "make_vec", "register_envs", "register_hand"]
__version__ = "0.1.0"
