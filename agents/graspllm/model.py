"""Multi-GraspLLM: frozen point encoder -> MLP adaptor -> LLM (+ LoRA) emitting per-hand grasp-bin tokens.

The special tokens live in their own embedding table (`new_emb`, tied as output rows, as SmolLM2 ties
its embeddings), so the base vocabulary and tokenizer stay untouched and only the new rows train.
Two decoders, both always valid (exactly the hand's number of bins, each in [0, n_bins)):
- `decode="ar"` (paper): greedy next-token decoding with a KV cache, logits restricted to bin tokens
  (with `bin_tokens=False`, to digits and spaces that spell exactly D numbers below n_bins);
- `decode="parallel"` (beyond the paper): ONE forward pass of the prompt; a head on the hidden state at
  the hand token predicts every dimension's bin at once (trained jointly, `parallel_weight`).
With contact tokens (`contact_tokens=True`) both first write one contact entry per finger of the hand
(its `<finger:f>` forced, then one of the G + 1 contact tokens: a point token's index or none, or the
entry a user gave: `contacts={"thumb": 12}`), then the bins; the one-pass head reads the hidden state at
the last contact entry.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from mg_env.cache import atomic_write_json
from mg_env.hands import get_hand

from ..base import CHECKPOINT_DIR
from .config import GraspLLMConfig
from .data import IGNORE, NO_CONTACT, POINT_SLOT, Formatter, ObjectCloud, contact_targets, object_cloud
from .encoder import EncoderConfig, PointEncoder
from .llm import add_lora, load_llm
from .pretrain import load_encoder, save_encoder
from .tokens import GraspBinner, Vocab, hand_fingers

def repo_path(p: str) -> Path:
    """A config path as given; "agents/checkpoints/..." (how configs name the shipped encoder) is found
    in the installed checkpoint folder from any working directory."""
    shipped = "agents/checkpoints/"
    if not Path(p).is_absolute() and not Path(p).exists() and p.startswith(shipped):
        return CHECKPOINT_DIR / p[len(shipped):]
    return Path(p)


TOKEN_STD_EPS = 1e-4  # floor of a channel's spread over an object's tokens: the frozen encoder's tokens differ by
#                       ~0.6 % of their norm (a residual of ~0.09 on a shared ~15.4 vector, i.e. ~0.006 per channel),
#                       so 1e-4 keeps the channels that vary and does not blow up the ones that do not


def standardise_tokens(tokens: torch.Tensor) -> torch.Tensor:
    """(..., G, C) -> each channel standardised over the object's G tokens. The frozen encoder's tokens share
    one large vector (its final LayerNorm's bias) and differ only by a small residual: this keeps the residual,
    where the tokens say which part of the object they are."""
    mean = tokens.mean(-2, keepdim=True)
    return (tokens - mean) / tokens.std(-2, keepdim=True).clamp_min(TOKEN_STD_EPS)


TINY_ENCODER = EncoderConfig(n_points=256, n_groups=16, group_size=16, width=32, depth=1, heads=2)


class GraspLLM(nn.Module):
    def __init__(self, cfg: GraspLLMConfig, bounds: dict, encoder: PointEncoder | None = None, llm=None):
        super().__init__()
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        if encoder is None:
            encoder = load_encoder(repo_path(cfg.encoder)) if cfg.encoder else PointEncoder(TINY_ENCODER).eval().requires_grad_(False)
        self.encoder = encoder
        self.llm, self.tok = llm if llm is not None else load_llm(cfg.llm, cfg.n_layers, cfg.seed, cfg.n_last)
        self.binner = GraspBinner(bounds, cfg.n_bins)
        base_vocab = self.llm.get_input_embeddings().weight.shape[0]
        self.vocab = Vocab(base_vocab, self.binner.hands, cfg.n_bins if cfg.bin_tokens else 0,
                           encoder.cfg.n_groups if cfg.contact_tokens else 0)
        self.fmt = Formatter(self.tok, self.vocab, self.binner, encoder.cfg.n_groups, cfg.hand_token, cfg.scale_token,
                             cfg.bin_tokens, cfg.context_k, cfg.context_window)
        if not cfg.bin_tokens:
            self.digit_ids, self.sep_id = self._number_token_ids()
        H = self.llm.config.hidden_size
        hid = cfg.adaptor_hidden or H
        self.adaptor = nn.Sequential(nn.Linear(encoder.cfg.width, hid), nn.GELU(), nn.Linear(hid, H))
        self.scale_mlp = nn.Sequential(nn.Linear(1, 64), nn.GELU(), nn.Linear(64, H))
        # new rows start at the mean base embedding (+ a little noise to tell them apart): random rows of
        # the base's std gave them huge initial logits (next-token CE ~25 nats on SmolLM2)
        W = self.llm.get_input_embeddings().weight
        self.new_emb = nn.Embedding(len(self.vocab), H)
        with torch.no_grad():
            self.new_emb.weight.copy_(W.mean(0) + 0.2 * W.std() * torch.randn(len(self.vocab), H))
        # one-pass decoder: per (hand, dimension) query vectors read from the hidden state, scored against bin codes
        self.dim_offset, n = {}, 0
        for h in self.binner.hands:
            self.dim_offset[h], n = n, n + self.binner.dim(h)
        self.par_query = nn.Linear(H, n * cfg.parallel_dim)
        self.par_codes = nn.Parameter(torch.randn(cfg.n_bins, cfg.parallel_dim) / cfg.parallel_dim ** 0.5)
        if cfg.contact_tokens:  # the contact pointer: a query from the LLM's state, a key per point token
            # (its frozen encoder feature standardised over the object's tokens: `standardise_tokens`), both
            # layer-normed so that the scores start at O(1) and differ between tokens (h . adaptor embedding
            # did not: over a batch of v2 val entries its spread over the 64 tokens was 0.03 against 0.3 of the rows)
            self.ptr_query = nn.Sequential(nn.LayerNorm(H), nn.Linear(H, cfg.pointer_dim))
            self.ptr_key = nn.Sequential(nn.LayerNorm(encoder.cfg.width), nn.Linear(encoder.cfg.width, cfg.pointer_dim))
        self.has_lora = False

    # --- parts -------------------------------------------------------------------------------------
    def enable_lora(self) -> None:
        if self.cfg.lora_rank and not self.has_lora:
            add_lora(self.llm, self.cfg.lora_rank, self.cfg.lora_alpha, self.cfg.seed)
            self.has_lora = True

    def head_params(self) -> list[nn.Parameter]:
        """Stage 1's trainable set: adaptor, scale MLP, special-token rows, one-pass decoder head."""
        ptr = [*self.ptr_query.parameters(), *self.ptr_key.parameters()] if self.cfg.contact_tokens else []
        return [*self.adaptor.parameters(), *self.scale_mlp.parameters(), *self.new_emb.parameters(),
                *self.par_query.parameters(), self.par_codes, *ptr]

    def _number_token_ids(self) -> tuple[list[int], int]:
        pieces = [self.fmt.text(str(d)) for d in range(10)] + [self.fmt.text(" ")]
        if any(len(p) != 1 for p in pieces):
            raise ValueError("bin_tokens=False needs a tokenizer with one token per digit and one for ' ' "
                             "(SmolLM2's and the byte tokenizer have them)")
        return [p[0] for p in pieces[:10]], pieces[10][0]

    def lora_params(self) -> list[nn.Parameter]:
        return [p for n, p in self.llm.named_parameters() if "lora_" in n]

    def embed(self, ids: torch.Tensor, points: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
        """ids (B, T) with POINT_SLOT placeholders -> input embeddings (B, T, H)."""
        V0 = self.vocab.base_vocab
        base = self.llm.get_input_embeddings()(ids.clamp(0, V0 - 1))
        new = self.new_emb((ids - V0).clamp(0, len(self.vocab) - 1))
        x = torch.where((ids >= V0)[..., None], new, base)
        is_scale = (ids == self.vocab.scale)[..., None]
        x = x + is_scale * self.scale_mlp(torch.log(scales.clamp_min(1e-4))[:, None] / 3.0)[:, None]
        slot = ids == POINT_SLOT
        k = ids - (self.vocab.point0 + 1)  # <point:i> -> i
        at_point = (k >= 0) & (k < self.vocab.n_points)
        if slot.any() or at_point.any():
            p = self.adaptor(standardise_tokens(points) if self.cfg.standardise_tokens else points)  # (B, G, H)
            # every row has exactly G slots, in order
            if slot.any():
                x = x.masked_scatter(slot[..., None], p[slot.any(1)].to(x.dtype))
            if at_point.any():  # a contact entry carries the point token it names: its row + that token's embedding
                picked = p.gather(1, k.clamp(0, self.vocab.n_points - 1)[..., None].expand(-1, -1, p.shape[-1]))
                x = x + at_point[..., None] * picked
        return x

    def hidden(self, x: torch.Tensor, mask: torch.Tensor | None = None, cache=None):
        out = self.llm.model(inputs_embeds=x, attention_mask=mask, cache=cache, use_cache=cache is not None)
        return out.last_hidden_state, out.cache

    def out_weight(self) -> torch.Tensor:
        return torch.cat([self.llm.get_output_embeddings().weight, self.new_emb.weight])

    def bin_logits(self, h: torch.Tensor) -> torch.Tensor:
        b0 = self.vocab.bin0 - self.vocab.base_vocab
        return h @ self.new_emb.weight[b0:b0 + self.vocab.n_bins].T

    def allowed_bins(self, logits: torch.Tensor) -> torch.Tensor:
        """A context model's decoder writes only corrections within its window (context.residual); others any bin."""
        if not self.cfg.context_k:
            return logits
        mid, w = self.cfg.n_bins // 2, self.cfg.context_window
        keep = torch.zeros(logits.shape[-1], dtype=torch.bool)
        keep[max(mid - w, 0):mid + w + 1] = True
        return logits.masked_fill(~keep, -float("inf"))

    def contact_logits(self, h: torch.Tensor, point_tokens: torch.Tensor) -> torch.Tensor:
        """h (N, H), the frozen encoder tokens of each row's object (N, G, C) -> (N, G + 1): class 0 =
        <point:none>, class i + 1 = point token i. A pointer: the logit of <point:i> is its row's score plus
        the scaled dot product of a query of h with a key of point token i's feature, so a contact can be
        learned as "the token that looks like this part", which a row per index alone cannot (the index of
        a place differs between objects: FPS order)."""
        c0 = self.vocab.point0 - self.vocab.base_vocab
        static = h @ self.new_emb.weight[c0:c0 + self.vocab.n_contact].T
        q, k = self.ptr_query(h), self.ptr_key(standardise_tokens(point_tokens))
        pointer = torch.einsum("nd,ngd->ng", q, k) / self.cfg.pointer_dim ** 0.5
        return static + F.pad(pointer, (1, 0))

    def new_tokens(self, ids: list[int]) -> torch.Tensor:
        """Input embeddings (1, n, H) of special tokens (not <scale>, whose embedding needs the cloud)."""
        return self.new_emb(torch.tensor([[i - self.vocab.base_vocab for i in ids]]))

    def parallel_logits(self, h: torch.Tensor, hand: str) -> torch.Tensor:
        """h (B, H) -> (B, D, n_bins) for `hand`."""
        D, d = self.binner.dim(hand), self.cfg.parallel_dim
        q = self.par_query(h).reshape(h.shape[0], -1, d)
        o = self.dim_offset[hand]
        return q[:, o:o + D] @ self.par_codes.T

    # --- training ----------------------------------------------------------------------------------
    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        x = self.embed(batch["ids"], batch["points"], batch["scales"])
        h, _ = self.hidden(x, batch["mask"])
        lab = batch["labels"]
        # Bin positions are scored over the bin tokens only, contact positions over the contact tokens
        # only, as the constrained decoder reads them; text positions (incl. the hand token) over the whole
        # vocabulary. Only labelled positions pay the vocabulary projection.
        is_bin = self.vocab.is_bin(lab)
        is_con = self.vocab.is_contact(lab) if self.vocab.n_points else torch.zeros_like(is_bin)
        txt = (lab != IGNORE) & ~is_bin & ~is_con
        terms = []
        if txt.any():
            terms.append(F.cross_entropy(h[txt] @ self.out_weight().T, lab[txt], reduction="sum"))
        stats = {"tokens": int(batch["mask"].sum())}
        if is_bin.any():
            bl = self.bin_logits(h[is_bin])
            target = lab[is_bin] - self.vocab.bin0
            terms.append(F.cross_entropy(bl, target, reduction="sum"))
            stats["bin_acc"] = float((bl.argmax(-1) == target).float().mean())
        if is_con.any():
            cl = self.contact_logits(h[is_con], batch["points"][is_con.nonzero()[:, 0]])
            target = lab[is_con] - self.vocab.point0
            terms.append(F.cross_entropy(cl, target, reduction="sum"))
            stats["contact_ce"] = terms[-1].item() / len(target)
            stats["contact_acc"] = float((cl.argmax(-1) == target).float().mean())
            stats["contact_n"] = int(is_con.sum())
        ce = torch.stack(terms).sum() / max(int(txt.sum() + is_bin.sum() + is_con.sum()), 1)
        stats["ce"] = ce.item()
        par = torch.zeros(())
        if batch["queries"] and self.cfg.parallel_weight > 0:
            terms = []
            for i, p, hand, bins in batch["queries"]:
                lg = self.parallel_logits(h[i, p][None], hand)[0]
                terms.append(F.cross_entropy(lg, bins, reduction="sum"))
                stats["par_hits"] = stats.get("par_hits", 0) + int((lg.argmax(-1) == bins).sum())
                stats["par_n"] = stats.get("par_n", 0) + len(bins)
            par = torch.stack(terms).sum() / stats["par_n"]
            stats["par_ce"] = par.item()
        return ce + self.cfg.parallel_weight * par, stats

    # --- inference ---------------------------------------------------------------------------------
    @torch.no_grad()
    def point_tokens(self, points, scale=None) -> tuple[torch.Tensor, torch.Tensor]:
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32).reshape(1, -1, 3)
        s = torch.as_tensor([float(np.asarray(scale).reshape(-1)[0])] if scale is not None else
                            [float(pts[0].norm(dim=-1).max())], dtype=torch.float32)
        return self.encoder(self.encoder.prepare(pts, s)), s

    def object_cloud(self, points, scale=None) -> ObjectCloud:
        """The encoder's input points and its point tokens' centres (object frame): what contact entries index."""
        return object_cloud(self.encoder, points, scale)

    def steer(self, hand: str, contacts: dict | None, cloud: ObjectCloud | None = None) -> list[int | None]:
        """A user's contacts {finger: point-token index | "none" | (x, y, z) object-frame point (m)} -> the
        forced entry per finger of the hand (HandSpec order), None where the model decides."""
        fingers = hand_fingers(hand)
        out: list[int | None] = [None] * len(fingers)
        if not contacts:
            return out
        if not self.vocab.n_points:
            raise ValueError("contacts: this model has no contact tokens (trained with contact_tokens=false)")
        if not isinstance(contacts, dict):
            raise ValueError(f"contacts must be a dict {{finger: index | 'none' | (x, y, z)}}, got {contacts!r}")
        G = self.vocab.n_points
        for f, c in contacts.items():
            if f not in fingers:
                raise ValueError(f"contacts: {f!r} is not a finger of the {hand}; its fingers: {fingers}")
            if isinstance(c, str) and c == "none":
                v = NO_CONTACT
            elif isinstance(c, (int, np.integer)) and not isinstance(c, bool) and 0 <= c < G:
                v = int(c)
            elif not isinstance(c, (str, bool, int, np.integer)) and np.asarray(c).shape == (3,) and \
                    np.isfinite(np.asarray(c, np.float64)).all():
                if cloud is None:
                    raise ValueError(f"contacts[{f!r}]: a point needs the object's cloud to find its point token")
                v = cloud.nearest_centre(c)
            else:
                raise ValueError(f"contacts[{f!r}] must be a point-token index in [0, {G - 1}], 'none', or an "
                                 f"(x, y, z) object-frame point in m; got {c!r}")
            out[fingers.index(f)] = v
        return out

    @torch.no_grad()
    def decode_grasp(self, tokens: torch.Tensor, scale: torch.Tensor, question: str, hand: str,
                     decode: str = "ar", temperature: float = 0.0, generator: torch.Generator | None = None,
                     contacts: list[int | None] | None = None, context: list | None = None) -> tuple[list[int], np.ndarray]:
        """(contact entries: one per finger of the hand, NO_CONTACT or a point-token index, [] without
        contact tokens; bins (D,): always D integers in [0, n_bins)). `contacts`: forced entries per finger
        (`steer`), None = the model's choice. `context` (a model with context_k > 0): the k retrieved grasp
        vectors of the hand (agents.graspllm.context); the decoded correction is applied to the first."""
        entries, bins = self._decode([context], tokens, scale, question, hand, decode, temperature, generator, contacts)
        return entries, bins[0]

    def _decode(self, contexts: list, tokens, scale, question: str, hand: str, decode: str, temperature: float,
                generator, contacts=None) -> tuple[list[int], list[np.ndarray]]:
        """One grasp per entry of `contexts` (None for a model without one), decoded as one batch: the prompts
        differ only in their context's bins, so they have one length. Contact entries and bins written as
        text are decoded for one prompt at a time. Returns (contact entries of the last grasp, bins per grasp)."""
        from transformers import DynamicCache

        hand = get_hand(hand).name
        if decode not in ("ar", "parallel"):
            raise ValueError(f"decode must be 'ar' or 'parallel', got {decode!r}")
        if len(contexts) > 1 and (self.vocab.n_points or not self.cfg.bin_tokens):
            out = [self._decode([c], tokens, scale, question, hand, decode, temperature, generator, contacts)
                   for c in contexts]
            return out[-1][0], [b for _, (b,) in out]
        B, D = len(contexts), self.binner.dim(hand)
        ids = torch.tensor([self.fmt.grasp_prompt(question, hand, c) for c in contexts])
        x = self.embed(ids, tokens.expand(B, -1, -1), scale.reshape(-1)[:1].expand(B))
        entries: list[int] = []
        if decode == "parallel" and not self.vocab.n_points:
            h, _ = self.hidden(x)
        else:
            h, cache = self.hidden(x, cache=DynamicCache())
            if self.vocab.n_points:
                entries, h, cache = self._ar_contacts([], cache, tokens, hand, contacts, temperature, generator)
        if decode == "parallel":
            bins = self._pick(self.allowed_bins(self.parallel_logits(h[:, -1], hand)), temperature, generator).numpy()
        elif self.cfg.bin_tokens:
            bins = self._ar_bin_tokens(h, cache, D, temperature, generator)[0].numpy()
        else:
            bins = np.array([self._ar_text_bins(h, cache, D, temperature, generator)[0]], dtype=np.int64)
        if self.cfg.context_k:
            from .context import absolute

            bins = [absolute(b, self.fmt.context_ref(hand, c), self.cfg.n_bins) for b, c in zip(bins, contexts)]
        return entries, list(bins)

    @torch.no_grad()
    def decode_candidates(self, tokens: torch.Tensor, scale: torch.Tensor, question: str, hand: str,
                          contexts: list[list], decode: str = "ar", temperature: float = 0.0,
                          generator: torch.Generator | None = None) -> list[np.ndarray]:
        """Bins (D,) of one grasp per retrieved context (a context model's candidates, `agent.propose`), decoded
        as one batch (`_decode`)."""
        return self._decode(contexts, tokens, scale, question, hand, decode, temperature, generator)[1]

    def decode_bins(self, tokens: torch.Tensor, scale: torch.Tensor, question: str, hand: str,
                    decode: str = "ar", temperature: float = 0.0, generator: torch.Generator | None = None,
                    contacts: list[int | None] | None = None, context: list | None = None) -> np.ndarray:
        """Bins (D,) of one grasp for `hand` (`decode_grasp` without its contact entries)."""
        return self.decode_grasp(tokens, scale, question, hand, decode, temperature, generator, contacts, context)[1]

    def _ar_contacts(self, pending: list[int], cache, tokens: torch.Tensor, hand: str, forced,
                     temperature: float = 0.0, generator=None) -> tuple[list[int], torch.Tensor, object]:
        """One contact entry per finger of `hand`: `pending` special tokens (e.g. the hand token) are fed
        first, then per finger its forced <finger:f> and the entry, picked over the G + 1 contact tokens
        (or the forced one). Returns (entries, hidden states after the last entry, cache)."""
        fingers = hand_fingers(hand)
        forced = forced if forced is not None else [None] * len(fingers)
        if len(forced) != len(fingers):
            raise ValueError(f"{hand}: {len(forced)} forced contact entries for its {len(fingers)} fingers")
        out = []
        feed = lambda ids: self.embed(torch.tensor([ids]), tokens, torch.ones(1))  # no <scale> among them
        for f, c in zip(fingers, forced):
            h, cache = self.hidden(feed(pending + [self.vocab.finger(f)]), cache=cache)
            if c is None:
                c = int(self._pick(self.contact_logits(h[:, -1], tokens), temperature, generator)[0]) - 1
            out.append(int(c))
            pending = [self.vocab.contact(int(c))]
        h, cache = self.hidden(feed(pending), cache=cache)
        return out, h, cache

    def _ar_bins(self, h, cache, D: int, temperature: float = 0.0, generator=None) -> tuple[list[int], torch.Tensor, object]:
        """D bins decoded after the hidden states h (1, T, H): (bins, last hidden states, cache)."""
        if not self.cfg.bin_tokens:
            return self._ar_text_bins(h, cache, D, temperature, generator)
        bins, h, cache = self._ar_bin_tokens(h, cache, D, temperature, generator)
        return [int(b) for b in bins[0]], h, cache

    def _ar_bin_tokens(self, h, cache, D: int, temperature: float = 0.0, generator=None):
        """D bin tokens decoded after the hidden states h (B, T, H) of B prompts: ((B, D) bins, h, cache)."""
        out = []
        for _ in range(D):
            b = self._pick(self.allowed_bins(self.bin_logits(h[:, -1])), temperature, generator)  # (B,)
            out.append(b)
            h, cache = self.hidden(self.new_emb(b + (self.vocab.bin0 - self.vocab.base_vocab))[:, None], cache=cache)
        return torch.stack(out, 1), h, cache

    def _ar_text_bins(self, h, cache, D: int, temperature: float, generator) -> tuple[list[int], torch.Tensor, object]:
        """Bins as decimal text ("12 305 7"), constrained to exactly D numbers in [0, n_bins): digits that
        keep the number below n_bins (none after a leading 0), a space between numbers; the last number
        ends at the first non-digit the model picks (that token is not fed)."""
        out, cur, W = [], "", self.out_weight()
        while True:
            last = len(out) == D - 1
            digits = [self.digit_ids[d] for d in range(10) if cur != "0" and int(cur + str(d)) < self.cfg.n_bins]
            if cur and not digits and last:
                return out + [int(cur)], h, cache
            logits = h[0, -1] @ W.T
            allowed = torch.zeros_like(logits, dtype=torch.bool)
            if cur and last:  # any non-digit ends the grasp
                allowed[:] = True
                allowed[self.digit_ids] = False
            elif cur:
                allowed[self.sep_id] = True
            allowed[digits] = True
            t = int(self._pick(logits.masked_fill(~allowed, -float("inf"))[None], temperature, generator)[0])
            if t in self.digit_ids:
                cur += str(self.digit_ids.index(t))
            elif last:
                return out + [int(cur)], h, cache
            else:
                out.append(int(cur))
                cur = ""
            h, cache = self.hidden(self.llm.get_input_embeddings()(torch.tensor([[t]])), cache=cache)

    @staticmethod
    def _pick(logits: torch.Tensor, temperature: float, generator) -> torch.Tensor:
        if temperature <= 0:
            return logits.argmax(-1)
        p = F.softmax(logits / temperature, -1)
        return torch.multinomial(p.reshape(-1, p.shape[-1]), 1, generator=generator).reshape(p.shape[:-1])

    @torch.no_grad()
    def log_likelihood(self, points, scale, question: str, hand: str, vectors) -> np.ndarray:
        """Mean per-dimension log-probability of each grasp vector's bins under the one-pass head, having read the
        cloud and the question: how much the model expects each of several given grasps (one forward pass for all,
        the prompt being theirs in common). For a model without a retrieved context or contact tokens."""
        if self.cfg.context_k or self.vocab.n_points or self.cfg.parallel_weight <= 0:
            raise ValueError("log_likelihood: needs a model with the one-pass head (parallel_weight > 0), "
                             "without a retrieved context or contact tokens")
        hand = get_hand(hand).name
        logp = F.log_softmax(self.parallel_logits(self.read(points, scale, question, hand)[None], hand)[0], -1)  # (D, n_bins)
        bins = torch.as_tensor(np.stack([self.binner.encode(hand, v) for v in vectors]), dtype=torch.long)  # (N, D)
        return logp[torch.arange(logp.shape[0]), bins].mean(-1).numpy()

    @torch.no_grad()
    def read(self, points, scale, question: str, hand: str) -> torch.Tensor:
        """The LLM's last hidden state (width) at the hand token of the paper's prompt, having read the cloud and the
        question: what the one-pass head decodes a grasp from."""
        tokens, s = self.point_tokens(points, scale)
        ids = torch.tensor([self.fmt.grasp_prompt(question, get_hand(hand).name)])
        h, _ = self.hidden(self.embed(ids, tokens, s.reshape(-1)[:1]))
        return h[0, -1]

    def grasp_vector(self, points, scale, question: str, hand: str, decode: str = "ar", **kw) -> np.ndarray:
        return self.grasp_with_contacts(points, scale, question, hand, decode, **kw)[0]

    def grasp_with_contacts(self, points, scale, question: str, hand: str, decode: str = "ar",
                            contacts: dict | None = None, **kw) -> tuple[np.ndarray, dict[str, int | None]]:
        """(grasp vector, {finger: point-token index or None (touches nothing)}; {} without contact tokens).
        `contacts`: the user's steering, as `steer` takes it; the other fingers are the model's. A
        retrieved-context model also takes `context=[vector, ...]` (`decode_grasp`)."""
        hand = get_hand(hand).name
        tokens, s = self.point_tokens(points, scale)
        cloud = self.object_cloud(points, scale) if contacts and self.vocab.n_points else None
        entries, bins = self.decode_grasp(tokens, s, question, hand, decode, contacts=self.steer(hand, contacts, cloud), **kw)
        named = {f: (None if c == NO_CONTACT else c) for f, c in zip(hand_fingers(hand), entries)}
        return self.grasp_of(hand, bins, kw.get("context")), named

    def grasp_of(self, hand: str, bins, context: list | None = None) -> np.ndarray:
        """Grasp vector of decoded bins: the bin centres, except that where a context model wrote "keep" the
        first retrieved grasp's exact value is kept (not its bin centre: on the real test split rounding the
        transfer to bin centres, at most half a bin, flipped 8 % of the verdicts)."""
        v = self.binner.decode(hand, bins)
        if self.cfg.context_k and context:
            ref = np.asarray(context[0], np.float64)
            keep = np.asarray(bins) == self.fmt.context_ref(hand, context)
            v[keep] = ref[keep]
        return v

    def contact_regions(self, cloud: ObjectCloud, contacts: dict[str, int | None]) -> dict[str, np.ndarray]:
        """{finger: (k, 3) cloud points of the point token it touches} for the touching fingers: the
        group_size points nearest the token's centre (its kNN group), the regions `agents.fitting.fit_grasps`
        takes as `targets`."""
        return {f: cloud.region(c, self.encoder.cfg.group_size) for f, c in contacts.items() if c is not None}

    @torch.no_grad()
    def chat(self, points, scale, turns: list[str], max_new: int = 96) -> tuple[str, list[tuple[str, np.ndarray]]]:
        """Answer the last human turn of a conversation about one object (multi-round, any hands).

        `turns` alternates human, assistant, ..., human; earlier assistant turns are given in the dataset's
        text form (grasps as `<hand:h> <grasp>v1 ... vN</grasp>`). Greedy text; after a hand token the
        decoder is constrained to exactly that hand's number of bins (with contact tokens: first one contact
        entry per finger, written as a `<contacts>` block; a history grasp without that block gets the
        entries its geometry gives on the observed cloud, `contact_targets`). Returns (answer text in the
        same form, [(hand, grasp vector)])."""
        from transformers import DynamicCache

        if len(turns) % 2 != 1:
            raise ValueError("turns must alternate human, assistant, ..., and end with a human turn")
        if self.cfg.context_k:
            raise ValueError("chat: a retrieved-context model (context_k > 0) reads the retrieved grasps of the hand it "
                             "is asked for, which free text does not name; ask it one grasp at a time "
                             "(GraspLLMAgent.act, or grasp_vector with context=...)")
        tokens, s = self.point_tokens(points, scale)
        cloud = self.object_cloud(points, scale) if self.vocab.n_points else None
        geometric = (lambda hand, v: contact_targets(hand, v, cloud)) if cloud is not None else None
        ids = []
        for t in range(0, len(turns) - 1, 2):
            ids += self.fmt.user_turn(turns[t], first=(t == 0)) + self.fmt.answer_ids(turns[t + 1], geometric)
        ids += self.fmt.user_turn(turns[-1], first=not ids)
        end = self.fmt.text("<|im_end|>")[-1]
        V0, bin0 = self.vocab.base_vocab, self.vocab.bin0  # bin0 on: bins and contact entries, only inside a grasp
        hand_ids = {self.vocab.hand(h): h for h in self.binner.hands}
        cache = DynamicCache()
        h, cache = self.hidden(self.embed(torch.tensor([ids]), tokens, s), cache=cache)
        out, grasps = [], []
        while len(out) < max_new:
            logits = h[0, -1] @ self.out_weight().T
            logits[bin0:] = -float("inf")  # bins only right after a hand token (below)
            logits[self.vocab.scale] = -float("inf")
            nxt = int(logits.argmax())
            if nxt == end:
                break
            seq = [nxt]
            if nxt in hand_ids:
                hand = hand_ids[nxt]
                entries = None
                if self.vocab.n_points:
                    entries, h, cache = self._ar_contacts([nxt], cache, tokens, hand, None)
                else:
                    h, cache = self.hidden(self.new_tokens([nxt]), cache=cache)
                bins, h, cache = self._ar_bins(h, cache, self.binner.dim(hand))
                grasps.append((hand, self.binner.decode(hand, bins)))
                out.append(("grasp", hand, grasps[-1][1], entries))
                continue
            out.append(("tok", nxt))
            h, cache = self.hidden(self.embed(torch.tensor([seq]), tokens, s), cache=cache)
        return self.fmt.render(out), grasps

    # --- saving ------------------------------------------------------------------------------------
    def trainable_state(self) -> dict[str, torch.Tensor]:
        keep = ("adaptor.", "scale_mlp.", "new_emb.", "par_query.", "par_codes", "ptr_query.", "ptr_key.")
        sd = {k: v for k, v in self.state_dict().items() if k.startswith(keep) or "lora_" in k}
        if self.cfg.llm == "tiny":  # a tiny LM is built from a config: its (random) base weights travel too
            sd.update({k: v for k, v in self.state_dict().items() if k.startswith("llm.") and "lora_" not in k})
        return {k: v.detach().contiguous().clone() for k, v in sd.items()}

    def save(self, path: str | Path, extra: dict | None = None) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        sd = self.trainable_state()
        if self.cfg.llm == "tiny":  # tied weights share memory: store the embedding once
            sd.pop("llm.lm_head.weight", None)
        save_file(sd, str(path / "model.safetensors"))
        save_encoder(self.encoder, path / "encoder")
        atomic_write_json(path / "config.json", {"config": self.cfg.to_dict(), "binner": self.binner.to_dict(),
                                                 "has_lora": self.has_lora, **(extra or {})})
        return path

    @classmethod
    def load(cls, path: str | Path, llm=None) -> "GraspLLM":
        path = Path(path)
        if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
            raise FileNotFoundError(f"no Multi-GraspLLM checkpoint at {str(path)!r} (needs config.json and "
                                    f"model.safetensors; train one with python -m agents.graspllm.train)")
        meta = json.loads((path / "config.json").read_text())
        cfg = GraspLLMConfig(**meta["config"])
        binner = meta["binner"]
        if binner["n_bins"] != cfg.n_bins:
            raise ValueError(f"checkpoint {path}: binner has {binner['n_bins']} bins, config {cfg.n_bins}")
        # a checkpoint whose frozen encoder is the shipped one it was trained with may leave it out (config `encoder`)
        enc_dir = path / "encoder" if (path / "encoder").exists() else repo_path(cfg.encoder)
        if not cfg.encoder and not (path / "encoder").exists():
            raise FileNotFoundError(f"checkpoint {path}: no encoder/ folder and no encoder named in its config")
        model = cls(cfg, binner["bounds"], encoder=load_encoder(enc_dir), llm=llm)
        if meta.get("has_lora"):
            model.enable_lora()
        sd = load_file(str(path / "model.safetensors"))
        missing, unexpected = model.load_state_dict(sd, strict=False)
        if unexpected:
            raise ValueError(f"checkpoint {path}: unexpected weights {unexpected[:5]}")
        need = set(model.trainable_state()) - {"llm.lm_head.weight"}
        lost = sorted(need & set(missing))
        if lost:
            raise ValueError(f"checkpoint {path}: missing weights {lost[:5]}")
        return model.eval()
