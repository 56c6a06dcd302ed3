"""Pin the library's geometry: each primitive and procedural object's mesh and CoACD collision model,
computed once here and shipped in assets/geometry (mg_env.objects.pinned).

    python -m dataset_tools.pin_geometry [--objects ID ...] [--workers 2] [--force]

Resumable: an object whose file exists is skipped unless --force (each file is written atomically);
the index (assets/geometry/index.json: hash, size, pieces per object) is rewritten at the end. A
CoACD failure stops that object with the reason (no silent convex hull). Re-pinning changes the
geometry every dataset was judged with: rebuild or re-judge datasets after it.
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed

from mg_env.cli import int_at_least, run


def pin_one(object_id: str) -> dict:
    """Generate the object with this machine's code and CoACD, and write its pinned file."""
    from mg_env.objects import generated_asset
    from mg_env.objects.collision import COACD_PARAMS
    from mg_env.objects.pinned import pinned_path, write_pinned

    asset = generated_asset(object_id)
    hulls = asset.collision_hulls
    method = "primitive (the mesh is convex)" if asset.meta.get("source") != "procedural" else "coacd"
    meta = {"object_id": object_id, "collision": {"method": method,
                                                  **({"params": dict(COACD_PARAMS)} if method == "coacd" else {})},
            "generator": asset.meta.get("generator")}
    digest = write_pinned(object_id, asset.mesh, asset.face_parts, hulls, meta)
    return {"object_id": object_id, "geometry": digest, "bytes": pinned_path(object_id).stat().st_size,
            "faces": int(len(asset.mesh.faces)), "hulls": len(hulls)}


def write_index() -> dict:
    """Index every pinned file (its hash recomputed from the file, not trusted from a run)."""
    from mg_env.cache import atomic_write_json
    from mg_env.objects.pinned import INDEX, geometry_dir, geometry_hash, read_pinned

    index = {}
    for path in sorted(geometry_dir().glob("*.npz")):
        mesh, _, hulls, _ = read_pinned(path.stem)
        index[path.stem] = {"geometry": geometry_hash(mesh, hulls), "bytes": path.stat().st_size,
                            "faces": int(len(mesh.faces)), "hulls": len(hulls)}
    atomic_write_json(geometry_dir() / INDEX, index)
    return index


def main(argv: list[str] | None = None) -> int:
    from mg_env.objects import PRIMITIVES, _procedural_index, list_objects
    from mg_env.objects.pinned import pinned_path

    ap = argparse.ArgumentParser(prog="python -m dataset_tools.pin_geometry", description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", nargs="+", default=None, help="object ids (default: every primitive and procedural object)")
    ap.add_argument("--workers", type=int_at_least(1), default=1, help="processes (CoACD is single-threaded)")
    ap.add_argument("--force", action="store_true", help="re-pin objects that already have a pinned file")
    a = ap.parse_args(argv)
    library = [o for o in list_objects() if o in PRIMITIVES or _procedural_index(o)]
    wanted = a.objects or library
    unknown = sorted(set(wanted) - set(library))
    if unknown:
        raise ValueError(f"--objects: {unknown} are not primitive or procedural library objects")
    todo = [o for o in wanted if a.force or not pinned_path(o).exists()]
    from tqdm import tqdm

    failed = []
    with ProcessPoolExecutor(max_workers=a.workers) as ex:
        futures = {ex.submit(pin_one, o): o for o in todo}
        for f in tqdm(as_completed(futures), total=len(futures), desc="pinning", unit="object"):
            try:
                f.result()
            except Exception as e:  # one object's CoACD failure must not lose the others
                failed.append(futures[f])
                tqdm.write(f"{futures[f]}: {e}", file=sys.stderr)
    index = write_index()
    size = sum(v["bytes"] for v in index.values())
    print(json.dumps({"pinned": len(index), "new": len(todo) - len(failed), "failed": failed,
                      "megabytes": round(size / 2**20, 2)}))
    return 1 if failed else 0


def cli() -> None:
    raise SystemExit(run(main))


if __name__ == "__main__":
    cli()
