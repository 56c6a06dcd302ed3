"""Grasps kept by the physics filter pass again in fresh envs (determinism of the whole pipeline)."""
import shutil
from pathlib import Path

from dataset_tools.recheck import recheck

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def test_fixture_grasps_recheck_at_100_percent(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    res = recheck(root, per_hand=3)
    assert set(res) == {"allegro", "shadow", "panda"}
    for hand, r in res.items():
        assert r["n"] >= 1 and r["success"] == 1.0, (hand, r["failures"])
    assert (root / "recheck.json").exists()
