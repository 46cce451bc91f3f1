"""The buildings BVH on the OpenCL device: closest hits and shadow tests of ray batches against it."""

from __future__ import annotations

import numpy as np

from nightbake.core.bvh import BVH
from nightbake.device.contract import LANES, PRIM_FLOOR, PRIM_SKY
from nightbake.device.runtime import runtime
from nightbake.tolerances import FLOOR_EPS

# the hit codes and the floor's offset, for the callers that read hits
__all__ = ["BATCH", "FLOOR_EPS", "PRIM_FLOOR", "PRIM_SKY", "DeviceScene"]
BATCH = 1 << 20


class DeviceScene:
    """BVH nodes and triangles uploaded once; shared by compose and the photon tracer."""

    def __init__(self, tree: BVH | None, triangles: np.ndarray):
        self.rt = runtime()
        if tree is None:
            self.n_nodes = 0
            self.nodes = self.rt.to_device(np.zeros(28, np.float32))
            self.tris = self.rt.to_device(np.zeros(12, np.float32))
        else:
            nodes = tree.packed_nodes()
            self.n_nodes = len(nodes)
            self.nodes = self.rt.to_device(nodes)
            self.tris = self.rt.to_device(tree.packed_triangles(triangles))

    def closest_hits(self, origin: np.ndarray, direction: np.ndarray, tmax: np.ndarray | float = np.inf,
                     coherent: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest hits of (n, 3) rays (local metres): t (n,), prim (n,) int32, u (n,), v (n,).

        ``prim`` is the original triangle index, ``PRIM_FLOOR`` for the floor z = 0 or
        ``PRIM_SKY`` when nothing is hit before ``tmax``. ``coherent`` rays (neighbours in the
        array travel alike: a camera's pixels in tiles) are traced LANES to a packet.
        """
        name, per = ("closest_hits16", LANES) if coherent else ("closest_hits", 1)
        out = self._run(name, per, origin, direction, tmax, (4,), np.float32)
        return out[:, 0], out[:, 1].view(np.int32), out[:, 2], out[:, 3]

    def occluded(self, origin: np.ndarray, direction: np.ndarray, tmax: np.ndarray | float) -> np.ndarray:
        """(n,) bool: whether a triangle lies on each segment origin + t · direction, 0 < t < tmax
        (shadow rays, coherent: LANES neighbours to a packet). The floor blocks nothing."""
        return self._run("any_hits16", LANES, origin, direction, tmax, (), np.uint8).astype(bool)

    def _run(self, name: str, per: int, origin, direction, tmax, shape: tuple, dtype) -> np.ndarray:
        n = len(origin)
        o4 = np.zeros((n, 4), np.float32)
        d4 = np.zeros((n, 4), np.float32)
        o4[:, :3], d4[:, :3] = origin, direction
        o4[:, 3] = np.broadcast_to(np.asarray(tmax, np.float32), (n,))
        out = np.empty((n, *shape), dtype)
        kernel = self.rt.kernel("raycast", name)
        for a in range(0, n, BATCH):
            b = min(n, a + BATCH)
            ob, db = self.rt.to_device(o4[a:b]), self.rt.to_device(d4[a:b])
            res = self.rt.empty((b - a, *shape), dtype)
            self.rt.launch(kernel, (-(-(b - a) // per),), self.nodes, self.tris, np.int32(self.n_nodes), ob, db,
                           np.int32(b - a), res)
            out[a:b] = self.rt.from_device(res, (b - a, *shape), dtype)
        return out
