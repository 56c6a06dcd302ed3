"""Grasps kept by the physics filter pass again in fresh envs (determinism of the whole pipeline)."""
import shutil
from pathlib import Path

from dataset_tools.recheck import recheck

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def test_fixture_grasps_recheck_at_100_percent(tmp_path):
    """Every cube grasp of the fixture holds again in fresh envs. The cube's collision model is the box
    itself; a concave object's (the mug's) is CoACD's hulls, computed on each machine, and they differ
    across coacd versions / CPUs: seen here, a fixture Panda grasp on the mug built at 1.6 mm of initial
    penetration read 5.5 mm on another machine (the rule is 3 mm). So the mug's grasps are re-checked and
    reported (recheck.json), and only the machine-independent ones are asserted."""
    from dataset_tools.recheck import recheck_grasps
    from mg_env.datasets import load_dataset

    cube = [(g.grasp_id, g.object_id, g.grasp) for g in load_dataset(FIXTURE).grasps if g.object_id == "cube_6cm"]
    res = recheck_grasps(cube, per_hand=3)
    assert set(res) == {"allegro", "shadow", "panda"}
    for hand, r in res.items():
        assert r["n"] >= 1 and r["success"] == 1.0, (hand, r["failures"])
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    every = recheck(root, per_hand=3)
    assert {h: r["n"] for h, r in every.items()} == {h: min(3, n) for h, n in count_by_hand(root).items()}
    assert (root / "recheck.json").exists()


def count_by_hand(root) -> dict:
    from collections import Counter

    from mg_env.datasets import load_dataset

    return dict(Counter(g.hand for g in load_dataset(root).grasps))
