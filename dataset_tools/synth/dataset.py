"""Dataset files and a typed loader.

Layout of a dataset folder:
- shards/<object>__<hand>.parquet + .json: one per (object, hand); the .json (stats) is written
  last, both atomically (temp file + os.replace): a shard is finished iff its .json exists.
- grasps.parquet: all kept grasps (one row each, see GRASP_SCHEMA).
- conversations.jsonl: LLaVA-style conversations, each referencing rows by `grasp_ids`.
- bounds.json: per hand, per grasp dimension, lower / upper over the train split (for binning).
- stats.json, README.md: counts (Table-1 style) and acceptance rates per hand.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mg_env.cache import atomic_write_bytes
from mg_env.grasp import Grasp
from mg_env.hands import get_hand

GRASP_SCHEMA = pa.schema([
    ("grasp_id", pa.string()), ("hand", pa.string()), ("object_id", pa.string()), ("category", pa.string()),
    ("split", pa.string()), ("source", pa.string()), ("grasp", pa.list_(pa.float64())),
    ("energy", pa.float64()), ("lift_height", pa.float64()), ("drift", pa.float64()),
    ("max_penetration", pa.float64()), ("penetration_cm", pa.float64()), ("q1", pa.float64()),
    ("fingers_in_contact", pa.list_(pa.string())), ("contact_parts", pa.list_(pa.string())),
    ("contact_fingers", pa.string()),  # JSON {finger: [parts]}
    ("contacts", pa.string()),  # JSON of mg_env.metrics ContactRecord
    ("contact_text_detailed", pa.string()), ("contact_text_general", pa.string()),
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
    pq.write_table(rows_to_table(rows), sink)
    atomic_write_bytes(Path(path), sink.getvalue().to_pybytes())


def read_rows(path: Path) -> list[dict]:
    rows = pq.read_table(path).to_pylist()
    for r in rows:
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
    _by_id: dict = field(default_factory=dict, repr=False)

    def grasp(self, grasp_id: str) -> GraspRecord:
        if not self._by_id:
            self._by_id = {g.grasp_id: g for g in self.grasps}
        return self._by_id[grasp_id]

    def select(self, hand: str | None = None, split: str | None = None) -> list[GraspRecord]:
        return [g for g in self.grasps if (hand is None or g.hand == hand) and (split is None or g.split == split)]


def load_dataset(root: str | Path) -> GraspDataset:
    root = Path(root)
    if not (root / "grasps.parquet").exists():
        raise FileNotFoundError(f"{root} has no grasps.parquet: not a finished dataset (run dataset_tools.build)")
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
    return GraspDataset(root, grasps, convs, bounds, stats)
