"""Grasps for one (object, hand): the one place that picks a candidate generator from the hand's
`HandSpec` and sends its candidates through the physics filter, spread over the object's parts.

- `spec.generator` (from `HandSpec.synthesis`) picks the generator: "dexopt" (the energy
  optimiser, `optimizer.DexOptimizer`, any multi-finger hand) or "antipodal" (`gripper.
  AntipodalSampler`, any parallel gripper). A new hand needs a `HandSpec` and nothing here.
- Parts: every candidate carries the object part it aims at (dexopt: the part under its contact
  points; antipodal: the part of the first contact). Candidates are tested round robin over the
  parts (best energy first within a part), so the kept grasps spread over them; testing goes on
  past k for a part that has no grasp yet (at most `part_tries` tests for it; later optimiser
rounds aim only at such parts), then the most
  covered part gives up its worst grasps so that exactly k are kept. The part a kept grasp holds
  is MEASURED (`held_part`: the part most of the hand's surface points within CONTACT_EPS touch).
- The report says per part how many candidates aimed at it, were tested and kept, why a part a
  hand could hold got nothing (the physics failures, counted), and why a pair fell short of k.

Parameters (`params`, all optional; the build's run_shard passes its whole dict):
preset "fast" (default) | "legacy" (the v0 build: OptimConfig.legacy with `batch`, `steps`,
`max_rounds`, the mesh as surface). fast: `dex_batch` (0: `dex_batch(k, parts)`), `dex_steps` (100),
`dex_rounds` (3),
`device` (None: CUDA when present). Both: `panda_candidates_factor` (antipodal candidates per
requested grasp, 10), `max_tests_factor` (physics tests per requested grasp, 6), `part_tries` (6).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.metrics import CONTACT_EPS, object_query, posed_hand
from mg_env.protocols import failure_kind

# dex_mode "close": starts slid in and closed to contact, no gradient steps (`DexOptimizer.sample_closed`);
# "optimise": dex_steps of the energy optimiser (`DexOptimizer.run`, the fast preset before "close")
FAST = {"dex_batch": 0, "dex_steps": 100, "dex_rounds": 3, "dex_mode": "close"}  # dex_batch 0: auto, see dex_batch()
ANTIPODAL_CHUNK = 3  # antipodal candidates sampled per requested grasp at a time (measured acceptance 0.3-0.5)
DEFAULTS = {"preset": "fast", "panda_candidates_factor": 10, "max_tests_factor": 6, "part_tries": 6,
            "batch": 64, "steps": 300, "max_rounds": 2, **FAST}


@dataclass
class Candidate:
    grasp: Grasp
    part: int  # the part it aims at (-1: unknown)
    energy: float | None = None
    gated: bool = True  # passed the generator's own gates (dexopt: E_fc, E_dis, depth, E_spen)


@dataclass
class Generated:
    kept: list[tuple[Grasp, dict, float | None]]  # (grasp as tested, filter info, energy)
    n_candidates: int
    t_generate: float  # CPU s (process time) in the generator
    t_filter: float  # CPU s in the physics filter
    report: dict = field(default_factory=dict)


def held_part(asset, grasp: Grasp) -> int:
    """The part most of the hand's surface points within CONTACT_EPS of the object touch (-1: none)."""
    ph = posed_hand(grasp.spec, grasp.to_vector().astype(np.float64))
    q = object_query(asset)
    near = ph.points[q.signed_distance(ph.points) < CONTACT_EPS]
    if not len(near):
        return -1
    _, _, fid = q.closest(near)
    return int(np.bincount(q.face_parts[fid]).argmax())


def _kind(info: dict) -> str:
    return failure_kind(str(info.get("failure", ""))) or "failed"


def dex_batch(k: int, n_parts: int) -> int:
    """Hands per optimiser batch: about 4 candidates per requested grasp (measured acceptance of
    the best half of a batch: 0.4-0.8) and at least 4 per part, 16-64."""
    return int(np.clip(max(4 * k, 4 * n_parts), 16, 64))


def _dex_rounds(asset, spec, p, rng, extra, k):
    from .optimizer import DexOptimizer, OptimConfig, graspable_parts

    if p["preset"] == "legacy":
        cfg, rounds = OptimConfig.legacy(batch=p["batch"], steps=p["steps"]), p["max_rounds"]
    else:
        batch = p["dex_batch"] or dex_batch(k, len(graspable_parts(asset)))
        cfg, rounds = OptimConfig(batch=batch, steps=p["dex_steps"]), p["dex_rounds"]
    opt = DexOptimizer(spec, cfg, device=p.get("device"))
    q = object_query(asset)
    aim = yield graspable_parts(asset)
    if p["dex_mode"] not in ("close", "optimise"):
        raise ValueError(f"params['dex_mode'] must be 'close' or 'optimise', got {p['dex_mode']!r}")
    sample = opt.sample_closed if p["preset"] == "fast" and p["dex_mode"] == "close" else opt.run
    for _ in range(rounds):
        # later rounds aim only at the parts that still lack a grasp (sent in by generate)
        res = sample(asset, seed=int(rng.integers(2**31)), parts=aim or None)
        _, _, fid = q.closest(res["contact_points"].reshape(-1, 3))
        parts = q.face_parts[fid].reshape(res["contact_points"].shape[:2])
        out = []
        for i in np.flatnonzero(res["selected"]):
            # the part it started on while a contact touches it (the anchor keeps it near), else the contacts' part
            aim = int(res["parts"][i]) if res["parts"][i] in parts[i] else int(np.bincount(parts[i]).argmax())
            out.append(Candidate(Grasp.from_vector(spec.name, res["grasps"][i]), aim,
                                 float(res["energy"]["total"][i]), bool(res["gates"][i])))
        aim = yield out


def _antipodal_rounds(asset, spec, p, rng, extra, k, physics):
    """Candidates in chunks of ANTIPODAL_CHUNK x k, sampled only while the tests need more (up to
    panda_candidates_factor x k in all)."""
    import torch

    from .gripper import AntipodalSampler, no_candidate_reason
    from .optimizer import ObjectField

    legacy = p["preset"] == "legacy"
    sampler = AntipodalSampler(physics, hand=spec, surface="mesh" if legacy else "hulls", by_part=not legacy)
    field = sampler.field(asset)
    total, budget = 0, p["panda_candidates_factor"] * k
    chunk = budget if legacy else max(8, ANTIPODAL_CHUNK * k)
    stats = extra.setdefault("antipodal", {})
    gs = sampler.sample(asset, min(chunk, budget), rng, field=field)
    # holdable: parts with at least one pair the gripper can span (in the first chunk's rays)
    yield [asset.part_names.index(n) for n, s in sampler.stats.items() if s["pairs"] > 0]
    while True:
        for n, s in sampler.stats.items():
            acc = stats.setdefault(n, dict.fromkeys(s, 0))
            for key, v in s.items():
                acc[key] += v
        total += len(gs)
        yield [Candidate(g, int(part)) for g, part in zip(gs, sampler.last_parts)]
        if not gs or total >= budget:
            if total == 0:  # measured: what the rays found (the report's "no_candidates")
                extra["no_candidates"] = no_candidate_reason(stats, sampler.max_pair_width)
            return
        gs = sampler.sample(asset, min(chunk, budget - total), rng, field=field)


def _order(cands: list[Candidate]) -> list[Candidate]:
    """Round robin over parts; within a part gated first, then by energy."""
    by_part: dict[int, list[Candidate]] = {}
    for c in sorted(cands, key=lambda c: (not c.gated, c.energy if c.energy is not None else 0.0)):
        by_part.setdefault(c.part, []).append(c)
    out, queues = [], list(by_part.values())
    while any(queues):
        for qu in queues:
            if qu:
                out.append(qu.pop(0))
    return out


def generate(asset, hand, k: int, rng: np.random.Generator, filt, params: dict | None = None) -> Generated:
    """Up to k physics-accepted grasps of `hand` on `asset`, spread over its parts (see module doc).

    `filt` is the `PhysicsFilter` of this (hand, object): the judge; nothing else accepts a grasp."""
    spec = get_hand(hand)
    p = {**DEFAULTS, **(params or {})}
    if p["preset"] not in ("fast", "legacy"):
        raise ValueError(f"params['preset'] must be 'fast' or 'legacy', got {p['preset']!r}")
    gen_name = spec.generator
    t0 = time.process_time()
    extra: dict = {}
    rounds = _dex_rounds(asset, spec, p, rng, extra, k) if gen_name == "dexopt" else \
        _antipodal_rounds(asset, spec, p, rng, extra, k, filt.env.physics)
    holdable = next(rounds)
    t_gen, t_filter = time.process_time() - t0, 0.0
    names = list(asset.part_names)
    per = {n: {"holdable": i in holdable, "candidates": 0, "gated": 0, "tested": 0, "kept": 0, "failures": Counter()}
           for i, n in enumerate(names)}
    kept: list[tuple[Grasp, dict, float | None, int]] = []
    failures: Counter = Counter()
    max_tests = p["max_tests_factor"] * k
    n_cand, n_rounds, n_gated = 0, 0, 0

    def covered(part: int) -> bool:
        return part < 0 or part not in holdable or per[names[part]]["kept"] > 0 or \
            per[names[part]]["tested"] >= p["part_tries"]

    while True:
        t = time.process_time()
        todo = [i for i in holdable if not covered(i)] if len(kept) >= k else None
        try:
            cands = rounds.send(todo)
        except StopIteration:
            cands = None
        t_gen += time.process_time() - t
        if cands is None:
            break
        n_rounds += 1
        n_cand += len(cands)
        for c in cands:
            if c.part >= 0:
                per[names[c.part]]["candidates"] += 1
        t = time.process_time()
        for c in _order(cands):
            if filt.n_tested >= max_tests:
                break
            if len(kept) >= k and covered(c.part):
                if all(covered(i) for i in holdable):
                    break
                continue
            rec = per[names[c.part]] if c.part >= 0 else None
            if not filt.placeable(c.grasp):  # the env's initial-penetration rule: it would fail, untested
                n_gated += 1
                if rec is not None:
                    rec["gated"] += 1
                continue
            ok, g, info = filt.test(c.grasp)
            if rec is not None:
                rec["tested"] += 1
            if ok:
                part = held_part(asset, g)
                kept.append((g, info, c.energy, part))
                if part >= 0:
                    per[names[part]]["kept"] += 1
            else:
                failures[_kind(info)] += 1
                if rec is not None:
                    rec["failures"][_kind(info)] += 1
        t_filter += time.process_time() - t
        if (len(kept) >= k and all(covered(i) for i in holdable)) or filt.n_tested >= max_tests:
            break
    rounds.close()
    # exactly k: the most covered part gives up its last grasps
    while len(kept) > k:
        counts = Counter(e[3] for e in kept)
        worst = max(counts, key=lambda part: (counts[part], part))
        j = max(i for i, e in enumerate(kept) if e[3] == worst)
        per[names[worst]]["kept"] -= 1
        kept.pop(j)
    report = {"generator": gen_name, "preset": p["preset"], "rounds": n_rounds, "candidates": n_cand,
              "gated_penetration": n_gated, "tested": filt.n_tested, "kept": len(kept), "failures": dict(failures.most_common(6)), "parts": {}, **extra}
    for n, r in per.items():
        r = {**r, "failures": dict(r["failures"].most_common(3))}
        if r["kept"] == 0:
            r["reason"] = ("smaller than a grasp target" if not r["holdable"] else
                           "no candidate aimed at it" if r["candidates"] == 0 else
                           f"all {r['gated']} candidates past the initial-penetration rule" if r["gated"] and not r["tested"] else
                           f"none of {r['tested']} tested held" if r["tested"] else "no test budget left")
        report["parts"][n] = r
    if len(kept) < k:
        report["reason"] = (f"{len(kept)} of {k}: {filt.n_tested} physics tests of {n_cand} candidates "
                            f"({n_gated} past the initial-penetration rule, untested; budget {max_tests}); "
                            f"failures: {dict(failures.most_common(3))}")
    return Generated([e[:3] for e in kept], n_cand, t_gen, t_filter, report)
