"""Two-stage training of Multi-GraspLLM on a dataset folder's conversations (paper section 4.3).

    python -m agents.graspllm.train --config cpu --data datasets/multigraspset_v0h \\
        --out outputs/graspllm_cpu_mix
    python -m agents.graspllm.train --config tiny --data tests/fixtures/synth_dataset --out outputs/tiny

Stage 1 (alignment): LLM frozen; adaptor, scale MLP, special-token rows and the one-pass decoder head
train on single-round grasp conversations. Stage 2 (instruction tuning): + LoRA on the LLM, all
conversation types (single, mix = describe the object then grasp, cross_hand = a second hand).
Only the train split is used for training; val conversations are scored after each stage. Frozen
encoder outputs are cached (one encoder pass per object). A resumable state is written every
`save_every` steps; re-running the same command resumes. `--set key=value` overrides a config field
(ablations: hand_token=false, scale_token=false, stage1=false, n_bins=256).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mg_env.cache import atomic_write_json
from mg_env.cli import Parser, about, make_folder, run

from ..base import parse_agent_args
from .config import CONFIGS, get_config
from .data import NO_CONTACT, collate, dataset_contacts, encode_objects
from .model import GraspLLM


def conversation_split(ds) -> dict[str, str]:
    """conversation id -> split of the object it is about (from its grasps' records)."""
    return {c.id: ds.grasp(c.grasp_ids[0]).split for c in ds.conversations if c.grasp_ids}


def pick(convs: list, n: int, rng: np.random.Generator) -> list:
    if not n or n >= len(convs):
        return list(convs)
    return [convs[i] for i in sorted(rng.choice(len(convs), n, replace=False))]


def build_sets(model: GraspLLM, ds, hands: list[str] | None, data: str = "", out: Path | None = None) -> dict:
    """Stage 1, stage 2 and val sequences; a context model reads its index from `cfg.context_data` (else `data`)
    and caches the contexts in `out`."""
    cfg = model.cfg
    rng = np.random.default_rng(cfg.seed)
    split = conversation_split(ds)
    vectors = {g.grasp_id: (g.hand, g.vector) for g in ds.grasps}
    ok = lambda c: c.id in split and (hands is None or set(c.hands) <= set(hands))
    train = [c for c in ds.conversations if ok(c) and split[c.id] == "train"]
    val = [c for c in ds.conversations if ok(c) and split[c.id] == "val"]
    chosen = {"stage1": pick([c for c in train if c.type == "single"], cfg.stage1_max_conversations, rng),
              "stage2": pick(train, cfg.stage2_max_conversations, rng), "val": pick(val, cfg.val_conversations, rng)}
    contacts = None
    if model.vocab.n_points:  # contact tokens: the targets of the grasps these conversations carry
        contacts = dataset_contacts(model.encoder, ds, {g for cs in chosen.values() for c in cs for g in c.grasp_ids})
    contexts = None
    if cfg.context_k:  # retrieved context: the neighbours of every request, from other train objects only
        from .context import Context, build_contexts

        context = Context(cfg.context_data or data, cfg.context_k)
        convs = [c for cs in chosen.values() for c in cs]
        contexts = build_contexts(context, convs, (out or Path(".")) / "context_cache.json")
    return {k: [model.fmt.conversation(c, vectors, cfg.max_len, contacts, contexts) for c in cs]
            for k, cs in chosen.items()}


def contact_stats(seqs: list, vocab) -> dict:
    """How the contact entries of training sequences are spread: touching fraction, distinct tokens used."""
    entries = [t - vocab.point0 - 1 for s in seqs for t in s.ids if vocab.is_contact(t)]
    touching = [e for e in entries if e != NO_CONTACT]
    return {"entries": len(entries), "touching_fraction": len(touching) / max(len(entries), 1),
            "distinct_point_tokens": len(set(touching))}


@torch.no_grad()
def evaluate(model: GraspLLM, seqs: list, cache: dict, bs: int) -> dict:
    """Mean next-token CE, bin-token accuracy (teacher forcing) and one-pass decoder accuracy."""
    if not seqs:
        return {}
    model.eval()
    tot = {"ce": 0.0, "bin_acc": 0.0, "n": 0, "par_hits": 0, "par_n": 0, "con_hits": 0.0, "con_n": 0}
    for i in range(0, len(seqs), bs):
        _, st = model.loss(collate(seqs[i:i + bs], cache))
        k = len(seqs[i:i + bs])
        tot["ce"] += st["ce"] * k
        tot["bin_acc"] += st.get("bin_acc", 0.0) * k
        tot["n"] += k
        tot["par_hits"] += st.get("par_hits", 0)
        tot["par_n"] += st.get("par_n", 0)
        tot["con_hits"] += st.get("contact_acc", 0.0) * st.get("contact_n", 0)
        tot["con_ce"] = tot.get("con_ce", 0.0) + st.get("contact_ce", 0.0) * st.get("contact_n", 0)
        tot["con_n"] += st.get("contact_n", 0)
    out = {"val_ce": tot["ce"] / tot["n"], "val_bin_acc": tot["bin_acc"] / tot["n"],
           "val_parallel_bin_acc": tot["par_hits"] / max(tot["par_n"], 1), "val_conversations": tot["n"]}
    if tot["con_n"]:  # contact tokens: teacher-forced accuracy of the contact entries
        out["val_contact_acc"] = tot["con_hits"] / tot["con_n"]
        out["val_contact_ce"] = tot["con_ce"] / tot["con_n"]  # nats per entry; uniform over G + 1: log(65) = 4.17
    return out


def run_stage(model, name, seqs, params, lr, epochs, minutes, max_steps, cache, state, out: Path) -> dict:
    cfg = model.cfg
    bs = cfg.batch_size
    total = max(1, math.ceil(epochs * len(seqs) / bs))
    total = min(total, max_steps) if max_steps else total
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / max(cfg.warmup_steps, 1)))
    st = state.setdefault(name, {"step": 0, "cpu": 0.0, "wall": 0.0, "tokens": 0, "done": False})
    if st["done"]:
        return st
    if "opt" in st:
        opt.load_state_dict(st.pop("opt"))
        sched.load_state_dict(st.pop("sched"))
    rng = np.random.default_rng(cfg.seed + 1000 * (name == "stage2"))
    order = np.concatenate([rng.permutation(len(seqs)) for _ in range(math.ceil(epochs) + 1)])
    model.train()
    c0, w0, cpu_before, wall_before = time.process_time(), time.time(), st["cpu"], st["wall"]
    bar = tqdm(total=total, initial=st["step"], desc=name)
    while st["step"] < total:
        if minutes and st["wall"] > 60 * minutes:
            print(f"{name}: time box of {minutes} min reached at step {st['step']}/{total}")
            break
        idx = order[st["step"] * bs:(st["step"] + 1) * bs]
        loss, stats = model.loss(collate([seqs[i] for i in idx], cache))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        st["step"] += 1
        st["tokens"] += stats["tokens"]
        st["cpu"] = cpu_before + time.process_time() - c0
        st["wall"] = wall_before + time.time() - w0
        state["log"].append({"stage": name, "step": st["step"], "loss": loss.item(), **stats, "cpu_s": st["cpu"]})
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}", tok_s=f"{st['tokens'] / max(st['cpu'], 1e-9):.0f}")
        if st["step"] % cfg.save_every == 0:
            save_state(model, state, out, opt, sched, name)
    bar.close()
    st["done"] = True
    st["epochs_seen"] = st["step"] * bs / max(len(seqs), 1)
    st["tokens_per_cpu_s"] = st["tokens"] / max(st["cpu"], 1e-9)
    st.update(evaluate(model, state["val_seqs"], cache, bs))
    save_state(model, state, out, None, None, name)
    return st


def save_state(model, state, out: Path, opt, sched, name) -> None:
    keep = {k: v for k, v in state.items() if k != "val_seqs"}
    if opt is not None:
        keep = {**keep, name: {**state[name], "opt": opt.state_dict(), "sched": sched.state_dict()}}
    tmp = out / "state.pt.tmp"
    torch.save({"model": model.trainable_state(), "has_lora": model.has_lora, "state": keep}, tmp)
    tmp.replace(out / "state.pt")


def plot_curves(log: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.arange(len(log))
    for key, a in (("ce", ax[0]), ("bin_acc", ax[1])):
        y = np.array([r.get(key, np.nan) for r in log], dtype=float)
        k = max(1, len(y) // 50)
        ys = np.convolve(np.nan_to_num(y), np.ones(k) / k, mode="same") if k > 1 else y
        a.plot(x, y, alpha=0.3, label=key)
        a.plot(x, ys, label=f"{key} (smoothed {k})")
        a.set_xlabel("step (stage 1 then stage 2)")
        a.legend()
    ax[0].set_ylabel("next-token cross-entropy")
    ax[1].set_ylabel("bin-token accuracy (teacher forcing)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def train(config: str, data: str, out: str, hands: list[str] | None = None, overrides: dict | None = None) -> dict:
    from mg_env.datasets import load_dataset

    cfg = get_config(config, **(overrides or {}))
    if cfg.context_k and not cfg.context_data:  # the checkpoint names its index; the agent reads it from there
        cfg = get_config(config, **{**(overrides or {}), "context_data": str(data)})
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(data)
    bounds = {h: b for h, b in ds.bounds.items() if hands is None or h in hands}
    model = GraspLLM(cfg, bounds)
    state = {"log": []}
    if (out / "state.pt").exists():  # resume
        saved = torch.load(out / "state.pt", weights_only=False)
        if saved["has_lora"]:
            model.enable_lora()
        model.load_state_dict(saved["model"], strict=False)
        state = saved["state"]
        print(f"resuming from {out / 'state.pt'}: " + ", ".join(f"{k} step {v['step']}" for k, v in state.items()
                                                                   if isinstance(v, dict)))
    sets = build_sets(model, ds, hands, str(data), out)
    state["val_seqs"] = sets["val"]
    cache_path = out / "encoder_cache.pt"
    if cache_path.exists():
        cache = torch.load(cache_path, weights_only=False)
    else:
        ids = {s.object_id for v in sets.values() for s in v}
        cache = encode_objects(model.encoder, ids)
        torch.save(cache, cache_path)
    n_tok = {k: sum(len(s.ids) for s in v) for k, v in sets.items()}
    print(f"data: {', '.join(f'{k} {len(v)} conversations / {n_tok[k]} tokens' for k, v in sets.items())}")
    contacts = {k: contact_stats(v, model.vocab) for k, v in sets.items()} if model.vocab.n_points else None
    if contacts:
        print(f"contact entries: {contacts}")
    if cfg.stage1:
        run_stage(model, "stage1", sets["stage1"], model.head_params(), cfg.stage1_lr, cfg.stage1_epochs,
                  cfg.stage1_minutes, cfg.stage1_max_steps, cache, state, out)
    model.enable_lora()
    run_stage(model, "stage2", sets["stage2"], model.head_params() + model.lora_params(), cfg.stage2_lr,
              cfg.stage2_epochs, cfg.stage2_minutes, cfg.stage2_max_steps, cache, state, out)
    summary = {"config_name": config, "data": str(data), "hands": hands or sorted(bounds),
               "data_size": {k: {"conversations": len(v), "tokens": n_tok[k]} for k, v in sets.items()},
               "train_grasps": len([g for g in ds.grasps if g.split == "train" and (hands is None or g.hand in hands)]),
               **({"contact_entries": contacts} if contacts else {}),
               **{k: {kk: vv for kk, vv in v.items() if kk not in ("opt", "sched")}
                  for k, v in state.items() if k.startswith("stage")}}
    model.save(out, extra={"summary": summary})
    atomic_write_json(out / "train_log.json", state["log"])
    atomic_write_json(out / "summary.json", summary)
    plot_curves(state["log"], out / "curves.png")
    print(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    from mg_env.datasets import load_dataset
    from mg_env.hands import get_hand

    ap = Parser(description=__doc__)
    ap.add_argument("--config", default="cpu", choices=sorted(CONFIGS), help="the recipe (agents.graspllm.config)")
    ap.add_argument("--data", required=True, help="dataset folder (mg_env.datasets layout)")
    ap.add_argument("--out", required=True, help="checkpoint folder (also holds the resumable state)")
    ap.add_argument("--hands", nargs="*", default=None, help="train on these hands only (-split models)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override config fields")
    args = ap.parse_args(argv)
    overrides = parse_agent_args(args.set, flag="--set")
    with about("--set"):
        get_config(args.config, **overrides)
    with about("--hands"):
        for h in args.hands or []:
            get_hand(h)
    with about("--data"):
        load_dataset(args.data)
    make_folder(args.out)
    train(args.config, args.data, args.out, args.hands, overrides)
    return 0


def cli() -> None:
    """Console entry point `mg-train-graspllm`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
