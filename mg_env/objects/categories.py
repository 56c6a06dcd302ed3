"""Procedural object categories: small declarations over the shared part builders (parts.py).

Each `Category` names its parts (in label order), a documented effective density (kg/m^3, mass of
the real object divided by the volume of the *modelled* solid: vessels are modelled hollow, closed
containers such as bottles and kettles are modelled solid, so their density is low), parameter
ranges in metres (or degrees / ratios), and a `build(p)` that returns {part: mesh or [meshes]}
from a dict of sampled parameters. Geometry is built with the base on z=0 (upright objects) or
lying in the resting pose with the long axis along +x (tools); the generator centres it.

Instance `k` of category `c` draws its parameters from a numpy generator seeded by
sha256(f"{c}_{k:03d}"), so ids such as `mug_003` mean the same object on every machine.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import parts as P

INSTANCES_PER_CATEGORY = 25


@dataclass(frozen=True)
class Category:
    name: str
    parts: tuple[str, ...]
    density: float  # kg/m^3, effective (see module doc)
    material: str  # what the density stands for
    params: dict  # name -> (low, high), sampled uniformly
    build: Callable[[dict], dict]
    count: int = INSTANCES_PER_CATEGORY


# ----------------------------------------------------------------------------------------------
def _mug(p):
    r, h, w = p["r"], p["h"], p["wall"]
    outer = [(0, 0), (r * p["taper"], 0), (r, h)]
    r_at = lambda z: np.interp(z, [0, h], [r * p["taper"], r])  # noqa: E731
    z_lo, z_hi = h * (0.5 - p["hz"]), h * (0.5 + p["hz"])
    return {
        "body": P.lathe(P.shell_profile(outer, w, 0.007)),
        "handle": P.loop_handle(r_at(z_lo) - w / 2, r_at(z_hi) - w / 2, z_lo, z_hi, p["reach"], p["ht"], aspect=0.8),
    }


def _wine_glass(p):
    bt, sh, br, bh, w = 0.005, p["stem_h"], p["bowl_r"], p["bowl_h"], p["wall"]
    z0 = bt + sh
    s = np.linspace(0.08, 1.0, 10)
    r = np.where(s < 0.6, 1 - (1 - s / 0.6) ** 2, 1 - (1 - p["lip"]) * ((s - 0.6) / 0.4) ** 2) * br
    outer = [(0, z0)] + list(zip(np.maximum(r, p["stem_r"] * 1.6), z0 + bh * s))
    lip_r = r[-1]
    return {
        "rim": P.ring(lip_r - w / 2, w * 0.75, z=z0 + bh),
        "bowl": P.lathe(P.shell_profile(outer, w, bh * 0.12)),
        "stem": P.cylinder(p["stem_r"], sh + 0.004, center=(0, 0, bt + sh / 2)),
        "base": P.lathe([(0, 0), (p["base_r"], 0), (p["base_r"], 0.0015), (p["stem_r"] * 2.5, bt), (0, bt)]),
    }


def _bottle(p):
    r, hb, sh, nr = p["r"], p["h"], p["shoulder"], p["neck_r"]
    s = np.linspace(0, 1, 7)
    shoulder = [(nr * 0.9 + (r - nr * 0.9) * np.cos(t * np.pi / 2), hb + sh * t) for t in s]
    top = hb + sh + p["neck_h"]
    return {
        "body": P.lathe([(0, 0), (r * 0.92, 0), (r, 0.006)] + shoulder + [(0, hb + sh)]),
        "neck": P.lathe([(0, hb + sh - 0.006), (nr, hb + sh - 0.006), (nr, top), (0, top)]),
        "cap": P.cylinder(nr * 1.2, p["cap_h"], center=(0, 0, top - p["cap_h"] * 0.2)),
    }


def _hammer(p):
    L, hs, hl = p["handle_l"], p["head_s"], p["head_l"]
    return {
        "handle": P.tube([(0, 0, 0), (L / 2, 0, 0), (L, 0, 0)], p["handle_r"], aspect=0.75),
        "head": [
            P.box((hs, hl, hs), center=(L - hs * 0.35, 0, 0)),
            P.cylinder(hs * 0.42, hl * 0.15, center=(L - hs * 0.35, hl / 2 + hl * 0.07, 0), axis="y"),
        ],
    }


def _knife(p):
    L, hw, hl = p["blade_l"], p["blade_w"] / 2, p["handle_l"]
    x = np.linspace(0.0, L, 8)
    edge = -hw + (hw + hw * 0.55) * (x / L) ** 2.5  # edge curves up to the tip near the spine
    blade = [(-0.006, hw), (L * 0.8, hw), (L, hw * 0.55)] + list(zip(x, edge)) + [(-0.006, -hw)]
    return {
        "handle": P.tube([(-hl, 0, 0), (-hl / 2, 0, 0), (0.006, 0, 0)], p["handle_w"] / 2,
                         aspect=p["handle_t"] / p["handle_w"]),
        "blade": P.prism(blade, p["blade_t"]),
    }


def _screwdriver(p):
    L, r, sl, sr = p["handle_l"], p["handle_r"], p["shaft_l"], p["shaft_r"]
    prof = [(0, 0), (r * 0.8, 0), (r, 0.012), (r, L * 0.72), (r * 0.8, L * 0.9), (r * 0.45, L), (0, L)]
    return {
        "handle": P.placed(P.lathe(prof, sections=24), rot=("y", 90)),
        "shaft": P.cylinder(sr, sl + 0.01, center=(L + sl / 2 - 0.005, 0, 0), axis="x", sections=16),
        "tip": P.box((0.01, sr * 2.4, sr * 0.7), center=(L + sl + 0.003, 0, 0)),
    }


def _bowl(p):
    r, h, w, fr = p["r"], p["h"], p["wall"], p["r"] * p["foot"]
    t = np.linspace(0, 1, 10)[1:]
    outer = [(0, 0), (fr, 0), (fr, 0.005)] + list(zip(fr + (r - fr) * np.sin(t * np.pi / 2),
                                                      0.005 + (h - 0.005) * (1 - np.cos(t * np.pi / 2))))
    return {
        "rim": P.ring(r - w / 2, w * 0.75, z=h),
        "body": P.lathe(P.shell_profile(outer, w, 0.006)),
    }


def _frying_pan(p):
    r, h, w = p["r"], p["h"], p["wall"]
    rb = r * 0.8
    zh = h * 0.65
    x0 = np.interp(zh, [0, h], [rb, r]) - w * 0.8
    a = np.radians(p["tilt"])
    d = np.array([np.cos(a), 0, np.sin(a)])
    start = np.array([x0, 0, zh])
    return {
        "pan": P.lathe(P.shell_profile([(0, 0), (rb, 0), (r, h)], w, 0.005)),
        "handle": P.tube([start, start + d * p["handle_l"] / 2, start + d * p["handle_l"]], p["handle_r"], aspect=0.55),
    }


def _spray_bottle(p):
    r, h, nr, hz = p["r"], p["h"], p["neck_r"], p["head_h"]
    zb = h + 0.02  # underside of the sprayer head
    x_back, x_front = -nr - 0.006, r + 0.02
    tl = p["trigger_l"]
    return {
        "body": P.lathe([(0, 0), (r * 0.95, 0), (r, 0.006), (r, h), (r * 0.6, h + 0.012), (nr, h + 0.016),
                         (nr, zb + 0.005), (0, zb + 0.005)]),
        "head": P.box((x_front - x_back, 0.026, hz), center=((x_front + x_back) / 2, 0, zb + hz / 2)),
        "nozzle": P.cylinder(p["nozzle_r"], p["nozzle_l"] + 0.004,
                             center=(x_front + p["nozzle_l"] / 2 - 0.002, 0, zb + hz * 0.65), axis="x", sections=16),
        "trigger": P.placed(P.prism([(r + 0.004, zb + 0.003), (r + 0.016, zb + 0.003), (r + 0.014, zb - tl),
                                     (r + 0.006, zb - tl)], 0.012), rot=("x", 90)),
    }


def _kettle(p):
    r, h, lr = p["r"], p["h"], p["r"] * p["lid"]
    outer_r, outer_z = [r * 0.85, r, r * 0.96, lr * 1.1], [0, h * 0.3, h * 0.75, h]
    r_at = lambda z: np.interp(z, outer_z, outer_r)  # noqa: E731
    z_lo, z_hi = h * 0.3, h * 0.8
    kr = p["knob_r"]
    spout = P.bezier((r_at(h * 0.3) - 0.01, 0, h * 0.3), (r * 1.3, 0, h * 0.35), (r * 1.45, 0, h * p["spout_z"]))
    return {
        "body": P.lathe([(0, 0)] + list(zip(outer_r, outer_z)) + [(0, h)]),
        "lid": P.lathe([(0, h - 0.004), (lr, h - 0.004), (lr, h + 0.004), (lr * 0.6, h + 0.012),
                        (kr, h + 0.013), (kr, h + 0.028), (0, h + 0.028)]),
        "spout": P.tube(spout, np.linspace(p["spout_r"], p["spout_r"] * 0.55, len(spout))),
        "handle": P.loop_handle(r_at(z_lo) - 0.006, r_at(z_hi) - 0.006, z_lo, z_hi, p["reach"], p["ht"], side=-1.0),
    }


def _flashlight(p):
    br, bh, hr, hh = p["r"], p["h"], p["r"] * p["head"], p["head_h"]
    return {
        "barrel": P.lathe([(0, 0), (br * 0.9, 0), (br, 0.004), (br, bh), (0, bh)], sections=32),
        "head": P.lathe([(0, bh - 0.006), (br * 0.98, bh - 0.006), (hr, bh + hh * 0.75), (hr, bh + hh),
                         (0, bh + hh)], sections=32),
        "switch": P.box((0.006, 0.01, 0.016), center=(br, 0, bh * 0.8)),
    }


def _carton(p):
    w, d, h, lh, o = p["w"], p["d"], p["h"], p["lid_h"], p["overhang"]
    return {
        "body": P.box((w, d, h), center=(0, 0, h / 2)),
        "lid": P.box((w + 2 * o, d + 2 * o, lh), center=(0, 0, h - lh / 2 + 0.002)),
    }


def _can(p):
    r, h = p["r"], p["h"]
    return {
        "body": P.lathe([(0, 0), (r * 0.8, 0), (r, 0.01), (r, h - 0.012), (r * 0.84, h - 0.003), (0, h - 0.003)]),
        "lid": [P.ring(r * 0.84, 0.0016, z=h - 0.0016), P.cylinder(r * 0.84, 0.003, center=(0, 0, h - 0.003))],
        "tab": P.box((0.02, 0.012, 0.002), center=(r * 0.3, 0, h - 0.0005)),
    }


CATEGORIES: dict[str, Category] = {c.name: c for c in [
    Category("mug", ("body", "handle"), 2000.0, "glazed ceramic (hollow shell)",
             {"r": (0.035, 0.048), "h": (0.08, 0.115), "wall": (0.004, 0.006), "taper": (0.9, 1.0),
              "hz": (0.25, 0.33), "reach": (0.022, 0.032), "ht": (0.005, 0.0075)}, _mug),
    Category("wine_glass", ("rim", "bowl", "stem", "base"), 2500.0, "soda-lime glass (hollow bowl)",
             {"bowl_r": (0.03, 0.045), "bowl_h": (0.06, 0.09), "lip": (0.75, 0.95), "wall": (0.0025, 0.0035),
              "stem_h": (0.05, 0.09), "stem_r": (0.003, 0.005), "base_r": (0.028, 0.04)}, _wine_glass),
    Category("bottle", ("body", "neck", "cap"), 900.0, "PET/glass bottle with liquid, modelled solid",
             {"r": (0.025, 0.04), "h": (0.1, 0.17), "shoulder": (0.02, 0.04), "neck_r": (0.01, 0.014),
              "neck_h": (0.02, 0.04), "cap_h": (0.012, 0.02)}, _bottle),
    Category("hammer", ("handle", "head"), 2500.0, "steel head + wooden handle, averaged",
             {"handle_l": (0.2, 0.26), "handle_r": (0.011, 0.015), "head_l": (0.09, 0.13),
              "head_s": (0.022, 0.03)}, _hammer),
    Category("knife", ("handle", "blade"), 2500.0, "steel blade + polymer handle, averaged",
             {"handle_l": (0.09, 0.12), "handle_w": (0.018, 0.024), "handle_t": (0.012, 0.016),
              "blade_l": (0.1, 0.18), "blade_w": (0.022, 0.04), "blade_t": (0.0015, 0.0025)}, _knife),
    Category("screwdriver", ("handle", "shaft", "tip"), 1500.0, "polymer handle + steel shaft, averaged",
             {"handle_l": (0.08, 0.12), "handle_r": (0.012, 0.017), "shaft_l": (0.06, 0.14),
              "shaft_r": (0.0025, 0.004)}, _screwdriver),
    Category("bowl", ("rim", "body"), 2000.0, "ceramic (hollow shell)",
             {"r": (0.055, 0.085), "h": (0.04, 0.07), "wall": (0.004, 0.006), "foot": (0.4, 0.55)}, _bowl),
    Category("frying_pan", ("pan", "handle"), 2700.0, "aluminium (hollow pan, solid handle)",
             {"r": (0.06, 0.085), "h": (0.025, 0.04), "wall": (0.003, 0.005), "handle_l": (0.09, 0.13),
              "handle_r": (0.008, 0.011), "tilt": (5.0, 15.0)}, _frying_pan),
    Category("spray_bottle", ("body", "head", "nozzle", "trigger"), 600.0, "HDPE bottle half full, modelled solid",
             {"r": (0.028, 0.04), "h": (0.11, 0.16), "neck_r": (0.011, 0.014), "head_h": (0.028, 0.038),
              "nozzle_r": (0.004, 0.006), "nozzle_l": (0.008, 0.014), "trigger_l": (0.02, 0.03)}, _spray_bottle),
    Category("kettle", ("body", "lid", "spout", "handle"), 350.0, "empty steel kettle, modelled solid",
             {"r": (0.06, 0.08), "h": (0.1, 0.14), "lid": (0.5, 0.65), "knob_r": (0.008, 0.012),
              "spout_r": (0.009, 0.013), "spout_z": (0.7, 0.85), "reach": (0.03, 0.045), "ht": (0.007, 0.01)},
             _kettle),
    Category("flashlight", ("barrel", "head", "switch"), 1300.0, "aluminium tube with batteries, modelled solid",
             {"r": (0.012, 0.02), "h": (0.1, 0.17), "head": (1.25, 1.7), "head_h": (0.025, 0.045)}, _flashlight),
    Category("carton", ("body", "lid"), 250.0, "cardboard box with light contents, modelled solid",
             {"w": (0.05, 0.14), "d": (0.04, 0.1), "h": (0.03, 0.14), "lid_h": (0.008, 0.015),
              "overhang": (0.002, 0.004)}, _carton),
    Category("can", ("body", "lid", "tab"), 1000.0, "full aluminium drink can, modelled solid",
             {"r": (0.026, 0.034), "h": (0.08, 0.13)}, _can),
]}


def sample_params(category: Category, index: int) -> dict:
    """Parameters of instance `index`: uniform in the ranges, seeded by the object id (stable everywhere)."""
    import hashlib

    seed = int.from_bytes(hashlib.sha256(f"{category.name}_{index:03d}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in sorted(category.params.items())}
