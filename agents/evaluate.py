"""Score any grasp generator the same way: the paper's Table 2 (CD, Pen-d, Suc., Q1) plus intention.

    python -m agents.evaluate --agent retrieval --agent-arg dataset=DATA --dataset DATA \
        --split test --hands allegro shadow panda [--limit 50] [--seed 0] --out runs/retrieval

Samples: every conversation of the split whose final grasp request is for one of --hands, with
its ground-truth grasp (agents.samples). For each sample the env is reset to the object with the
instruction, the agent acts once on the observation, and `env.step(grasp)` judges it (default
protocol). Metrics (mg_env.metrics, computed on the grasp as placed):
- CD (cm): Chamfer distance between the predicted and the ground-truth hand point clouds;
- Pen-d (cm), Q1: from info["metrics"];  Suc.: info["success"];
- part hit (mid-level samples): the part most of the grasp's fingers touch is the named part;
- finger IoU (high-level samples): Jaccard of the touching fingers and the named fingers
  (both from the contacts of the hand as closed by the simulation, the state the dataset's
  annotation and so its instructions describe);
- s / grasp: CPU time of this process inside `agent.act` (time.process_time, because wall time on
  a shared machine measures the neighbours).
Output folder: records.jsonl (one line per sample, appended atomically; a rerun skips the samples
already there, and judges again those whose line a kill tore), run.json (the configuration; a rerun with another one is refused), summary.json /
summary.csv (means with 95% intervals: Wilson for Suc., bootstrap otherwise), table.md, bars.png.
Deterministic for a seed: the agent is re-seeded per sample from (seed, sample id).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from mg_env.cache import LOCK_FILE, folder_lock, remove_stale_temp_files
from mg_env.cli import Parser, UsageError, about, int_at_least, machine, make_folder, run
from mg_env.datasets.conversations import main_part
from mg_env.datasets import load_dataset, resolve_dataset
from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.metrics import chamfer_cm
from mg_env.protocols import PROTOCOLS

from .base import Agent, agent_class, available_agents, make_agent, parse_agent_args
from .report import summarise, write_outputs
from .samples import SPLITS, Sample, make_samples, sample_seed, subset


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = Parser(description=__doc__)
    p.add_argument("--agent", required=True, help=f"agent name: {', '.join(available_agents())}")
    p.add_argument("--checkpoint", default=None, help="folder of a trained agent (agent.save)")
    p.add_argument("--agent-arg", action="append", default=[], metavar="K=V",
                   help="agent option (repeatable; values parsed as JSON when they parse)")
    p.add_argument("--dataset", required=True, help="dataset folder (dataset_tools.build output)")
    p.add_argument("--split", default="test", choices=SPLITS, help="object split of the samples")
    p.add_argument("--objects", nargs="*", default=None, help="only these objects (e.g. a fixture's)")
    p.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"], help="hands to evaluate")
    p.add_argument("--limit", type=int_at_least(1), default=None, help="at most N samples per hand (seeded subset)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="subset and per-sample agent seeds")
    p.add_argument("--protocol", default=None, choices=PROTOCOLS,
                   help="env protocol (default: the env's own, the honest test)")
    p.add_argument("--engine", default="physx", choices=("physx", "mujoco"),
                   help="the judge's physics engine (mujoco: the second judge, same protocol)")
    p.add_argument("--num-envs", type=int_at_least(1), default=1,
                   help="envs side by side through mg_env.make_vec (processes)")
    p.add_argument("--robust", type=int_at_least(0), default=0,
                   help="also judge each grasp under K perturbations (mg_env.robust); robust Suc. = fraction held")
    p.add_argument("--name", default=None, help="row name in the tables (default: the agent name)")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--threads", type=int_at_least(1), default=1, help="torch threads (1: the machine is shared)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


# --- one sample --------------------------------------------------------------------------------------
def intention(sample: Sample, fingers: dict[str, list[str]]) -> tuple[bool | None, float | None]:
    """(part hit, finger IoU) of a grasp whose touching fingers -> parts are `fingers`."""
    on_part = None
    if sample.named_part is not None:
        on_part = main_part({"contact_fingers": fingers}) == sample.named_part
    iou = None
    if sample.named_fingers is not None:
        a, b = set(fingers), set(sample.named_fingers)
        iou = 1.0 if not a and not b else len(a & b) / len(a | b)
    return on_part, iou


def score(sample: Sample, grasp: Grasp, info: dict) -> dict:
    """The record of one judged sample (JSON-friendly). CD, Pen-d and Q1 are of the grasp as placed
    (the paper's); intention is read from the contacts of the hand as the simulation closed it
    (info["metrics_closed"]), the state the dataset's contact annotation, hence its instructions,
    describe (dataset_tools.synth.annotate)."""
    m = info["metrics"]
    mc = info.get("metrics_closed") or m
    on_part, iou = intention(sample, mc["contacts"]["fingers"])
    return {
        "id": sample.id, "hand": sample.hand, "object": sample.object_id, "category": sample.category,
        "level": sample.level, "instruction": sample.instruction, "gt_grasp_id": sample.grasp_id,
        "grasp": [round(float(x), 6) for x in grasp.to_vector()],
        "success": bool(info["success"]), "failure": info["failure"],
        "cd_cm": chamfer_cm(grasp, Grasp.from_vector(sample.hand, sample.gt_vector)),
        "pen_cm": float(m["penetration_cm"]), "q1": None if m["q1"] is None else float(m["q1"]),
        "on_part": on_part, "finger_jaccard": iou,
        "fingers": sorted(mc["contacts"]["fingers"]), "intention_state": "closed" if "metrics_closed" in info else "placed",
        "clipped_joints": info["clipped_joints"], "geometry": info.get("geometry"),
        **({"robust_success": info["robustness"]} if "robustness" in info else {}),
    }


# --- records file ------------------------------------------------------------------------------------
def read_records(path: Path, repair: bool = False) -> list[dict]:
    """Records of a (possibly interrupted) run. A torn line (a write cut by a kill: the last line without
    its newline, or anywhere, with the next record appended onto it) is not a record: it is dropped, and
    its sample is judged again. `repair` (a run, holding the folder's lock) also rewrites the file
    without such lines, atomically, so that appends stay valid."""
    if not path.exists():
        return []
    data = path.read_bytes()
    good, records = [], []
    for line in data.splitlines(keepends=True):
        try:
            rec = json.loads(line) if line.endswith(b"\n") and line.strip() else None
        except (json.JSONDecodeError, UnicodeDecodeError):
            rec = None
        if isinstance(rec, dict) and "id" in rec:
            good.append(line)
            records.append(rec)
    if repair and sum(map(len, good)) != len(data):
        from mg_env.cache import atomic_write_bytes

        atomic_write_bytes(path, b"".join(good))
    return records


def append_record(path: Path, record: dict) -> None:
    """One write() of one whole line with O_APPEND, then fsync: a crash leaves whole lines only
    (or one torn line, which read_records drops)."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(record, sort_keys=True) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def check_run_config(out: Path, config: dict) -> None:
    from mg_env.cache import atomic_write_json

    p = out / "run.json"
    if p.exists():
        old = json.loads(p.read_text())
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        if diff:
            raise ValueError(f"{out} holds a run with other settings ({', '.join(diff)}); use another --out")
    else:
        atomic_write_json(p, config)


# --- the judges: one env, or several through mg_env.make_vec ------------------------------------------
class EnvJudge:
    """One in-process env per hand: reset to the sample's object + instruction, step its grasp."""

    def __init__(self, hand: str, objects: list[str], protocol: str | None, engine: str = "physx", robust: int = 0):
        from mg_env.envs.grasp_env import MultiGraspEnv

        self.env = MultiGraspEnv(hand=hand, objects=objects, metrics="closed", engine=engine,
                                 **({"protocol": protocol} if protocol else {}))
        self.protocol = self.env.protocol
        self.robust = robust  # K perturbed trials per grasp (mg_env.robust) besides the plain one; 0: none

    def observe(self, sample: Sample, seed: int) -> dict:
        return self.env.reset(seed=seed, options={"object": sample.object_id, "instruction": sample.instruction})[0]

    def judge(self, object_id: str, grasps: list[Grasp]) -> list[dict]:
        infos = []
        from mg_env.robust import robust_verdict

        for g in grasps:  # env.step after env.step runs a fresh trial on the same object
            info = self.env.step(g)[4]
            info["sim_wall_s"] = self.env.last_wall_time
            if self.robust:
                info["robustness"] = robust_verdict(self.env, g, k=self.robust, seed=0)["robustness"]
            infos.append(info)
        return infos

    def close(self) -> None:
        self.env.close()


def unbatch(info, i: int):
    """Entry i of a gymnasium vector-env info dict (masked keys "_k" say which entries hold k)."""
    if isinstance(info, dict):
        return {k: unbatch(v, i) for k, v in info.items()
                if not k.startswith("_") and ("_" + k not in info or bool(info["_" + k][i]))}
    if isinstance(info, np.ndarray):
        v = info[i]
        return v.item() if isinstance(v, np.generic) else v
    return info[i] if isinstance(info, (list, tuple)) else info


class VecJudge:
    """`num_envs` envs in processes (mg_env.make_vec): each call judges up to num_envs grasps at once."""

    def __init__(self, hand: str, objects: list[str], protocol: str | None, num_envs: int, engine: str = "physx"):
        import mg_env

        kw = {"protocol": protocol} if protocol else {}
        kw["metrics"], kw["engine"] = "closed", engine
        self.n = num_envs
        self.venv = mg_env.make_vec(mg_env.env_id(hand), num_envs=num_envs, objects=objects, **kw)
        self.protocol = protocol or "env default"
        self._obs: dict[str, dict] = {}

    def observe(self, sample: Sample, seed: int) -> dict:
        if sample.object_id not in self._obs:
            obs, _ = self.venv.reset(seed=seed, options={"object": sample.object_id})
            self._obs = {sample.object_id: {k: v[0] for k, v in obs.items()}}
        # the env's observation of this object; only the instruction differs from sample to sample
        return {**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self._obs[sample.object_id].items()},
                "instruction": sample.instruction}

    def judge(self, object_id: str, grasps: list[Grasp]) -> list[dict]:
        out = []
        for k in range(0, len(grasps), self.n):
            chunk = grasps[k:k + self.n]
            batch = np.stack([g.to_vector() for g in chunk] + [chunk[-1].to_vector()] * (self.n - len(chunk)))
            self.venv.reset(options={"object": object_id})  # the autoreset may have drawn another object
            info = self.venv.step(batch)[4]["final_info"]
            out += [{**unbatch(info, i), "sim_wall_s": None} for i in range(len(chunk))]
        return out

    def close(self) -> None:
        self.venv.close()


# --- the loop ----------------------------------------------------------------------------------------
def evaluate(agent: Agent, samples: list[Sample], out: str | Path, seed: int = 0, protocol: str | None = None,
             name: str | None = None, config: dict | None = None, progress: bool = True,
             num_envs: int = 1, engine: str = "physx", robust: int = 0) -> dict:
    """Judge `agent` on `samples` through env.step (one env per hand, or `num_envs` of them through
    mg_env.make_vec), append records to out/records.jsonl, write the summary files, return the summary.
    protocol None = the env's default (the honest test); engine "mujoco" judges with the second engine;
    robust K > 0 also judges each grasp under K perturbations (mg_env.robust: "robust Suc." = fraction held)."""
    if robust and num_envs > 1:
        raise UsageError("--robust runs in one env per hand: use it without --num-envs")
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = name or agent.name
    for hand in sorted({s.hand for s in samples}):
        agent.check_hand(hand)
    check_run_config(out, {"agent": name, "seed": seed, "protocol": protocol or "env default", **(config or {}),
                           **({"engine": engine} if engine != "physx" else {}), **({"robust": robust} if robust else {})})
    path = out / "records.jsonl"
    done = {r["id"] for r in read_records(path, repair=True)}
    todo = [s for s in samples if s.id not in done]
    groups: dict[tuple[str, str], list[Sample]] = {}
    for s in todo:
        groups.setdefault((s.hand, s.object_id), []).append(s)
    judges: dict = {}
    protocols = set()
    bar = tqdm(total=len(todo), desc=f"evaluate {name}", disable=not progress, unit="grasp")
    try:
        for (hand, object_id), group in groups.items():
            if hand not in judges:
                objects = sorted({t.object_id for t in samples if t.hand == hand})
                judges[hand] = (EnvJudge(hand, objects, protocol, engine, robust) if num_envs <= 1
                                else VecJudge(hand, objects, protocol, num_envs, engine))
                protocols.add(judges[hand].protocol)
            judge = judges[hand]
            for k in range(0, len(group), max(1, num_envs)):
                chunk = group[k:k + max(1, num_envs)]
                acted = [act_on(agent, judge, s, seed, name) for s in chunk]
                infos = judge.judge(object_id, [g for g, _ in acted])
                for s, (g, times), info in zip(chunk, acted, infos):
                    rec = score(s, g, info)
                    rec.update(times, sim_wall_s=info["sim_wall_s"])
                    append_record(path, rec)
                bar.update(len(chunk))
    finally:
        bar.close()
        for j in judges.values():
            j.close()
    ids = {s.id for s in samples}
    records = [r for r in read_records(path) if r["id"] in ids]
    meta = {"seed": seed, "protocol": protocol or "env default", "engine": engine, **(config or {}),
            "env_protocols": sorted(protocols),
            "agent_stats": agent.stats(),  # of this invocation only (a resumed run counts its own part)
            "reads_ground_truth": bool(agent.needs_ground_truth),  # the oracle: a ceiling, not a method
            "machine": machine(),  # CPU model and cores: verdicts are compared within one machine
            "geometry": geometry_of(records), "robust_k": robust,
            "n_clipped": sum(bool(r["clipped_joints"]) for r in records)}
    summary = summarise(records, name, meta=meta)
    write_outputs(summary, out)
    return summary


def geometry_of(records: list[dict]) -> dict[str, str]:
    """{object: geometry digest} the run's verdicts were made with (one per object, or a ValueError)."""
    out: dict[str, str] = {}
    for r in records:
        g = r.get("geometry")
        if g is not None and out.setdefault(r["object"], g) != g:
            raise ValueError(f"records of {r['object']} were judged with two geometries ({out[r['object']]}, {g}): "
                             "the object changed during the run; start a new --out")
    return out


def index_splits(agent) -> list[tuple[str, str]]:
    """(dataset, split) of every retrieval index inside `agent` (its base too), for the scored-split check."""
    out = []
    cfg = getattr(agent, "config", None)
    if isinstance(cfg, dict) and cfg.get("dataset") and cfg.get("split") and not cfg.get("leave_out_query"):
        out.append((str(cfg["dataset"]), str(cfg["split"])))
    if getattr(agent, "base", None) is not None:
        out += index_splits(agent.base)
    return out


def act_on(agent: Agent, judge, s: Sample, seed: int, name: str) -> tuple[Grasp, dict]:
    """The agent's grasp for sample `s` (seeded by the sample) and its CPU / wall time."""
    k = sample_seed(seed, s.id)
    obs = judge.observe(s, k)
    if agent.needs_ground_truth:
        obs["ground_truth"] = s.gt_vector
    agent.seed(k)
    t0, w0 = time.process_time(), time.perf_counter()
    grasp = agent.act(obs)
    t_cpu, t_wall = time.process_time() - t0, time.perf_counter() - w0
    if not isinstance(grasp, Grasp) or grasp.hand != s.hand:
        raise TypeError(f"agent {name!r} must return a Grasp for hand {s.hand!r}, got {grasp!r}")
    grasp, _ = grasp.validated()  # what the env judges (joints clipped); bad values raise here, clearly
    return grasp, {"time_s": t_cpu, "wall_s": t_wall, "seed": k}


def check_out(out: Path) -> None:
    """--out must be new, empty or a run of this command (its run.json): never a folder of other files."""
    if out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir()) and not (out / "run.json").exists():
        raise UsageError(f"--out {out} is not empty and holds no agents.evaluate run (run.json); "
                         "choose a new or empty folder")
    make_folder(out)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    for h in a.hands:
        with about("--hands"):
            get_hand(h)  # unknown hand names: a clear error before anything loads
    kwargs = parse_agent_args(a.agent_arg)
    with about("--agent"):
        agent_class(a.agent)
    check_out(Path(a.out))
    with about("--checkpoint" if a.checkpoint else "--agent-arg" if kwargs else "--agent"):
        agent = make_agent(a.agent, checkpoint=a.checkpoint, **kwargs)
    with about("--hands"):
        for h in a.hands:
            agent.check_hand(h)
    with about("--dataset"):
        ds = load_dataset(a.dataset)
    if a.objects:
        known = {g.object_id for g in ds.grasps}
        unknown = [o for o in a.objects if o not in known]
        if unknown:
            raise UsageError(f"--objects: {unknown} not in dataset {a.dataset} (its objects: "
                             f"{', '.join(sorted(known)[:8])}{' ...' if len(known) > 8 else ''})")
    samples = make_samples(ds, a.split, a.hands, a.objects)
    missing = [h for h in a.hands if not any(s.hand == h for s in samples)]
    if missing:
        flags = "--split/--objects" if a.objects else "--split"
        raise UsageError(f"{flags}: dataset {a.dataset} has no {a.split!r} samples for hand(s) {missing}")
    for index_data, index_split in index_splits(agent):  # a retrieval scored on its own index is an oracle
        same = resolve_dataset(index_data).resolve() == ds.root.resolve()
        if same and (index_split in (a.split, "all") or a.split == "all"):
            raise UsageError(f"--split {a.split}: the agent's retrieval index is built from the {index_split!r} split "
                             "of the same dataset, so it would look up the answers; index another split "
                             "(--agent-arg split=train) or pass --agent-arg leave_out_query=true")
    samples = subset(samples, a.limit, a.seed)
    config = {"dataset": str(Path(a.dataset).resolve()), "split": a.split, "hands": a.hands, "limit": a.limit,
              "dataset_sha256": (ds.manifest.get("files", {}).get("grasps.parquet") or {}).get("sha256"),
              "objects": a.objects, "checkpoint": a.checkpoint, "agent_args": kwargs, "agent_name": a.agent}
    with folder_lock(Path(a.out), "agents.evaluate run"):  # two runs into one folder would record samples twice
        remove_stale_temp_files(Path(a.out))  # of a killed run's atomic writes (no live writer: we hold the lock)
        summary = evaluate(agent, samples, a.out, a.seed, a.protocol, a.name, config, progress=not a.no_progress,
                           num_envs=a.num_envs, engine=a.engine, robust=a.robust)
    print((Path(a.out) / "table.md").read_text())
    print(f"{summary['n']} samples; files in {a.out}")
    return 0


def cli() -> None:
    """Console entry point `mg-evaluate`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
