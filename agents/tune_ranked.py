"""Choose the `ranked` agent's order_weight on val: what one place down the base's order costs in log-odds of holding.

    python -m agents.tune_ranked --command label --dataset multigraspset_v2 --out outputs/tune_ranked [--shard 0/2]
    python -m agents.tune_ranked --command llm --out outputs/tune_ranked [--shard 0/2]       # optional
    python -m agents.tune_ranked --command choose --out outputs/tune_ranked

Why: the hold classifier (agents/ranker.py) reads the observed cloud, never the instruction; retrieval's order
does read it (its nearest transfers are nearest in shape and instruction). Ranked by holding alone, retrieval's
transfers hold more often but touch the named part and fingers less often (docs/results.md, whole v2 test
split). `ranked` with order_weight w scores candidate j (0 = the base's first) as log-odds(hold) - w * j, so w
trades the two: w = 0 is the classifier alone, a large w the base's first candidate.

One file, arguments at the top (CleanRL style).
- `label`: every val sample (agents.samples, the evaluation's; `--limit` per hand seeded as agents.evaluate's;
  `--split train` for a dataset without val, each sample's candidates from other objects),
  the base's N_CANDIDATES candidates (retrieval indexing the train split), each judged by the evaluation's env
  (`agents.evaluate.EnvJudge`, its observation and seed) and scored as the evaluation scores a grasp
  (`agents.evaluate.score`: success, CD, part hit, finger IoU), with the ranker's log-odds of it. One line per sample
  in OUT/labels.<shard>.jsonl; a stopped run started again skips the samples already there. The test split is never read.
- `llm` (optional): the same candidates scored by a Multi-GraspLLM checkpoint (`--llm`): the mean per-dimension
  log-probability its one-pass head gives each, having read the cloud and the instruction
  (`GraspLLMAgent.log_likelihood`: the LLM choosing among candidates it did not write), and retrieval's text
  distance of each (its source request's instruction to this one's). OUT/llm.<shard>.jsonl.
- `choose`: for each weight of WEIGHTS (and, where `llm` ran, each LLM_WEIGHTS u: + u * that log-probability, and
  each TEXT_WEIGHTS t: - t * the text distance), the candidate `ranked` would pick for every labelled sample and the
  val figures of those picks (hand-equal means, as agents.report); kept: the weight of highest Suc. among those
  whose part hit and finger IoU are at least the first candidate's (retrieval's own); where none does, `chosen`
  is null. OUT/choice.json, and OUT/choice.png (each figure against the weight).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from agents.fitted import N_CANDIDATES
from agents.train_ranker import read_labels, read_shards, shard_of
from mg_env.cache import atomic_write_json
from mg_env.cli import UsageError, arg, int_at_least, make_folder, parser_from_dataclass, run

# log-odds per place: 0 is the classifier alone; ~0.3 lets a 1.3x odds gain move one place; 4 keeps the first
# candidate unless the classifier is nearly sure (e^4 ~ 55x the odds) that it fails and the next holds
WEIGHTS = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 100.0)
# log-probability per dimension, in nats: the one-pass head's candidates differ by ~0.1-0.5 nats where their log-odds
# of holding differ by a few units, so u = 10 lets the LLM outvote the classifier on a near tie and 30 almost always
LLM_WEIGHTS = (0.0, 1.0, 3.0, 10.0, 30.0)
# log-odds per unit of retrieval's text distance (1 - cos of the instructions' embeddings): requests of one template
# naming another part or other fingers lie ~0.05-0.3 apart, so t = 10 moves a candidate by ~0.5-3 log-odds
TEXT_WEIGHTS = (0.0, 3.0, 10.0, 30.0, 100.0)
FIGURES = ("success", "on_part", "finger_jaccard", "cd_cm", "pen_cm")
LABEL = "python -m agents.tune_ranked --command label"  # what writes OUT/labels.<shard>.jsonl


@dataclass
class Args:
    command: str = arg("", "label | llm | choose", required=True, choices=("label", "llm", "choose"))
    dataset: str = arg("multigraspset_v2", "label: dataset folder or a shipped dataset's name (its val split)")
    ranker: str = arg("agents/checkpoints/ranker_v4", "label: the ranker checkpoint whose log-odds are recorded")
    llm: str = arg("agents/checkpoints/graspllm_cpu_mix_v1", "llm: the Multi-GraspLLM checkpoint that scores the candidates")
    out: str = arg("outputs/tune_ranked", "labels and choice folder")
    shard: str = arg("0/1", "label: i/n takes every n-th sample from the i-th")
    split: str = arg("val", "label: the split whose samples are judged (train: each from other objects only, "
                     "retrieval's leave_out_query)", choices=("val", "train"))
    limit: int = arg(None, "label: at most this many val samples per hand, seeded (default all)", type=int_at_least(1))
    seed: int = arg(0, "the evaluation's run seed (sample draw and per-sample seeds)", type=int_at_least(0))


def each_sample(a: Args, path: Path, keep=None, desc: str = ""):
    """(sample, its judge, its observation, the retrieval base seeded for it) for every sample of this shard not yet
    in `path` (and in `keep`, where given), observed and seeded as agents.evaluate does."""
    from tqdm import tqdm

    from agents.evaluate import EnvJudge, read_records
    from agents.retrieval import RetrievalAgent
    from agents.samples import load_samples, sample_seed, subset
    from mg_env.datasets import resolve_dataset

    i, n = shard_of(a)
    done = {r["id"] for r in read_records(path, repair=True)}
    data = str(resolve_dataset(a.dataset))
    samples = [s for s in subset(load_samples(data, a.split), a.limit, a.seed) if keep is None or s.id in keep]
    todo = [s for s in samples[i::n] if s.id not in done]
    base = RetrievalAgent(dataset=data, leave_out_query=a.split == "train")  # the train split: val objects never in it
    judges: dict[str, EnvJudge] = {}
    try:
        for s in tqdm(todo, desc=f"{desc} (shard {a.shard})", unit="sample"):
            if s.hand not in judges:
                judges[s.hand] = EnvJudge(s.hand, sorted({t.object_id for t in samples if t.hand == s.hand}), None)
            k = sample_seed(a.seed, s.id)
            obs = judges[s.hand].observe(s, k)
            base.seed(k)
            yield s, judges[s.hand], obs, base
    finally:
        for j in judges.values():
            j.close()


def label(a: Args) -> None:
    from agents.evaluate import append_record, score
    from agents.fitted import candidates
    from agents.ranker import load_scorers, scores

    path = make_folder(a.out) / f"labels.{shard_of(a)[0]}.jsonl"
    scorers = load_scorers(a.ranker)
    for s, judge, obs, base in each_sample(a, path, desc="judging every candidate"):
        proposals = candidates(base, obs, N_CANDIDATES)
        logits = scores(scorers[s.hand], proposals, obs["points"], obs["normals"])  # as `ranked` scores them
        grasps = [g.validated()[0] for g in proposals]  # as the evaluation judges them
        recs = [score(s, g, info) for g, info in zip(grasps, judge.judge(s.object_id, grasps))]
        append_record(path, {"id": s.id, "hand": s.hand, "level": s.level, "logit": [float(x) for x in logits],
                             **{f: [r[f] for r in recs] for f in FIGURES}})


def llm(a: Args) -> None:
    from agents.base import make_agent
    from agents.evaluate import append_record

    out = Path(a.out)
    labelled = {r["id"]: r for r in read_labels(out, LABEL)}
    path = out / f"llm.{shard_of(a)[0]}.jsonl"
    model = make_agent("graspllm", checkpoint=a.llm)
    for s, _, obs, base in each_sample(a, path, labelled, desc="the LLM scoring every candidate"):
        rows = base.neighbours(obs, N_CANDIDATES)
        proposals = [base.transfer(i, obs) for i in rows]  # `candidates` of a retrieval base, as labelled
        if len(proposals) != len(labelled[s.id]["logit"]):
            raise RuntimeError(f"{s.id}: {len(proposals)} candidates, labelled with {len(labelled[s.id]['logit'])}: "
                               "the index changed since `label`; label again into a new --out")
        append_record(path, {"id": s.id, "llm": [float(x) for x in model.log_likelihood(obs, proposals)],
                             "d_text": [float(x) for x in base.text_distance(obs, rows)]})


def picks(r: dict, weight: float, u: float = 0.0, t: float = 0.0) -> int:
    """The candidate `ranked` returns for labelled sample r with this order_weight (inf: the base's first), its
    log-odds plus u times the LLM's log-probability and minus t times the text distance where they are > 0."""
    from agents.ranker import pick

    if weight == float("inf"):
        return 0
    s = np.asarray(r["logit"], np.float64)
    if u:
        s = s + u * np.asarray(r["llm"])
    if t:
        s = s - t * np.asarray(r["d_text"])
    return pick(s, weight)


def figures(records: list[dict], weight: float, u: float = 0.0, t: float = 0.0) -> dict:
    """Val figures of the picks under (weight, u, t) (`figures_of`)."""
    return {"weight": weight, "llm_weight": u, "text_weight": t,
            **figures_of(records, [picks(r, weight, u, t) for r in records])}


def figures_of(records: list[dict], chosen: list[int]) -> dict:
    """Val figures of labelled records' chosen candidates: per hand and the hand-equal mean (None where a hand has
    none), as agents.report averages them."""
    per_hand: dict[str, dict] = {}
    for hand in sorted({r["hand"] for r in records}):
        mine = [{f: r[f][j] for f in FIGURES} for r, j in zip(records, chosen) if r["hand"] == hand]
        per_hand[hand] = {f: (float(np.mean(v)) if (v := [c[f] for c in mine if c[f] is not None]) else None)
                          for f in FIGURES}
        per_hand[hand]["n"] = len(mine)
    mean = {f: (float(np.mean(v)) if (v := [h[f] for h in per_hand.values() if h[f] is not None]) else None)
            for f in FIGURES}
    return {"mean": mean, "per_hand": per_hand}


def keeps_intention(row: dict, first: dict) -> bool:
    """Part hit and finger IoU at least the first candidate's (a figure no labelled sample names is kept)."""
    return all(first[f] is None or row["mean"][f] >= first[f] for f in ("on_part", "finger_jaccard"))


def best_of(rows: list[dict], first: dict) -> dict | None:
    """The rule: highest val Suc. among the rows that keep the first candidate's part hit and finger IoU
    (ties: the smaller weights)."""
    ok = [r for r in rows if keeps_intention(r, first)]
    return max(ok, key=lambda r: (r["mean"]["success"], -r["weight"], -r["llm_weight"], -r["text_weight"])) if ok else None


def choose(a: Args) -> None:
    out = Path(a.out)
    records = read_labels(out, LABEL)
    scored = {r["id"]: r for r in read_shards(out, "llm")}
    if scored:
        missing = [r["id"] for r in records if r["id"] not in scored]
        if missing:
            raise UsageError(f"{out}: {len(missing)} labelled samples have no LLM scores (e.g. {missing[0]}); "
                             "run `python -m agents.tune_ranked --command llm` to the end")
        records = [{**r, "llm": scored[r["id"]]["llm"], "d_text": scored[r["id"]]["d_text"]} for r in records]
    first = figures(records, float("inf"))["mean"]  # weight inf: always the base's first candidate
    rows = [figures(records, w) for w in WEIGHTS]
    grid = [figures(records, w, u, t) for w in WEIGHTS for u in LLM_WEIGHTS for t in TEXT_WEIGHTS if u or t] if scored else []
    best, best_all = best_of(rows, first), best_of(rows + grid, first)
    no_llm = best_of(rows + [g for g in grid if not g["llm_weight"]], first)
    atomic_write_json(out / "choice.json", {
        "args": asdict(a), "samples": len(records), "weights": list(WEIGHTS),
        "llm_weights": list(LLM_WEIGHTS) if scored else None, "text_weights": list(TEXT_WEIGHTS) if scored else None,
        "first_candidate": first, "tried": rows + grid,
        "rule": "highest val Suc. among the weights whose part hit and finger IoU are >= the first candidate's",
        "chosen": None if best is None else best["weight"],
        "chosen_with_scores": None if best_all is None or not scored else
        {k: best_all[k] for k in ("weight", "llm_weight", "text_weight", "mean")},
        "chosen_without_llm": None if no_llm is None or not scored else
        {k: no_llm[k] for k in ("weight", "llm_weight", "text_weight", "mean")}})
    plot(rows, first, out / "choice.png")
    for r in rows + sorted((g for g in grid if keeps_intention(g, first)), key=lambda g: -g["mean"]["success"])[:10]:
        print(f"w={r['weight']:<6} u={r['llm_weight']:<5} t={r['text_weight']:<5} {line(r['mean'])}")
    print(f"first candidate: {line(first)}")
    print(f"chosen order_weight: {None if best is None else best['weight']} ({len(records)} val samples); {out / 'choice.json'}")
    for what, b in (("with the LLM's log-probability and the text distance", best_all), ("without the LLM", no_llm)):
        if scored:
            print(f"{what}: " + ("no weight keeps the intention" if b is None else
                  f"order_weight {b['weight']}, llm_weight {b['llm_weight']}, text_weight {b['text_weight']} ({line(b['mean'])})"))


def line(m: dict) -> str:
    """Val figures in one line ("-" for a figure no labelled sample names)."""
    f = lambda x, spec=".3f": "-" if x is None else format(x, spec)  # noqa: E731
    return (f"Suc {f(m['success'])}  part hit {f(m['on_part'])}  IoU {f(m['finger_jaccard'])}  CD {f(m['cd_cm'], '.2f')}  "
            f"Pen-d {f(m['pen_cm'])}")


def plot(rows: list[dict], first: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    for ax, (f, title) in zip(axes, (("success", "Suc."), ("on_part", "part hit (mid)"),
                                      ("finger_jaccard", "finger IoU (high)"), ("cd_cm", "CD (cm)"))):
        ax.plot(x, [np.nan if r["mean"][f] is None else r["mean"][f] for r in rows], "o-", label="ranked")
        if first[f] is not None:  # (None: no labelled sample names a part / fingers)
            ax.axhline(first[f], color="grey", ls="--", label="first candidate (retrieval)")
        ax.set_xticks(x, [f"{r['weight']:g}" for r in rows], rotation=60, fontsize=7)
        ax.set_title(title)
        ax.set_xlabel("order_weight (log-odds per place)")
    axes[0].legend(fontsize=7)
    fig.suptitle("ranked on val: the hold classifier against the base's order (hand-equal means)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    import torch

    a = Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))
    torch.set_num_threads(1)
    {"label": label, "llm": llm, "choose": choose}[a.command](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
