"""Bounding volume hierarchy over the building triangles, built with vectorised numpy.

The build is top down and breadth first: each node's triangles are binned by
centroid and split where the surface area heuristic says (:func:`build`). Each
level of the tree is one vectorised step over 4-byte triangle indices, so a
million triangles build in a few seconds and some 120 bytes each. The kernels
traverse a 4-wide collapse of it (:func:`widen`, see ``kernels/nightbake.h``):
one node visit tests four boxes at once, the shape incoherent photon rays on a
CPU like best. Compose and the tracer share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nightbake.device.contract import BVH_DEPTH, LEAF_BITS

LEAF_SIZE = 4     # at most 2^LEAF_BITS - 1
SAH_BINS = 16     # centroid slabs the surface area heuristic weighs per node
FAR = 1e30        # where empty 4-wide slots put their (point) boxes
NODES_AT_ONCE = 4096  # nodes whose slabs are weighed at once: (nodes, bins, 3) arrays stay small


@dataclass(frozen=True)
class BVH:
    lo: np.ndarray      # (m, 3) float32 node box minima
    hi: np.ndarray      # (m, 3) float32 node box maxima
    child: np.ndarray   # (m,) int32: left child (inner) or first triangle (leaf)
    count: np.ndarray   # (m,) int32: triangles in a leaf, 0 for inner nodes
    order: np.ndarray   # (n,) int32: BVH triangle slot → original triangle index
    depth: int

    @property
    def n_nodes(self) -> int:
        return len(self.child)

    def packed_nodes(self) -> np.ndarray:
        """The 4-wide layout the kernels traverse: (m4, 7, 4) float32 (see :func:`widen`)."""
        return widen(self)

    def packed_triangles(self, triangles: np.ndarray) -> np.ndarray:
        """(n, 12) float32 in BVH order: v0, as_float(original id), e1, 0, e2, 0."""
        t = np.asarray(triangles, np.float32)[self.order]
        out = np.zeros((len(t), 12), np.float32)
        out[:, 0:3] = t[:, 0]
        out[:, 3] = self.order.astype(np.int32).view(np.float32)
        out[:, 4:7] = t[:, 1] - t[:, 0]
        out[:, 8:11] = t[:, 2] - t[:, 0]
        return out


def widen(tree: BVH) -> np.ndarray:
    """Collapse the binary tree into a 4-wide one for SIMD box tests: (m4, 7, 4) float32.

    Node k holds its up-to-four children as structure of arrays: rows 0-2 the box
    minima (x, y, z of the four children), rows 3-5 the maxima, row 6 the children as
    int32 bits: an inner child's node index, or -1 - (first << LEAF_BITS | count) for a leaf.
    Empty slots hold a point box far away (never hit). Each wide node takes the grandchildren
    of a binary inner node (the children themselves where they are leaves).
    """
    is_leaf = tree.count > 0

    def code(b: np.ndarray) -> np.ndarray:
        return np.where(is_leaf[b], -1 - ((tree.child[b].astype(np.int64) << LEAF_BITS) | tree.count[b]), 0)

    if is_leaf[0]:  # a single leaf: one wide node with one slot
        out = np.full((1, 7, 4), FAR, np.float32)
        out[0, :3, 0], out[0, 3:6, 0] = tree.lo[0], tree.hi[0]
        out[0, 6, 0] = np.array([code(np.array([0]))[0]], np.int32).view(np.float32)[0]
        return out
    level = np.array([0])
    rows = []
    total = 1
    wide_of_arr = np.full(tree.n_nodes, -1, np.int64)  # binary inner node → wide node index
    wide_of_arr[0] = 0
    while len(level):
        left = tree.child[level]
        slots = np.full((len(level), 4), -1, np.int64)
        for side, kid in ((0, left), (1, left + 1)):
            inner = ~is_leaf[kid]
            slots[:, 2 * side] = np.where(inner, tree.child[kid], kid)
            slots[:, 2 * side + 1] = np.where(inner, tree.child[kid] + 1, -1)
        flat = slots.ravel()
        used = flat >= 0
        new_inner = used & ~is_leaf[np.maximum(flat, 0)]
        wide_of_arr[flat[new_inner]] = total + np.arange(new_inner.sum())
        total += int(new_inner.sum())
        rows.append((level, slots))
        level = flat[new_inner]
    out = np.full((total, 7, 4), FAR, np.float32)
    child = np.zeros((total, 4), np.int64)
    for level, slots in rows:
        w = wide_of_arr[level]
        for j in range(4):
            b = slots[:, j]
            ok = b >= 0
            bb = b[ok]
            out[w[ok], 0:3, j] = tree.lo[bb]
            out[w[ok], 3:6, j] = tree.hi[bb]
            child[w[ok], j] = np.where(is_leaf[bb], code(bb), wide_of_arr[bb])
    out[:, 6, :] = child.astype(np.int32).view(np.float32)
    return out


def _surface(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Half the surface area of boxes (..., 3); 0 for empty (inverted) boxes."""
    d = np.maximum(hi - lo, 0.0)
    return d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]


def build(triangles: np.ndarray, leaf_size: int = LEAF_SIZE, bins: int = SAH_BINS) -> BVH:
    """Build a BVH over (n, 3, 3) triangles (n ≥ 1) by the surface area heuristic, binned.

    Top down and breadth first, every level one vectorised step over all its nodes: each node's
    triangles are binned by centroid along the longest axis of their centroid box into ``bins``
    slabs, and the node is split at the slab boundary of least expected cost (area × triangles on
    either side); a node becomes a leaf when it holds ``leaf_size`` triangles or fewer. The children
    of a node are adjacent in the node arrays.
    """
    if not 1 <= leaf_size < 1 << LEAF_BITS:
        raise ValueError(f"leaf_size {leaf_size}: a leaf holds 1 to {(1 << LEAF_BITS) - 1} triangles")
    tri = np.asarray(triangles)  # not copied to float64: min and max are exact, the mean sums in float64
    n = len(tri)
    # each triangle's bounds (float32, rounded outward, so every box built from them holds its
    # triangles) and centroid; they stay in place: a level moves the 4-byte indices ``idx`` of its
    # inner nodes' triangles, node after node, not the records (a city has 10⁶ triangles)
    rec = np.empty((n, 9), np.float32)
    rec[:, 0:3] = np.nextafter(tri.min(axis=1).astype(np.float32), np.float32(-np.inf))
    rec[:, 3:6] = np.nextafter(tri.max(axis=1).astype(np.float32), np.float32(np.inf))
    rec[:, 6:9] = tri.mean(axis=1, dtype=np.float64)
    idx = np.arange(n, dtype=np.int32)
    order = np.empty(n, np.int32)  # BVH triangle slot → triangle
    child = np.zeros(max(2 * n - 1, 1), np.int32)
    count = np.zeros(max(2 * n - 1, 1), np.int32)
    key_type = np.int32 if n * bins < 2**31 else np.int64
    # nodes of the current level: first slot, size, node index
    lv_start, lv_size, lv_node = np.array([0]), np.array([n]), np.array([0])
    levels = [0]  # first node of each level: breadth first, a level's nodes are contiguous
    total = 1
    while len(lv_start):
        leaf = lv_size <= leaf_size
        child[lv_node[leaf]], count[lv_node[leaf]] = lv_start[leaf], lv_size[leaf]
        row0 = np.concatenate([[0], np.cumsum(lv_size)[:-1]])  # each node's first row in ``idx``
        if leaf.any():  # leaves leave the level for their final slots
            rows = np.repeat(row0[leaf], lv_size[leaf]) + _ranks(lv_size[leaf])
            order[np.repeat(lv_start[leaf], lv_size[leaf]) + _ranks(lv_size[leaf])] = idx[rows]
            idx = idx[np.repeat(~leaf, lv_size)]
        inner = ~leaf
        if not inner.any():
            break
        s, m, node = lv_start[inner], lv_size[inner], lv_node[inner]
        k = len(m)
        first = np.concatenate([[0], np.cumsum(m)[:-1]])
        seg = np.repeat(np.arange(k, dtype=np.int32), m)
        cmin, ext = np.empty((k, 3), np.float32), np.empty((k, 3), np.float32)
        for j in range(3):  # the centroids' box of each node, an axis at a time
            cj = rec[idx, 6 + j]
            cmin[:, j] = np.minimum.reduceat(cj, first)
            ext[:, j] = np.maximum.reduceat(cj, first) - cmin[:, j]
        axis = np.argmax(ext, axis=1)
        span = ext[np.arange(k), axis]
        ca = rec[idx, 6 + axis[seg]]
        with np.errstate(invalid="ignore", divide="ignore"):
            b = np.where(span[seg] > 0, (ca - cmin[np.arange(k), axis][seg]) / span[seg] * np.float32(bins), 0.0)
        del ca
        b = np.clip(b.astype(np.int64), 0, bins - 1)
        # sort each node's triangles by slab: the slabs' counts and bounds, and any split, follow
        key = seg.astype(key_type) * bins + b.astype(key_type)
        del seg, b
        perm = np.argsort(key, kind="stable")
        idx, key = idx[perm], key[perm]
        del perm
        heads = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
        n_left = np.empty(k, np.int64)
        cut = np.searchsorted(key[heads], np.arange(0, k + NODES_AT_ONCE, NODES_AT_ONCE).clip(max=k) * bins)
        for c0, (h0, h1) in enumerate(zip(cut[:-1], cut[1:])):  # the nodes' slabs, some nodes at a time
            nodes = slice(c0 * NODES_AT_ONCE, min(k, (c0 + 1) * NODES_AT_ONCE))
            t0, t1 = int(heads[h0]), int(heads[h1]) if h1 < len(heads) else len(key)
            n_left[nodes] = _split(rec[idx[t0:t1]], key[heads[h0:h1]] - nodes.start * bins, heads[h0:h1] - t0,
                                   m[nodes], bins)
        del key
        kids = total + 2 * np.arange(k)
        child[node] = kids
        levels.append(total)
        total += 2 * k
        lv_start = np.stack([s, s + n_left], axis=1).ravel()
        lv_size = np.stack([n_left, m - n_left], axis=1).ravel()
        lv_node = np.stack([kids, kids + 1], axis=1).ravel()

    child_all, count_all = child[:total].copy(), count[:total].copy()
    del child, count
    lo, hi = _node_bounds(child_all, count_all, rec[order, 0:3], rec[order, 3:6], levels + [total])
    return BVH(lo, hi, child_all, count_all, order, depth=_checked_depth(len(levels)))


def _checked_depth(depth: int) -> int:
    """``depth``, which the kernels' traversal stack must hold."""
    if depth > BVH_DEPTH:
        raise RuntimeError(f"BVH depth {depth} exceeds the kernel stack ({BVH_DEPTH})")
    return depth


def tile_nodes(tree: BVH, first_triangle: int, first_node: int) -> np.ndarray:
    """(m,) int32 children of a tile's tree (over triangles from ``first_triangle``) as :func:`join_roots`
    wants them: a leaf's first triangle slot in the city, an inner node's children among the tiles' nodes
    after their roots, of which the tile's own (all but its root) come from ``first_node``."""
    return np.where(tree.count > 0, tree.child + first_triangle, tree.child - 1 + first_node).astype(np.int32)


def join_roots(lo: np.ndarray, hi: np.ndarray, child: np.ndarray, count: np.ndarray, depth: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The first nodes of a BVH over tiles' trees: a top tree over the boxes (k, 3) of their roots, each
    root (children as :func:`tile_nodes` gives them) in the place of its tile's leaf. Returns lo, hi,
    child and count of the top's m nodes, an inner root's children moved past them, and the joined
    tree's depth (the tiles' ``depth`` (k,) under the top's levels); the tiles' other nodes follow, their
    inner children shifted by m. One tile's root is the whole top."""
    at = np.zeros(1, np.int64)
    top_lo, top_hi, top_child, top_count, above = lo.copy(), hi.copy(), child.astype(np.int32), count.copy(), 0
    if len(child) > 1:
        top = build(np.stack([lo, hi, (lo + hi) / 2], axis=1), leaf_size=1)
        leaves = np.flatnonzero(top.count > 0)
        at = np.empty(len(child), np.int64)
        at[top.order[top.child[leaves]]] = leaves  # each tile's leaf in the top tree
        top_lo, top_hi, top_child, top_count = top.lo, top.hi, top.child, top.count
        top_lo[at], top_hi[at], top_child[at], top_count[at] = lo, hi, child, count
        above = top.depth - 1
    m = len(top_child)
    top_child[at[count == 0]] += np.int32(m)
    return top_lo, top_hi, top_child, top_count.astype(np.int32), _checked_depth(above + int(np.max(depth)))


def build_tiled(triangles: np.ndarray, starts: np.ndarray, leaf_size: int = LEAF_SIZE) -> BVH:
    """A BVH over (n, 3, 3) triangles made of one per range ``starts[k]:starts[k + 1]`` (a tile each, non-empty),
    joined under a top tree over their boxes (:func:`join_roots`), so that no build holds more than a
    tile's temporaries; one range is :func:`build` itself."""
    subs = [build(triangles[a:b], leaf_size) for a, b in zip(starts[:-1], starts[1:])]
    first_node = np.cumsum([0] + [t.n_nodes - 1 for t in subs])
    child = [tile_nodes(t, a, f) for t, a, f in zip(subs, starts, first_node)]
    lo, hi, top_child, count, depth = join_roots(np.stack([t.lo[0] for t in subs]), np.stack([t.hi[0] for t in subs]),
                                                 np.array([c[0] for c in child]), np.array([t.count[0] for t in subs]),
                                                 np.array([t.depth for t in subs]))
    m = len(top_child)
    return BVH(np.concatenate([lo] + [t.lo[1:] for t in subs]), np.concatenate([hi] + [t.hi[1:] for t in subs]),
               np.concatenate([top_child] + [np.where(t.count[1:] == 0, c[1:] + np.int32(m), c[1:])
                                             for t, c in zip(subs, child)]),
               np.concatenate([count] + [t.count[1:] for t in subs]),
               np.concatenate([t.order + np.int32(a) for t, a in zip(subs, starts)]), depth)


def _split(rec: np.ndarray, key: np.ndarray, heads: np.ndarray, m: np.ndarray, bins: int) -> np.ndarray:
    """Where k nodes split by the surface area heuristic: their triangles' records (t, 9) sorted by node
    and slab, the (node, slab) key and first record of each occupied slab, the nodes' sizes (k,).
    Returns the triangles (k,) left of each split."""
    k = len(m)
    cnt = np.zeros(k * bins, np.int64)
    blo = np.full((k * bins, 3), np.inf, np.float32)
    bhi = np.full((k * bins, 3), -np.inf, np.float32)
    cnt[key] = np.diff(np.append(heads, len(rec)))
    blo[key] = np.minimum.reduceat(rec[:, 0:3], heads, axis=0)
    bhi[key] = np.maximum.reduceat(rec[:, 3:6], heads, axis=0)
    cnt, blo, bhi = cnt.reshape(k, bins), blo.reshape(k, bins, 3), bhi.reshape(k, bins, 3)
    # split after slab j (j = 0 … bins-2): left = slabs ≤ j
    l_lo, l_hi = np.minimum.accumulate(blo, axis=1), np.maximum.accumulate(bhi, axis=1)
    r_lo = np.minimum.accumulate(blo[:, ::-1], axis=1)[:, ::-1]
    r_hi = np.maximum.accumulate(bhi[:, ::-1], axis=1)[:, ::-1]
    n_l = np.cumsum(cnt, axis=1)[:, :-1]
    cost = _surface(l_lo[:, :-1], l_hi[:, :-1]) * n_l + _surface(r_lo[:, 1:], r_hi[:, 1:]) * (m[:, None] - n_l)
    cost = np.where((n_l > 0) & (n_l < m[:, None]), cost, np.inf)
    split = np.argmin(cost, axis=1)
    # nodes that binning cannot split (all centroids in one slab) are cut in the middle
    return np.where(np.isfinite(cost[np.arange(k), split]), n_l[np.arange(k), split], m // 2)


def _ranks(sizes: np.ndarray) -> np.ndarray:
    """0 … size-1 for each of the sizes, concatenated."""
    return np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)


def _node_bounds(child: np.ndarray, count: np.ndarray, tmin: np.ndarray, tmax: np.ndarray, levels: list[int]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of every node: leaves reduce their triangle ranges (triangle bounds in BVH order),
    inner nodes their two children, level by level from the deepest (``levels``: each level's
    first node, then the node count)."""
    m = len(child)
    lo = np.empty((m, 3), tmin.dtype)
    hi = np.empty((m, 3), tmax.dtype)
    leaves = np.flatnonzero(count > 0)
    leaves = leaves[np.argsort(child[leaves])]
    lo[leaves] = np.minimum.reduceat(tmin, child[leaves], axis=0)
    hi[leaves] = np.maximum.reduceat(tmax, child[leaves], axis=0)
    for a, b in zip(levels[-2::-1], levels[:0:-1]):
        nodes = np.arange(a, b)
        nodes = nodes[count[nodes] == 0]
        lc = child[nodes]
        lo[nodes] = np.minimum(lo[lc], lo[lc + 1])
        hi[nodes] = np.maximum(hi[lc], hi[lc + 1])
    return lo, hi
