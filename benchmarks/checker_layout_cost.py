"""What a shared (union) layout costs the MJX checker: build, first check (compile) and a
second check of 32 grasps for the first N test objects (1 per category) in one checker.

    python -m benchmarks.checker_layout_cost 1
    python -m benchmarks.checker_layout_cost 32

Prints the layout's geom count and MJX contact slots; the grasps are in empty air, so
every one runs the full protocol (it is a timing of the physics, not of outcomes).
"""
import sys
import time

import numpy as np

from hgd_jax import sim
from hgd_jax.objects.procedural import make_object, object_split


def main(n: int = 32, grasps: int = 32) -> dict:
    objs = [make_object(c, s) for c, s in object_split("test", 1, None)[:n]]
    t0 = time.perf_counter()
    ck = sim.make_checker(objs)
    out = {"objects": n, "geoms": int(ck.mj_models[0].ngeom), "contact_slots": int(ck.n_contacts),
           "build_s": time.perf_counter() - t0}
    poses = np.tile(np.eye(4), (grasps, 1, 1))
    poses[:, 2, 3] = -0.3  # 0.3 m below the object: empty air
    for name in ("first_check_s", "second_check_s"):
        t0 = time.perf_counter()
        ck.check(np.zeros(grasps, np.int64), poses, chunk_size=grasps)
        out[name] = time.perf_counter() - t0
    print(" ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in out.items()), flush=True)
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 32)
