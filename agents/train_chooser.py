"""Train the `chosen` agent's chooser (agents/chooser.py) on val samples whose every candidate was judged.

    python -m agents.tune_ranked --command label --out outputs/tune_ranked                     # the labels (physics)
    python -m agents.train_chooser --command features --labels outputs/tune_ranked [--shard 0/2]
    python -m agents.train_chooser --command fit --labels outputs/tune_ranked --out outputs/chooser_v1
    # fitted on train requests, chosen on val (val held out): labels and features with --split train into their own folder
    python -m agents.train_chooser --command fit --labels outputs/tune_ranked_train --val-labels outputs/tune_ranked --out ...

One file, arguments at the top (CleanRL style).
- `features`: for every sample that `agents.tune_ranked --command label` judged (its val split, the evaluation's
  observations and seeds), retrieval's candidate rows (their source grasp ids), the text distances, and the
  request's matches to each candidate's source annotation by each reader (agents.chooser: MiniLM, the LLM).
  One line per sample in LABELS/chooser_features.<shard>.jsonl; a stopped run started again skips what is there.
- `fit`: per reader of agents.chooser.READERS and per CD weight of CD_WEIGHTS, FOLDS-fold cross-validation over
  the val OBJECTS (a fold's objects are never in its training part): each sample's pick by the model trained on the
  other folds, and the val figures of those picks (hand-equal means, as agents.tune_ranked.figures), next to
  retrieval's first candidate and `ranked`'s picks (order weight 0 and its default). Kept (`pick`): the highest
  cross-validated Suc. among those whose part hit, finger IoU and CD are at least as good as retrieval's first
  candidate's, a near tie (SUC_TIE) going to the one reading fewer texts; it is trained again on all the labelled
  samples and written to OUT (config.json with the cross-validated figures, model.pt). With `--val-labels`, each
  (reader, CD weight) is fitted on --labels (train requests: `--split train`, each request's candidates from other
  objects) and all figures, the rule's included, are the val requests' of --val-labels, which no fit sees; the kept
  chooser is the one fitted on train. The test split is never read.
Training target (listwise): a softmax over the request's candidates against the uniform distribution over those
of highest utility = held + touched the named part (mid-level requests) + finger IoU (high-level requests)
- CD weight x CD.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from agents.chooser import (MATCHES, READERS, Chooser, SourceAnnotations, candidate_features, features_of, make_readers,
                            read_request, save_chooser)
from agents.fitted import N_CANDIDATES
from agents.ranker import ORDER_WEIGHT
from agents.train_ranker import read_labels, read_shards, shard_of
from agents.tune_ranked import LABEL, figures, figures_of, keeps_intention, line
from mg_env.cli import UsageError, arg, int_at_least, make_folder, parser_from_dataclass, run

FOLDS = 5  # cross-validation folds over val objects: v2 has 26, so ~5 objects and ~350 requests are held out per fold
EPOCHS = 1500  # full-batch Adam steps: 6 weights; 400 steps at lr 3e-3 had not converged (CV part hit 0.870 vs 0.912)
LR = 1e-2  # Adam on standardised features: a few hundred steps move a weight by ~1
SEED = 0  # torch init of every fit (same for every reader and fold) and the fold deal
# utility per cm of CD (the candidate's distance to the request's own grasp): 0 leaves CD out; 0.1 makes a centimetre
# worth a tenth of a held grasp or of a touched part, so it breaks ties among the candidates that hold and touch
# what was asked (v2 val: ~6 of 8 do) towards the one nearest the annotated grasp, and rarely outvotes more
CD_WEIGHTS = (0.0, 0.1)
# two cross-validated Suc. within 0.005 (9 of 1,727 requests; a fold's refit moves ~0.003) are a tie: the choice
# reading fewer texts wins (cheaper per grasp: the LLM reads its 3 source texts in ~0.5-0.9 s CPU a request), then the
# smaller CD weight
SUC_TIE = 0.005


@dataclass
class Args:
    command: str = arg("", "features | fit", required=True, choices=("features", "fit"))
    labels: str = arg("outputs/tune_ranked", "the folder of agents.tune_ranked's labels (features are written there)")
    dataset: str = arg("multigraspset_v2", "the labels' dataset (its val split; retrieval indexes its train split)")
    ranker: str = arg("agents/checkpoints/ranker_v4", "the ranker whose log-odds the labels hold (recorded in OUT)")
    out: str = arg("outputs/chooser_v1", "fit: the chooser checkpoint folder")
    val_labels: str = arg(None, "fit: labels of val requests to choose on; then --labels (of train requests, "
                          "`--split train`) only fit, and val stays held out (default: cross-validate over --labels)")
    shard: str = arg("0/1", "features: i/n takes every n-th sample from the i-th")
    split: str = arg("val", "features: the labels' split", choices=("val", "train"))
    limit: int = arg(None, "features: the labels' --limit", type=int_at_least(1))
    seed: int = arg(0, "the evaluation's run seed the labels were judged with", type=int_at_least(0))


def features(a: Args) -> None:
    from agents.evaluate import append_record
    from agents.tune_ranked import each_sample

    labels = Path(a.labels)
    labelled = {r["id"]: r for r in read_labels(labels, LABEL)}
    path = labels / f"chooser_features.{shard_of(a)[0]}.jsonl"
    readers = make_readers(MATCHES)
    annotations = SourceAnnotations(a.dataset)
    for s, _, obs, base in each_sample(a, path, labelled, desc="reading every request"):
        rows = base.neighbours(obs, N_CANDIDATES)  # `candidates` of a retrieval base, as labelled
        if len(rows) != len(labelled[s.id]["logit"]):
            raise RuntimeError(f"{s.id}: {len(rows)} candidates, labelled with {len(labelled[s.id]['logit'])}: "
                               "the index changed since `label`; label again into a new folder")
        d_text, matches = read_request(readers, annotations, base, obs, rows)
        append_record(path, {"id": s.id, "object": s.object_id, "grasp_ids": [str(g) for g in base.index["grasp_id"][rows]],
                             "d_text": [float(x) for x in d_text],
                             **{f: np.round(v, 5).tolist() for f, v in matches.items()}})


# --- fitting -----------------------------------------------------------------------------------------
def utility(r: dict, cd_weight: float = 0.0) -> np.ndarray:
    """Per candidate: held + touched the named part (where named) + finger IoU (where fingers are named)
    - cd_weight x CD in cm."""
    u = np.asarray(r["success"], np.float64)
    if cd_weight:
        u = u - cd_weight * np.asarray(r["cd_cm"], np.float64)
    if r["on_part"][0] is not None:
        u = u + np.asarray(r["on_part"], np.float64)
    if r["finger_jaccard"][0] is not None:
        u = u + np.asarray(r["finger_jaccard"], np.float64)
    return u


def tensors(records: list[dict], reader: str, cd_weight: float = 0.0) -> dict:
    """Candidate features x, listwise targets (uniform over the candidates of highest utility) and the feature names
    of records."""
    feats = features_of(reader)
    x = np.stack([candidate_features(r["logit"], r["d_text"], r, feats) for r in records])
    u = np.stack([utility(r, cd_weight) for r in records])
    target = (u >= u.max(1, keepdims=True) - 1e-9).astype(np.float32)
    return {"x": torch.as_tensor(x), "target": torch.as_tensor(target / target.sum(1, keepdims=True)),
            "features": feats}


def train(data: dict) -> Chooser:
    torch.manual_seed(SEED)
    model = Chooser(data["features"])
    flat = data["x"].reshape(-1, data["x"].shape[-1])
    model.mean.copy_(flat.mean(0))
    model.std.copy_(flat.std(0).clamp_min(1e-6))  # a feature that is constant stays 0
    opt = torch.optim.Adam(model.parameters(), lr=LR)
    for _ in range(EPOCHS):
        loss = -(data["target"] * torch.log_softmax(model(data["x"]), -1)).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.final_loss = float(loss.detach())
    return model.eval()


def choices(model: Chooser, data: dict) -> list[int]:
    with torch.no_grad():
        return model(data["x"]).argmax(-1).tolist()


def folds_of(records: list[dict]) -> np.ndarray:
    """Each record's fold: objects shuffled (seeded) and dealt round-robin."""
    objects = sorted({r["object"] for r in records})
    order = np.random.default_rng(SEED).permutation(len(objects))
    fold = {objects[k]: i % FOLDS for i, k in enumerate(order)}
    return np.array([fold[r["object"]] for r in records])


def cross_validate(records: list[dict], reader: str, cd_weight: float) -> list[int]:
    """Each record's pick by the chooser trained on the folds that do not hold its object."""
    fold, out = folds_of(records), np.zeros(len(records), np.int64)
    for f in range(FOLDS):
        train_part = [r for r, k in zip(records, fold) if k != f]
        held = [r for r, k in zip(records, fold) if k == f]
        out[fold == f] = choices(train(tensors(train_part, reader, cd_weight)), tensors(held, reader, cd_weight))
    return out.tolist()


def labelled_records(labels: Path) -> list[dict]:
    """The labelled samples of a labels folder with their features (agents.tune_ranked label + `features`)."""
    records = read_labels(labels, LABEL)
    feats = {r["id"]: r for r in read_shards(labels, "chooser_features")}
    missing = [r["id"] for r in records if r["id"] not in feats]
    if missing:
        raise UsageError(f"{labels}: {len(missing)} labelled samples have no features (e.g. {missing[0]}); "
                         "run `python -m agents.train_chooser --command features` to the end")
    return [{**r, **feats[r["id"]]} for r in records]


def fit(a: Args) -> None:
    labels = Path(a.labels)
    records = labelled_records(labels)
    # without --val-labels: cross-validated over the labels' objects, then refitted on all of them; with it: fitted on
    # --labels (train requests) and every figure, the choice included, measured on the held-out val requests
    held = labelled_records(Path(a.val_labels)) if a.val_labels else records
    how = "fitted on train" if a.val_labels else f"{FOLDS}-fold CV"
    name = lambda reader, w: f"chooser, reader {reader}, CD weight {w} ({how})"  # noqa: E731 - a row of the figures
    first = figures(held, float("inf"))["mean"]  # weight inf: always the base's first candidate
    rows = {"retrieval's first": first,
            "ranked, order weight 0": figures(held, 0.0)["mean"],
            f"ranked, order weight {ORDER_WEIGHT}": figures(held, ORDER_WEIGHT)["mean"],
            "best of the candidates (utility)": figures_of(held, [int(np.argmax(utility(r))) for r in held])["mean"]}
    t0 = time.process_time()
    cv, fitted = {}, {}
    for reader in READERS:
        for w in CD_WEIGHTS:
            if a.val_labels:
                fitted[reader, w] = train(tensors(records, reader, w))
                picked = choices(fitted[reader, w], tensors(held, reader, w))
            else:
                picked = cross_validate(records, reader, w)
            rows[name(reader, w)] = cv[reader, w] = figures_of(held, picked)["mean"]
    for row, m in rows.items():
        print(f"{row:<58} {line(m)}")
    kept = pick(cv, first)
    if kept is None:
        print(f"no chooser keeps retrieval's part hit, finger IoU and CD ({how}): nothing written")
        return
    reader, cd_weight = kept
    model = fitted[kept] if a.val_labels else train(tensors(records, reader, cd_weight))
    config = {"reader": reader, "features": list(model.features), "cd_weight": cd_weight, "ranker": a.ranker,
              "dataset": a.dataset, "n_candidates": N_CANDIDATES,
              "weights": model.weights(), "samples": len(records), "objects": len({r["object"] for r in records}),
              "labels": str(labels), "val_labels": a.val_labels, "val_samples": len(held),
              "recipe": {"folds": None if a.val_labels else FOLDS, "epochs": EPOCHS, "lr": LR, "seed": SEED},
              "final_loss": model.final_loss, "cpu_s": round(time.process_time() - t0, 1), "val_figures": rows,
              "rule": f"highest val Suc. ({how}) among the (reader, CD weight) whose part hit, finger IoU and CD "
              f"are at least as good as retrieval's first candidate's; Suc. within {SUC_TIE} tie: fewer texts read, "
              "then the smaller CD weight", "args": asdict(a)}
    save_chooser(model, make_folder(a.out), config)
    plot(rows, Path(a.out) / "val_figures.png", name(reader, cd_weight), how)
    print(f"chosen: reader {reader}, CD weight {cd_weight}; weights {model.weights()}; {a.out}")


def pick(cv: dict[tuple[str, float], dict], first: dict) -> tuple[str, float] | None:
    """The rule (config's "rule"): among the (reader, CD weight) keeping retrieval's first candidate's part hit,
    finger IoU (agents.tune_ranked.keeps_intention) and CD, those within SUC_TIE of the best Suc.; of them the one
    reading fewest texts, then of the smaller CD weight."""
    ok = [k for k, m in cv.items() if keeps_intention({"mean": m}, first) and m["cd_cm"] <= first["cd_cm"]]
    if not ok:
        return None
    best = max(cv[k]["success"] for k in ok)
    return min((k for k in ok if cv[k]["success"] >= best - SUC_TIE), key=lambda k: (len(READERS[k[0]]), k[1]))


def plot(rows: dict[str, dict], path: Path, kept: str | None = None, how: str = f"{FOLDS}-fold CV") -> None:
    """One panel per figure (Suc., part hit, finger IoU), a horizontal bar per choice; retrieval's first as a dashed
    line, the kept choice in a colour of its own."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = (("success", "Suc."), ("on_part", "part hit (mid)"), ("finger_jaccard", "finger IoU (high)"))
    names = list(rows)
    fig, axes = plt.subplots(1, len(figs), figsize=(11, 0.32 * len(names) + 1.2), sharey=True)
    for ax, (f, title) in zip(axes, figs):
        values = [rows[n][f] or 0 for n in names]
        colours = ["tab:red" if n == kept else "tab:blue" if n.startswith("chooser") else "tab:gray" for n in names]
        ax.barh(range(len(names)), values, color=colours)
        ax.axvline(rows["retrieval's first"][f] or 0, color="k", ls="--", lw=0.8)
        lo = min(values) - 0.05
        ax.set_xlim(max(0.0, lo), 1.0)
        ax.set_title(title, fontsize=9)
        for i, v in enumerate(values):
            ax.text(v, i, f" {v:.3f}", va="center", fontsize=6.5)
    axes[0].set_yticks(range(len(names)), [n.replace(f" ({how})", "") for n in names], fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle(f"choices among retrieval's 8 transfers on v2 val (hand-equal means; choosers {how}; "
                 "red: kept; dashed: retrieval's first)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    a = Args(**vars(parser_from_dataclass(Args, description=__doc__).parse_args(argv)))
    torch.set_num_threads(1)
    {"features": features, "fit": fit}[a.command](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
