"""Dataset files and a typed loader.

Layout of a dataset folder:
- shards/<object>__<hand>.parquet + .json: one per (object, hand); the .json (stats) is written
  last, both atomically (temp file + os.replace): a shard is finished iff its .json exists.
- grasps.parquet: all kept grasps (one row each, see GRASP_SCHEMA).
- conversations.jsonl: LLaVA-style conversations, each referencing rows by `grasp_ids`. Derived
  deterministically from the grasps and the build seed: a shipped dataset may leave it out of git
  (v1 does); `load_dataset` regenerates it and checks it against the manifest's checksum.
- bounds.json: per hand, per grasp dimension, lower / upper over the train split (for binning).
- stats.json, README.md: counts (Table-1 style) and acceptance rates per hand.
- build.json: the build parameters, written first (marks the folder as a dataset of this tool).
- manifest.json: written LAST by the build: the build parameters, counts, the sha256 of every
  file above and the geometry digest of every object (`Asset.geometry`: the mesh and collision
  model its grasps were judged with). `load_dataset` checks it, so a build killed during the final
  merge (or a file edited since) is refused instead of loading as a smaller dataset, and it warns,
  naming the objects, when this machine's geometry is not the one the labels were made with. It also
  refuses grasp ids that appear twice and per-hand counts of stats.json that disagree with the rows.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mg_env.cache import atomic_write_bytes
from mg_env.grasp import Grasp
from mg_env.hands import get_hand

MANIFEST = "manifest.json"
BUILD_FILE = "build.json"
MANIFEST_FORMAT = "mg_env-grasp-dataset/1"
DATASET_FILES = ("grasps.parquet", "conversations.jsonl", "bounds.json", "stats.json", "README.md")

GRASP_SCHEMA = pa.schema([
    ("grasp_id", pa.string()), ("hand", pa.string()), ("object_id", pa.string()), ("category", pa.string()),
    ("split", pa.string()), ("source", pa.string()), ("grasp", pa.list_(pa.float64())),
    ("closed_grasp", pa.list_(pa.float64())),  # the hand as the simulation closed it (null in older builds)
    ("energy", pa.float64()), ("lift_height", pa.float64()), ("drift", pa.float64()),
    ("max_penetration", pa.float64()), ("penetration_cm", pa.float64()), ("q1", pa.float64()),
    ("fingers_in_contact", pa.list_(pa.string())), ("contact_parts", pa.list_(pa.string())),
    ("contact_fingers", pa.string()),  # JSON {finger: [parts]}
    ("contacts", pa.string()),  # JSON of mg_env.metrics ContactRecord
    ("contact_text_detailed", pa.string()), ("contact_text_general", pa.string()),
    # second judge (build --cross-check, synth/cross_check.py); null when not cross-checked
    ("cross_check", pa.string()), ("cross_check_success", pa.bool_()), ("cross_check_failure", pa.string()),
    # fraction of the K perturbed trials held when the label was made with a margin (rejudge --robust); null before
    ("robustness", pa.float64()),
])


def rows_to_table(rows: list[dict]) -> pa.Table:
    cols = {}
    for f in GRASP_SCHEMA:
        vals = [r.get(f.name) for r in rows]
        if f.name in ("contact_fingers", "contacts"):
            vals = [json.dumps(v, sort_keys=True) for v in vals]
        cols[f.name] = vals
    return pa.table(cols, schema=GRASP_SCHEMA)


def write_parquet(path: Path, rows: list[dict]) -> None:
    sink = pa.BufferOutputStream()
    pq.write_table(rows_to_table(rows), sink, compression="zstd")
    atomic_write_bytes(Path(path), sink.getvalue().to_pybytes())


def read_rows(path: Path) -> list[dict]:
    """The rows of a grasps parquet, with every column of GRASP_SCHEMA (None where an older file lacks one)."""
    rows = pq.read_table(path).to_pylist()
    for r in rows:
        for f in GRASP_SCHEMA.names:
            r.setdefault(f, None)
        for k in ("contact_fingers", "contacts"):
            r[k] = json.loads(r[k]) if r[k] else {}
    return rows


def grasp_bounds(rows: list[dict], split: str = "train") -> dict:
    out = {}
    for hand in sorted({r["hand"] for r in rows}):
        V = np.array([r["grasp"] for r in rows if r["hand"] == hand and r["split"] == split])
        spec = get_hand(hand)
        dims = ["x", "y", "z", "rx", "ry", "rz", *spec.joint_names]
        if len(V) == 0:
            continue
        out[hand] = {"split": split, "n_grasps": int(len(V)), "dims": dims,
                     "lower": V.min(0).tolist(), "upper": V.max(0).tolist()}
    return out


# --- loader ---------------------------------------------------------------------------------------
@dataclass
class GraspRecord:
    grasp_id: str
    hand: str
    object_id: str
    category: str
    split: str
    source: str
    vector: np.ndarray
    energy: float | None
    lift_height: float
    drift: float
    max_penetration: float
    penetration_cm: float
    q1: float | None
    fingers_in_contact: list[str]
    contact_parts: list[str]
    contact_fingers: dict[str, list[str]]
    contacts: dict
    contact_text_detailed: str
    contact_text_general: str | None
    closed_grasp: list | None = None  # the hand as the simulation closed it (None in builds before it)
    cross_check: str | None = None  # the second engine, None when the build did not cross-check
    cross_check_success: bool | None = None
    cross_check_failure: str | None = None
    robustness: float | None = None  # held fraction of the perturbed trials at labelling; None: one trial

    @property
    def grasp(self) -> Grasp:
        return Grasp.from_vector(self.hand, self.vector)


@dataclass
class Conversation:
    id: str
    object_id: str
    type: str
    level: str
    hands: list[str]
    grasp_ids: list[str]
    parts_mentioned: list[str]
    conversations: list[dict]


@dataclass
class GraspDataset:
    root: Path
    grasps: list[GraspRecord]
    conversations: list[Conversation]
    bounds: dict
    stats: dict
    manifest: dict = field(default_factory=dict)  # build parameters, counts, checksums ({} if built before)
    _by_id: dict = field(default_factory=dict, repr=False)

    def grasp(self, grasp_id: str) -> GraspRecord:
        if not self._by_id:
            self._by_id = {g.grasp_id: g for g in self.grasps}
        return self._by_id[grasp_id]

    def select(self, hand: str | None = None, split: str | None = None) -> list[GraspRecord]:
        return [g for g in self.grasps if (hand is None or g.hand == hand) and (split is None or g.split == split)]


def file_digest(path: Path) -> dict:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"sha256": h.hexdigest(), "bytes": Path(path).stat().st_size}


class GeometryWarning(UserWarning):
    """A dataset's labels were made with other object geometry than this machine loads."""


def object_geometry(objects: list[str]) -> dict[str, str]:
    """{object_id: Asset.geometry} as this machine loads the objects."""
    from mg_env.objects import load_asset

    return {o: load_asset(o).geometry for o in sorted(objects)}


def check_geometry(root: Path, manifest: dict) -> list[str]:
    """The objects whose geometry here differs from the manifest's (or all of them, for a dataset
    built before geometry was recorded); warns once naming them. Unknown objects count as differing."""
    recorded = manifest.get("geometry")
    objects = manifest.get("build", {}).get("objects") or []
    if recorded is None:
        if objects:
            warnings.warn(f"{root}: built before object geometry was recorded: its {len(objects)} objects' verdicts "
                          "were made with one machine's collision models and may not reproduce here "
                          "(re-judge it: python -m dataset_tools.rejudge)", GeometryWarning, stacklevel=3)
        return list(objects)
    from mg_env.objects import list_objects

    known = set(list_objects(source="all"))  # by id, whatever the source (the real set too)
    here = object_geometry([o for o in recorded if o in known])
    differ = sorted(o for o, g in recorded.items() if here.get(o) != g)
    if differ:
        warnings.warn(f"{root}: {len(differ)} of {len(recorded)} objects have other geometry here than the labels "
                      f"were made with ({', '.join(differ[:8])}{', ...' if len(differ) > 8 else ''}): their "
                      "verdicts may not reproduce (an object re-imported, or re-pinned)", GeometryWarning, stacklevel=3)
    return differ


def write_manifest(root: Path, build: dict, counts: dict, geometry: dict[str, str] | None = None) -> dict:
    """The finished marker: build parameters, counts, checksums of DATASET_FILES and the objects'
    geometry digests (`object_geometry`). Write it last."""
    root = Path(root)
    from mg_env.cli import machine

    doc = {"format": MANIFEST_FORMAT, "build": build, "counts": counts, "machine": machine(),  # who judged the labels
           "files": {name: file_digest(root / name) for name in DATASET_FILES},
           **({"geometry": geometry} if geometry is not None else {})}
    atomic_write_bytes(root / MANIFEST, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    return doc


def check_manifest(root: Path) -> dict | None:
    """The manifest if every file matches it; None for a dataset built before manifests existed
    (no build.json; accepted with a warning when its last-written file, README.md, is there).
    Raises FileNotFoundError for an unfinished build and ValueError for a changed file."""
    root = Path(root)
    path = root / MANIFEST
    if not path.exists():
        legacy = not (root / BUILD_FILE).exists()  # a build of this version writes build.json first
        if legacy and all((root / f).exists() for f in ("README.md", "stats.json", "grasps.parquet")):
            warnings.warn(f"{root} has no {MANIFEST} (built before manifests): counts are checked against "
                          "stats.json, checksums are not; rerun its build command to write one", stacklevel=3)
            return None
        raise FileNotFoundError(f"{root} has no {MANIFEST}: not a finished dataset (an interrupted build? rerun "
                                "the same `python -m dataset_tools.build` command to finish it)")
    doc = json.loads(path.read_text())
    if doc.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    for name, want in doc["files"].items():
        f = root / name
        if not f.exists():
            raise ValueError(f"{root}: {name} is missing (listed in {MANIFEST})")
        got = file_digest(f)
        if got != want:
            raise ValueError(f"{root}: {name} changed since the build ({got['bytes']} bytes, sha256 "
                             f"{got['sha256'][:12]}; the manifest says {want['bytes']} bytes, {want['sha256'][:12]})")
    return doc


def dataset_dirs() -> list[Path]:
    """Where named datasets live: $MG_ENV_DATASETS (os.pathsep-separated), ./datasets, then the shipped
    ones (the checkout's datasets/, or the wheel's copy: mg_env.paths)."""
    import os

    from mg_env.paths import shipped_dir

    dirs = [Path(d) for d in os.environ.get("MG_ENV_DATASETS", "").split(os.pathsep) if d]
    if (Path.cwd() / "datasets").is_dir():
        dirs.append(Path.cwd() / "datasets")
    try:
        shipped = shipped_dir("datasets")
        if shipped.resolve() not in [d.resolve() for d in dirs]:
            dirs.append(shipped)
    except FileNotFoundError:
        pass
    return dirs


def resolve_dataset(name_or_path: str | Path) -> Path:
    """A dataset folder from a path, or from a name such as "multigraspset_v1" (see `dataset_dirs`)."""
    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1:
        return path
    for d in dataset_dirs():
        if (d / path).is_dir():
            return d / path
    known = sorted({p.name for d in dataset_dirs() for p in d.iterdir() if (p / BUILD_FILE).exists()})
    raise FileNotFoundError(f"no dataset {str(name_or_path)!r}: not a folder, and not a name in "
                            f"{[str(d) for d in dataset_dirs()]} (known: {known}); set MG_ENV_DATASETS to add folders")


def regenerate_conversations(root: Path, manifest: dict) -> None:
    """Write conversations.jsonl from grasps.parquet and the build seed (what the build wrote, byte for
    byte; check_manifest verifies it). Only for builds whose conversations were not LLM-rewritten."""
    from mg_env.objects import load_asset

    from .conversations import make_conversations

    build = manifest.get("build", {})
    if build.get("conversations", "regenerable") != "regenerable":
        raise FileNotFoundError(f"{root}: conversations.jsonl is missing and was LLM-rewritten at build time: "
                                "it cannot be regenerated")
    rows = read_rows(root / "grasps.parquet")
    objects = build.get("objects") or sorted({r["object_id"] for r in rows})
    parts = {o: list(load_asset(o).part_names) for o in objects}
    convs = make_conversations(rows, parts, seed=int(build.get("seed", 0)))
    atomic_write_bytes(root / "conversations.jsonl",
                       "".join(json.dumps(c, sort_keys=True) + "\n" for c in convs).encode())


def check_consistency(root: Path, grasps: list[GraspRecord], stats: dict) -> None:
    """What the checksums cannot see, because a build wrote it so: a grasp id twice (a shard merged
    twice) and per-hand counts of stats.json, hence of the card, that disagree with the rows. ValueError."""
    ids = [g.grasp_id for g in grasps]
    if len(set(ids)) < len(ids):
        seen: set[str] = set()
        dup = sorted({i for i in ids if i in seen or seen.add(i)})
        raise ValueError(f"{root}: grasp id(s) {dup[:3]} appear more than once in grasps.parquet ({len(dup)} in all): "
                         "a shard's rows taken twice; rebuild the dataset")
    for hand, blk in (stats.get("per_hand") or {}).items():
        n = sum(g.hand == hand for g in grasps)
        if isinstance(blk, dict) and "grasps" in blk and blk["grasps"] != n:
            raise ValueError(f"{root}: stats.json (and the card) count {blk['grasps']} {hand} grasps, grasps.parquet "
                             f"holds {n}: a shard's n_kept disagrees with its rows; rebuild the dataset")


def load_dataset(root: str | Path, require_agreement: bool = False) -> GraspDataset:
    """A finished dataset, verified against its manifest (counts and checksums); `root` is a folder or
    the name of a shipped dataset ("multigraspset_v1": `resolve_dataset`). A dataset shipped without
    conversations.jsonl gets it regenerated on first load (and checked against the manifest).

    `require_agreement`: only the grasps the second judge (build `--cross-check`) accepted too, and the
    conversations whose grasps all remain; an error for a dataset built without a cross-check."""
    root = resolve_dataset(root)
    if (root / MANIFEST).exists() and (root / "grasps.parquet").exists() and not (root / "conversations.jsonl").exists():
        regenerate_conversations(root, json.loads((root / MANIFEST).read_text()))
    if not (root / "grasps.parquet").exists():
        progress = ""
        if (root / BUILD_FILE).exists():  # a build in progress: say how far it is and how to go on
            b = json.loads((root / BUILD_FILE).read_text())
            done = len(list((root / "shards").glob("*.json"))) if (root / "shards").is_dir() else 0
            progress = (f": {done} of {len(b['objects']) * len(b['hands'])} shards finished; continue it with "
                        f"python -m dataset_tools.build --out {root} and the parameters of its build.json")
        raise FileNotFoundError(f"{root} has no grasps.parquet: not a finished dataset{progress or ' (run dataset_tools.build)'}")
    manifest = check_manifest(root)
    if manifest:
        check_geometry(root, manifest)
    grasps = []
    for r in read_rows(root / "grasps.parquet"):
        r["vector"] = np.asarray(r.pop("grasp"), dtype=np.float64)
        grasps.append(GraspRecord(**r))
    convs = []
    cpath = root / "conversations.jsonl"
    if cpath.exists():
        with open(cpath) as f:
            convs = [Conversation(**json.loads(line)) for line in f if line.strip()]
    bounds = json.loads((root / "bounds.json").read_text()) if (root / "bounds.json").exists() else {}
    stats = json.loads((root / "stats.json").read_text()) if (root / "stats.json").exists() else {}
    want = manifest["counts"] if manifest else {"grasps": stats.get("n_grasps"), "conversations": stats.get("n_conversations")}
    got = {"grasps": len(grasps), "conversations": len(convs)}
    for k, n in got.items():
        if want.get(k) != n:
            raise ValueError(f"{root}: {n} {k} on disk, but the {'manifest' if manifest else 'stats.json'} says "
                             f"{want.get(k)}: an incomplete or mixed dataset")
    check_consistency(root, grasps, stats)
    if require_agreement:
        if any(g.cross_check is None for g in grasps):
            raise ValueError(f"{root}: require_agreement=True, but the dataset was built without a second judge "
                             "(rebuild with `python -m dataset_tools.build ... --cross-check mujoco`)")
        grasps = [g for g in grasps if g.cross_check_success]
        kept = {g.grasp_id for g in grasps}
        convs = [c for c in convs if all(i in kept for i in c.grasp_ids)]
    return GraspDataset(root, grasps, convs, bounds, stats, manifest=manifest or {})
