"""`chosen`: retrieval's transfers, the one a learned chooser that reads the instruction picks.

    agent = make_agent("chosen")      # default checkpoint agents/checkpoints/chooser_v1 (agents.train_chooser)

Why: the `ranked` agent's hold classifier reads the cloud, never the instruction, so the transfers it prefers
hold more often but touch the named part and fingers less often than retrieval's first (docs/results.md).
Among retrieval's 8 transfers one holds and touches what was asked far more often than either picks (v2 val:
Suc. 0.997, part hit 0.978, finger IoU 0.854 for the best of the 8, against 0.909 / 0.870 / 0.673 for
`ranked`). The chooser scores each candidate j by a linear function of
- what `ranked` knows: the hold classifier's log-odds, the place j in retrieval's order, retrieval's text
  distance of the candidate's source request to this one;
- how well the request matches what the candidate was made from: its source train grasp's annotation (main
  part, per-finger contact text, summary; `SourceAnnotations`), the texts the dataset's requests were written
  from. A reader gives the matches: MiniLM (cosine of sentence embeddings: retrieval's embedder) or the LLM
  (SmolLM2, the Multi-GraspLLM's base model, zero-shot: the log-probability of each text as its answer to the
  request); a chooser reads with none, one or both (`READERS`).
The highest score is returned (the base's order breaks ties). The weights are fitted listwise on physics verdicts
of every candidate of val requests, and the reader chosen by cross-validation over val objects (agents.train_chooser).
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from mg_env.datasets.conversations import main_part
from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from .base import CHECKPOINT_DIR, Agent, hand_of, register_agent
from .ranker import load_scorers, scores

MATCHERS = ("minilm", "llm")  # what can read the request (module docstring)
READERS = ("none", "minilm", "llm", "minilm+llm")  # a chooser's readers: none, one, or both
SOURCE_TEXTS = ("part", "contacts", "summary")  # a source's main part, its contact text, its contact summary
MATCHES = len(SOURCE_TEXTS)  # a reader's features per candidate: its match to each source text
FEATURES = ("log_odds", "place", "text_distance") + tuple(f"{m}_{t}" for m in MATCHERS for t in SOURCE_TEXTS)
QUESTION = "Describe where the hand should touch the object."  # the LLM reader's question after the instruction
TEXT_DIM = 384  # MiniLM (agents.common.TextEmbedder) embedding width
LOG_ODDS_CLIP = 10.0  # the ranker's log-odds beyond +-10 (odds 22,000:1) say nothing more


class SourceAnnotations:
    """Per candidate source (a train grasp of the dataset): the texts its annotation gives, in MATCHES order: its
    main part's name ("" where no finger touches), its per-finger contact text, its summary (the contact text where
    there is none). The dataset's requests were written from these (mg_env.datasets.conversations)."""

    def __init__(self, dataset: str):
        from mg_env.datasets import load_dataset

        self.texts = {}
        for r in load_dataset(dataset).grasps:
            part = main_part({"contact_fingers": r.contact_fingers})
            detailed = r.contact_text_detailed or ""
            self.texts[r.grasp_id] = ((part or "").replace("_", " "), detailed, r.contact_text_general or detailed)

    def of(self, grasp_ids) -> list[tuple[str, str, str]]:
        return [self.texts[str(g)] for g in grasp_ids]


class MiniLMReader:
    """Matches by sentence embedding: cos(instruction, text) under retrieval's MiniLM embedder (0 for no text)."""

    def __init__(self):
        from .common import text_embedder

        self.embedder, self.memo = text_embedder(), {}

    def embed(self, texts: list[str]) -> np.ndarray:
        new = sorted({t for t in texts if t and t not in self.memo})
        if new:
            self.memo.update(zip(new, self.embedder.embed(new)))
        return np.stack([self.memo[t] if t else np.zeros(TEXT_DIM, np.float32) for t in texts])

    def match(self, instruction: str, sources: list[tuple[str, ...]]) -> np.ndarray:
        q = self.embed([instruction])[0]
        return (self.embed([t for s in sources for t in s]) @ q).reshape(len(sources), MATCHES)


class LLMReader:
    """Matches by the LLM (SmolLM2-135M-Instruct, the Multi-GraspLLM's base, all 30 blocks, as shipped): the mean
    per-token log-probability of each text as its answer to the instruction followed by QUESTION; zero-shot, so it
    reads instructions it was never trained on (0 for no text)."""

    def __init__(self, llm: str = "smollm2"):
        from .graspllm.llm import load_llm

        self.model, self.tok = load_llm(llm)

    @torch.no_grad()
    def log_prob(self, instruction: str, texts: list[str]) -> np.ndarray:
        """Mean per-token log-probability of each text as the answer (the prompt run once, its cache shared)."""
        prompt = self.tok.encode(f"<|im_start|>user\n{instruction}\n{QUESTION}<|im_end|>\n<|im_start|>assistant\n")
        out = self.model(input_ids=torch.tensor([prompt]), use_cache=True)
        cache, last = out.past_key_values, torch.log_softmax(out.logits[0, -1].float(), -1)
        answers = [self.tok.encode(t) for t in texts]
        width = max(len(a) for a in answers)
        ids = torch.zeros(len(texts), width, dtype=torch.long)
        mask = torch.zeros(len(texts), len(prompt) + width, dtype=torch.long)
        mask[:, :len(prompt)] = 1
        for i, a in enumerate(answers):
            ids[i, :len(a)] = torch.tensor(a)
            mask[i, len(prompt):len(prompt) + len(a)] = 1
        cache.batch_repeat_interleave(len(texts))
        with warnings.catch_warnings():  # transformers renames `past_key_values` (FutureWarning on every call)
            warnings.simplefilter("ignore", FutureWarning)
            out = self.model(input_ids=ids, attention_mask=mask, past_key_values=cache)
        logp = torch.log_softmax(out.logits.float(), -1)
        res = np.zeros(len(texts))
        for i, a in enumerate(answers):  # the first answer token from the prompt's last state, the rest from the answer's
            lp = [float(last[a[0]])] + [float(logp[i, t - 1, a[t]]) for t in range(1, len(a))]
            res[i] = float(np.mean(lp))
        return res

    def match(self, instruction: str, sources: list[tuple[str, ...]]) -> np.ndarray:
        flat = [t for s in sources for t in s]
        unique = sorted({t for t in flat if t})
        scored = dict(zip(unique, self.log_prob(instruction, unique))) if unique else {}
        return np.array([scored.get(t, 0.0) for t in flat]).reshape(len(sources), MATCHES)


def matchers_of(reader: str) -> list[str]:
    """The matchers (MATCHERS) a chooser's `reader` (READERS) reads with."""
    if reader not in READERS:
        raise ValueError(f"chooser: reader must be one of {READERS}, got {reader!r}")
    return [m for m in reader.split("+") if m != "none"]


def make_readers(reader: str) -> dict:
    """{matcher name: its reader} of a chooser's `reader` (READERS)."""
    return {m: {"minilm": MiniLMReader, "llm": LLMReader}[m]() for m in matchers_of(reader)}


def read_request(readers: dict, annotations: SourceAnnotations, base, obs: dict, rows) -> tuple[np.ndarray, dict]:
    """(retrieval's text distance of each of index rows `rows`, {matcher: (n, MATCHES) matches}) for `obs`'s
    request: what the chooser reads besides the log-odds, the same in training (agents.train_chooser) and acting."""
    sources = annotations.of(base.index["grasp_id"][rows])
    instruction = str(obs.get("instruction", ""))
    return base.text_distance(obs, rows), {m: r.match(instruction, sources) for m, r in readers.items()}


def candidate_features(log_odds, d_text, matches: dict[str, np.ndarray]) -> np.ndarray:
    """(n, len(FEATURES)) of a request's n candidates in the base's order: the ranker's log-odds (clipped), the
    place, retrieval's text distance and each reader's (n, MATCHES) matches (zeros for a matcher not read)."""
    n = len(log_odds)
    base = np.stack([np.clip(log_odds, -LOG_ODDS_CLIP, LOG_ODDS_CLIP), np.arange(n, dtype=np.float64), d_text], 1)
    read = [np.asarray(matches[m], np.float64) if m in matches else np.zeros((n, MATCHES)) for m in MATCHERS]
    return np.concatenate([base] + read, 1).astype(np.float32)


class Chooser(torch.nn.Module):
    """A linear score of the candidate features (FEATURES, standardised): `ranked`'s log-odds - w * place, with
    every weight learned and the reader's matches added."""

    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(len(FEATURES), 1)
        self.register_buffer("mean", torch.zeros(len(FEATURES)))
        self.register_buffer("std", torch.ones(len(FEATURES)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, n, len(FEATURES)) -> scores (B, n)."""
        return self.linear((features - self.mean) / self.std).squeeze(-1)

    def weights(self) -> dict[str, float]:
        """The weight of each feature in its own units (per unit of log-odds, per place, ...)."""
        w = (self.linear.weight[0] / self.std).detach().numpy()
        return {f: float(x) for f, x in zip(FEATURES, w)}


def save_chooser(model: Chooser, folder: str | Path, config: dict) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), folder / "model.pt")
    (folder / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True) + "\n")
    return folder


def load_chooser(folder: str | Path) -> tuple[Chooser, dict]:
    folder = Path(folder)
    if not (folder / "model.pt").exists():
        raise FileNotFoundError(f"chooser checkpoint {str(folder)!r} has no model.pt (agents.train_chooser writes it)")
    model = Chooser()
    model.load_state_dict(torch.load(folder / "model.pt", map_location="cpu", weights_only=True))
    return model.eval(), json.loads((folder / "config.json").read_text())


@register_agent("chosen")
class Chosen(Agent):
    """Retrieval's n_candidates transfers, the one the chooser scores highest (module docstring). The checkpoint
    (agents.train_chooser's output) names the rest in its config.json: the ranker whose log-odds it reads, the
    retrieval dataset, the reader. Options: dataset (the retrieval index's dataset, default the checkpoint's; its
    grasps' annotations are the sources'), leave_out_query and cache (retrieval's options)."""

    checkpoint_only = True

    def __init__(self, model: Chooser, config: dict, dataset: str | None = None, leave_out_query: bool = False,
                 cache: bool = True):
        from .retrieval import RetrievalAgent

        self.model, self.config = model, config
        self.readers = make_readers(config["reader"])
        self.base = RetrievalAgent(dataset=dataset or config["dataset"], leave_out_query=leave_out_query, cache=cache)
        self.annotations = SourceAnnotations(self.base.config["dataset"])
        ranker = Path(config["ranker"])  # a shipped ranker is found from any folder (and from the wheel)
        self.scorers = load_scorers(ranker if ranker.exists() else CHECKPOINT_DIR / ranker.name)
        self.hands = tuple(h for h in self.base.hands if h in self.scorers)
        self.name = f"retrieval+chooser({config['reader']})"
        self.counts = {"grasps": 0, "first_kept": 0}
        self.seed(0)

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "Chosen":
        return cls(*load_chooser(path), **kwargs)

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.base.seed(seed)

    def features(self, obs: dict, rows: list[int], proposals: list[Grasp]) -> np.ndarray:
        """The candidate features of `proposals` (retrieval's transfers of index rows `rows`) for `obs`."""
        hand = get_hand(hand_of(obs)).name
        log_odds = scores(self.scorers[hand], proposals, obs["points"], obs["normals"])
        return candidate_features(log_odds, *read_request(self.readers, self.annotations, self.base, obs, rows))

    def act(self, obs: dict) -> Grasp:
        self.check_hand(hand_of(obs))
        rows = self.base.neighbours(obs, self.config["n_candidates"])
        proposals = [self.base.transfer(i, obs) for i in rows]
        with torch.no_grad():
            best = int(self.model(torch.as_tensor(self.features(obs, rows, proposals))[None])[0].argmax())
        self.counts["grasps"] += 1
        self.counts["first_kept"] += best == 0
        return proposals[best]

    def stats(self) -> dict:
        return dict(self.counts)
