"""Object library: `load_asset(object_id)`, `list_objects(...)`, `list_categories()`, `split_of(id)`.

Three sources, all with the same `Asset` treatment:
* primitives (primitives.py): cube_4cm, cube_6cm, cylinder_6x12cm, sphere_6cm (all in "train");
* procedural categories (categories.py): `<category>_<NNN>`, e.g. `mug_003`;
primitives and procedural objects load their pinned mesh and collision model (pinned.py, shipped in
assets/geometry), so that every machine judges the same geometry;
* the user library (library.py): meshes imported with `python -m dataset_tools.import_mesh`;
* the real set (real.py): household objects of the LIBERO-PRO asset packages, `real_<name>`, read from
  `real_dir()` where `python -m dataset_tools.real_objects` (scripts/setup.sh) derived them from the installed
  packages; listed with `list_objects(source="real")` or `source="all"`.

Importing this package builds no mesh; `list_objects()` only formats ids and reads the small
meta.json files of the user library.
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

from .asset import DEFAULT_DENSITY, Asset, PointCloud, N_POINTS
from .categories import CATEGORIES
from .primitives import PRIMITIVES, primitive_asset

HULLS_FILE = "hulls.npz"  # an imported object's collision model, in its library entry
SPLITS = ("train", "val", "test")
# list_objects(source=...): None keeps what list_objects() has always listed (primitives, procedural, the user
# library); "real" (real.py) is listed only when asked for, so that no default draw needs its package.
SOURCES = ("procedural", "imported", "real", "all")
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)


def _h(object_id: str) -> int:
    return int.from_bytes(hashlib.sha256(object_id.encode()).digest()[:8], "big")


@lru_cache(maxsize=1)
def _procedural() -> tuple[dict[str, str], dict[str, str]]:
    """({id: category}, {id: split}) of all procedural objects (cheap: string formatting + sha256)."""
    cats, splits = {}, {}
    for name, cat in CATEGORIES.items():
        ids = [f"{name}_{i:03d}" for i in range(cat.count)]
        cats.update(dict.fromkeys(ids, name))
        # stratified by category: every category has train, val and test objects
        ranked = sorted(ids, key=_h)
        n_train = round(SPLIT_FRACTIONS[0] * len(ids))
        n_val = round(SPLIT_FRACTIONS[1] * len(ids))
        for k, oid in enumerate(ranked):
            splits[oid] = "train" if k < n_train else "val" if k < n_train + n_val else "test"
    return cats, splits


def _hash_split(object_id: str) -> str:
    u = (_h(object_id) % 10_000) / 10_000
    return "train" if u < SPLIT_FRACTIONS[0] else "val" if u < SPLIT_FRACTIONS[0] + SPLIT_FRACTIONS[1] else "test"


def _library() -> dict[str, dict]:
    from .library import library_metas

    return library_metas()


def split_of(object_id: str) -> str:
    """"train", "val" or "test". Procedural objects: 80/10/10 within each category by hash rank of the
    id; imported objects: by hash of the id alone (stable whatever else is imported); primitives: train."""
    if object_id in PRIMITIVES:
        return "train"
    from .real import real_splits

    if object_id in real_splits():
        return real_splits()[object_id]
    cats, splits = _procedural()
    if object_id in splits:
        return splits[object_id]
    return _hash_split(object_id)


def source_of(object_id: str) -> str:
    """"procedural" (primitives and procedural categories), "real" (real.py) or "imported" (anything else:
    the user library), as `list_objects(source=...)` groups them."""
    from .real import real_categories

    if object_id in PRIMITIVES or object_id in _procedural()[0]:
        return "procedural"
    return "real" if object_id in real_categories() else "imported"


def _all_categories(source: str | None = None) -> dict[str, str]:
    """{id: category} of a source (SOURCES; None: primitives, procedural and the user library)."""
    if source is not None and source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES} or None, got {source!r}")
    out = {}
    if source in (None, "procedural", "all"):
        out.update({oid: oid.split("_")[0] for oid in PRIMITIVES})
        out.update(_procedural()[0])
    if source in ("real", "all"):
        from .real import real_categories

        out.update(real_categories())
    if source in (None, "imported", "all"):
        for oid, meta in _library().items():
            out.setdefault(oid, meta.get("category", "unknown"))
    return out


def list_objects(split: str | None = None, category: str | None = None, source: str | None = None) -> list[str]:
    """Object ids, optionally filtered by split and category. `source`: "procedural" (primitives and
    procedural categories), "imported" (the user library), "real" (real.py), "all"; None (default): all
    but the real set, as before it existed."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    ids = _all_categories(source)
    return sorted(oid for oid, cat in ids.items()
                  if (category is None or cat == category) and (split is None or split_of(oid) == split))


def list_categories(source: str | None = None) -> list[str]:
    """Categories of a source's objects (primitives excluded; None: procedural and imported, as list_objects)."""
    cats = {c for oid, c in _all_categories(source).items() if oid not in PRIMITIVES}
    if source in (None, "procedural", "all"):
        cats.update(CATEGORIES)
    return sorted(cats)


def _procedural_index(object_id: str) -> tuple[str, int] | None:
    cat, _, idx = object_id.rpartition("_")
    if cat in CATEGORIES and idx.isdigit() and len(idx) == 3 and int(idx) < CATEGORIES[cat].count:
        return cat, int(idx)
    return None


def generated_asset(object_id: str) -> Asset:
    """A primitive or procedural object built by this machine's code (what pinning writes; what
    `load_asset` falls back to for an object that is not pinned)."""
    if object_id in PRIMITIVES:
        return primitive_asset(object_id)
    from .procedural import cached_generate, generator_key

    cat_name, index = _procedural_index(object_id)
    cat = CATEGORIES[cat_name]
    mesh, labels, params = cached_generate(cat_name, index)
    asset = Asset(object_id=object_id, category=cat_name, mesh=mesh, face_parts=labels,
                  part_names=list(cat.parts), density=cat.density,
                  meta={"source": "procedural", "params": params, "material": cat.material,
                        "generator": generator_key(), "split": split_of(object_id)})
    return _with_coacd(asset)


def _with_coacd(asset: Asset) -> Asset:
    """Hulls from the CoACD disk cache now if present, else lazily on first `collision_hulls`."""
    from .collision import coacd_hulls, hull_cache_path, load_cached_hulls, COACD_PARAMS

    asset.hull_loader = coacd_hulls
    asset.hulls = load_cached_hulls(hull_cache_path(asset.mesh))
    asset.meta.setdefault("collision", {"method": "coacd", "params": dict(COACD_PARAMS)})
    return asset


def _with_entry_hulls(asset: Asset, entry: Path) -> Asset:
    """An imported object keeps its collision model in its library entry (hulls.npz), computed by
    CoACD on first use: the entry, not the machine, then fixes the geometry its verdicts are made with."""
    from .collision import coacd_hulls, load_cached_hulls, save_hulls

    stored = load_cached_hulls(entry / HULLS_FILE)
    if stored is not None:
        asset.hulls, asset.hull_loader = stored, None
        return asset

    def compute_and_store(mesh):
        hulls = coacd_hulls(mesh)
        try:
            save_hulls(entry / HULLS_FILE, hulls)
        except OSError:  # a read-only library: the machine's hull cache still holds them
            pass
        return hulls

    if asset.hulls is None:
        asset.hull_loader = compute_and_store
    else:  # computed on this machine before the entry kept hulls: keep them with the entry now
        compute_and_store(asset.mesh)
    return asset


def _pinned(object_id: str, category: str, part_names: list[str], density: float, meta: dict) -> Asset | None:
    """The object from its shipped mesh and collision model (mg_env.objects.pinned), or None when
    it is not pinned."""
    from .pinned import read_pinned

    got = read_pinned(object_id)
    if got is None:
        return None
    mesh, labels, hulls, pin_meta = got
    meta = {**meta, "collision": {**pin_meta.get("collision", {}), "pinned": True}}
    return Asset(object_id=object_id, category=category, mesh=mesh, face_parts=labels, part_names=part_names,
                 density=density, hulls=hulls, meta=meta)


@lru_cache(maxsize=512)
def load_asset(object_id: str) -> Asset:
    """A library object: primitives and procedural objects from their pinned geometry (shipped in
    assets/geometry; generated, with CoACD hulls cached on this machine, only when not pinned),
    imported objects from the user library."""
    if object_id in PRIMITIVES:
        return _pinned(object_id, object_id.split("_")[0], ["body"], DEFAULT_DENSITY, {}) or primitive_asset(object_id)
    proc = _procedural_index(object_id)
    if proc is not None:
        from .procedural import sample_params

        cat_name, index = proc
        cat = CATEGORIES[cat_name]
        meta = {"source": "procedural", "params": sample_params(cat, index), "material": cat.material,
                "split": split_of(object_id)}
        return _pinned(object_id, cat_name, list(cat.parts), cat.density, meta) or generated_asset(object_id)
    from .real import BY_ID, load_real

    if object_id in BY_ID:
        return load_real(object_id)
    lib = _library()
    if object_id in lib:
        from .library import read_library_object

        meta = dict(lib[object_id])
        mesh, labels = read_library_object(meta)
        meta["split"] = split_of(object_id)
        asset = Asset(object_id=object_id, category=meta["category"], mesh=mesh, face_parts=labels,
                      part_names=list(meta["part_names"]), density=float(meta["density"]), meta=meta)
        return _with_entry_hulls(_with_coacd(asset), Path(meta["_dir"]))
    raise ValueError(f"unknown object {object_id!r}; see list_objects() ({len(list_objects())} objects)")


__all__ = ["Asset", "PointCloud", "N_POINTS", "CATEGORIES", "list_objects", "list_categories", "load_asset", "source_of",
           "split_of"]
