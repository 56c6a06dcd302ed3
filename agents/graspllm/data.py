"""Conversations -> token sequences for the LLM, and the cache of frozen point-encoder outputs.

A sequence is SmolLM2's chat format without a system prompt (short prompts on CPU):

    <|im_start|>user\\n [P x G] <scale> {question}<|im_end|>\\n<|im_start|>assistant\\n {answer}<|im_end|>\\n ...

[P x G] are the adaptor's outputs of the G point tokens (id POINT_SLOT in `ids`), <scale> carries the
cloud's scale. In answers, each `<hand:h> <grasp>v1 ... vN</grasp>` of the dataset becomes the hand
token + N bin tokens of the grasp's exact stored vector (looked up by `grasp_ids`). Labels (next-token
targets) cover the answers and their <|im_end|>; everything else is -100.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import torch

from .tokens import GraspBinner, Vocab

POINT_SLOT = -1  # placeholder id of a point token in `ids`
IGNORE = -100
GRASP_RE = re.compile(r"<hand:(\w+)>\s*<grasp>[^<]*</grasp>")


@dataclass
class Sequence:
    ids: list[int]
    labels: list[int]
    object_id: str
    grasps: list[tuple[int, str, np.ndarray]] = field(default_factory=list)  # (query position, hand, bins)


class Formatter:
    """Builds training sequences and inference prompts with one tokenizer, vocab, binner and flags."""

    def __init__(self, tok, vocab: Vocab, binner: GraspBinner, n_point_tokens: int,
                 hand_token: bool = True, scale_token: bool = True, bin_tokens: bool = True):
        self.tok, self.vocab, self.binner, self.G = tok, vocab, binner, n_point_tokens
        self.hand_token, self.scale_token, self.bin_tokens = hand_token, scale_token, bin_tokens

    def text(self, s: str) -> list[int]:
        return list(self.tok.encode(s, add_special_tokens=False)) if s else []

    def user_turn(self, question: str, first: bool) -> list[int]:
        ids = self.text("<|im_start|>user\n")
        if first:
            ids += [POINT_SLOT] * self.G + ([self.vocab.scale] if self.scale_token else [])
        return ids + self.text(question.replace("<point>", "").strip() + "<|im_end|>\n<|im_start|>assistant\n")

    def grasp_ids(self, hand: str, vector) -> tuple[list[int], list[int]]:
        """(ids of an answer's grasp: [hand token] + bins, the bins); bins as bin tokens or as decimal text."""
        bins = self.binner.encode(hand, vector)
        body = [self.vocab.bin(b) for b in bins] if self.bin_tokens else self.text(" ".join(map(str, bins)))
        return ([self.vocab.hand(hand)] if self.hand_token else []) + body, bins

    def conversation(self, conv, vectors: dict, max_len: int) -> Sequence:
        """`conv`: a dataset Conversation; `vectors`: grasp_id -> (hand, vector)."""
        ids, labels, grasps = [], [], []
        queue = list(conv.grasp_ids)
        turns = conv.conversations
        for t in range(0, len(turns) - 1, 2):
            q, a = turns[t]["value"], turns[t + 1]["value"]
            u = self.user_turn(q, first=(t == 0))
            ans, pos = [], 0
            turn_grasps = []
            for m in GRASP_RE.finditer(a):
                ans += self.text(a[pos:m.start()])
                hand, vec = vectors[queue.pop(0)]
                if hand != m.group(1):
                    raise ValueError(f"conversation {conv.id}: grasp_ids and <hand:{m.group(1)}> disagree")
                g, bins = self.grasp_ids(hand, vec)
                # the one-pass decoder reads the hidden state at the hand token (or the token before the bins)
                turn_grasps.append((len(u) + len(ans) + (0 if self.hand_token else -1), hand, bins))
                ans += g
                pos = m.end()
            ans += self.text(a[pos:] + "<|im_end|>\n")
            if t > 0 and len(ids) + len(u) + len(ans) > max_len:
                break  # cut at a turn boundary
            base = len(ids)
            grasps += [(base + p, h, b) for p, h, b in turn_grasps]
            ids += u + ans
            labels += [IGNORE] * len(u) + ans
        return Sequence(ids, labels, conv.object_id, grasps)

    def answer_ids(self, answer: str) -> list[int]:
        """An assistant turn in the dataset's text form -> ids (grasps from their printed numbers)."""
        ids, pos = [], 0
        for m in GRASP_RE.finditer(answer):
            hand = m.group(1)
            nums = [float(x) for x in m.group(0).split("<grasp>")[1].split("</grasp>")[0].split()]
            ids += self.text(answer[pos:m.start()]) + self.grasp_ids(hand, nums)[0]
            pos = m.end()
        return ids + self.text(answer[pos:] + "<|im_end|>\n")

    def render(self, pieces: list[tuple]) -> str:
        """Generated pieces [("tok", id) | ("grasp", hand, vector)] -> text in the dataset's form."""
        text, buf = "", []
        for p in pieces:
            if p[0] == "tok":
                buf.append(p[1])
                continue
            text += self.tok.decode(buf) if buf else ""
            buf = []
            text += f"<hand:{p[1]}> <grasp>" + " ".join(f"{x:.5f}" for x in p[2]) + "</grasp>"
        return (text + (self.tok.decode(buf) if buf else "")).strip()

    def grasp_prompt(self, question: str, hand: str) -> list[int]:
        """Inference prompt: the question, then the answer forced to start with the hand token."""
        return self.user_turn(question, first=True) + ([self.vocab.hand(hand)] if self.hand_token else [])


def collate(seqs: list[Sequence], point_cache: dict) -> dict:
    """Right-padded batch: ids, labels, attention mask, point tokens (B, G, C), scales (B,), grasp queries."""
    T = max(len(s.ids) for s in seqs)
    ids = torch.zeros(len(seqs), T, dtype=torch.long)
    labels = torch.full((len(seqs), T), IGNORE, dtype=torch.long)
    mask = torch.zeros(len(seqs), T, dtype=torch.long)
    for i, s in enumerate(seqs):
        n = len(s.ids)
        ids[i, :n], mask[i, :n] = torch.tensor(s.ids), 1
        # shift: position j predicts token j+1
        labels[i, : n - 1] = torch.tensor(s.labels[1:])
    points = torch.stack([point_cache[s.object_id][0] for s in seqs])
    scales = torch.tensor([point_cache[s.object_id][1] for s in seqs], dtype=torch.float32)
    queries = [(i, p, h, torch.as_tensor(b)) for i, s in enumerate(seqs) for p, h, b in s.grasps]
    return {"ids": ids, "labels": labels, "mask": mask, "points": points, "scales": scales, "queries": queries}


@torch.no_grad()
def encode_objects(encoder, object_ids, n_points_obs: int = 8192) -> dict:
    """object id -> (frozen encoder tokens (G, C), scale) from the env's cloud (seed 0, as `env.reset` gives)."""
    from tqdm import tqdm

    from mg_env.objects import load_asset

    out = {}
    for oid in tqdm(sorted(set(object_ids)), desc="encode objects", leave=False):
        pc = load_asset(oid).point_cloud(n_points_obs)
        pts = torch.tensor(pc.points, dtype=torch.float32)[None]
        scale = torch.tensor([pc.scale])
        out[oid] = (encoder(encoder.prepare(pts, scale))[0].clone(), float(pc.scale))
    return out
