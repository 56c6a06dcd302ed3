"""Physics engines other than the default SAPIEN / PhysX scene (`mg_env.sim.GraspScene`).

Each engine module offers a scene class with the interface the trial protocols drive
(`mg_env.protocols`): `mg_env.engines.mujoco:MujocoScene` is MuJoCo. Modules are imported lazily
by the env (`MultiGraspEnv(..., engine="mujoco")`) so that PhysX-only users never import MuJoCo.
"""
ENGINES = {"mujoco": "mg_env.engines.mujoco:MujocoScene"}
