"""Train the `diffusion` agent (agents/diffusion.py) on a dataset's train split; choose its DDIM steps on val.

    python -m agents.train_diffusion --dataset multigraspset_v1 --out outputs/diffusion [--steps 4000]
    python -m agents.train_diffusion --dataset multigraspset_v1 --out outputs/diffusion --resume

One file, arguments at the top (CleanRL style). Samples are agents.samples' (each train conversation's
final grasp request + its ground-truth grasp), encoded and conditioned as the cvae's are
(agents.train_cvae: Tensors, batch_condition). A step draws OBJECTS_PER_BATCH train objects, a few of
their samples each (the point encoder runs once per object) and a few noise levels per sample, and
minimises the masked MSE between the true and the predicted v (agents.diffusion: why v, not the noise). The weights
kept are an exponential moving average of the trained ones (the usual for diffusion models), at the
validation of lowest val loss (the same loss on val samples, fixed noise). Then DDIM's step count
is chosen on val by the hand-point error (cm) of the samples to their ground truth, the quantity CD
measures; the test split is never read.

Every step's randomness (batch, points, noise levels, noise) comes from a generator seeded by (seed,
step), so a run stopped and continued with --resume (OUT/state.pt: weights, average, optimiser, step,
times) ends with the same weights as one that never stopped. The instruction embeddings are kept in
OUT/text.npz (v1: ~19 K distinct instructions, ~3 CPU minutes to embed), so a resumed run does not
embed them again. Writes OUT/model.pt, OUT/config.json (every hyper-parameter, data sizes, samples
seen, wall and CPU minutes, the val choice) and OUT/train_log.jsonl.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mg_env.cache import atomic_write_bytes, atomic_write_json
from mg_env.cli import (UsageError, about, arg, float_in, int_at_least, make_folder, parser_from_dataclass,
                        positive_float, run)

STD_FLOOR = 1e-2  # a dimension the train grasps barely vary (a joint at its limit) is not blown up to unit spread
DEVICES = ("auto", "cpu", "cuda")
# The moving average's decay is min(ema, (1 + step) / (EMA_WARMUP + step)) (the warm-up of TensorFlow's
# ExponentialMovingAverage): early on it spans the last ~(10 + step) / 9 steps, not the random initial
# weights; it reaches the full 1,000-step span of ema = 0.999 after ~9,000 steps.
EMA_WARMUP = 10


@dataclass
class Args:
    dataset: str = arg("", "dataset folder or a shipped dataset's name (its train split is trained on)",
                       required=True)
    out: str = arg("outputs/diffusion", "checkpoint folder (model, config, log, resumable state)")
    seed: int = arg(0, "model initialisation and every step's draws", type=int_at_least(0))
    resume: bool = arg(False, "continue from OUT/state.pt (else a run there is replaced)")
    # --- model ------------------------------------------------------------------------------------
    T: int = arg(1000, "diffusion steps of the noise schedule: DDPM's 1000 (DDIM samples with a few of them)",
                 type=int_at_least(2))
    width: int = arg(256, "hidden width of the denoiser and the condition: as the cvae's, ~1 M parameters "
                          "(a 4 MB checkpoint)", type=int_at_least(1))
    blocks: int = arg(4, "FiLM residual blocks: SceneDiffuser's denoiser has 4 layers; each sees the condition",
                      type=int_at_least(1))
    point_width: int = arg(256, "PointNet feature size: the cvae's", type=int_at_least(1))
    text_width: int = arg(128, "the 384-d MiniLM embedding is projected to this: the cvae's", type=int_at_least(1))
    n_points: int = arg(512, "object points per forward: the cvae's (a max-pooled feature is stable by a few "
                             "hundred)", type=int_at_least(1))
    # --- optimisation -----------------------------------------------------------------------------
    objects_per_batch: int = arg(16, "train objects per step: the point encoder, the step's dearest part on a "
                                     "CPU, runs once per object", type=int_at_least(1))
    samples_per_object: int = arg(4, "samples drawn per object and step (64 requests a step)", type=int_at_least(1))
    noise_draws: int = arg(4, "noise levels per sample and step: the condition is computed once and the cheap "
                              "denoiser sees 256 rows", type=int_at_least(1))
    lr: float = arg(1e-3, "Adam's rate for MLPs of this size (the cvae's)", type=positive_float)
    weight_decay: float = arg(1e-4, "mild, as the cvae's: ~260 train objects, the point encoder can memorise them",
                              type=float_in(0.0))
    grad_clip: float = arg(1.0, "gradient norm clip: single batches of 64 requests are noisy at the extreme noise levels",
                           type=positive_float)
    ema: float = arg(0.999, "decay of the weights' moving average: an average over the last ~1,000 steps",
                     type=float_in(0.0, 1.0, open_hi=True))
    steps: int = arg(4000, "optimiser steps: ~13 minutes at the ~5 steps/s of one torch thread on a lightly "
                           "loaded 2-core CPU; on a busy one --max-minutes ends the run first (--resume goes on)",
                     type=int_at_least(1))
    max_minutes: float = arg(15.0, "wall-clock stop of the training loop (the brief: at most 15 min); a run "
                                   "stopped here can be continued with --resume", type=positive_float)
    # --- validation and the DDIM choice -----------------------------------------------------------
    val_every: int = arg(500, "steps between val checks (one costs about 10 steps)", type=int_at_least(1))
    val_per_hand: int = arg(64, "val samples per hand (seeded, the same at every check): the val loss's spread "
                                "over draws is a few per cent", type=int_at_least(1))
    ddim_steps: list[int] = arg([10, 25, 50], "candidates for DDIM's step count, chosen on val (ties: fewer)",
                                type=int_at_least(1))
    points_per_hand: int = arg(256, "hand surface points of the val point error (the cvae's)", type=int_at_least(1))
    checkpoint_every: int = arg(250, "steps between writes of OUT/state.pt (~20 s of training lost at most)",
                                type=int_at_least(1))
    log_every: int = arg(50, "steps per line of the train log (the mean loss over them)", type=int_at_least(1))
    threads: int = arg(1, "torch threads: the machine is shared by several engineers", type=int_at_least(1))
    device: str = arg("auto", "auto: a GPU when torch sees one, else the CPU", choices=DEVICES)
    progress: bool = arg(True, "progress bar")
    stop_at: int | None = arg(None, "stop after this step as an interrupted run would, its state on disk (tests "
                                    "of --resume)", type=int_at_least(1))


def parse_args(argv: list[str] | None = None) -> Args:
    return Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))


# --- data ----------------------------------------------------------------------------------------------
def cached_embed(path: Path):
    """MiniLM embeddings of instructions, kept in `path` (npz: texts, vectors) between runs."""
    from .common import text_embedder

    known: dict[str, np.ndarray] = {}
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            known = dict(zip(z["texts"].tolist(), z["vectors"]))

    def embed(texts: list[str]) -> np.ndarray:
        todo = sorted(set(texts) - set(known))
        if todo:
            known.update(zip(todo, text_embedder().embed(todo)))
            import io

            buf = io.BytesIO()
            np.savez(buf, texts=np.array(sorted(known)), vectors=np.stack([known[t] for t in sorted(known)]))
            atomic_write_bytes(path, buf.getvalue())
        return np.stack([known[t] for t in texts]).astype(np.float32)

    return embed


def standardisation(x: torch.Tensor, hand: torch.Tensor, mask: torch.Tensor, n_hands: int) -> tuple[list, list]:
    """Per-hand mean and std of the train vectors' real dimensions (padding: mean 0, std 1)."""
    mean, std = torch.zeros(n_hands, x.shape[1]), torch.ones(n_hands, x.shape[1])
    for k in range(n_hands):
        rows = hand == k
        if rows.any():
            m = mask[rows][0].bool()
            mean[k, m] = x[rows][:, m].mean(0)
            std[k, m] = x[rows][:, m].std(0, unbiased=False).clamp(min=STD_FLOOR)
    return mean.tolist(), std.tolist()


def draw_batch(rng: np.random.Generator, by_object: list[np.ndarray], args: Args) -> np.ndarray:
    """Rows of one step: `objects_per_batch` objects, `samples_per_object` samples of each."""
    objs = rng.choice(len(by_object), size=min(args.objects_per_batch, len(by_object)), replace=False)
    return np.concatenate([rng.choice(by_object[o], size=args.samples_per_object) for o in np.sort(objs)])


# --- the loss and the validation -----------------------------------------------------------------------
def diffusion_loss(model, std, data, rows: np.ndarray, args: Args, rng: np.random.Generator) -> torch.Tensor:
    """The v loss (agents.diffusion) on `rows`, each with `noise_draws` noise levels, all drawn from rng."""
    from .train_cvae import batch_condition

    rows_t = torch.as_tensor(rows, device=data.x.device)
    c = batch_condition(model, data, rows_t, args.n_points, rng)
    rep = torch.arange(len(rows), device=c.device).repeat(args.noise_draws)
    hand, mask = data.hand[rows_t][rep], data.mask[rows_t][rep]
    x0 = std.forward(data.x[rows_t][rep], hand)
    t = torch.as_tensor(rng.integers(0, args.T, size=len(rep)), device=c.device)
    eps = torch.as_tensor(rng.standard_normal(x0.shape), dtype=torch.float32, device=c.device) * mask
    x_t, v = model.noised(x0, t, eps)
    return ((((model(x_t, t, c[rep]) - v) ** 2) * mask).sum(-1) / mask.sum(-1)).mean()


def val_loss(model, std, data, args: Args) -> float:
    """The loss on every val row, with the same draws at every check."""
    rng = np.random.default_rng([args.seed, 1])
    with torch.no_grad():
        losses = [diffusion_loss(model, std, data, np.arange(k, min(k + 64, len(data.samples))), args, rng).item()
                  * min(64, len(data.samples) - k) for k in range(0, len(data.samples), 64)]
    return float(np.sum(losses) / len(data.samples))


def val_point_error(model, std, data, hp, steps: int, args: Args) -> float:
    """Mean hand-point distance (cm) of one DDIM sample per val row to its ground truth (fixed noise)."""
    from .train_cvae import batch_condition, point_error_cm

    rng = np.random.default_rng([args.seed, 2])
    gen = torch.Generator(device=data.x.device).manual_seed(args.seed)
    errs = []
    with torch.no_grad():
        for k in range(0, len(data.samples), 256):
            rows = torch.arange(k, min(k + 256, len(data.samples)), device=data.x.device)
            c = batch_condition(model, data, rows, args.n_points, rng)
            hand = data.hand[rows]
            x = std.inverse(model.ddim(c, std.rows(hand, c.device)[2], steps, gen), hand).cpu()
            errs.append(point_error_cm(hp(x, hand.cpu(), data.scale[rows].cpu()), data.points[k:k + len(rows)]))
    return float(torch.cat(errs).mean())


# --- state ---------------------------------------------------------------------------------------------
def save_state(out: Path, **state) -> None:
    tmp = out / "state.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, out / "state.pt")


def read_log(path: Path, up_to_step: int) -> list[dict]:
    """The train log's lines up to `up_to_step` (a resumed run drops lines written after its state)."""
    if not path.exists():
        return []
    return [r for r in map(json.loads, path.read_text().splitlines()) if r["step"] <= up_to_step]


def train(args: Args) -> dict:
    from tqdm import tqdm

    from mg_env.datasets import load_dataset

    from .cvae import GraspCodec
    from .diffusion import DiffusionAgent, Standardiser, build_model
    from .samples import subset, training_samples
    from .train_cvae import HandPoints, Tensors, object_clouds

    t_wall0, t_cpu0 = time.perf_counter(), time.process_time()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: torch sees no GPU here (use --device auto or cpu)")
    device = torch.device("cuda" if args.device != "cpu" and torch.cuda.is_available() else "cpu")
    with about("--dataset"):
        ds = load_dataset(args.dataset)
    out = make_folder(args.out)
    train_s, val_s, val_note, hands = training_samples(ds, args.dataset)
    val_s = subset(val_s, args.val_per_hand, args.seed)
    codec = GraspCodec(hands)
    clouds = object_clouds({s.object_id for s in train_s + val_s})
    embed = cached_embed(out / "text.npz")
    hp = HandPoints(codec, args.points_per_hand, args.seed)
    tr = Tensors(train_s, codec, clouds, embed, lambda *a: None)  # true hand points: needed for val only
    va = Tensors(val_s, codec, clouds, embed, hp)
    mean, sd = standardisation(tr.x, tr.hand, tr.mask, len(hands))
    for data in (tr, va):
        for k in ("obj", "scale", "hand", "x", "mask", "text"):
            setattr(data, k, getattr(data, k).to(device))
    by_object = [np.flatnonzero(tr.obj.cpu().numpy() == k) for k in range(len(tr.objects))]
    config = {**{k: v for k, v in asdict(args).items() if k not in ("out", "dataset", "resume", "progress",
                                                                     "device", "threads", "max_minutes", "stop_at")},
              "hands": list(hands), "dataset": str(args.dataset), "x_mean": mean, "x_std": sd,
              "n_train_samples": len(train_s), "n_train_grasps": len({s.grasp_id for s in train_s}),
              "n_train_objects": len(tr.objects), "n_val_samples": len(val_s), "validation": val_note,
              "setup_wall_minutes": round((time.perf_counter() - t_wall0) / 60, 2)}
    model = build_model(config).to(device)
    std = Standardiser(codec, mean, sd)
    ema = build_model(config).to(device)
    ema.load_state_dict(model.state_dict())
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    step, best, best_state, wall, cpu = 0, float("inf"), None, 0.0, 0.0  # wall / cpu: training loop seconds
    losses: list[float] = []  # the steps' losses since the last line of the log
    if args.resume and (out / "state.pt").exists():
        st = torch.load(out / "state.pt", map_location=device, weights_only=False)
        model.load_state_dict(st["model"])
        ema.load_state_dict(st["ema"])
        opt.load_state_dict(st["opt"])
        step, best, best_state, wall, cpu = st["step"], st["best"], st["best_state"], st["wall"], st["cpu"]
        losses = st["losses"]
    log = read_log(out / "train_log.jsonl", step)
    with open(out / "train_log.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in log)
    log_f = open(out / "train_log.jsonl", "a")
    bar = tqdm(total=args.steps, initial=step, desc="diffusion", unit="step", disable=not args.progress)
    w0, c0 = time.perf_counter() - wall, time.process_time() - cpu

    def checkpoint():
        save_state(out, model=model.state_dict(), ema=ema.state_dict(), opt=opt.state_dict(), step=step,
                   best=best, best_state=best_state, losses=losses, wall=time.perf_counter() - w0,
                   cpu=time.process_time() - c0)

    try:
        while step < args.steps:
            if time.perf_counter() - t_wall0 > args.max_minutes * 60:
                break
            model.train()
            rng = np.random.default_rng([args.seed, 1000, step])  # this step's draws: the same when resumed
            loss = diffusion_loss(model, std, tr, draw_batch(rng, by_object, args), args, rng)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
            opt.step()
            decay = min(args.ema, (1 + step) / (EMA_WARMUP + step))  # the average starts short, then lengthens
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.mul_(decay).add_(pm.detach(), alpha=1 - decay)
            step += 1
            losses.append(loss.item())
            bar.update(1)
            do_val = step % args.val_every == 0 or step == args.steps
            if step % args.log_every == 0 or do_val:
                rec = {"step": step, "loss": round(float(np.mean(losses)), 5),
                       "wall_minutes": round((time.perf_counter() - w0) / 60, 3),
                       "cpu_minutes": round((time.process_time() - c0) / 60, 3)}
                losses = []
                if do_val:
                    ema.eval()
                    rec["val_loss"] = round(val_loss(ema, std, va, args), 5)
                    if rec["val_loss"] < best:
                        best, rec["best"] = rec["val_loss"], True
                        best_state = {k: v.detach().clone() for k, v in ema.state_dict().items()}
                bar.set_postfix(loss=rec["loss"], **({"val": rec["val_loss"]} if "val_loss" in rec else {}))
                log_f.write(json.dumps(rec) + "\n")
                log_f.flush()
            if step % args.checkpoint_every == 0 or step == args.steps:
                checkpoint()
            if args.stop_at is not None and step >= args.stop_at:
                break
    finally:
        bar.close()
        log_f.close()
    checkpoint()
    if best_state is None:  # stopped before its first val check
        best, best_state = val_loss(ema, std, va, args), ema.state_dict()
    model.load_state_dict(best_state)
    model.eval()
    choice = {str(n): round(val_point_error(model, std, va, hp, n, args), 3) for n in args.ddim_steps}
    config.update(ddim_steps=min(args.ddim_steps, key=lambda n: (choice[str(n)], n)), ddim_choice_val_points_cm=choice,
                  best_val_loss=best, steps_run=step, samples_seen=step * args.objects_per_batch * args.samples_per_object,
                  train_wall_minutes=round((time.perf_counter() - w0) / 60, 2),
                  train_cpu_minutes=round((time.process_time() - c0) / 60, 2),
                  device=str(device), threads=args.threads, parameters=sum(p.numel() for p in model.parameters()))
    DiffusionAgent(model.cpu(), config).save(out)
    atomic_write_json(out / "config.json", config)
    return config


def main(argv: list[str] | None = None) -> int:
    cfg = train(parse_args(argv))
    print(json.dumps({k: cfg[k] for k in ("steps_run", "ddim_steps", "ddim_choice_val_points_cm", "best_val_loss",
                                          "train_wall_minutes", "train_cpu_minutes", "n_train_samples")}, indent=1))
    return 0


def cli() -> None:
    """Console entry point `mg-train-diffusion`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
