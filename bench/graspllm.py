"""Multi-GraspLLM speed on this CPU: time per grasp of each decoder, and training tokens/s.

    python bench/graspllm.py [--checkpoint agents/checkpoints/graspllm_cpu_mix_v1] [--n 5] [--threads 1]

Times are process CPU time (time.process_time: wall time on the shared machine measures the neighbours),
medians over objects x hands, of the agent alone and of `fitted` around it (8 candidates where the model gives
several, ranked by the fit cost, the best fitted), for the default (CPU) recipe: SmolLM2-135M truncated to 8 layers + LoRA,
64 point tokens; and of the `chosen` agent (`--chooser`: retrieval's 8 transfers, the hold classifier, the readers
of the instruction, zero-shot SmolLM2 among them, and the chooser). Without a checkpoint the same architecture is built untrained (speed does not depend on
the weights; bounds from docs/datasets/multigraspset_v0); `chosen` also with its pick fitted (`fitted`). Target: <= 1.5 s per grasp, fit included. Writes
bench/results/graspllm.json.
"""
from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

# bench/agents.py would shadow the agents package when this file runs as a script from bench/
sys.path[:0] = [str(Path(__file__).resolve().parents[1])]
from agents.graspllm.config import get_config
from agents.graspllm.data import collate, encode_objects
from agents.graspllm.encoder import EncoderConfig, PointEncoder
from agents.graspllm.model import GraspLLM
from agents.graspllm.pretrain import load_encoder
from mg_env.datasets import load_dataset
from mg_env.cache import atomic_write_json
from mg_env.cli import Parser, int_at_least, run
from mg_env.objects import load_asset

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ["mug_003", "hammer_002", "bottle_004", "cube_6cm", "kettle_004", "knife_007", "bowl_002", "can_000"]
HANDS = ["allegro", "shadow", "panda"]


def observations(n: int) -> list[dict]:
    out = []
    for oid in OBJECTS[:n]:
        pc = load_asset(oid).point_cloud()
        for hand in HANDS:
            out.append({"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
                        "hand": hand, "object": oid, "instruction": f"How do you grasp the {oid.split('_')[0]} using the {hand}?"})
    return out


def time_agent(agent, obs: list[dict]) -> dict:
    per = []
    agent.act(obs[0])  # the first call builds what is built once (a context model's index)
    for o in obs:
        c0 = time.process_time()
        agent.act(o)
        per.append(time.process_time() - c0)
    return {"median_s": float(np.median(per)), "max_s": float(np.max(per)), "n": len(per)}


def time_decoders(model: GraspLLM, n: int) -> dict:
    """CPU seconds per grasp of `make_agent("graspllm")` with each decoder (a context model's retrieval
    included), and of `fitted` around it (its candidates ranked by the fit cost, the best fitted: the
    whole cost of a grasp)."""
    from agents.base import make_agent
    from agents.graspllm.agent import GraspLLMAgent

    obs = observations(n)
    out = {}
    for decode in ("ar", "parallel"):
        out[decode] = time_agent(GraspLLMAgent(model=model, decode=decode), obs)
        out[f"{decode}+fit"] = time_agent(make_agent("fitted", base=GraspLLMAgent(model=model, decode=decode)), obs)
    clouds = obs[::len(HANDS)]  # one observation per object
    c0 = time.process_time()
    for o in clouds:
        model.point_tokens(o["points"], o["scale"])
    out["encoder_only_s"] = (time.process_time() - c0) / len(clouds)
    return out


def relative(path: str) -> str:
    """A path inside the checkout as seen from its root (no machine paths in the figures file)."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def time_chosen(checkpoint: str | None, n: int) -> dict:
    """CPU seconds per grasp of `make_agent("chosen")` with `checkpoint` (None: the default; its reader included),
    and of `fitted` around it (its one pick fitted on the cloud)."""
    from agents.base import default_checkpoint, make_agent

    checkpoint = checkpoint or str(default_checkpoint("chosen"))
    agent = make_agent("chosen", checkpoint=checkpoint)
    obs = observations(n)
    return {"checkpoint": relative(checkpoint), "reader": agent.config["reader"], **time_agent(agent, obs),
            "fit": time_agent(make_agent("fitted", base=agent), obs)}


def time_training(model: GraspLLM, steps: int = 4) -> dict:
    """Stage-2 forward + backward tokens/s on the fixture's conversations (LoRA on)."""
    from agents.graspllm.train import build_sets

    import tempfile

    ds = load_dataset(ROOT / "tests/fixtures/synth_dataset")
    model.enable_lora()
    # a context model reads its neighbours from other objects: the fixture's Shadow has grasps on one only
    hands = ["allegro", "panda"] if model.cfg.context_k else None
    with tempfile.TemporaryDirectory() as tmp:
        seqs = build_sets(model, ds, hands, out=Path(tmp))["stage2"]
    cache = encode_objects(model.encoder, {s.object_id for s in seqs})
    model.train()
    tok, cpu = 0, 0.0
    for i in range(steps):
        batch = collate(seqs[i * 8:(i + 1) * 8], cache)
        c0 = time.process_time()
        loss, st = model.loss(batch)
        loss.backward()
        cpu += time.process_time() - c0
        tok += st["tokens"]
    model.zero_grad(set_to_none=True)
    model.eval()
    return {"tokens_per_cpu_s": tok / cpu, "tokens": tok, "batch": 8,
            "mean_tokens_per_conversation": tok / (8 * steps)}


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--checkpoint", default=str(ROOT / "agents/checkpoints/graspllm_cpu_mix_v1"),
                    help="the model timed (without one: the untrained cpu recipe)")
    ap.add_argument("--chooser", default=None, help="the `chosen` agent's checkpoint (default: its default checkpoint)")
    ap.add_argument("--n", type=int_at_least(1), default=5, help="objects (x 3 hands) per decoder")
    ap.add_argument("--threads", type=int_at_least(1), default=1, help="torch threads")
    ap.add_argument("--out", default=str(ROOT / "bench/results/graspllm.json"), help="figures file (JSON)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    c0 = time.process_time()
    if (Path(args.checkpoint) / "config.json").exists():
        model, source = GraspLLM.load(args.checkpoint), relative(args.checkpoint)
    else:
        bounds = json.loads((ROOT / "docs/datasets/multigraspset_v0/bounds.json").read_text())
        cfg = get_config("cpu")
        enc_dir = ROOT / cfg.encoder
        enc = load_encoder(enc_dir) if (enc_dir / "encoder.safetensors").exists() else PointEncoder(EncoderConfig()).eval()
        model, source = GraspLLM(cfg, bounds, encoder=enc).eval(), "untrained cpu recipe (no checkpoint)"
    load_s = time.process_time() - c0
    res = {"model": source, "config": model.cfg.to_dict(), "threads": args.threads, "load_cpu_s": load_s,
           "decoders": time_decoders(model, args.n), "chosen": time_chosen(args.chooser, args.n),
           "training": time_training(model),
           "cpu": platform.processor() or platform.machine(),
           "target": "median time per grasp <= 1.5 s, fitting and ranking included (issue 25)"}
    out = Path(args.out)
    atomic_write_json(out, res)
    print(json.dumps(res["decoders"], indent=1), json.dumps(res["chosen"], indent=1), json.dumps(res["training"], indent=1),
          f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
