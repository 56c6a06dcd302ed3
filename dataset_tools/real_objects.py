"""Derive the real-object set (mg_env.objects.real) from the installed LIBERO-PRO asset packages.

    python -m dataset_tools.real_objects            # derive what is missing or stale, print the table
    python -m dataset_tools.real_objects --quiet    # the same, printing only what it derived (scripts/setup.sh)
    python -m dataset_tools.real_objects --pin      # ... and write assets/real_objects.json (digests, sizes, masses)
    python -m dataset_tools.real_objects --force    # derive every object again

Each object of `REAL_OBJECTS` is imported by `dataset_tools.import_mjcf` from its own package's XML into
`mg_env.objects.real.real_dir()`, the one folder `load_real` reads. Its entry records the package version
and `_code_key()` (the importing code and the table) it was made with; an entry whose record differs from
what is installed here is derived again, an up-to-date one is left alone, so a second run does nothing.
The deriving lives here, not in mg_env, because mg_env (the bottom of the house) imports no tool.
"""
from __future__ import annotations

import hashlib
import warnings
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Iterator

from mg_env.cli import Parser, UsageError, run
from mg_env.objects.real import (ASSETS, BY_ID, PACKAGE, PARTS, PIN_FILE, REAL_DENSITIES, REAL_OBJECTS,
                                 RealObject, RealObjectWarning, RealPackageMissing, entry_meta, load_real,
                                 package_distribution, real_dir, real_splits)

RECORD_KEYS = ("package_version", "code_key")  # what an entry records of how it was made (see is_current)


def xml_path(obj: RealObject) -> Path:
    """The object's XML inside its own installed package (never another part's copy)."""
    dist = package_distribution(obj)
    path = Path(dist.locate_file(f"{ASSETS}/{obj.xml}"))
    if not path.exists():
        raise RealPackageMissing(f"{obj.package} {dist.version} has no {ASSETS}/{obj.xml} (real object "
                                 f"{obj.object_id!r}); reinstall it: pip install --force-reinstall {obj.package}")
    return path


def import_scale(obj: RealObject, xml: Path) -> float:
    """The factor after the XML's own scale: file_unit / the XML's (uniform) mesh scale, or 1."""
    if obj.file_unit is None:
        return 1.0
    scales = {tuple(float(x) for x in m.get("scale", "1 1 1").split()) for m in ET.parse(xml).getroot().iter("mesh")}
    if len(scales) != 1 or len(set(next(iter(scales)))) != 1:
        raise ValueError(f"{obj.object_id}: file_unit needs one uniform mesh scale in {obj.xml}, found {sorted(scales)}")
    return obj.file_unit / next(iter(scales))[0]


@lru_cache(maxsize=1)
def _code_key() -> str:
    """Hash of what a derived object depends on besides the package: the importers, the assembly, this
    module, the table and densities (not real.py's bytes: a docstring edit there derives nothing again)."""
    import trimesh

    from mg_env.objects import procedural

    from . import import_mesh, import_mjcf

    h = hashlib.sha256()
    for file in (import_mesh.__file__, import_mjcf.__file__, procedural.__file__, __file__):
        h.update(Path(file).read_bytes())
    h.update(repr((REAL_OBJECTS, sorted(REAL_DENSITIES.items()))).encode())
    h.update(trimesh.__version__.encode())
    return h.hexdigest()[:16]


def _record(obj: RealObject) -> dict[str, str]:
    """What the entry derived here now would record (RealPackageMissing when its package is absent)."""
    return {"package_version": package_distribution(obj).version, "code_key": _code_key()}


def is_current(obj: RealObject) -> bool:
    """Whether real_dir() holds the object derived from the installed package version with this code."""
    meta = entry_meta(obj.object_id)
    return meta is not None and all(meta.get(k) == v for k, v in _record(obj).items())


@contextmanager
def _waiting_lock(path: Path) -> Iterator[None]:
    """fcntl lock on `path` for the body, waiting for another holder (released by the OS on kill -9)."""
    import fcntl

    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def derive(obj: RealObject, *, force: bool = False) -> dict:
    """Import the object from its package into real_dir() unless an up-to-date entry is there (`force`:
    import it again); returns the entry's meta."""
    from mg_env.objects import CATEGORIES

    from .import_mesh import MeshImportWarning
    from .import_mjcf import import_mjcf

    if not force and is_current(obj):
        return entry_meta(obj.object_id)
    root = real_dir()
    root.mkdir(parents=True, exist_ok=True)
    with _waiting_lock(root / f".{obj.object_id}.lock"):  # a second process waits, then finds the entry made
        if force or not is_current(obj):
            xml = xml_path(obj)
            density, why = (None, None) if obj.category in CATEGORIES else REAL_DENSITIES[obj.category]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", MeshImportWarning)  # recorded in the entry's repairs
                import_mjcf(xml, obj.category, object_id=obj.object_id, library=root, scale=import_scale(obj, xml),
                            density=density,
                            density_source=None if why is None else f"real set: {obj.category} ({why})",
                            overwrite=True, allow_pieces=obj.allow_pieces,
                            extra_meta={"source": "real", "package": obj.package, "xml": obj.xml,
                                        "source_name": obj.source, "source_path": f"{ASSETS}/{obj.xml}",
                                        **_record(obj)})
    return entry_meta(obj.object_id)


def derive_all(ids: list[str] | None = None, *, force: bool = False) -> list[str]:
    """Derive the objects `ids` (default all) that are missing or stale (`force`: all of them); the ids derived."""
    todo = [BY_ID[i] for i in (ids or BY_ID) if force or not is_current(BY_ID[i])]
    for obj in todo:
        derive(obj, force=force)
    return [o.object_id for o in todo]


def row(asset) -> dict:
    """What is pinned per object."""
    return {"geometry": asset.geometry, "category": asset.category, "split": real_splits()[asset.object_id],
            "size_cm": [round(100 * float(x), 2) for x in asset.extents], "mass_g": round(1000 * asset.mass, 1),
            "parts": list(asset.part_names), "hulls": len(asset.collision_hulls), "faces": int(len(asset.mesh.faces)),
            "package": BY_ID[asset.object_id].package, "xml": BY_ID[asset.object_id].xml}


def table_text(rows: dict[str, dict]) -> str:
    lines = [f"{'id':26s} {'category':11s} {'split':5s} {'size cm (x y z)':>20s} {'mass g':>8s} parts hulls"]
    for oid, r in rows.items():
        size = " x ".join(f"{x:.1f}" for x in r["size_cm"])
        lines.append(f"{oid:26s} {r['category']:11s} {r['split']:5s} {size:>20s} {r['mass_g']:8.1f} "
                     f"{len(r['parts']):5d} {r['hulls']:5d}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from importlib.metadata import version

    from mg_env.cache import atomic_write_json
    from mg_env.paths import asset_path

    ap = Parser(prog="python -m dataset_tools.real_objects", description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", nargs="+", default=None, help="ids to derive and print (default: all)")
    ap.add_argument("--force", action="store_true", help="derive again even where an up-to-date entry is there")
    ap.add_argument("--pin", action="store_true", help=f"write assets/{PIN_FILE} from the objects derived here")
    ap.add_argument("--quiet", action="store_true", help="print only what was derived (nothing when up to date)")
    a = ap.parse_args(argv)
    ids = a.objects or list(BY_ID)
    unknown = [o for o in ids if o not in BY_ID]
    if unknown:
        raise UsageError(f"--objects: unknown real object(s) {unknown}; known: {', '.join(BY_ID)}")
    if a.pin and a.objects:
        raise UsageError("--pin writes every object: leave out --objects")
    if a.pin and a.quiet:
        raise UsageError("--pin prints the table it writes: leave out --quiet")
    done = derive_all(ids, force=a.force)
    if done or not a.quiet:
        print(f"derived {len(done)} of {len(ids)} real objects into {real_dir()}"
              + ("" if done else " (all up to date)"))
    if a.quiet:
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RealObjectWarning)  # pinning replaces what is pinned
        rows = {oid: row(load_real(oid)) for oid in ids}
    print(table_text(rows))
    if a.pin:
        atomic_write_json(asset_path(PIN_FILE), {
            "about": "real objects derived from the LIBERO-PRO asset packages (mg_env.objects.real): pinned geometry "
                     "digest (Asset.geometry), size and mass per object; python -m dataset_tools.real_objects --pin",
            "packages": {PACKAGE.format(part=p): version(PACKAGE.format(part=p)) for p in PARTS},
            "objects": rows})
        print(f"wrote assets/{PIN_FILE} ({len(rows)} objects)")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
