"""``karl bench grasps``: time to sample and physics-verify a grasp pool for a built-in object."""

from __future__ import annotations

import time
from typing import Any


def bench_grasps(name: str = "soda can", n: int = 200, seed: int = 0) -> dict[str, Any]:
    """Sample ``n`` antipodal candidates on ``name`` and verify them in MuJoCo (nothing saved)."""
    from karl.grasping import build_grasp_pool
    from karl.objects.registry import find_object

    entry = find_object(name)
    t0 = time.perf_counter()
    pool = build_grasp_pool(entry, n=n, seed=seed, save=False, refine_top=0)
    seconds = time.perf_counter() - t0
    return {
        "object": entry.name, "candidates": len(pool), "verified_held": int(pool.n_held),
        "seconds": seconds, "target_seconds": 60.0,
    }
