"""Dataset files, conversations and the build CLI (resume, workers, Ray, determinism)."""
import json
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mg_env.hands import get_hand
from mg_env.objects import load_asset

from dataset_tools import build as B
from mg_env.datasets.conversations import (LEVELS, TYPES, canonical, grasp_placeholder, make_conversations,
                                               parse_answer)
from mg_env.datasets import load_dataset, read_rows
from mg_env.datasets.phrasings import load_phrasings

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"


def test_placeholder_roundtrip_exact():
    rng = np.random.default_rng(0)
    for hand in ("allegro", "shadow", "panda"):
        v = canonical(rng.uniform(-1, 1, get_hand(hand).grasp_dim))
        (h, w), = parse_answer("Sure. " + grasp_placeholder(hand, v) + " ok")
        assert h == hand and np.array_equal(w, v)
    with pytest.raises(ValueError):
        parse_answer("<hand:panda> <grasp>0.1 0.2</grasp>")


def test_phrasing_table_extensible(tmp_path, monkeypatch):
    base = load_phrasings()
    assert len(base["grasp_low"]) >= 10 and len(base["grasp_high"]) >= 8
    extra = tmp_path / "mine.json"
    extra.write_text(json.dumps({"grasp_low": ["Grab that {object} with the {hand}, please."]}))
    monkeypatch.setenv("MG_PHRASINGS", str(extra))
    assert len(load_phrasings()["grasp_low"]) == len(base["grasp_low"]) + 1
    extra.write_text(json.dumps({"grasp_low": ["Grab the {colour} {object}."]}))
    with pytest.raises(ValueError, match="colour"):
        load_phrasings()


def test_fixture_loader_typed_records():
    ds = load_dataset(FIXTURE)
    assert {g.hand for g in ds.grasps} == {"allegro", "shadow", "panda"}
    assert {g.object_id for g in ds.grasps} == {"cube_6cm", "mug_000"}
    for g in ds.grasps:
        assert g.grasp.to_vector().shape == (get_hand(g.hand).grasp_dim,)
        assert isinstance(g.contact_fingers, dict) and isinstance(g.contact_text_detailed, str)
        assert g.max_penetration <= 0.003 and g.drift < 0.02  # held under the six loads of "hold"
    for hand, b in ds.bounds.items():
        assert len(b["lower"]) == len(b["upper"]) == get_hand(hand).grasp_dim
        assert all(lo <= hi for lo, hi in zip(b["lower"], b["upper"]))
    card = (FIXTURE / "README.md").read_text()
    a = ds.stats["per_hand"]["allegro"]
    assert f"| allegro | {a['objects']} | {a['grasps']} | {a['conversations']} |" in card  # the per-hand counts
    for section in ("## Quality per hand", "## Build time", "## Re-check in fresh envs", "## Grasps per part"):
        assert section in card, section
    assert ds.stats["n_conversations"] == len(ds.conversations)
    assert sum(p.stat().st_size for p in FIXTURE.rglob("*") if p.is_file()) < 1_000_000


def test_conversations_parse_back_and_name_real_parts():
    ds = load_dataset(FIXTURE)
    per_grasp = {}
    for c in ds.conversations:
        assert c.type in TYPES and c.level in LEVELS
        per_grasp[c.grasp_ids[0]] = per_grasp.get(c.grasp_ids[0], 0) + 1
        answers = [t["value"] for t in c.conversations if t["from"] == "gpt"]
        parsed = [p for a in answers for p in parse_answer(a)]
        assert len(parsed) == len(c.grasp_ids)
        for (hand, v), gid in zip(parsed, c.grasp_ids):
            rec = ds.grasp(gid)
            assert hand == rec.hand and np.array_equal(v, rec.vector)
        parts = set(load_asset(c.object_id).part_names)
        assert set(c.parts_mentioned) <= parts
        assert c.conversations[0]["value"].startswith("<point>\n")
    assert all(5 <= n <= 10 for n in per_grasp.values()) and len(per_grasp) == len(ds.grasps)
    # texts name only parts of their object: any known part name of another category is absent
    from mg_env.objects.categories import CATEGORIES

    all_parts = {p for cat in CATEGORIES.values() for p in cat.parts}
    for c in ds.conversations:
        own = set(load_asset(c.object_id).part_names)
        text = " ".join(t["value"] for t in c.conversations if t["from"] == "human" or "<grasp>" not in t["value"])
        for p in all_parts - own:
            assert f" {p.replace('_', ' ')} " not in f" {text} ".replace(".", " ").replace(",", " ").replace(":", " ")


def test_conversations_deterministic_and_rewrite_hook():
    rows = read_rows(FIXTURE / "grasps.parquet")
    parts = {o: load_asset(o).part_names for o in {r["object_id"] for r in rows}}
    a = make_conversations(rows, parts, seed=3)
    assert a == make_conversations(rows, parts, seed=3)
    c = make_conversations(rows[:1], parts, seed=3, rewrite=lambda text, ctx: text.upper())
    humans = [t["value"].removeprefix("<point>\n") for conv in c for t in conv["conversations"] if t["from"] == "human"]
    assert humans and all(h == h.upper() for h in humans)
    assert all("<grasp>" in t["value"] for conv in c for t in conv["conversations"] if t["from"] == "gpt"
               and "<grasp>" in t["value"])


PARAMS = {"batch": 8, "steps": 30, "max_rounds": 1}
OBJS = ["cube_6cm", "cylinder_6x12cm"]
HANDS = ["allegro", "panda"]


def _read(d):
    rows = pq.read_table(d / "grasps.parquet").to_pylist()
    return rows, (d / "conversations.jsonl").read_text()


@pytest.mark.slow
def test_interrupted_build_resumes_to_same_result(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sa = B.build(HANDS, OBJS, 1, a, seed=5, params=PARAMS, progress=False)
    assert sa is not None and sa["n_grasps"] >= 2
    assert B.build(HANDS, OBJS, 1, b, seed=5, params=PARAMS, max_shards=1, progress=False) is None
    done = sorted(p.name for p in (b / "shards").glob("*.json"))
    assert len(done) == 1 and not (b / "grasps.parquet").exists()
    mtime = (b / "shards" / done[0]).stat().st_mtime_ns
    # a crash mid-write leaves at most a temp file, never a half shard: simulate one
    (b / "shards" / "cylinder_6x12cm__panda.parquet.xyz.tmp").write_bytes(b"partial")
    sb = B.build(HANDS, OBJS, 1, b, seed=5, params=PARAMS, workers=2, progress=False)
    assert sb is not None
    assert (b / "shards" / done[0]).stat().st_mtime_ns == mtime  # finished shard not redone
    assert _read(a) == _read(b)
    assert sa["per_hand"] == sb["per_hand"]


def test_a_shipped_dataset_keeps_one_copy_of_its_grasps_and_still_finalizes(tmp_path):
    """Shipped datasets keep the shards' .json and grasps.parquet only: the build takes a finished
    shard's rows from grasps.parquet, so finalizing again gives the same rows; a count that disagrees
    with the shard's .json is refused, naming the shard."""
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    before = read_rows(root / "grasps.parquet")
    for p in (root / "shards").glob("*.parquet"):
        p.unlink()
    build = json.loads((root / "build.json").read_text())
    B.finalize(root, build["objects"], build["hands"], build["seed"], request=build, recheck_per_hand=0)
    assert read_rows(root / "grasps.parquet") == before
    assert len(load_dataset(root).grasps) == len(before)
    stats = root / "shards" / "mug_000__panda.json"
    stats.write_text(json.dumps({**json.loads(stats.read_text()), "n_kept": 99}))
    with pytest.raises(ValueError, match="mug_000__panda: grasps.parquet holds .* its .json says 99"):
        B.shard_rows(root, "mug_000", "panda")


@pytest.mark.slow
def test_ray_build_matches_local(tmp_path):
    ray = pytest.importorskip("ray")
    a, b = tmp_path / "a", tmp_path / "b"
    objs, hands = ["cube_6cm"], ["panda"]
    B.build(hands, objs, 2, a, seed=1, params=PARAMS, progress=False)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        B.build(hands, objs, 2, b, seed=1, params=PARAMS, use_ray=True, progress=False)
    finally:
        ray.shutdown()
    assert _read(a) == _read(b)


def test_cli_runs_panda_shard(tmp_path):
    out = tmp_path / "cli"
    assert B.main(["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "1", "--out", str(out)]) == 0
    rows = read_rows(out / "grasps.parquet")
    assert len(rows) == 1 and rows[0]["split"] == "train" and rows[0]["hand"] == "panda"


def test_datasets_load_by_name_and_regenerate_their_conversations(tmp_path, monkeypatch):
    """A shipped dataset may leave conversations.jsonl out of git: loading it by name regenerates the
    file from the grasps and the build seed, with the checksum the manifest recorded."""
    import shutil

    from mg_env.datasets import file_digest, load_dataset

    src = Path(__file__).parents[1] / "datasets" / "multigraspset_v0h"
    dst = tmp_path / "multigraspset_v0h"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("shards", ".lock"))
    (dst / "conversations.jsonl").unlink()
    monkeypatch.setenv("MG_ENV_DATASETS", str(tmp_path))
    ds = load_dataset("multigraspset_v0h")
    assert ds.root == dst and len(ds.conversations) == ds.manifest["counts"]["conversations"]
    assert file_digest(dst / "conversations.jsonl") == file_digest(src / "conversations.jsonl")
    with pytest.raises(FileNotFoundError, match="no dataset 'no_such_set'"):
        load_dataset("no_such_set")
    # a build in progress says how far it is
    part = tmp_path / "partial"
    (part / "shards").mkdir(parents=True)
    (part / "build.json").write_text(json.dumps({"objects": ["cube_4cm", "sphere_6cm"], "hands": ["panda"]}))
    (part / "shards" / "cube_4cm__panda.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="1 of 2 shards finished"):
        load_dataset("partial")


def test_committed_v1_shards_match_their_build_so_any_machine_can_continue_it():
    """datasets/multigraspset_v1 is built shard by shard across machines: every committed shard must
    have the build's parameters and seed (or a rerun would refuse or redo it) and the rows its stats say."""
    root = Path(__file__).parents[1] / "datasets" / "multigraspset_v1"
    build = json.loads((root / "build.json").read_text())
    assert build["grasps_per_object"] == 8 and build["hands"] == ["allegro", "shadow", "panda"]
    from mg_env.objects import list_objects

    assert sorted(build["objects"]) == sorted(list_objects())  # the whole library
    done = sorted((root / "shards").glob("*.json"))
    assert done, "no finished shard committed"
    for path in done:
        s = json.loads(path.read_text())
        assert (s["k"], s["params"]) == (build["grasps_per_object"], build["params"]), path.name
        assert s["seed"] == B.shard_seed(build["seed"], s["object_id"], s["hand"]), path.name
        assert not path.with_suffix(".parquet").exists(), "one copy of the grasps: grasps.parquet"
        rows = B.shard_rows(root, s["object_id"], s["hand"])
        assert len(rows) == s["n_kept"] <= 8 and all(r["split"] in ("train", "val", "test") for r in rows)


V1 = Path(__file__).parents[1] / "datasets" / "multigraspset_v1"


@pytest.mark.slow  # the first load regenerates v1's conversations (not in git) from its grasps
def test_v1_loads_by_name_with_its_counts_splits_and_checksums(monkeypatch):
    """A fresh clone loads the shipped v1 with one call; what it loads is what the build made."""
    from collections import Counter

    from mg_env.datasets import DATASET_FILES, file_digest
    from mg_env.objects import list_objects, split_of

    monkeypatch.chdir(V1.parents[1])  # the checkout's root, as every README command runs
    monkeypatch.delenv("MG_ENV_DATASETS", raising=False)
    ds = load_dataset("multigraspset_v1")
    manifest = json.loads((V1 / "manifest.json").read_text())
    build = manifest["build"]
    # checksums: every file (the regenerated conversations included) is the one the build wrote
    for name in DATASET_FILES:
        assert file_digest(V1 / name) == manifest["files"][name], name
    # counts: the whole library x 3 hands, every grasp of every shard, nothing more
    objects = list_objects()
    assert sorted(build["objects"]) == sorted(objects) and manifest["counts"]["shards"] == 3 * len(objects)
    shards = [json.loads(p.read_text()) for p in sorted((V1 / "shards").glob("*.json"))]
    assert len(shards) == 3 * len(objects)
    assert len(ds.grasps) == manifest["counts"]["grasps"] == sum(s["n_kept"] for s in shards)
    assert len(ds.conversations) == manifest["counts"]["conversations"]
    per_pair = Counter((g.object_id, g.hand) for g in ds.grasps)
    for s in shards:
        assert per_pair[(s["object_id"], s["hand"])] == s["n_kept"] <= build["grasps_per_object"]
    short = {e["shard"] for e in ds.stats["short_shards"]}  # the card lists every pair short of 8, with why
    assert short == {f"{s['object_id']}__{s['hand']}" for s in shards if s["n_kept"] < build["grasps_per_object"]}
    # splits: 80/10/10 by object within each category; every grasp carries its object's split
    assert all(g.split == split_of(g.object_id) for g in ds.grasps)
    by_cat = {}
    for o in objects:
        by_cat.setdefault(load_asset(o).category, Counter())[split_of(o)] += 1
    for cat, c in by_cat.items():
        n = sum(c.values())
        if cat in ("cube", "cylinder", "sphere"):  # the 4 primitives: train only
            assert c["train"] == n, cat
            continue
        for split, frac in (("train", 0.8), ("val", 0.1), ("test", 0.1)):
            assert abs(c[split] - frac * n) <= 1, (cat, dict(c))
    assert {g.split for g in ds.grasps} == {"train", "val", "test"}


V2 = Path(__file__).parents[1] / "datasets" / "multigraspset_v2"


@pytest.mark.slow  # the first load regenerates v2's conversations (not in git) from its grasps
def test_v2_loads_by_name_with_labels_that_have_a_margin(monkeypatch):
    """v2 is v1 re-judged: every grasp is one of v1's, held in the single trial and in all K perturbed
    trials, judged by MuJoCo too; counts, splits and checksums are what the re-judge wrote."""
    from collections import Counter

    from mg_env.datasets import DATASET_FILES, file_digest
    from mg_env.objects import split_of

    monkeypatch.chdir(V2.parents[1])
    monkeypatch.delenv("MG_ENV_DATASETS", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # v2 records its geometry: no GeometryWarning here
        ds = load_dataset("multigraspset_v2")
    manifest = json.loads((V2 / "manifest.json").read_text())
    for name in DATASET_FILES:
        assert file_digest(V2 / name) == manifest["files"][name], name
    rejudge = json.loads((V2 / "rejudge.json").read_text())
    assert rejudge["robust_k"] == 8 and rejudge["cross_check"] == "mujoco"
    per_hand = Counter(g.hand for g in ds.grasps)
    assert per_hand == {h: d["after"] for h, d in rejudge["per_hand"].items()}
    assert len(ds.grasps) == manifest["counts"]["grasps"] and len(ds.conversations) == manifest["counts"]["conversations"]
    assert all(g.robustness == 1.0 and g.cross_check == "mujoco" for g in ds.grasps)
    assert all(g.split == split_of(g.object_id) for g in ds.grasps)
    # every v2 grasp is a v1 grasp (same object, hand and vector), none invented
    v1 = {(g.object_id, g.hand, tuple(np.round(g.vector, 5))) for g in load_dataset("multigraspset_v1").grasps}
    assert all((g.object_id, g.hand, tuple(np.round(g.vector, 5))) in v1 for g in ds.grasps)
