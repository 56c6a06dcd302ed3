"""Run CoACD in a child process: `python -m mg_env.objects._coacd_worker IN.npz OUT.npz PARAMS_JSON`.

CoACD can abort the whole process on some inputs (a C++ assertion in its intersection test), so the
library never calls it in the caller's process. IN holds vertices/faces; OUT gets vertices/offsets.
"""
import json
import sys

import numpy as np


def main() -> None:
    src, dst, params = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    import coacd

    try:
        coacd.set_log_level("error")
    except Exception:
        pass
    with np.load(src) as z:
        mesh = coacd.Mesh(z["vertices"].astype(np.float64), z["faces"].astype(np.int32))
    parts = coacd.run_coacd(mesh, **params)
    hulls = [np.asarray(v, dtype=np.float32) for v, _f in parts if len(v) >= 4]
    offsets = np.cumsum([0] + [len(h) for h in hulls]).astype(np.int64)
    verts = np.vstack(hulls) if hulls else np.zeros((0, 3), np.float32)
    with open(dst, "wb") as f:
        np.savez(f, vertices=verts, offsets=offsets)


if __name__ == "__main__":
    main()
