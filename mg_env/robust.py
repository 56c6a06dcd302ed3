"""The robust verdict: one grasp judged under K seeded perturbations (wrist, friction, mass).

`env.step(grasp)` stays one trial, fast and deterministic. `robust_verdict(env, grasp)` runs the same
trial K times, each with the wrist moved by up to ROBUST_POSITION / ROBUST_ROTATION and the friction
and the object's mass scaled by up to ROBUST_FRICTION / ROBUST_MASS (mg_env.physics, with reasons),
and returns the fraction held: a verdict with a margin, the same on any machine whose floats differ
in the last bits. Seeded: equal (grasp, seed) give equal perturbations. With `stop_on_failure` (an
all-or-nothing filter) it stops at the first perturbation that fails.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from .grasp import Grasp, as_grasp
from .physics import ROBUST_FRICTION, ROBUST_K, ROBUST_MASS, ROBUST_POSITION, ROBUST_ROTATION


def perturbations(k: int, seed: int) -> list[dict]:
    """K perturbations: wrist offset (m), wrist turn (rotation vector, rad), friction and mass factors."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        out.append({"offset": rng.uniform(-ROBUST_POSITION, ROBUST_POSITION, 3),
                    "turn": axis * rng.uniform(-ROBUST_ROTATION, ROBUST_ROTATION),
                    "friction": 1.0 + rng.uniform(-ROBUST_FRICTION, ROBUST_FRICTION),
                    "mass": 1.0 + rng.uniform(-ROBUST_MASS, ROBUST_MASS)})
    return out


def perturbed(grasp: Grasp, p: dict) -> Grasp:
    """The grasp with its wrist moved and turned (about the wrist's own origin)."""
    R = Rotation.from_rotvec(p["turn"]) * Rotation.from_rotvec(grasp.rotation)
    return Grasp(grasp.hand, grasp.position + p["offset"], R.as_rotvec(), grasp.joints)


def with_density(asset, density: float):
    """The asset with another density (mass) and the same geometry: what is derived from the mesh and
    hulls (collision model, digest, clouds) is shared, not recomputed."""
    out = dataclasses.replace(asset, density=float(density))
    for key, value in asset.__dict__.items():
        if key.startswith("_"):
            out.__dict__[key] = value
    return out


def robust_verdict(env, grasp, k: int = ROBUST_K, seed: int = 0, stop_on_failure: bool = False) -> dict:
    """{"robustness": held trials / K, "held": [bool per trial run],
    "failures": [failure text per trial run]} for `grasp` on the env's current object. The env's
    physics and object are restored afterwards."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"robust_verdict: k must be an integer >= 1, got {k!r}")
    base = env.unwrapped
    if base.asset is None:
        raise RuntimeError("call reset() before robust_verdict()")
    grasp, _ = as_grasp(grasp, base.spec_hand).validated(strict=base.strict)
    scene, physics, asset = base.sim, base.sim.physics, base.asset
    held, failures = [], []
    try:
        for p in perturbations(int(k), seed):
            scene.physics = dataclasses.replace(physics, friction=min(10.0, physics.friction * p["friction"]))
            scene.set_object(with_density(asset, asset.density * p["mass"]))
            g, _ = perturbed(grasp, p).validated()
            info = base.run_trial(g)
            held.append(bool(info["success"]))
            failures.append(info["failure"])
            if stop_on_failure and not held[-1]:
                break
    finally:
        scene.physics = physics
        scene.set_object(asset)
    # a trial not run after a failure (stop_on_failure) counts as not held: a lower bound then
    return {"robustness": sum(held) / int(k), "held": held, "failures": failures, "k": int(k)}
