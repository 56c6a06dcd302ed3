"""Pretrain the point encoder on the object library (Point-MAE masked modelling), then a linear probe.

    python -m agents.graspllm.pretrain --out outputs/encoder_cpu --minutes 15

Only TRAIN-split objects are seen in pretraining (all categories + primitives), so the probe's
held-out val/test objects and the grasp test split stay unseen. Augmentations: rotation about z,
anisotropic scaling, jitter, a fresh random subsample of the 8192 surface points each time (two
differently-seeded samplings per object). Probes (`probe`): linear classifiers on frozen features, fit
on train objects, scored on held-out val+test objects (category from pooled tokens over rotated views;
object part from single tokens), next to the same probes on a randomly initialised encoder. Resumable (state saved every `--save-every`).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from mg_env.cache import atomic_write_json
from mg_env.cli import UsageError, int_at_least, make_folder, parser_from_dataclass, positive_float, run
from mg_env.objects import list_objects, load_asset
from mg_env.objects.primitives import PRIMITIVES

from .encoder import EncoderConfig, MAEDecoder, PointEncoder, chamfer_l2, farthest_point_sample, group_points

# --- arguments (defaults = the CPU recipe's encoder) -------------------------------------------------
MASK_RATIO = 0.6  # Point-MAE's ratio: most patches hidden, so geometry must be inferred, not copied
LR = 1e-3  # AdamW, cosine-free constant rate: the run is time-boxed, not epoch-boxed
BATCH = 16  # objects per step; small because 2 shared CPU cores
SEEDS = (0, 1)  # point-cloud samplings per object (augmentation by resampling the surface)


def library_clouds(split: str | None, seeds=SEEDS) -> tuple[list[str], list[str], list[np.ndarray]]:
    """(ids, categories, [(len(seeds), 8192, 3) arrays]) of the library's objects of `split`."""
    ids = list_objects(split=split)
    cats, clouds = [], []
    for oid in tqdm(ids, desc=f"clouds {split or 'all'}", leave=False):
        a = load_asset(oid)
        cats.append(a.category)
        clouds.append(np.stack([a.point_cloud(seed=s).points for s in seeds]))
    return ids, cats, clouds


def augment(clouds: list[np.ndarray], n: int, rng: np.random.Generator) -> torch.Tensor:
    out = []
    for c in clouds:
        p = c[rng.integers(len(c))][rng.permutation(c.shape[1])[:n]]
        a = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        p = (p @ R.T) * rng.uniform(0.85, 1.15, 3) + rng.normal(0, 0.002, p.shape)
        out.append(p / np.linalg.norm(p, axis=1).max())
    return torch.tensor(np.stack(out), dtype=torch.float32)


def mae_loss(enc: PointEncoder, dec: MAEDecoder, xyz: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    cfg = enc.cfg
    centres, patches = group_points(xyz, cfg.n_groups, cfg.group_size)
    B, G = centres.shape[:2]
    n_mask = int(round(MASK_RATIO * G))
    order = torch.rand(B, G, generator=gen).argsort(-1)
    mask_i, vis_i = order[:, :n_mask], order[:, n_mask:]
    take = lambda t, i: torch.gather(t, 1, i.reshape(B, -1, *([1] * (t.dim() - 2))).expand(-1, -1, *t.shape[2:]))
    vis = enc.encode_groups(take(centres, vis_i), take(patches, vis_i))
    pred = dec(vis, take(centres, vis_i), take(centres, mask_i))
    return chamfer_l2(pred, take(patches, mask_i))


@torch.no_grad()
def view_tokens(enc: PointEncoder, cloud: np.ndarray, parts: np.ndarray, rng=None) -> tuple[torch.Tensor, np.ndarray]:
    """Tokens (G, C) of one view and the part label at each token's centre. rng=None: the canonical view
    (seed-0 sampling, first n_points); else a rotated (about z), anisotropically scaled view."""
    n = enc.cfg.n_points
    p, lab = cloud[:n], parts[:n]
    if rng is not None:
        a = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        p = (p @ R.T) * rng.uniform(0.85, 1.15, 3)
    xyz = enc.prepare(torch.tensor(p[None], dtype=torch.float32))
    centre_idx = farthest_point_sample(xyz, enc.cfg.n_groups)[0].numpy()  # the encoder's own (deterministic) FPS
    return enc(xyz)[0], lab[centre_idx]


def linear_probe(f_tr, y_tr, f_te, y_te, n_classes: int, steps: int = 300, wd: float = 1e-3) -> float:
    mu, sd = f_tr.mean(0), f_tr.std(0) + 1e-6
    f_tr, f_te = (f_tr - mu) / sd, (f_te - mu) / sd
    lin = torch.nn.Linear(f_tr.shape[1], n_classes)
    opt = torch.optim.Adam(lin.parameters(), lr=1e-2, weight_decay=wd)
    for _ in range(steps):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(lin(f_tr), y_tr).backward()
        opt.step()
    with torch.no_grad():
        return float((lin(f_te).argmax(-1) == y_te).float().mean())


def probe_data(split_ids: list[str], views: int, seed: int):
    out = []
    for oid in tqdm(split_ids, desc="probe clouds", leave=False):
        a = load_asset(oid)
        pc = a.point_cloud(seed=0)
        out.append((a.category, [f"{a.category}:{a.part_names[k]}" for k in range(len(a.part_names))], pc))
    return out


def probe(enc: PointEncoder, seed: int = 0, views: int = 2) -> dict:
    """Linear probes on frozen tokens, fit on train objects, scored on held-out val+test objects:
    - category from [max, mean] of the tokens, canonical view and `views` rotated/scaled views per object;
    - object part (category:part, e.g. mug:handle) from each single token (local geometry)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    enc.eval()
    tr_ids = [o for o in list_objects(split="train") if o not in PRIMITIVES]
    te_ids = list_objects(split="val") + list_objects(split="test")
    data = {"train": probe_data(tr_ids, views, seed), "heldout": probe_data(te_ids, views, seed)}
    classes = sorted({c for c, _, _ in data["train"]})
    part_classes = sorted({p for _, names, _ in data["train"] for p in names})
    feats = {}
    for k, rows in data.items():
        per = []  # per object: (pooled features of each view, its category, canonical tokens, token part labels)
        for cat, names, pc in rows:
            F, T, P = [], None, None
            for v in range(1 + views):
                tok, lab = view_tokens(enc, pc.points, pc.parts, None if v == 0 else rng)
                F.append(torch.cat([tok.max(0).values, tok.mean(0)]))
                if v == 0:
                    T = tok
                    P = torch.tensor([part_classes.index(names[i]) if names[i] in part_classes else -1 for i in lab])
            per.append((torch.stack(F), classes.index(cat), T, P))
        feats[k] = per

    def stack(per):
        return (torch.cat([f for f, *_ in per]), torch.tensor([c for f, c, *_ in per for _ in range(len(f))]),
                torch.cat([t for *_, t, _ in per]), torch.cat([p for *_, p in per]))

    f_te, y_te, t_te, p_te = stack(feats["heldout"])
    keep = p_te >= 0
    res = {"category_chance": float(np.bincount(y_te.numpy()).max() / len(y_te)),
           "part_chance": float(np.bincount(p_te[keep].numpy()).max() / int(keep.sum())),
           "n_categories": len(classes), "n_part_classes": len(part_classes), "views_per_object": 1 + views,
           "n_train_objects": len(tr_ids), "n_heldout_objects": len(te_ids)}
    # all train objects, and a 1-shot fit (one train object per category): the library's 13 categories
    # in canonical poses are easy, so the full fit saturates even on random features
    first = {}
    for i, (_, c, *_) in enumerate(feats["train"]):
        first.setdefault(c, i)
    for tag, per in (("", feats["train"]), ("_1shot", [feats["train"][i] for i in first.values()])):
        f_tr, y_tr, t_tr, p_tr = stack(per)
        ok = p_tr >= 0
        res["category_accuracy" + tag] = linear_probe(f_tr, y_tr, f_te, y_te, len(classes))
        res["part_accuracy" + tag] = linear_probe(t_tr[ok], p_tr[ok], t_te[keep], p_te[keep], len(part_classes))
    return res


def save_encoder(enc: PointEncoder, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in enc.state_dict().items()}, str(out / "encoder.safetensors"))
    atomic_write_json(out / "encoder.json", enc.cfg.to_dict())


def load_encoder(path: str | Path) -> PointEncoder:
    """The frozen pretrained encoder of folder `path` (encoder.json + encoder.safetensors)."""
    path = Path(path)
    if not (path / "encoder.safetensors").exists():
        raise FileNotFoundError(f"no pretrained point encoder at {str(path)!r} (encoder.safetensors missing); "
                                f"run python -m agents.graspllm.pretrain --out {path}")
    enc = PointEncoder(EncoderConfig(**json.loads((path / "encoder.json").read_text())))
    enc.load_state_dict(load_file(str(path / "encoder.safetensors")))
    return enc.eval().requires_grad_(False)


def main(argv: list[str] | None = None) -> int:
    ap = parser_from_dataclass(EncoderConfig, description=__doc__)  # the encoder's shape: its own fields
    ap.add_argument("--out", default="outputs/encoder_cpu", help="encoder folder (also holds the resumable state)")
    ap.add_argument("--minutes", type=positive_float, default=15.0, help="time box (process CPU time is logged too)")
    ap.add_argument("--max-steps", type=int_at_least(1), default=100_000, help="optimiser steps, upper bound")
    ap.add_argument("--seed", type=int_at_least(0), default=0, help="torch, augmentation and probe seed")
    ap.add_argument("--threads", type=int_at_least(1), default=1, help="torch threads (1: the machine is shared)")
    ap.add_argument("--save-every", type=int_at_least(1), default=100, help="steps between resumable states")
    ap.add_argument("--probe-only", action="store_true", help="only (re)run the probes of the saved encoder")
    args = ap.parse_args(argv)
    if args.width % args.heads:
        raise UsageError(f"--heads {args.heads} must divide --width {args.width}")
    if max(args.n_groups, args.group_size) > args.n_points:
        raise UsageError(f"--n-groups and --group-size must be <= --n-points ({args.n_points})")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    if args.probe_only:
        if not (out / "encoder.json").is_file():
            raise UsageError(f"--probe-only: {out} holds no saved encoder (encoder.json); --out names its folder")
        res = {"probe_pretrained": probe(load_encoder(out), args.seed),
               "probe_random_init": probe(PointEncoder(EncoderConfig(**json.loads((out / "encoder.json").read_text()))).eval(), args.seed)}
        prev = json.loads((out / "pretrain.json").read_text()) if (out / "pretrain.json").exists() else {}
        atomic_write_json(out / "pretrain.json", {**prev, **res})
        print(json.dumps(res, indent=1))
        return 0
    make_folder(out)
    cfg = EncoderConfig(**{k: getattr(args, k) for k in EncoderConfig().to_dict()})
    enc, dec = PointEncoder(cfg), MAEDecoder(cfg)
    opt = torch.optim.AdamW([*enc.parameters(), *dec.parameters()], lr=LR, weight_decay=0.05)
    step, log, cpu0 = 0, [], 0.0
    state_path = out / "pretrain_state.pt"
    if state_path.exists():  # resume
        st = torch.load(state_path, weights_only=False)
        enc.load_state_dict(st["enc"]), dec.load_state_dict(st["dec"]), opt.load_state_dict(st["opt"])
        step, log, cpu0 = st["step"], st["log"], st["cpu"]
        print(f"resumed at step {step}")
    rng = np.random.default_rng(args.seed + step)
    gen = torch.Generator().manual_seed(args.seed + step)
    ids, _, clouds = library_clouds("train")
    print(f"pretraining on {len(ids)} train-split objects x {len(SEEDS)} samplings")
    t0, c0 = time.time(), time.process_time()
    bar = tqdm(total=args.max_steps, initial=step, desc="point-MAE")

    def save():
        out.mkdir(parents=True, exist_ok=True)
        torch.save({"enc": enc.state_dict(), "dec": dec.state_dict(), "opt": opt.state_dict(), "step": step,
                    "log": log, "cpu": cpu0 + time.process_time() - c0}, state_path)

    enc.train()
    while step < args.max_steps and time.time() - t0 < 60 * args.minutes:
        batch = [clouds[i] for i in rng.integers(len(clouds), size=BATCH)]
        loss = mae_loss(enc, dec, augment(batch, cfg.n_points, rng), gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        log.append({"step": step, "loss": loss.item()})
        bar.update(1)
        bar.set_postfix(loss=f"{log[-1]['loss']:.5f}")
        if step % args.save_every == 0:
            save()
    bar.close()
    save()
    cpu = cpu0 + time.process_time() - c0
    save_encoder(enc, out)
    enc.eval()
    result = {"encoder": cfg.to_dict(), "steps": step, "batch": BATCH, "mask_ratio": MASK_RATIO, "lr": LR,
              "process_cpu_s": cpu, "final_loss_mean_last100": float(np.mean([r["loss"] for r in log[-100:]])),
              "first_loss_mean_first10": float(np.mean([r["loss"] for r in log[:10]])),
              "n_pretrain_objects": len(ids), "probe_pretrained": probe(enc, args.seed),
              "probe_random_init": probe(PointEncoder(cfg).eval(), args.seed)}
    atomic_write_json(out / "pretrain.json", result)
    atomic_write_json(out / "pretrain_log.json", log)
    print(json.dumps(result, indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-pretrain-encoder`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
