"""Golden verdicts: the cross-machine check. tests/fixtures/golden_verdicts.json holds grasps over all
hands judged once (dataset_tools.golden): "holds" (the plain trial and all K perturbed ones held),
"fails" (none did) and "near" (some did: near a threshold). Re-judged here, on whatever machine CI
runs: every "holds" must hold and every "fails" must fail; the near ones are reported, not asserted."""
import json
from collections import Counter
from pathlib import Path

import gymnasium as gym
import pytest

import mg_env  # noqa: F401

GOLDEN = Path(__file__).parent / "fixtures" / "golden_verdicts.json"


@pytest.mark.slow
@pytest.mark.parametrize("hand", ["allegro", "shadow", "panda"])
def test_golden_verdicts_reproduce_on_this_machine(hand):
    doc = json.loads(GOLDEN.read_text())
    grasps = [g for g in doc["grasps"] if g["hand"] == hand]
    assert {g["label"] for g in grasps} >= {"holds", "fails"}, "the golden set needs both verdicts per hand"
    env = gym.make(f"MultiGrasp-{hand.capitalize()}-v0", objects=sorted({g["object"] for g in grasps}), metrics=None)
    wrong, near = [], Counter()
    for g in grasps:
        env.reset(options={"object": g["object"]})
        info = env.step(g["grasp"])[4]
        assert info["geometry"] == g["geometry"], f"{g['object']}: other geometry here than when the verdict was made"
        if g["label"] == "near":
            near["agree" if info["success"] == g["success"] else "differ"] += 1
        elif info["success"] != (g["label"] == "holds"):
            wrong.append(f"{g['object']} {g['kind']} {g['label']}: now {info['failure'] or 'held'}")
    env.close()
    print(f"{hand}: {len(grasps)} golden grasps, near-threshold ones {dict(near)} (reported, not asserted)")
    assert not wrong, f"{len(wrong)} robust verdicts changed on this machine: {wrong[:5]}"


SHIPPED_SAMPLE = 34  # grasps per hand of the shipped dataset, seeded: ~100 trials, ~15 s


@pytest.mark.slow
def test_the_shipped_dataset_holds_on_this_machine():
    """Issue target: re-judged on another machine, >= 99 % of the shipped grasps hold. Each CI run re-judges a
    seeded sample of v3's grasps (labelled with the robust verdict: the plain trial and all 8 perturbed ones held)."""
    import numpy as np

    from mg_env.datasets import load_dataset

    ds = load_dataset("multigraspset_v3")
    rng = np.random.default_rng(0)
    held, failed = 0, []
    for hand in ("allegro", "shadow", "panda"):
        mine = [g for g in ds.grasps if g.hand == hand]
        sample = [mine[i] for i in sorted(rng.choice(len(mine), SHIPPED_SAMPLE, replace=False))]
        env = gym.make(f"MultiGrasp-{hand.capitalize()}-v0", objects=sorted({g.object_id for g in sample}),
                       split=None, metrics=None)
        for g in sample:
            env.reset(options={"object": g.object_id})
            info = env.step(g.grasp)[4]
            if info["success"]:
                held += 1
            else:
                failed.append(f"{g.grasp_id}: {info['failure']}")
        env.close()
    n = 3 * SHIPPED_SAMPLE
    print(f"shipped v3 grasps held here: {held} / {n}")
    assert held >= 0.99 * n, f"only {held} / {n} shipped grasps hold on this machine: {failed[:5]}"
