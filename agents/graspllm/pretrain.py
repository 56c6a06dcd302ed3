"""Pretrain the point encoder on the object library (Point-MAE masked modelling), then a linear probe.

    python -m agents.graspllm.pretrain --out agents/graspllm/checkpoints/encoder_cpu --minutes 15

Only TRAIN-split objects are seen in pretraining (all categories + primitives), so the probe's
held-out val/test objects and the grasp test split stay unseen. Augmentations: rotation about z,
anisotropic scaling, jitter, a fresh random subsample of the 8192 surface points each time (two
differently-seeded samplings per object). The probe: frozen features (max + mean of the tokens) ->
softmax regression on train objects' categories, accuracy on val+test objects, next to the same probe
on a randomly initialised encoder (what pretraining adds). Resumable (state saved every `--save-every`).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from mg_env.cache import atomic_write_json
from mg_env.objects import list_objects, load_asset
from mg_env.objects.primitives import PRIMITIVES

from .encoder import EncoderConfig, MAEDecoder, PointEncoder, chamfer_l2, group_points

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
def features(enc: PointEncoder, clouds: list[np.ndarray]) -> torch.Tensor:
    """Probe features of each object's canonical cloud (seed 0, first n_points): [max, mean] of tokens."""
    enc.eval()
    out = []
    for c in clouds:
        t = enc(enc.prepare(torch.tensor(c[:1], dtype=torch.float32)))
        out.append(torch.cat([t.max(1).values, t.mean(1)], -1))
    return torch.cat(out)


def linear_probe(f_tr, y_tr, f_te, y_te, n_classes: int, steps: int = 500, wd: float = 1e-3) -> float:
    mu, sd = f_tr.mean(0), f_tr.std(0) + 1e-6
    f_tr, f_te = (f_tr - mu) / sd, (f_te - mu) / sd
    lin = torch.nn.Linear(f_tr.shape[1], n_classes)
    opt = torch.optim.Adam(lin.parameters(), lr=1e-2, weight_decay=wd)
    for _ in range(steps):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(lin(f_tr), y_tr).backward()
        opt.step()
    return float((lin(f_te).argmax(-1) == y_te).float().mean())


def probe(enc: PointEncoder, seed: int = 0) -> dict:
    """Category accuracy of a linear probe: fit on train objects, score on val+test objects (procedural only)."""
    torch.manual_seed(seed)
    tr = [(o, c, x) for o, c, x in zip(*library_clouds("train", seeds=(0,))) if o not in PRIMITIVES]
    te = [(o, c, x) for s in ("val", "test") for o, c, x in zip(*library_clouds(s, seeds=(0,)))]
    classes = sorted({c for _, c, _ in tr})
    y = lambda rows: torch.tensor([classes.index(c) for _, c, _ in rows])
    acc = linear_probe(features(enc, [x for *_, x in tr]), y(tr), features(enc, [x for *_, x in te]), y(te), len(classes))
    return {"accuracy": acc, "n_train_objects": len(tr), "n_heldout_objects": len(te), "n_classes": len(classes),
            "chance": float(np.bincount(y(te)).max() / len(te))}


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="agents/graspllm/checkpoints/encoder_cpu")
    ap.add_argument("--minutes", type=float, default=15.0, help="time box (process CPU time is logged too)")
    ap.add_argument("--max-steps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--save-every", type=int, default=100)
    for k, v in EncoderConfig().to_dict().items():
        ap.add_argument(f"--{k.replace('_', '-')}", type=int, default=v)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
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


if __name__ == "__main__":
    main()
