"""The RL refiner (agents/refiner): bounded valid outputs, training that fixes a spoiled base agent,
checkpoints that reload, and the env as standard RL libraries use it."""
from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import mg_env
from agents.base import make_agent
from agents.refiner.agent import Refined, load_refiner
from agents.refiner.env import RefineEnv, RewardWeights
from agents.refiner.features import ACTION_DIM, RESIDUAL, STATE_DIM, apply_residual, refiner_features
from agents.refiner.policy import RefinerPolicy
from mg_env.reference_grasps import good_grasps

HANDS = ("allegro", "shadow", "panda")


@pytest.mark.parametrize("hand", HANDS)
def test_residual_keeps_a_valid_grasp_within_bounds(hand):
    obj, g = good_grasps()[hand]
    spec = g.spec
    rng = np.random.default_rng(0)
    squeeze = np.abs(np.asarray(spec.squeeze))
    for _ in range(50):
        r = rng.uniform(-3, 3, ACTION_DIM)  # beyond [-1, 1]: clipped
        out = apply_residual(g, r)
        out.validated(strict=True)  # joints within limits, wrist within the workspace
        local = Rotation.from_rotvec(g.rotation).inv().apply(out.position - g.position)
        assert np.all(np.abs(local) <= RESIDUAL.position + 1e-9)
        turn = (Rotation.from_rotvec(g.rotation).inv() * Rotation.from_rotvec(out.rotation)).magnitude()
        assert turn <= np.sqrt(3) * RESIDUAL.rotation + 1e-9
        assert np.all(np.abs(out.joints - g.joints) <= RESIDUAL.closure * squeeze + 1e-9)  # along the synergy
    closed = apply_residual(g, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert np.allclose(closed.joints, spec.closed_pose(g.joints, RESIDUAL.closure))
    with pytest.raises(ValueError, match="residual"):
        apply_residual(g, np.full(ACTION_DIM, np.nan))
    with pytest.raises(ValueError, match="residual"):
        apply_residual(g, np.zeros(3))


@pytest.mark.parametrize("hand", HANDS)
def test_refined_agent_output_is_valid_for_any_policy(hand):
    """Even a policy with huge weights gives a grasp the env accepts as valid input."""
    obj, g = good_grasps()[hand]
    env = gym.make(mg_env.env_id(hand, obj), metrics=None)
    obs, _ = env.reset(seed=0)
    policy = RefinerPolicy()
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(100.0)
    agent = Refined(make_agent("reference"), policy)
    out = agent.act(obs)
    out.validated(strict=True)
    f = refiner_features(obs, g)
    assert f["points"].shape == (256, 3) and f["state"].shape == (STATE_DIM,)
    assert np.all(np.isfinite(f["state"]))


def test_refine_env_spaces_are_equal_across_hands_and_pass_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    envs = []
    for hand in ("allegro", "panda"):
        obj, _ = good_grasps()[hand]
        envs.append(RefineEnv(gym.make(mg_env.env_id(hand, obj), metrics=None).unwrapped, make_agent("reference")))
    assert envs[0].observation_space == envs[1].observation_space
    assert envs[0].action_space == envs[1].action_space
    check_env(envs[1], skip_render_check=True)
    sb3_check_env(gym.wrappers.FlattenObservation(envs[1]), warn=True)
    from mg_env.wrappers import FlatObservation

    flat = FlatObservation(gym.make(mg_env.env_id("panda", "cube_4cm"), metrics=None), n_points=64)
    obs, _ = flat.reset(seed=0)
    assert obs.shape == flat.observation_space.shape and flat.observation_space.contains(obs)
    sb3_check_env(flat, warn=True)
    with pytest.raises(ValueError, match="n_points"):
        FlatObservation(gym.make(mg_env.env_id("panda", "cube_4cm")), n_points=0)


def test_refine_env_rewards_success_and_penalises_distance():
    obj, _ = good_grasps()["panda"]
    env = RefineEnv(gym.make(mg_env.env_id("panda", obj), metrics=None), make_agent("reference"),
                    reward=RewardWeights(contact=0.0, fit=0.0, proposal=0.1))
    env.reset(seed=0)
    _, r0, term, _, info = env.step(np.zeros(ACTION_DIM))  # the unspoiled reference holds
    assert info["success"] and term and r0 == pytest.approx(1.0)
    env.reset(seed=0)
    a = np.zeros(ACTION_DIM)
    a[1] = 1.0  # 3 cm sideways: the fingers land on the cube
    _, r1, _, _, info = env.step(a)
    assert not info["success"] and r1 < 0.0
    with pytest.raises(ValueError, match="residual"):
        env.step(np.zeros(5))


def test_refine_env_asks_the_given_instructions_and_caches_per_instruction():
    obj, _ = good_grasps()["panda"]
    seen = []
    reference = make_agent("reference")

    def proposer(obs):
        seen.append(obs["instruction"])
        return reference.act(obs)

    asks = {obj: ["grasp it by the side", "hold the top"]}
    env = RefineEnv(gym.make(mg_env.env_id("panda", obj), metrics=None), proposer, deterministic=True, instructions=asks)
    env.reset(seed=0)
    for _ in range(11):
        env.reset()
    assert sorted(seen) == sorted(asks[obj])  # both asked, each proposed once (the cache is per instruction)
    env.reset(options={"object": obj, "instruction": "a new one"})  # options still override
    assert seen[-1] == "a new one"
    env = RefineEnv(gym.make(mg_env.env_id("panda", obj), metrics=None), proposer, instructions={})
    env.reset(seed=1)
    assert seen[-1] == ""  # an object without instructions gets the empty one


def test_train_instructions_are_the_objects_own_train_requests():
    from agents.refiner.train import parse_args, train_instructions
    from agents.samples import load_samples

    data = "datasets/multigraspset_v0h"
    args = parse_args(["--dataset", data, "--instructions-per-object", "3"])
    train = load_samples(data, "train", hands=["allegro"])
    objects = sorted({s.object_id for s in train})[:2]
    asks = train_instructions(args, "allegro", objects)
    assert sorted(asks) == objects
    for o, mine in asks.items():
        own = {s.instruction for s in train if s.object_id == o}
        assert 1 <= len(mine) <= 3 and len(set(mine)) == len(mine) and set(mine) <= own
    assert train_instructions(parse_args(["--dataset", data, "--instructions-per-object", "0"]), "allegro", objects) is None


def test_make_vec_mixes_hands_behind_a_common_wrapper():
    objs = [good_grasps()[h][0] for h in ("allegro", "panda")]
    venv = mg_env.make_vec([mg_env.env_id("allegro", objs[0]), mg_env.env_id("panda", objs[1])], num_envs=2,
                           vectorization_mode="sync", metrics=None,
                           wrappers=[lambda e: RefineEnv(e, make_agent("reference"))])
    obs, _ = venv.reset(seed=0)
    assert obs["state"].shape == (2, STATE_DIM)
    _, reward, term, _, info = venv.step(np.zeros((2, ACTION_DIM), np.float32))
    assert term.all() and list(info["final_info"]["hand"]) == ["allegro", "panda"]
    assert info["final_info"]["success"].all()  # both reference grasps hold
    venv.close()


@pytest.mark.slow
def test_tiny_training_fixes_a_spoiled_base_agent_and_checkpoints_reload(tmp_path):
    """PPO on the Panda reference grasp shifted 2 cm (rejected by physics) learns to move it back."""
    from agents.refiner import train

    out = tmp_path / "rf"
    base = '{"shift": 0.02, "axis": 1}'
    args = ["--hands", "panda", "--objects", "cube_4cm", "--bases", f"reference:{base}", "--num-envs", "2",
            "--init-std", "0.3", "--num-steps", "16", "--total-steps", "1920", "--checkpoint-every", "20", "--out", str(out)]
    assert train.main(args) == 0
    rows = list(csv.DictReader(open(out / "train_log.csv")))
    first = np.mean([float(r["success"]) for r in rows[:5]])
    last = np.mean([float(r["success"]) for r in rows[-5:]])
    assert last > first + 0.05, (first, last)  # the stochastic policy holds more often (CI: 0.09 -> 0.17 at 1,280)

    spoiled = make_agent("reference", shift=0.02, axis=1)
    env = gym.make(mg_env.env_id("panda", "cube_4cm"), metrics=None)
    obs, _ = env.reset(seed=0)
    assert env.step(spoiled.act(obs))[1] == 0.0  # the base alone fails
    refined = Refined(spoiled, str(out))
    g = refined.act(obs)
    true = good_grasps()["panda"][1]
    assert abs(g.position[1] - true.position[1]) < 0.6 * 0.02  # at least 40 % of the 2 cm shift along y undone
    #                                                             (read 48 % under the geometric penetration rule)
    assert env.step(g)[1] == 1.0  # and physics now accepts it

    # the checkpoint reloads to the same outputs; resume continues the step count
    again = Refined(spoiled, load_refiner(out))
    assert np.allclose(again.act(obs).to_vector(), g.to_vector())
    assert train.main(args[:-4] + ["--total-steps", "1984", "--resume", "--out", str(out)]) == 0
    rows2 = list(csv.DictReader(open(out / "train_log.csv")))
    assert int(rows2[-1]["env_steps"]) == 1984 and len(rows2) == len(rows) + 2


def test_per_hand_bounds_are_parsed_checked_stored_and_applied(tmp_path):
    """A checkpoint trained with a wider Panda reach (panda.position=0.06) is applied with that reach;
    the other hands and checkpoints without overrides keep features.RESIDUAL."""
    import json

    from agents.refiner.features import parse_bounds, residual_bounds

    overrides = parse_bounds(["panda.position=0.06"])
    bounds = residual_bounds(overrides)
    assert bounds["panda"].position == 0.06 and bounds["panda"].rotation == RESIDUAL.rotation
    assert bounds["allegro"] == RESIDUAL and bounds["shadow"] == RESIDUAL
    for bad, what in [("panda.position", "HAND.FIELD=VALUE"), ("hand.position=0.1", "hand must be one of"),
                      ("panda.reach=0.1", "field must be one of"), ("panda.position=3", r"in \[0, 1\]")]:
        with pytest.raises(ValueError, match=what):
            parse_bounds([bad])

    policy = RefinerPolicy()
    with torch.no_grad():  # mean u = +5 on the wrist's y move for every hand: residual tanh(5) ~ 1
        policy.mean.bias.view(3, ACTION_DIM)[:, 1] = 5.0
    torch.save(policy.state_dict(), tmp_path / "policy.pt")
    (tmp_path / "config.json").write_text(json.dumps({"bounds_overrides": overrides}))
    for hand, reach in [("panda", 0.06), ("allegro", RESIDUAL.position)]:
        obj, g = good_grasps()[hand]
        env = gym.make(mg_env.env_id(hand, obj), metrics=None)
        obs, _ = env.reset(seed=0)
        out = Refined(make_agent("reference"), str(tmp_path)).act(obs)
        local = Rotation.from_rotvec(g.rotation).inv().apply(out.position - g.position)
        assert abs(local[1] - reach) < 1e-3 * reach, (hand, local)
        env.close()
    (tmp_path / "config.json").unlink()  # an older checkpoint: the default reach
    assert load_refiner(tmp_path).bounds["panda"] == RESIDUAL


def test_overlapped_rollout_trains_on_every_batch_and_closes_cleanly(tmp_path):
    """--rollout overlap: each update gets its own batch (one update behind), the log counts every grasp,
    and a mode that does not exist is refused before any process starts."""
    from agents.refiner import train

    out = tmp_path / "rf"
    args = ["--hands", "panda", "--objects", "cube_4cm", "--bases", 'reference:{"shift": 0.02, "axis": 1}',
            "--num-envs", "2", "--num-steps", "8", "--total-steps", "48", "--rollout", "overlap", "--out", str(out)]
    assert train.main(args) == 0
    rows = list(csv.DictReader(open(out / "train_log.csv")))
    assert [int(r["env_steps"]) for r in rows] == [16, 32, 48]
    assert all(r["env_step_median_ms"] != "" for r in rows)  # the workers' own trial times came back
    assert load_refiner(out).bounds["panda"] == RESIDUAL
    with pytest.raises(SystemExit) as e:
        train.main(args[:-4] + ["--rollout", "async", "--out", str(tmp_path / "no")])
    assert e.value.code == 2 and not (tmp_path / "no").exists()


def test_missing_refiner_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        load_refiner(tmp_path / "nothing")
    default = Refined(make_agent("reference"), None)  # no refiner given: the documented default
    assert default.refiner is not None


@pytest.mark.slow
def test_sb3_example_trains_on_the_wrapped_env():
    """The Stable-Baselines3 example runs end to end (SB3's PPO on RefineEnv + FlattenObservation)."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "examples" / "sb3_refiner.py"
    out = subprocess.run([sys.executable, str(script), "--steps", "128"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "success" in out.stdout and "before" in out.stdout and "after 128 grasps" in out.stdout


def test_gate_learns_which_proposals_hold_and_the_refined_agent_keeps_those(tmp_path):
    """agents/refiner/gate.py on physics verdicts: reference grasps (hold) and the same grasps 15 cm off
    (fail); a gated Refined agent leaves a proposal the gate trusts as it is and refines the others."""
    import json

    from agents.refiner.gate import GateArgs, load_gate, select_threshold, train_gate

    records = []
    for hand in HANDS:
        obj, g = good_grasps()[hand]
        env = gym.make(mg_env.env_id(hand, obj), metrics=None)
        env.reset(seed=0)
        for shift in ([0, 0, 0], [0.15, 0, 0], [0, 0.15, 0], [0, 0, 0.15]):
            moved = type(g)(g.hand, g.position + np.array(shift), g.rotation, g.joints)
            info = env.step(moved)[4]
            assert info["success"] == (shift == [0, 0, 0]), info["failure"]  # physics' verdict, not assumed
            records.append({"id": f"{hand}{shift}", "object": obj, "hand": hand, "grasp": moved.to_vector().tolist(),
                            "success": info["success"]})
        env.close()
    run = tmp_path / "run"
    run.mkdir()
    (run / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    summary = train_gate(GateArgs(runs=(str(run),), out=str(tmp_path / "gate"), holdout=0.0, epochs=200))
    assert summary["samples"] == 12 and summary["held_rate"] == 0.25 and summary["fit_auc"] == 1.0
    gate = load_gate(tmp_path / "gate")
    # picking the threshold: a "refined" run that holds exactly where the base failed -> the gate routes each
    # sample to the run that held (verdicts made up here: this checks the bookkeeping, physics judged above)
    other = tmp_path / "refined_run"
    other.mkdir()
    (other / "records.jsonl").write_text("".join(json.dumps({**r, "success": not r["success"]}) + "\n" for r in records))
    sel = select_threshold(gate, str(run), str(other))
    assert sel["base_success"] == 0.25 and sel["refined_success"] == 0.75 and sel["gated_success"] == 1.0

    obj, g = good_grasps()["allegro"]
    obs, _ = gym.make(mg_env.env_id("allegro", obj), metrics=None).reset(seed=0)
    policy = RefinerPolicy()
    with torch.no_grad():
        policy.mean.bias.fill_(1.0)  # a refiner that always moves the grasp
    base = make_agent("reference")
    kept = Refined(base, policy, gate=gate).act(obs)
    np.testing.assert_allclose(kept.to_vector(), base.act(obs).to_vector())  # trusted: not refined
    moved = Refined(base, policy, gate=gate, gate_threshold=1.0).act(obs)  # nothing is trusted
    assert np.abs(moved.to_vector() - kept.to_vector()).max() > 1e-3
    with pytest.raises(ValueError, match="gate_threshold"):
        Refined(base, policy, gate=gate, gate_threshold=1.5)
    with pytest.raises(FileNotFoundError, match="gate.pt"):
        load_gate(tmp_path)


def test_landscape_reproduces_the_verdicts_and_refuses_test_runs(tmp_path):
    import json

    from agents.refiner.landscape import main, probe_hand

    obj, grasp = good_grasps()["panda"]
    far = grasp.to_vector().copy()
    far[:3] += 0.3  # 30 cm away: nothing to hold
    records = [{"hand": "panda", "object": obj, "instruction": "", "seed": 0, "grasp": list(v), "success": ok}
               for v, ok in ((grasp.to_vector(), True), (far, False))]
    res = probe_hand("panda", records, k=2, sigma=0.0, seed=0)  # sigma 0: the "random" residuals are zero
    assert res["reproduced"] == 1.0 and res["holds_kept"] == 1.0 and res["rescued_any"] == 0.0
    assert set(res["fixed"]) == {"close +0.5", "open 0.5", "push 3 mm", "back 3 mm"}
    (tmp_path / "run.json").write_text(json.dumps({"split": "test"}))
    (tmp_path / "records.jsonl").write_text("")
    with pytest.raises(ValueError, match="test-split"):
        main(["--run", str(tmp_path)])


def test_an_older_train_log_gets_the_new_columns_before_resume_appends(tmp_path):
    from agents.refiner.train import upgrade_log

    log = tmp_path / "train_log.csv"
    log.write_text("update,env_steps,reward\n1,96,0.5\n2,192,0.6\n")
    upgrade_log(log, ["update", "env_steps", "env_step_median_ms", "reward"])
    rows = list(csv.DictReader(open(log)))
    assert [r["reward"] for r in rows] == ["0.5", "0.6"] and rows[0]["env_step_median_ms"] == ""
