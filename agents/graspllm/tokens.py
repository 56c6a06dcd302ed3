"""Special tokens and the hand-aware grasp discretisation (paper section 4.1, Fig. 5).

Special tokens (appended after the base vocabulary, ids >= `base_vocab`): one per hand
(`<hand:allegro>`...), the scale token `<scale>` (its embedding is computed from the cloud's
normalisation factor), and `n_bins` grasp-bin tokens `<bin_0>`..`<bin_{N-1}>` shared by all dimensions.
With contact tokens (`contact_tokens=True`, issue 25) they are followed by one `<finger:f>` per finger
name of the hands (forced by the decoder, never predicted), `<point:none>` and `<point:0>`..`<point:{G-1}>`,
one per point token (the encoder's FPS groups): where a finger touches the object. Appended last, so
the ids of a model without them are unchanged.

Discretisation per hand and per dimension with the train split's bounds (bounds.json):
W = (U - L) / N, B = floor((p - L) / W) clipped to [0, N-1], decoded to the bin centre L + (B + 0.5) W,
so a grasp inside the bounds comes back within W / 2 in every dimension (the paper's L + B W is the
bin's lower edge, off by up to a whole bin).
"""
from __future__ import annotations

import numpy as np

from mg_env.hands import FINGERS, get_hand

MIN_WIDTH = 1e-4  # a dimension that never varies in the train split still gets a (tiny) range


class GraspBinner:
    def __init__(self, bounds: dict, n_bins: int = 384):
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2, got {n_bins}")
        self.n_bins = n_bins
        self.bounds = {}
        for hand, b in bounds.items():
            lo, hi = np.asarray(b["lower"], np.float64), np.asarray(b["upper"], np.float64)
            dim = get_hand(hand).grasp_dim
            if lo.shape != (dim,) or hi.shape != (dim,):
                raise ValueError(f"bounds[{hand!r}] must have {dim} lower/upper values, got {lo.shape}, {hi.shape}")
            mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, MIN_WIDTH / 2)
            self.bounds[hand] = (mid - half, mid + half)

    @property
    def hands(self) -> list[str]:
        return sorted(self.bounds)

    def dim(self, hand: str) -> int:
        return len(self._lu(hand)[0])

    def width(self, hand: str) -> np.ndarray:
        lo, hi = self._lu(hand)
        return (hi - lo) / self.n_bins

    def _lu(self, hand: str) -> tuple[np.ndarray, np.ndarray]:
        if hand not in self.bounds:
            raise ValueError(f"no grasp bounds for hand {hand!r}; the model knows {self.hands}")
        return self.bounds[hand]

    def encode(self, hand: str, vector) -> np.ndarray:
        lo, _ = self._lu(hand)
        v = np.asarray(vector, np.float64)
        if v.shape != lo.shape:
            raise ValueError(f"grasp vector for {hand!r} must have {lo.shape[0]} values, got {v.shape}")
        return np.clip(np.floor((v - lo) / self.width(hand)), 0, self.n_bins - 1).astype(np.int64)

    def decode(self, hand: str, bins) -> np.ndarray:
        lo, _ = self._lu(hand)
        b = np.asarray(bins, np.int64)
        if b.shape != lo.shape or b.min() < 0 or b.max() >= self.n_bins:
            raise ValueError(f"bins for {hand!r} must be {lo.shape[0]} integers in [0, {self.n_bins - 1}]")
        return lo + (b + 0.5) * self.width(hand)

    def to_dict(self) -> dict:
        return {"n_bins": self.n_bins,
                "bounds": {h: {"lower": lo.tolist(), "upper": hi.tolist()} for h, (lo, hi) in self.bounds.items()}}


FINGER_ORDER = (*FINGERS, "left", "right")  # every finger name a HandSpec may use (spec.py checks it)


def hand_fingers(hand: str) -> list[str]:
    """The hand's fingers in HandSpec order: the order of a grasp's contact entries."""
    return list(get_hand(hand).fingers)


class Vocab:
    """Ids of the special tokens, placed right after a base vocabulary of size `base_vocab`.
    `n_points` > 0 adds the contact tokens: a `<finger:f>` per finger of `hands`, `<point:none>`, and
    `<point:i>` for each of the n_points point tokens."""

    def __init__(self, base_vocab: int, hands: list[str], n_bins: int, n_points: int = 0):
        self.base_vocab, self.hands, self.n_bins = base_vocab, list(hands), n_bins
        self.names = [f"<hand:{h}>" for h in self.hands] + ["<scale>"] + [f"<bin_{i}>" for i in range(n_bins)]
        self.bin0 = base_vocab + len(self.hands) + 1
        self.n_points = n_points
        used = {f for h in self.hands for f in hand_fingers(h)} if n_points else set()
        self.fingers = [f for f in FINGER_ORDER if f in used]
        self.finger0 = self.bin0 + n_bins
        self.point0 = self.finger0 + len(self.fingers)  # <point:none>; <point:i> is point0 + 1 + i
        if n_points:
            self.names += [f"<finger:{f}>" for f in self.fingers] + ["<point:none>"] + [f"<point:{i}>" for i in range(n_points)]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def total(self) -> int:
        return self.base_vocab + len(self.names)

    def hand(self, hand: str) -> int:
        return self.base_vocab + self.hands.index(hand)

    @property
    def scale(self) -> int:
        return self.base_vocab + len(self.hands)

    def bin(self, b: int) -> int:
        return self.bin0 + int(b)

    def is_bin(self, ids):
        """Elementwise: is the id a bin token (an array / tensor of ids in, booleans out)."""
        return (ids >= self.bin0) & (ids < self.bin0 + self.n_bins)

    def finger(self, f: str) -> int:
        if f not in self.fingers:
            raise ValueError(f"no contact token for finger {f!r}; the model's fingers: {self.fingers}")
        return self.finger0 + self.fingers.index(f)

    def is_finger(self, ids):
        return (ids >= self.finger0) & (ids < self.point0)

    @property
    def n_contact(self) -> int:
        """Contact choices per finger: "none" + one per point token (0 without contact tokens)."""
        return self.n_points + 1 if self.n_points else 0

    def contact(self, c: int) -> int:
        """Id of a contact entry: c = -1 for <point:none>, else the point-token index."""
        if not -1 <= c < self.n_points:
            raise ValueError(f"contact must be -1 (none) or a point-token index in [0, {self.n_points - 1}], got {c}")
        return self.point0 + 1 + int(c)

    def is_contact(self, ids):
        return (ids >= self.point0) & (ids < self.point0 + self.n_contact)


class ByteTokenizer:
    """UTF-8 bytes as tokens (vocab 256 + 3 chat markers): the tiny test config's tokenizer, no download."""

    vocab_size = 259
    markers = {"<|im_start|>": 256, "<|im_end|>": 257, "<|endoftext|>": 258}

    def encode(self, text: str, add_special_tokens: bool = False) -> list[int]:
        out, i = [], 0
        while i < len(text):
            for m, t in self.markers.items():
                if text.startswith(m, i):
                    out.append(t)
                    i += len(m)
                    break
            else:
                out.extend(text[i].encode())
                i += 1
        return out

    def decode(self, ids: list[int]) -> str:
        inv = {t: m for m, t in self.markers.items()}
        parts, buf = [], bytearray()
        for t in ids:
            if t in inv:
                parts.append(buf.decode(errors="replace") + inv[t])
                buf = bytearray()
            elif t < 256:
                buf.append(t)
        return "".join(parts) + buf.decode(errors="replace")
