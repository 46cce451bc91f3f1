"""Reference ray casting in plain numpy: the oracles the device kernels are tested against."""

from __future__ import annotations

import numpy as np

from nightbake.core.bvh import BVH
from nightbake.tolerances import DET_EPS, TINY


def closest_hit_reference(bvh: BVH, triangles: np.ndarray, o: np.ndarray, d: np.ndarray,
                          tmax: float = np.inf) -> tuple[float, int]:
    """Plain-python BVH traversal of one ray (tests): (t, triangle index or -1); floor not included."""
    tri = np.asarray(triangles, np.float64)
    inv = 1.0 / np.where(np.abs(d) > TINY, d, TINY)
    best_t, best = tmax, -1
    stack = [0]
    while stack:
        k = stack.pop()
        t0 = (bvh.lo[k] - o) * inv
        t1 = (bvh.hi[k] - o) * inv
        tn = max(np.minimum(t0, t1).max(), 0.0)
        tf = min(np.maximum(t0, t1).min(), best_t)
        if tn > tf:
            continue
        if bvh.count[k] > 0:
            for slot in range(bvh.child[k], bvh.child[k] + bvh.count[k]):
                idx = bvh.order[slot]
                t = ray_triangle(o, d, tri[idx])
                if t is not None and t < best_t:
                    best_t, best = t, int(idx)
        else:
            stack += [bvh.child[k], bvh.child[k] + 1]
    return best_t, best


def ray_triangle(o: np.ndarray, d: np.ndarray, t: np.ndarray) -> float | None:
    """Möller–Trumbore for one ray and one (3, 3) triangle; t > 0 or None."""
    e1, e2 = t[1] - t[0], t[2] - t[0]
    p = np.cross(d, e2)
    det = e1 @ p
    if abs(det) < DET_EPS:
        return None
    s = o - t[0]
    u = (s @ p) / det
    q = np.cross(s, e1)
    v = (d @ q) / det
    tt = (e2 @ q) / det
    if u < 0 or v < 0 or u + v > 1 or tt <= 0:
        return None
    return float(tt)


def brute_force_hits(triangles: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest triangle for many rays by testing all triangles (tests): t (r,), index (r,) or -1."""
    tri = np.asarray(triangles, np.float64)
    o = np.asarray(o, np.float64)[:, None, :]
    d = np.asarray(d, np.float64)[:, None, :]
    e1, e2 = (tri[:, 1] - tri[:, 0])[None], (tri[:, 2] - tri[:, 0])[None]
    p = np.cross(d, e2)
    det = (e1 * p).sum(-1)
    ok = np.abs(det) > DET_EPS
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tri[None, :, 0]
    u = (s * p).sum(-1) * inv
    q = np.cross(s, e1)
    v = (d * q).sum(-1) * inv
    t = (e2 * q).sum(-1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(hit, t, np.inf)
    idx = t.argmin(axis=1)
    tbest = t[np.arange(len(t)), idx]
    return tbest, np.where(np.isfinite(tbest), idx, -1)
