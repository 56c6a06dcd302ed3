"""Train the `ranked` agent's hold classifier (agents/ranker.py): label retrieval's transfers by physics, fit, choose on val.

    python -m agents.train_ranker --command label --dataset multigraspset_v2 --out outputs/ranker [--shard 0/2]
    python -m agents.train_ranker --command fit --dataset multigraspset_v2 --out outputs/ranker

One file, arguments at the top (CleanRL style).
- `label`: for up to PER_PAIR train (VAL_PER_PAIR val) requests of every (hand, object), seeded, the retrieval
  agent's N_CANDIDATES nearest transfers (from other objects only, `leave_out_query`), each judged by one
  `env.step` (the default trial) on the request's object. Appends one line per request to
  OUT/labels.<shard>.jsonl; a run stopped and started again skips the requests already there. `--shard i/n`
  takes every n-th (hand, object) pair, so n processes label disjoint parts. The test split is never read.
- `margin` (optional): every labelled transfer that held once is judged again under MARGIN_K seeded perturbations
  (`mg_env.robust.robust_verdict`, stopping at the first failure); OUT/margins.<shard>.jsonl, resumable.
  `fit --target margin` then counts as held only a transfer that held in all of them (a label with a margin).
- `fit`: features of every labelled transfer (`grasp_features` on the request's observed cloud), one
  HoldScorer per hand trained by Adam on the train labels, for each weight decay of WEIGHT_DECAYS; kept: the
  one whose top-scored transfer holds most often on the val requests (ties: lower val loss). Writes
  OUT/model.pt, OUT/config.json (the recipe, data sizes, times, the val figures of every choice).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from agents.fitted import N_CANDIDATES  # the `fitted` / `ranked` wrappers' proposals per grasp
from mg_env.cache import atomic_write_bytes, atomic_write_json
from mg_env.cli import UsageError, arg, int_at_least, make_folder, parser_from_dataclass, run

PER_PAIR = 2  # train requests per (hand, object): 616 pairs x 2 x 8 transfers ~ 10 K trials, ~10 wall min on 2 cores;
#               a pair's requests differ in instruction, so retrieval's neighbours differ too
VAL_PER_PAIR = 4  # val has 49 pairs only: 4 requests each give ~200 requests for the choice
EPOCHS = 300  # full-batch Adam steps: the loss flattens by ~200 on a few thousand labels per hand
LR = 3e-3  # Adam's step on standardised features
WEIGHT_DECAYS = (1e-4, 1e-3, 1e-2)  # L2 strengths tried (chosen on val): few labels per feature for Shadow
DROPOUT = 0.1
MARGIN_K = 2  # perturbed trials per transfer that held once (`margin`): 2 of the robust verdict's 8 perturbations,
#               about one labelling's cost again, enough to tell a grasp on a knife's edge (robust ~0.5) from a firm one
TARGETS = ("held", "margin")


@dataclass
class Args:
    command: str = arg("", "label | margin | fit", required=True, choices=("label", "margin", "fit"))
    dataset: str = arg("multigraspset_v2", "dataset folder or a shipped dataset's name")
    out: str = arg("outputs/ranker", "labels and checkpoint folder")
    shard: str = arg("0/1", "label: i/n takes every n-th (hand, object) pair from the i-th")
    source: str = arg("all", "label: only objects of this source (mg_env.objects.list_objects: procedural, real, all)",
                      choices=("all", "procedural", "real"))
    seed: int = arg(0, "which requests are labelled, and the MLP's initialisation", type=int_at_least(0))
    target: str = arg("held", "fit: held = held once; margin = held once and in the MARGIN_K perturbed trials", choices=TARGETS)
    threads: int = arg(1, "torch threads", type=int_at_least(1))


def requests(ds, seed: int) -> list:
    """The labelled requests: up to PER_PAIR train and VAL_PER_PAIR val samples per (hand, object), seeded."""
    from agents.samples import make_samples

    rng = np.random.default_rng(seed)
    out = []
    for split, k in (("train", PER_PAIR), ("val", VAL_PER_PAIR)):
        pairs: dict[tuple[str, str], list] = {}
        for s in make_samples(ds, split):
            pairs.setdefault((s.hand, s.object_id), []).append(s)
        for key in sorted(pairs):
            mine = pairs[key]
            out += [mine[i] for i in sorted(rng.choice(len(mine), size=min(k, len(mine)), replace=False))]
    return out


def shard_of(a: Args) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in a.shard.split("/"))
        assert 0 <= i < n
    except (ValueError, AssertionError):
        raise UsageError(f"--shard must be i/n with 0 <= i < n, got {a.shard!r}") from None
    return i, n


def label(a: Args) -> None:
    from tqdm import tqdm

    from agents.evaluate import append_record, read_records
    from agents.retrieval import RetrievalAgent
    from agents.fitted import candidates
    from mg_env.datasets import load_dataset, resolve_dataset
    from mg_env.envs.grasp_env import MultiGraspEnv

    i, n = shard_of(a)
    out = make_folder(a.out)
    path = out / f"labels.{i}.jsonl"
    done = {r["id"] for r in read_records(path, repair=True)}
    ds = load_dataset(a.dataset)
    from mg_env.objects import list_objects

    allowed = set(list_objects(source=a.source))
    asked = requests(ds, a.seed)
    pairs = sorted({(s.hand, s.object_id) for s in asked if s.object_id in allowed})[i::n]
    mine = set(pairs)
    todo = [s for s in asked if (s.hand, s.object_id) in mine and s.id not in done]
    agent = RetrievalAgent(dataset=str(resolve_dataset(a.dataset)), leave_out_query=True)
    envs: dict[str, MultiGraspEnv] = {}
    for s in tqdm(todo, desc=f"labelling transfers (shard {a.shard})"):
        if s.hand not in envs:
            envs[s.hand] = MultiGraspEnv(hand=s.hand, objects=sorted({o for h, o in pairs if h == s.hand}), split=None,
                                         metrics=None)
        env = envs[s.hand]
        obs = env.reset(seed=0, options={"object": s.object_id, "instruction": s.instruction})[0]
        grasps = candidates(agent, obs, N_CANDIDATES)
        held = [bool(env.step(g)[1] > 0) for g in grasps]
        append_record(path, {"id": s.id, "hand": s.hand, "object": s.object_id, "split": s.split,
                             "instruction": s.instruction, "grasps": [g.to_vector().tolist() for g in grasps],
                             "held": held})
    for e in envs.values():
        e.close()


def read_shards(out: Path, stem: str) -> list[dict]:
    """The records of every shard's OUT/<stem>.<shard>.jsonl, in shard order."""
    from agents.evaluate import read_records

    return [r for p in sorted(out.glob(f"{stem}.*.jsonl")) for r in read_records(p)]


def read_labels(out: Path, command: str = "python -m agents.train_ranker --command label") -> list[dict]:
    """Every shard's labelled requests in OUT (what `command` wrote); a clear error where there are none."""
    records = read_shards(out, "labels")
    if not records:
        raise UsageError(f"{out}: no labels.*.jsonl; run `{command}` first")
    return records


def margin(a: Args) -> None:
    from tqdm import tqdm

    from agents.evaluate import append_record, read_records
    from mg_env.envs.grasp_env import MultiGraspEnv
    from mg_env.grasp import Grasp
    from mg_env.robust import robust_verdict

    i, n = shard_of(a)
    out = Path(a.out)
    records = read_labels(out)
    path = out / f"margins.{i}.jsonl"
    done = {r["id"] for p in sorted(out.glob("margins.*.jsonl")) for r in read_records(p, repair=p == path)}
    todo = [r for r in records[i::n] if r["id"] not in done]
    envs: dict[str, MultiGraspEnv] = {}
    for r in tqdm(todo, desc=f"margins of held transfers (shard {a.shard})"):
        if r["hand"] not in envs:
            envs[r["hand"]] = MultiGraspEnv(hand=r["hand"], objects=sorted({x["object"] for x in records if x["hand"] == r["hand"]}),
                                            split=None, metrics=None)
        env = envs[r["hand"]]
        env.reset(seed=0, options={"object": r["object"]})
        m = [robust_verdict(env, Grasp.from_vector(r["hand"], v), k=MARGIN_K, seed=0, stop_on_failure=True)["robustness"]
             if h else 0.0 for v, h in zip(r["grasps"], r["held"])]
        append_record(path, {"id": r["id"], "margin": m})
    for e in envs.values():
        e.close()


def with_target(records: list[dict], out: Path, target: str) -> list[dict]:
    """The records with `held` as the fit's target: as labelled, or (margin) held in the perturbed trials too."""
    if target == "held":
        return records
    margins = {r["id"]: r["margin"] for r in read_shards(out, "margins")}
    missing = [r["id"] for r in records if r["id"] not in margins]
    if missing:
        raise UsageError(f"{out}: {len(missing)} labelled requests have no margins (e.g. {missing[0]}); "
                         "run `python -m agents.train_ranker --command margin` first")
    return [{**r, "held": [bool(h and m >= 1.0) for h, m in zip(r["held"], margins[r["id"]])]} for r in records]


def features(records: list[dict]) -> dict[str, dict[str, list]]:
    """{hand: {"x", "y", "request", "split", "fit_cost": one entry per labelled transfer}}; fit_cost is the
    `fitted` wrapper's hand-made ranking, kept to compare with on val."""
    from scipy.spatial import cKDTree

    from agents.ranker import grasp_features
    from mg_env.envs.grasp_env import MultiGraspEnv
    from mg_env.grasp import Grasp

    out: dict[str, dict[str, list]] = {}
    by_hand: dict[str, list[dict]] = {}
    for r in records:
        by_hand.setdefault(r["hand"], []).append(r)
    for hand, recs in by_hand.items():
        env = MultiGraspEnv(hand=hand, objects=sorted({r["object"] for r in recs}), split=None, metrics=None)
        d = out.setdefault(hand, {"x": [], "y": [], "request": [], "split": [], "fit_cost": []})
        clouds: dict[str, dict] = {}
        trees: dict[str, cKDTree] = {}
        for k, r in enumerate(recs):
            if r["object"] not in clouds:  # the observed cloud is a function of the pinned object (and seed 0)
                clouds[r["object"]] = env.reset(seed=0, options={"object": r["object"]})[0]
                trees[r["object"]] = cKDTree(np.asarray(clouds[r["object"]]["points"], np.float64))
            obs = clouds[r["object"]]
            for v, h in zip(r["grasps"], r["held"]):
                d["x"].append(grasp_features(Grasp.from_vector(hand, v), obs["points"], obs["normals"], trees[r["object"]]))
                d["fit_cost"].append(float(d["x"][-1][-1]))  # its last feature (capped at COST_CAP)
                d["y"].append(float(h))
                d["request"].append(k)
                d["split"].append(r["split"])
        env.close()
    return out


def top1(model, x: torch.Tensor, y: torch.Tensor, request: np.ndarray) -> float:
    """Share of requests whose top-scored transfer holds (the first of equal scores: retrieval's order)."""
    with torch.no_grad():
        s = model(x).numpy()
    hits = []
    for k in np.unique(request):
        rows = np.flatnonzero(request == k)
        hits.append(float(y[rows[int(np.argmax(s[rows]))]]))
    return float(np.mean(hits))


def fit_hand(d: dict, weight_decay: float, seed: int):
    from agents.ranker import HIDDEN, HoldScorer

    x, y = torch.tensor(np.stack(d["x"])), torch.tensor(d["y"])
    split, request = np.array(d["split"]), np.array(d["request"])
    tr, va = split == "train", split == "val"
    torch.manual_seed(seed)
    m = HoldScorer(x.shape[1], HIDDEN, DROPOUT)
    m.mean.copy_(x[tr].mean(0))
    m.std.copy_(x[tr].std(0).clamp_min(1e-3))
    opt = torch.optim.Adam(m.parameters(), lr=LR, weight_decay=weight_decay)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    for _ in range(EPOCHS):
        m.train()
        opt.zero_grad()
        loss = loss_fn(m(x[tr]), y[tr])
        loss.backward()
        opt.step()
    m.eval()
    with torch.no_grad():
        val_loss = float(loss_fn(m(x[va]), y[va]))
    first = float(np.mean([y[np.flatnonzero(request == k)[0]] for k in np.unique(request[va])]))
    best = float(np.mean([y[np.flatnonzero(request == k)].max() for k in np.unique(request[va])]))
    cost = np.asarray(d["fit_cost"])
    by_cost = float(np.mean([y[rows[int(np.argmin(cost[rows]))]] for rows in
                             (np.flatnonzero(request == k) for k in np.unique(request[va]))]))
    return m, {"weight_decay": weight_decay, "train_loss": loss.item(), "val_loss": val_loss,
               "val_top1_held": top1(m, x[va], y[va], request[va]), "val_first_held": first, "val_fit_cost_top1_held": by_cost, "val_any_held": best,
               "train_transfers": int(tr.sum()), "val_transfers": int(va.sum()),
               "train_held_share": float(y[tr].mean()), "val_requests": int(len(np.unique(request[va])))}


def fit(a: Args) -> None:
    from agents.ranker import CLIP_CM, COST_CAP, HIDDEN, TOUCH_CM

    out = Path(a.out)
    records = with_target(read_labels(out), out, a.target)
    if not any(r["split"] == "val" for r in records):
        raise UsageError(f"{out}: no val requests among the labels; the choice is made on val "
                         "(label a dataset with a val split)")
    t0, c0 = time.time(), time.process_time()
    data = features(records)
    t_feat = time.time() - t0
    state, chosen, tried = {}, {}, {}
    for hand in sorted(data):
        if "val" not in data[hand]["split"]:
            raise UsageError(f"{out}: no val requests of {hand}; the choice is made on val")
        runs = [fit_hand(data[hand], wd, a.seed) for wd in WEIGHT_DECAYS]
        tried[hand] = [r for _, r in runs]
        m, r = max(runs, key=lambda mr: (mr[1]["val_top1_held"], -mr[1]["val_loss"]))
        state[hand], chosen[hand] = m.state_dict(), r
        print(hand, json.dumps(r), flush=True)
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(out / "model.pt", buf.getvalue())
    atomic_write_json(out / "config.json", {
        "args": asdict(a), "dataset": a.dataset, "hidden": HIDDEN, "dropout": DROPOUT, "epochs": EPOCHS, "lr": LR,
        "weight_decays": list(WEIGHT_DECAYS), "clip_cm": CLIP_CM, "touch_cm": TOUCH_CM, "fit_cost": True, "cost_cap": COST_CAP, "per_pair": PER_PAIR,
        "val_per_pair": VAL_PER_PAIR, "n_candidates": N_CANDIDATES, "target": a.target, "margin_k": MARGIN_K,
        "n_features": {h: int(len(data[h]["x"][0])) for h in data}, "requests": len(records),
        "chosen": chosen, "tried": tried, "features_wall_s": t_feat,
        "fit_wall_s": time.time() - t0 - t_feat, "fit_cpu_s": time.process_time() - c0})
    print(f"wrote {out / 'model.pt'} and {out / 'config.json'}")


def main(argv: list[str] | None = None) -> int:
    a = Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))
    torch.set_num_threads(a.threads)
    {"label": label, "margin": margin, "fit": fit}[a.command](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
