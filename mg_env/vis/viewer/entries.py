"""What the viewer shows: one `Entry` per grasp, read from a dataset folder or evaluation records.

Sources
- a dataset folder (`dataset_tools.build` output, read with `load_dataset`): every kept grasp, with
  the conversations that use it; `success` is True (the build keeps env successes only);
- evaluation records (`agents.evaluate` writes `<out>/records.jsonl`): a results folder or the
  .jsonl file itself. Each line is one judged grasp. Required keys: "hand", "object" (or
  "object_id"), "grasp" (the grasp vector), "success". Optional: "id", "category", "instruction",
  "level", "failure", "agent", "machine", "conversation" (a list of {"from", "value"} turns), and
  any numbers (e.g. "cd_cm", "pen_cm", "q1"), shown as metrics. The agent is named by the record,
  else by run.json or summary.json beside it; only without any of them by the folder's name.

`success` is the STORED verdict: judged where the dataset was built or the records were written
(`judged_on`: the "machine" the files name, when they name one). A grasp re-simulated by the viewer
(--animate) carries that verdict too (`resim_success`, `resim_outcome`); pages show that one first.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...hands import get_hand

# Numbers of a record shown in the metrics table, in this order, when present (not "lift_height":
# the legacy lift protocol's, 0 under the current one).
METRIC_KEYS = ("cd_cm", "pen_cm", "penetration_cm", "q1", "drift", "max_penetration", "energy",
               "on_part", "finger_jaccard", "time_s")
DATASET_METRICS = ("q1", "penetration_cm", "drift", "max_penetration", "energy")


@dataclass
class Entry:
    id: str
    source: str  # dataset folder name or agent name
    hand: str
    object_id: str
    grasp: list[float]
    success: bool | None
    category: str = ""
    instruction: str = ""
    level: str = ""
    failure: str = ""
    contact_text: str = ""
    conversations: list[list[dict]] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    agent: str = ""  # the agent that proposed the grasp (records); "" for dataset grasps
    judged_on: str = ""  # the machine of the stored verdict, when the files name it
    resim_success: bool | None = None  # the viewer's own re-simulation (--animate), when there is one
    resim_outcome: str = ""  # its verdict in words: "success" or "failed: <why>"


def _strip_point(text: str) -> str:
    return text.replace("<point>", "").strip()


def _request_for(turns: list[dict], hand: str) -> str:
    """The human turn answered by the first grasp for `hand` in a conversation ("" if none)."""
    for k, t in enumerate(turns):
        if t["from"] != "human" and f"<hand:{hand}>" in t["value"] and k > 0:
            return _strip_point(turns[k - 1]["value"])
    return ""


def from_dataset(root: Path) -> list[Entry]:
    """One entry per kept grasp of a dataset folder, with the conversations that reference it."""
    from mg_env.datasets import load_dataset

    ds = load_dataset(root)
    machine = _machine(ds.manifest, _json(Path(ds.root) / "build.json"), ds.stats)
    convs: dict[str, list] = {}
    for c in ds.conversations:
        for gid in c.grasp_ids:
            convs.setdefault(gid, []).append(c)
    out = []
    for g in ds.grasps:
        cs = sorted(convs.get(g.grasp_id, []), key=lambda c: c.type != "single")  # single-hand ones first
        asked = [(c, _request_for(c.conversations, g.hand)) for c in cs]
        first, request = next(((c, r) for c, r in asked if r), (cs[0], "") if cs else (None, ""))
        metrics = {k: getattr(g, k) for k in DATASET_METRICS}
        out.append(Entry(
            id=g.grasp_id, source=Path(root).name, hand=g.hand, object_id=g.object_id,
            grasp=[float(x) for x in g.vector], success=True, category=g.category,
            instruction=request, level=first.level if first else "",
            contact_text=g.contact_text_detailed, conversations=[c.conversations for c in cs[:4]],
            metrics={"split": g.split, "generator": g.source, **metrics}, judged_on=machine))
    return out


def _machine(*docs: dict) -> str:
    """The first "machine" named by these JSON documents (top level or under "meta"), else ""."""
    for d in docs:
        m = d.get("machine") or (d.get("meta") or {}).get("machine")
        if m:
            return str(m)
    return ""


def _json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text()) if path.exists() else {}
    except json.JSONDecodeError:
        return {}
    return doc if isinstance(doc, dict) else {}


def _records_path(path: Path) -> Path:
    if path.is_dir():
        p = path / "records.jsonl"
        if not p.exists():
            raise FileNotFoundError(f"{path} has neither grasps.parquet (a dataset) nor records.jsonl (results)")
        return p
    return path


def from_records(path: Path) -> list[Entry]:
    """Entries of evaluation records (records.jsonl, or a folder holding it and run.json)."""
    p = _records_path(Path(path))
    run, summary = _json(p.parent / "run.json"), _json(p.parent / "summary.json")
    run_agent = str(run.get("agent") or summary.get("agent") or "")
    run_machine = _machine(run, summary)
    out = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        if not line.strip():
            continue
        r = json.loads(line)
        missing = [k for k in ("hand", "grasp", "success") if k not in r]
        if "object" not in r and "object_id" not in r:
            missing.append("object")
        if missing:
            raise ValueError(f"{p}:{n}: record has no {', '.join(repr(m) for m in missing)} (needs hand, "
                             "object, grasp, success)")
        spec = get_hand(r["hand"])
        if len(r["grasp"]) != spec.grasp_dim:
            raise ValueError(f"{p}:{n}: 'grasp' has {len(r['grasp'])} values; hand {spec.name!r} needs {spec.grasp_dim}")
        metrics = {k: r[k] for k in METRIC_KEYS if k in r and r[k] is not None}
        conv = r.get("conversation") or ([{"from": "human", "value": r["instruction"]}] if r.get("instruction") else [])
        agent = str(r.get("agent") or run_agent)
        name = agent or p.parent.name
        out.append(Entry(
            id=str(r.get("id", f"{name}-{n}")), source=name, hand=spec.name,
            object_id=r.get("object", r.get("object_id")), grasp=[float(x) for x in r["grasp"]],
            success=bool(r["success"]), category=r.get("category", ""), instruction=r.get("instruction", ""),
            level=r.get("level") or "", failure=r.get("failure", ""), conversations=[conv] if conv else [],
            metrics=metrics, agent=agent, judged_on=str(r.get("machine") or run_machine)))
    return out


def load_entries(source: str | Path) -> list[Entry]:
    """Entries of a dataset folder (or a shipped dataset's name, "multigraspset_v1"), a results folder or
    a records .jsonl file."""
    from mg_env.datasets import resolve_dataset

    source = Path(source)
    if not source.exists():
        try:
            source = resolve_dataset(source)
        except FileNotFoundError:
            raise FileNotFoundError(f"{source} does not exist (give a dataset folder or the name of a shipped "
                                    "dataset, a results folder or records.jsonl)") from None
    if source.is_dir() and (source / "grasps.parquet").exists():
        return from_dataset(source)
    return from_records(source)


def pick(entries: list[Entry], per_group: int, limit: int, seed: int = 0) -> list[Entry]:
    """At most `per_group` entries per (source, object, hand) and `limit` in all, spread round robin:
    each next grasp comes from the group shown least so far, then from the least shown source, hand
    and object, so that `--limit 6` of a dataset is six objects over the three hands, not two
    bottles. Seeded (ties and the grasps of a group), so a rebuild shows the same grasps."""
    groups: dict[tuple, list[Entry]] = {}
    for e in entries:
        groups.setdefault((e.source, e.object_id, e.hand), []).append(e)
    rng = np.random.default_rng(seed)
    keys = sorted(groups)
    queues = {k: [groups[k][i] for i in rng.permutation(len(groups[k]))[:per_group]] for k in keys}
    order = [keys[i] for i in rng.permutation(len(keys))]  # the seeded tie break
    shown: dict[tuple, int] = {}

    def times(*key) -> int:
        return shown.get(key, 0)

    out: list[Entry] = []
    while len(out) < limit:
        left = [k for k in order if times("group", k) < len(queues[k])]
        if not left:
            break
        k = min(left, key=lambda k: (times("group", k), times("source", k[0]), times("hand", k[2]),
                                     times("object", k[1])))
        out.append(queues[k][times("group", k)])
        for key in (("group", k), ("source", k[0]), ("hand", k[2]), ("object", k[1])):
            shown[key] = shown.get(key, 0) + 1
    return out
