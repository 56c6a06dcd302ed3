"""The diffusion baseline: a tiny config trains on the fixture, its loss falls, a stopped run resumes to
the same state, and the agent proposes valid grasps for every hand that vary with the seed."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.base import make_agent
from mg_env.hands import HANDS

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
# A config small enough for seconds of CPU: the plumbing, not the quality.
TINY = ["--dataset", str(FIXTURE), "--width", "32", "--point-width", "32", "--text-width", "16", "--blocks", "1",
        "--n-points", "64", "--objects-per-batch", "2", "--samples-per-object", "8", "--val-every", "10",
        "--log-every", "5", "--ddim-steps", "2", "4", "--val-per-hand", "4", "--checkpoint-every", "7",
        "--lr", "3e-3", "--no-progress"]
STEPS = 40


def fixture_obs(hand: str, object_id: str = "mug_000", instruction: str = "Pick up the mug.") -> dict:
    from mg_env.objects import load_asset

    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
            "hand": list(HANDS).index(hand), "object": object_id, "instruction": instruction}


def train(out: Path, *extra: str) -> dict:
    from agents.train_diffusion import main

    assert main([*TINY, "--out", str(out), "--steps", str(STEPS), *extra]) == 0
    return json.loads((out / "config.json").read_text())


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("diffusion")
    train(out)
    return out


def log_losses(out: Path) -> list[float]:
    return [r["loss"] for r in map(json.loads, (out / "train_log.jsonl").read_text().splitlines())]


def test_tiny_config_trains_and_its_loss_falls(checkpoint):
    cfg = json.loads((checkpoint / "config.json").read_text())
    assert cfg["steps_run"] == STEPS and cfg["ddim_steps"] in (2, 4) and cfg["n_train_samples"] == 69
    assert set(cfg["ddim_choice_val_points_cm"]) == {"2", "4"}
    losses = log_losses(checkpoint)
    assert len(losses) == STEPS // 5
    # the untrained denoiser's loss is ~1 (it predicts ~0 noise of unit variance)
    assert losses[0] > 0.7 and np.mean(losses[-2:]) < 0.75 * losses[0]


def test_a_stopped_run_resumes_to_the_same_state(checkpoint, tmp_path):
    train(tmp_path, "--stop-at", "17")  # as if stopped there: its state on disk, the rest of the run not done
    first = torch.load(tmp_path / "state.pt", weights_only=False)
    assert first["step"] == 17
    cfg = train(tmp_path, "--resume")
    a = torch.load(checkpoint / "state.pt", weights_only=False)
    b = torch.load(tmp_path / "state.pt", weights_only=False)
    assert a["step"] == b["step"] == STEPS and a["best"] == b["best"]
    for part in ("model", "ema", "best_state"):
        for k in a[part]:
            torch.testing.assert_close(a[part][k], b[part][k], rtol=0, atol=0, msg=f"{part}.{k}")
    for k, v in torch.load(checkpoint / "model.pt").items():
        torch.testing.assert_close(torch.load(tmp_path / "model.pt")[k], v, rtol=0, atol=0)
    assert log_losses(tmp_path) == log_losses(checkpoint)  # the resumed log goes on where the first stopped
    assert cfg["ddim_steps"] == json.loads((checkpoint / "config.json").read_text())["ddim_steps"]


def test_agent_gives_valid_grasps_for_every_hand_and_seeds_vary_them(checkpoint):
    agent = make_agent("diffusion", checkpoint=checkpoint)
    assert agent.hands == ("allegro", "shadow", "panda")
    for hand in agent.hands:
        obs = fixture_obs(hand)
        grasps = []
        for seed in (0, 1, 2):
            agent.seed(seed)
            g = agent.act(obs)
            assert g.hand == hand
            g.validated()  # finite, wrist within the env's range: no ValueError
            grasps.append(g.to_vector())
        agent.seed(1)
        np.testing.assert_array_equal(agent.act(obs).to_vector(), grasps[1])  # same seed, same grasp
        assert not np.allclose(grasps[0], grasps[1]) and not np.allclose(grasps[1], grasps[2])
        several = [g.to_vector() for g in agent.decode_batch([obs] * 3)]  # N samples of one request
        assert len({tuple(np.round(v, 6)) for v in several}) == 3


def test_options_and_missing_checkpoints_are_clear(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="ddim_steps must be >= 1"):
        make_agent("diffusion", checkpoint=checkpoint, ddim_steps=0)
    with pytest.raises(ValueError, match=r"eta must be in \[0, 1\]"):
        make_agent("diffusion", checkpoint=checkpoint, eta=2)
    with pytest.raises(FileNotFoundError, match="model.pt"):
        make_agent("diffusion", checkpoint=tmp_path)
    best = make_agent("diffusion", checkpoint=checkpoint, samples=3, backoff=True)
    best.seed(0)
    best.act(fixture_obs("panda")).validated()


def test_the_default_checkpoint_loads_and_proposes():
    agent = make_agent("diffusion")
    assert agent.hands == ("allegro", "shadow", "panda")
    agent.seed(0)
    assert agent.act(fixture_obs("shadow")).validated()[0].hand == "shadow"
