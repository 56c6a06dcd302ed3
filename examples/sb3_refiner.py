"""Stable-Baselines3 on a MultiGrasp env: PPO learns to fix a spoiled grasp, judged by physics.

    python examples/sb3_refiner.py [--steps 3000] [--shift 0.02]

The base agent is the Panda's reference grasp of cube_4cm moved 2 cm sideways along the wrist's y
axis (agents.oracle "reference" with shift): its fingers land on the cube, so the env rejects it
("initial penetration"). `RefineEnv` turns the env into "correct this proposal" (action: a bounded
residual in [-1, 1]^28; observation: the proposal's features), gymnasium's FlattenObservation makes
the Dict one Box, and SB3's PPO with an MLP policy trains on it with nothing else to adapt. The
raw env works too: `mg_env.wrappers.FlatObservation` gives it a fixed-size Box observation.
Prints the deterministic policy's success before and after training (about 2 minutes on 2 cores).
"""
from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mg_env  # noqa: E402
from mg_env.cli import Parser, int_at_least, positive_float, run  # noqa: E402
from agents.base import make_agent  # noqa: E402
from agents.refiner.env import RefineEnv  # noqa: E402


def make_env(shift: float) -> gym.Env:
    env = gym.make(mg_env.env_id("panda", "cube_4cm"), metrics=None)
    return gym.wrappers.FlattenObservation(RefineEnv(env, make_agent("reference", shift=shift, axis=1)))


def success(model, env, n: int = 4) -> float:
    """Deterministic policy's success over n episodes (the env is deterministic: n equal trials)."""
    wins = []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        action, _ = model.predict(obs, deterministic=True)
        wins.append(env.step(action)[4]["success"])
    return float(np.mean(wins))


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--steps", type=int_at_least(1), default=3000, help="env steps (grasps) of PPO training")
    ap.add_argument("--shift", type=positive_float, default=0.02, help="how far the base grasp is spoiled (m)")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="PPO's seed")
    a = ap.parse_args(argv)
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    env = make_env(a.shift)
    check_env(env, warn=True)
    # one-step episodes: gamma is irrelevant; small rollouts so that the policy updates every 64 grasps
    # exploration std 0.3 (SB3's default is 1.0: residuals at the bounds, which break every grasp)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=4, learning_rate=3e-4, seed=a.seed, verbose=0,
                policy_kwargs={"log_std_init": float(np.log(0.3))})
    before = success(model, env)
    model.learn(total_timesteps=a.steps, progress_bar=False)
    after = success(model, env)
    print(f"SB3 PPO, Panda cube_4cm, base grasp shifted {100 * a.shift:.0f} cm: "
          f"success {before:.2f} before, {after:.2f} after {a.steps} grasps")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
