"""`chosen`: retrieval's transfers, the one a learned chooser that reads the instruction picks.

    agent = make_agent("chosen")      # default checkpoint agents/checkpoints/chooser_v3 (agents.train_chooser)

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
of every candidate of train requests (each from other objects), and the reader chosen on val requests
(agents.train_chooser; chooser_v1 and chooser_v2 were fitted on val, the reader chosen by cross-validation).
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
SOURCE_TEXTS = ("part", "contacts", "summary")  # a source's main part, its contact text, its contact summary
MATCHES = tuple(f"{m}_{t}" for m in MATCHERS for t in SOURCE_TEXTS)  # every match a reader can give a candidate
BASE_FEATURES = ("log_odds", "place", "text_distance")  # what `ranked` knows of a candidate
# a chooser's reading: the matches it adds to BASE_FEATURES. "minilm+llm contacts" reads with the LLM only the text
# whose match carried weight in "minilm+llm" (chooser_v1: 0.21 a nat against ~0 for the part and the summary): a third
# of the LLM's answers to score
READERS = {"none": (), "minilm": MATCHES[:3], "llm": MATCHES[3:], "minilm+llm": MATCHES,
           "minilm+llm contacts": MATCHES[:3] + ("llm_contacts",)}
QUESTION = "Describe where the hand should touch the object."  # the LLM reader's question after the instruction
TEXT_DIM = 384  # MiniLM (agents.common.TextEmbedder) embedding width
LOG_ODDS_CLIP = 10.0  # the ranker's log-odds beyond +-10 (odds 22,000:1) say nothing more


def prefix_tree(answers: list[list[int]]) -> tuple[list[int], list[int], list[list[int]]]:
    """The token sequences `answers` as one tree of shared prefixes: (each node's token, its parent node or -1, each
    answer's path of nodes). The texts of one request share long prefixes ("The thumb, index and ..."), so the tree
    has ~20 % fewer tokens than the texts and no padding; each node is run once, seeing only its ancestors."""
    node_of: dict[tuple[int, ...], int] = {}
    tokens, parent, paths = [], [], []
    for a in answers:
        path = []
        for k in range(len(a)):
            key = tuple(a[:k + 1])
            if key not in node_of:
                node_of[key] = len(tokens)
                tokens.append(a[k])
                parent.append(path[-1] if path else -1)
            path.append(node_of[key])
        paths.append(path)
    return tokens, parent, paths


def tree_mask(parent: list[int], prompt_len: int, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(the additive attention mask (1, 1, n, prompt_len + n), the position ids (1, n)) of the tree's n nodes after a
    cached prompt: a node sees the whole prompt and its ancestors (itself included), at the position its text puts it.
    `dtype`: the model's (an additive mask is added to its attention scores)."""
    n = len(parent)
    allowed = torch.zeros(n, prompt_len + n, dtype=torch.bool)
    allowed[:, :prompt_len] = True
    depth = [0] * n
    for i, j in enumerate(parent):  # a parent comes before its children
        allowed[i, prompt_len:] = allowed[j, prompt_len:] if j >= 0 else False
        allowed[i, prompt_len + i] = True
        depth[i] = depth[j] + 1 if j >= 0 else 0
    mask = torch.zeros(1, 1, n, prompt_len + n, dtype=dtype).masked_fill(~allowed, torch.finfo(dtype).min)
    return mask, torch.tensor([[prompt_len + d for d in depth]])


def features_of(reader: str) -> tuple[str, ...]:
    """The candidate features a chooser with `reader` (READERS) scores."""
    if reader not in READERS:
        raise ValueError(f"chooser: reader must be one of {tuple(READERS)}, got {reader!r}")
    return BASE_FEATURES + READERS[reader]


def texts_read(features: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """{matcher: the SOURCE_TEXTS it matches} for the match features among `features` (no entry: not read)."""
    unknown = [f for f in features if f not in BASE_FEATURES + MATCHES]
    if unknown:
        raise ValueError(f"chooser: unknown features {unknown}; allowed {BASE_FEATURES + MATCHES}")
    out = {m: tuple(t for t in SOURCE_TEXTS if f"{m}_{t}" in features) for m in MATCHERS}
    return {m: t for m, t in out.items() if t}


class SourceAnnotations:
    """Per candidate source (a train grasp of the dataset): the texts its annotation gives, in SOURCE_TEXTS order: its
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

    def match(self, instruction: str, texts: list[str]) -> np.ndarray:
        return self.embed(texts) @ self.embed([instruction])[0]


class LLMReader:
    """Matches by the LLM (SmolLM2-135M-Instruct, the Multi-GraspLLM's base, all 30 blocks, as shipped): the mean
    per-token log-probability of each text as its answer to the instruction followed by QUESTION; zero-shot, so it
    reads instructions it was never trained on (0 for no text)."""

    def __init__(self, llm: str = "smollm2"):
        from .graspllm.llm import load_llm

        self.model, self.tok = load_llm(llm)

    @torch.no_grad()
    def log_prob(self, instruction: str, texts: list[str]) -> np.ndarray:
        """Mean per-token log-probability of each text as the answer: the prompt run once and cached, then every text
        in one pass as a tree of shared prefixes (`prefix_tree`, `tree_mask`), the vocabulary head applied once per
        node that a text goes on from. Equal to each text run alone (to ~1e-5) at ~60 % of the batched texts' cost."""
        prompt = self.tok.encode(f"<|im_start|>user\n{instruction}\n{QUESTION}<|im_end|>\n<|im_start|>assistant\n")
        out = self.model.model(input_ids=torch.tensor([prompt]), use_cache=True)
        last = torch.log_softmax(self.model.lm_head(out.last_hidden_state[0, -1]).float(), -1)
        answers = [self.tok.encode(t) for t in texts]
        tokens, parent, paths = prefix_tree(answers)
        mask, positions = tree_mask(parent, len(prompt), self.model.dtype)
        with warnings.catch_warnings():  # transformers renames `past_key_values` (FutureWarning on every call)
            warnings.simplefilter("ignore", FutureWarning)
            hidden = self.model.model(input_ids=torch.tensor([tokens]), position_ids=positions, attention_mask=mask,
                                      past_key_values=out.past_key_values).last_hidden_state[0]
        inner = sorted({q for path in paths for q in path[:-1]})  # the nodes whose next token some text scores
        head = torch.log_softmax(self.model.lm_head(hidden[inner]).float(), -1) if inner else None
        row = {q: r for r, q in enumerate(inner)}
        res = np.zeros(len(texts))
        for i, (a, path) in enumerate(zip(answers, paths)):  # the first token from the prompt's last state
            rest = sum(float(head[row[path[k - 1]], a[k]]) for k in range(1, len(a)))
            res[i] = (float(last[a[0]]) + rest) / len(a)
        return res

    def match(self, instruction: str, texts: list[str]) -> np.ndarray:
        unique = sorted({t for t in texts if t})
        scored = dict(zip(unique, self.log_prob(instruction, unique))) if unique else {}
        return np.array([scored.get(t, 0.0) for t in texts])


def make_readers(features: tuple[str, ...]) -> dict:
    """{matcher name: its reader} of the matchers that `features` read."""
    return {m: {"minilm": MiniLMReader, "llm": LLMReader}[m]() for m in texts_read(features)}


def read_request(readers: dict, annotations: SourceAnnotations, base, obs: dict, rows,
                 features: tuple[str, ...] = MATCHES) -> tuple[np.ndarray, dict]:
    """(retrieval's text distance of each of index rows `rows`, {match feature: (n,) matches}) for `obs`'s request,
    each match of `features` by its reader in `readers`: what the chooser reads besides the log-odds, the same in
    training (agents.train_chooser) and acting. Each reader scores only the texts asked of it."""
    sources = annotations.of(base.index["grasp_id"][rows])
    instruction = str(obs.get("instruction", ""))
    matches = {}
    for m, texts in texts_read(features).items():
        cols = [SOURCE_TEXTS.index(t) for t in texts]
        flat = readers[m].match(instruction, [s[c] for s in sources for c in cols])
        matches.update({f"{m}_{t}": flat[k::len(cols)] for k, t in enumerate(texts)})
    return base.text_distance(obs, rows), matches


def candidate_features(log_odds, d_text, matches: dict[str, np.ndarray], features: tuple[str, ...]) -> np.ndarray:
    """(n, len(features)) of a request's n candidates in the base's order: of BASE_FEATURES the ranker's log-odds
    (clipped), the place and retrieval's text distance; of MATCHES the reader's match in `matches`."""
    n = len(log_odds)
    base = {"log_odds": np.clip(log_odds, -LOG_ODDS_CLIP, LOG_ODDS_CLIP), "place": np.arange(n, dtype=np.float64),
            "text_distance": d_text}
    missing = [f for f in features if f not in base and f not in matches]
    if missing:
        raise ValueError(f"chooser: no matches read for features {missing}")
    return np.stack([np.asarray(base[f] if f in base else matches[f], np.float64) for f in features], 1).astype(np.float32)


class Chooser(torch.nn.Module):
    """A linear score of the candidate features (`features`, standardised): `ranked`'s log-odds - w * place, with
    every weight learned and the reader's matches added."""

    def __init__(self, features: tuple[str, ...]):
        super().__init__()
        texts_read(features)  # the names are checked
        self.features = tuple(features)
        self.linear = torch.nn.Linear(len(features), 1)
        self.register_buffer("mean", torch.zeros(len(features)))
        self.register_buffer("std", torch.ones(len(features)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, n, len(features)) -> scores (B, n)."""
        return self.linear((features - self.mean) / self.std).squeeze(-1)

    def weights(self) -> dict[str, float]:
        """The weight of each feature in its own units (per unit of log-odds, per place, ...)."""
        w = (self.linear.weight[0] / self.std).detach().numpy()
        return {f: float(x) for f, x in zip(self.features, w)}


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
    config = json.loads((folder / "config.json").read_text())
    if "features" not in config:
        raise ValueError(f"chooser checkpoint {str(folder)!r}: config.json names no 'features' (agents.train_chooser writes them)")
    model = Chooser(tuple(config["features"]))
    model.load_state_dict(torch.load(folder / "model.pt", map_location="cpu", weights_only=True))
    return model.eval(), config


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
        self.readers = make_readers(model.features)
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
        read = read_request(self.readers, self.annotations, self.base, obs, rows, self.model.features)
        return candidate_features(log_odds, *read, self.model.features)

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
