"""Train the `cvae` agent (agents/cvae.py) on a dataset's train split; choose z_scale on val.

    python -m agents.train_cvae --dataset DATA --out runs/cvae_ckpt [--max-minutes 25] [--seed 0]

One file, arguments at the top (CleanRL style). Samples are agents.samples' (each train
conversation's final grasp request + its ground-truth grasp). Loss per batch:
    masked MSE(x_hat, x) + W_POINTS * hand-point error (cm) + BETA * KL(q(z|x,c) || N(0, I))
The hand-point error is the mean distance between the predicted and the true hand surface points
(POINTS_PER_HAND fixed points of mg_env's 2048, posed by torch forward kinematics): the quantity
the CD metric measures, so the network is not left to weigh a wrist centimetre against a joint
radian by itself. The checkpoint kept is the epoch with the lowest val point error at z = 0; then
z_scale (the spread of z at test time) is chosen on val by success through env.step (the same
evaluation as the test), ties broken by CD. The test split is never read.
Writes OUT/model.pt, OUT/config.json (every hyper-parameter, data sizes, times) and OUT/train_log.jsonl.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mg_env.cache import atomic_write_json
from mg_env.cli import (about, arg, float_in, int_at_least, make_folder, parser_from_dataclass,
                        positive_float, run)


@dataclass
class Args:
    dataset: str = arg("", "dataset folder (dataset_tools.build output)", required=True)
    out: str = arg("runs/cvae_ckpt", "checkpoint folder")
    seed: int = arg(0, "torch, batch order, val subset", type=int_at_least(0))
    # --- model ------------------------------------------------------------------------------------
    latent: int = arg(32, "z size: GraspTTA uses 64 for ~60 MANO numbers; our grasp vectors have at most 31",
                      type=int_at_least(1))
    width: int = arg(256, "hidden width of condition / encoder / decoder MLPs: ~0.5 M parameters, CPU-trainable",
                     type=int_at_least(1))
    point_width: int = arg(256, "PointNet feature size (GraspTTA's PointNet encoder gives 1024; smaller for "
                                "~50 objects)", type=int_at_least(1))
    text_width: int = arg(128, "the 384-d MiniLM embedding is projected to this before it joins the condition",
                          type=int_at_least(1))
    n_points: int = arg(512, "object points per forward: a max-pooled PointNet feature is stable by a few hundred",
                        type=int_at_least(1))
    # --- optimisation -----------------------------------------------------------------------------
    batch: int = arg(64, "samples per step: ~100 steps per epoch on ~7 K train samples", type=int_at_least(1))
    lr: float = arg(1e-3, "Adam's usual rate for MLPs of this size", type=positive_float)
    weight_decay: float = arg(1e-4, "mild: ~50 train objects are few, the point encoder can memorise them",
                              type=float_in(0.0))
    beta: float = arg(1.0, "KL weight: the ELBO's own 1.0. On the fixture (train samples, no val there) 0.01 and "
                           "0.1 left a gap between posterior and prior: point error at z = 0 of 7.6 / 5.8 cm "
                           "against 3.1 cm at 1.0", type=float_in(0.0))
    w_points: float = arg(1.0, "weight of the hand-point error in cm: 1 cm of mean point error weighs as much as "
                               "~1 unit of x MSE", type=float_in(0.0))
    points_per_hand: int = arg(256, "of the 2048 hand surface points: the mean distance converges well before",
                               type=int_at_least(1))
    epochs: int = arg(400, "upper bound; --max-minutes usually ends training first", type=int_at_least(1))
    max_minutes: float = arg(25.0, "the brief: train on this CPU in under 30 minutes (wall clock, whole script)",
                             type=positive_float)
    val_every: int = arg(2, "epochs between val checks (a val pass costs about one tenth of an epoch)",
                         type=int_at_least(1))
    z_scales: list[float] = arg([0.0, 0.5, 1.0], "candidates for the test-time spread of z", type=float_in(0.0))
    val_env_limit: int = arg(20, "val samples per hand judged by env.step per z_scale candidate",
                             type=int_at_least(1))
    threads: int = arg(1, "torch threads: the machine is shared by several engineers", type=int_at_least(1))
    max_steps: int | None = arg(None, "stop after this many optimiser steps (tests)", type=int_at_least(1))


def parse_args(argv: list[str] | None = None) -> Args:
    return Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))


# --- data ----------------------------------------------------------------------------------------------
class Tensors:
    """Everything one split needs, as tensors: targets, masks, text, hand ids, object ids, clouds."""

    def __init__(self, samples, codec, clouds: dict, embed, hand_points_fn):
        self.samples = samples
        objs = sorted({s.object_id for s in samples})
        self.objects = objs
        self.obj = torch.tensor([objs.index(s.object_id) for s in samples])
        self.scale = torch.tensor([clouds[s.object_id][1] for s in samples], dtype=torch.float32)
        self.cloud = [clouds[o][0] for o in objs]  # (8192, 3) / scale, numpy
        self.hand = torch.tensor([codec.hand_index(s.hand) for s in samples])
        self.x = torch.tensor(np.stack([codec.encode(s.hand, s.gt_vector, clouds[s.object_id][1]) for s in samples]))
        self.mask = torch.tensor(np.stack([codec.mask(s.hand) for s in samples]))
        self.text = torch.tensor(embed([s.instruction for s in samples]))
        with torch.no_grad():
            self.points = hand_points_fn(self.x, self.hand, self.scale)  # (N, P, 3) true hand points


def object_clouds(object_ids) -> dict:
    """object -> (points / scale, scale): the cloud the env observes, normalised like the agent does."""
    from mg_env.objects import load_asset

    out = {}
    for o in object_ids:
        pc = load_asset(o).point_cloud()
        out[o] = (pc.points / pc.scale, pc.scale)
    return out


class HandPoints:
    """Differentiable hand surface points (object frame, m) of network vectors x, for any hand mix."""

    def __init__(self, codec, n: int, seed: int):
        from mg_env.hands.fk import TorchHand

        self.codec = codec
        self.th = [TorchHand(spec, device="cpu") for spec in codec.specs]
        rng = np.random.default_rng(seed)
        self.idx = [torch.as_tensor(np.sort(rng.choice(t.n_points, size=min(n, t.n_points), replace=False)))
                    for t in self.th]
        self.n = min(len(i) for i in self.idx)

    def __call__(self, x: torch.Tensor, hand: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(x.shape[0], self.n, 3)
        for k, (th, idx) in enumerate(zip(self.th, self.idx)):
            rows = torch.nonzero(hand == k).flatten()
            if len(rows) == 0:
                continue
            xs = x[rows]
            q = self.codec.joints(self.codec.hands[k], xs)
            g = torch.cat([torch.zeros(len(rows), 6), q], -1)
            local = th.surface_points(g)[:, idx[: self.n]]  # wrist frame
            R = self.codec.rotation(xs[:, 3:9])
            pos = xs[:, :3] * scale[rows, None]
            out = out.index_copy(0, rows, local @ R.transpose(1, 2) + pos[:, None])
        return out


# --- training ------------------------------------------------------------------------------------------
def batch_condition(model, data: Tensors, rows: torch.Tensor, n_points: int, rng: np.random.Generator):
    """Condition vectors of `rows`: the PointNet runs once per distinct object of the batch."""
    from .cvae import subsample

    objs, inv = torch.unique(data.obj[rows], return_inverse=True)
    pts = torch.tensor(np.stack([subsample(data.cloud[int(o)], n_points, rng) for o in objs]), dtype=torch.float32,
                       device=data.text.device)  # the device the split's tensors were moved to (train_diffusion: GPU)
    return model.condition(pts, data.text[rows], data.hand[rows], data.scale[rows].log(), index=inv)


def point_error_cm(P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    return (P - Q).norm(dim=-1).mean(-1) * 100.0


def val_point_error(model, data: Tensors, hp: HandPoints, args: Args, z_scale: float = 0.0) -> float:
    rng = np.random.default_rng(args.seed + 1)
    errs = []
    with torch.no_grad():
        for k in range(0, len(data.samples), 256):
            rows = torch.arange(k, min(k + 256, len(data.samples)))
            c = batch_condition(model, data, rows, args.n_points, rng)
            z = torch.as_tensor(rng.normal(size=(len(rows), model.latent)) * z_scale, dtype=torch.float32)
            P = hp(model.sample(c, z), data.hand[rows], data.scale[rows])
            errs.append(point_error_cm(P, data.points[rows]))
    return float(torch.cat(errs).mean())


def train(args: Args) -> dict:
    from mg_env.datasets import load_dataset

    from .common import text_embedder
    from .cvae import CVAEAgent, GraspCodec, build_model
    from .samples import training_samples

    t_start = time.perf_counter()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    with about("--dataset"):
        ds = load_dataset(args.dataset)
    out = make_folder(args.out)
    train_s, val_s, val_note, hands = training_samples(ds, args.dataset)
    codec = GraspCodec(hands)
    clouds = object_clouds({s.object_id for s in train_s + val_s})
    embed = text_embedder().embed
    hp = HandPoints(codec, args.points_per_hand, args.seed)
    tr, va = Tensors(train_s, codec, clouds, embed, hp), Tensors(val_s, codec, clouds, embed, hp)
    config = {**{k: v for k, v in asdict(args).items() if k not in ("out", "dataset", "max_steps")},
              "hands": list(hands), "dataset": str(Path(args.dataset).resolve()),
              "n_train_samples": len(train_s), "n_train_grasps": len({s.grasp_id for s in train_s}),
              "n_train_objects": len(tr.objects), "n_val_samples": len(val_s), "validation": val_note}
    model = build_model(config)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    log = open(out / "train_log.jsonl", "w")
    best, best_state, step, epoch = float("inf"), None, 0, 0
    t_cpu0 = time.process_time()
    stop = False
    for epoch in range(1, args.epochs + 1):
        model.train()
        perm = torch.as_tensor(rng.permutation(len(train_s)))
        sums = np.zeros(4)
        for k in range(0, len(perm), args.batch):
            rows = perm[k:k + args.batch]
            c = batch_condition(model, tr, rows, args.n_points, rng)
            x_hat, mu, logvar = model(tr.x[rows], c)
            m = tr.mask[rows]
            recon = (((x_hat - tr.x[rows]) ** 2) * m).sum(-1).div(m.sum(-1)).mean()
            pts = point_error_cm(hp(x_hat, tr.hand[rows], tr.scale[rows]), tr.points[rows]).mean()
            kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(-1)).mean()
            loss = recon + args.w_points * pts + args.beta * kl
            opt.zero_grad()
            loss.backward()
            opt.step()
            sums += [t.item() for t in (loss.detach(), recon.detach(), pts.detach(), kl.detach())]
            step += 1
            if args.max_steps is not None and step >= args.max_steps:
                stop = True
                break
        minutes = (time.perf_counter() - t_start) / 60
        n_b = max(1, int(np.ceil(len(perm) / args.batch)))
        rec = {"epoch": epoch, "step": step, "minutes": round(minutes, 2),
               **dict(zip(("loss", "recon", "points_cm", "kl"), (sums / n_b).round(4).tolist()))}
        if epoch % args.val_every == 0 or stop or minutes > args.max_minutes * 0.8:
            model.eval()
            rec["val_points_cm_z0"] = val_point_error(model, va, hp, args, 0.0)
            if rec["val_points_cm_z0"] < best:
                best, best_state = rec["val_points_cm_z0"], {k: v.clone() for k, v in model.state_dict().items()}
                rec["best"] = True
        log.write(json.dumps(rec) + "\n")
        log.flush()
        print(json.dumps(rec), flush=True)
        if stop or minutes > args.max_minutes * 0.8:  # the last fifth is left for the z_scale choice on val
            break
    log.close()
    if best_state is None:  # no val pass happened (a very short run)
        best, best_state = val_point_error(model, va, hp, args, 0.0), model.state_dict()
    model.load_state_dict(best_state)
    model.eval()
    config.update(epochs_run=epoch, steps_run=step, train_cpu_minutes=round((time.process_time() - t_cpu0) / 60, 2),
                  train_wall_minutes=round((time.perf_counter() - t_start) / 60, 2), best_val_points_cm_z0=best)
    agent = CVAEAgent(model, config)
    config["z_scale"], config["z_choice"] = choose_z_scale(agent, val_s, args, out)
    agent.z_scale = config["z_scale"]
    config["total_wall_minutes"] = round((time.perf_counter() - t_start) / 60, 2)
    agent.config = config
    agent.save(out)
    atomic_write_json(out / "train_summary.json", config)
    return config


def choose_z_scale(agent, val_samples, args: Args, out: Path) -> tuple[float, dict]:
    """The z_scale with the best val success through env.step (ties: lower CD)."""
    from .evaluate import evaluate
    from .samples import subset

    picked = subset(val_samples, args.val_env_limit, args.seed)
    scores = {}
    for zs in args.z_scales:
        agent.z_scale = float(zs)
        s = evaluate(agent, picked, out / f"val_z{zs:g}", seed=args.seed, name=f"cvae z={zs:g}",
                     config={"split": "val", "z_scale": zs}, progress=False)
        scores[f"{zs:g}"] = {"success": s["average"]["success"]["mean"], "cd_cm": s["average"]["cd_cm"]["mean"]}
    best = min(args.z_scales, key=lambda z: (-scores[f"{z:g}"]["success"], scores[f"{z:g}"]["cd_cm"]))
    return float(best), scores


def main(argv: list[str] | None = None) -> int:
    cfg = train(parse_args(argv))
    print(json.dumps({k: cfg[k] for k in ("z_scale", "z_choice", "epochs_run", "train_wall_minutes",
                                          "best_val_points_cm_z0", "n_train_samples")}, indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-train-cvae`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
