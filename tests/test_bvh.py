"""The BVH: numpy build, python reference traversal, OpenCL kernel; all against brute force."""

import numpy as np
import pytest

from nightbake.core import bvh
from nightbake.oracles import rays as oracle
from nightbake.device.rays import FLOOR_EPS, PRIM_FLOOR, PRIM_SKY, DeviceScene

from conftest import box_mesh


def random_soup(n, seed=0, extent=100.0):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, extent, (n, 1, 3))
    c[..., 2] = rng.uniform(1, 30, (n, 1))
    return c + rng.normal(0, 2.0, (n, 3, 3))


def random_rays(n, seed=1, extent=100.0):
    rng = np.random.default_rng(seed)
    o = rng.uniform(0, extent, (n, 3))
    o[:, 2] = rng.uniform(0.5, 40, n)
    d = rng.normal(size=(n, 3))
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def whole(tri):
    return tri, bvh.build(tri)


def tiled(tri):
    """build_tiled over the soup sorted by x and cut into uneven ranges, one a lone leaf of 3 triangles."""
    tri = tri[np.argsort(tri[:, :, 0].mean(axis=1), kind="stable")]
    n = len(tri)
    return tri, bvh.build_tiled(tri, np.array([0, 3, n // 5, n // 2, 7 * n // 10, n]))


BUILDS = pytest.mark.parametrize("make", [whole, tiled], ids=["whole", "tiled"])


def test_one_tile_is_the_whole_build():
    tri = random_soup(2000, seed=4).astype(np.float32)
    a, b = bvh.build(tri), bvh.build_tiled(tri, np.array([0, len(tri)]))
    for name in ("lo", "hi", "child", "count", "order"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_tiles_join_under_a_top_tree_one_node_per_tile_root():
    tri, tree = tiled(random_soup(3000).astype(np.float32))
    n = len(tri)
    starts = np.array([0, 3, n // 5, n // 2, 7 * n // 10, n])
    subs = [bvh.build(tri[a:b]) for a, b in zip(starts[:-1], starts[1:])]
    assert tree.n_nodes == sum(t.n_nodes for t in subs) + len(subs) - 1  # the top's inner nodes added
    assert tree.depth <= max(t.depth for t in subs) + len(subs) - 1
    for k, t in enumerate(subs):  # a tile's triangles are its own slots
        assert sorted(tree.order[starts[k]:starts[k + 1]].tolist()) == list(range(starts[k], starts[k + 1]))


@BUILDS
def test_structure_invariants(make):
    tri, tree = make(random_soup(3000))
    assert sorted(tree.order.tolist()) == list(range(len(tri)))  # each triangle in exactly one leaf
    leaves = tree.count > 0
    assert tree.count[leaves].sum() == len(tri) and tree.count.max() <= bvh.LEAF_SIZE
    inner = np.flatnonzero(~leaves)
    for side in (0, 1):  # children lie inside their parents
        ch = tree.child[inner] + side
        assert np.all(tree.lo[ch] >= tree.lo[inner]) and np.all(tree.hi[ch] <= tree.hi[inner])
    for k in np.flatnonzero(leaves):  # leaves bound their triangles
        t = tri[tree.order[tree.child[k]:tree.child[k] + tree.count[k]]]
        assert np.all(t.min(axis=(0, 1)) >= tree.lo[k]) and np.all(t.max(axis=(0, 1)) <= tree.hi[k])


def test_the_split_weighed_a_few_nodes_at_a_time_gives_the_same_tree(monkeypatch):
    tri = random_soup(5000, seed=3).astype(np.float32)
    whole = bvh.build(tri)
    monkeypatch.setattr(bvh, "NODES_AT_ONCE", 3)  # every level of more than 3 inner nodes in several parts
    parts = bvh.build(tri)
    for name in ("lo", "hi", "child", "count", "order"):
        a, b = getattr(whole, name), getattr(parts, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert whole.depth == parts.depth > 8


@BUILDS
def test_reference_traversal_equals_brute_force(make):
    tri, tree = make(random_soup(1500))
    o, d = random_rays(300)
    t_bf, i_bf = oracle.brute_force_hits(tri, o, d)
    for k in range(len(o)):
        t, i = oracle.closest_hit_reference(tree, tri, o[k], d[k])
        assert i == i_bf[k]
        if i >= 0:
            assert abs(t - t_bf[k]) < 1e-9 * max(1.0, t)


@BUILDS
def test_kernel_equals_brute_force_with_floor(make):
    tri, tree = make(random_soup(4000, seed=2))
    dev = DeviceScene(tree, tri)
    o, d = random_rays(4000, seed=3)
    t, prim, u, v = dev.closest_hits(o, d)
    t_bf, i_bf = oracle.brute_force_hits(tri, o, d)
    t_floor = np.where(d[:, 2] < 0, -(o[:, 2] + FLOOR_EPS) / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
    expect = np.where(t_floor < t_bf, PRIM_FLOOR, np.where(np.isfinite(t_bf), i_bf, PRIM_SKY))
    t_exp = np.minimum(t_floor, t_bf)
    # float32 may order two hits closer than 1e-5 m differently; those rays are not errors
    first = np.minimum(t_floor, t_bf)
    close = np.isfinite(first) & (np.abs(np.where(np.isfinite(first), first, 0) - t) < 1e-4)
    agree = (prim == expect)
    assert agree.mean() > 0.999 and np.all(agree | close)
    hit = np.isfinite(t_exp) & agree
    np.testing.assert_allclose(t[hit], t_exp[hit], rtol=1e-4, atol=1e-4)
    tri_hit = hit & (prim >= 0)  # barycentrics reproduce the hit point
    p = o[tri_hit] + t[tri_hit, None] * d[tri_hit]
    tt = tri[prim[tri_hit]]
    q = (1 - u[tri_hit] - v[tri_hit])[:, None] * tt[:, 0] + u[tri_hit, None] * tt[:, 1] + v[tri_hit, None] * tt[:, 2]
    np.testing.assert_allclose(p, q, atol=1e-3)


def test_empty_scene_is_floor_or_sky():
    dev = DeviceScene(None, np.zeros((0, 3, 3)))
    t, prim, _, _ = dev.closest_hits(np.array([[0, 0, 5.0], [0, 0, 5.0]]), np.array([[0, 0, -1.0], [0, 1.0, 0]]))
    assert prim.tolist() == [PRIM_FLOOR, PRIM_SKY] and t[0] == pytest.approx(5.0 + FLOOR_EPS)


def test_rays_parallel_to_walls_and_grazing_the_floor():
    box = box_mesh(0, 0, 10, 10, 10)
    tri = box.triangles
    dev = DeviceScene(bvh.build(tri), tri)
    o = np.array([[-5, 5, 5.0], [-5, 0.0, 5.0], [-5, 10.0, 5.0], [-5, 5, 1e-4], [-5, 5, 5.0]])
    d = np.array([[1, 0, 0.0], [1, 0, 0.0], [1, 0, 0.0], [1, 0, -1e-7], [1, 0, -1e-30]])
    t, prim, _, _ = dev.closest_hits(o, d)
    assert np.all(np.isfinite(t))
    assert prim[0] >= 0 and t[0] == pytest.approx(5.0)   # straight at a wall
    assert prim[3] >= 0                                  # grazing the floor, the wall comes first
    assert prim[4] >= 0 and t[4] == pytest.approx(5.0)   # a direction with a denormal-sized z




def test_packets_equal_single_rays_and_brute_force():
    """The sixteen-ray packets (closest hits of coherent rays, shadow rays) against one ray at a time
    and against testing every triangle."""
    tri = random_soup(3000, seed=4)
    dev = DeviceScene(bvh.build(tri), tri)
    rng = np.random.default_rng(5)
    eye = np.array([50.0, -20.0, 15.0])
    d = rng.normal([0.0, 1.0, -0.2], 0.3, (4096, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(eye, d.shape)
    one = dev.closest_hits(o, d, np.float32(500.0))
    pack = dev.closest_hits(o, d, np.float32(500.0), coherent=True)
    assert np.array_equal(one[1], pack[1])
    same = one[1] == pack[1]
    np.testing.assert_allclose(pack[0][same], one[0][same], rtol=1e-5)  # vector and scalar float rounding
    # shadow rays: segments to a lamp, blocked exactly when brute force finds a triangle before its end
    pts = rng.uniform([0.0, 0.0, 0.0], [100.0, 100.0, 0.0], (4096, 3))
    lamp = np.array([40.0, 60.0, 35.0])
    w = lamp - pts
    length = np.linalg.norm(w, axis=1)
    w /= length[:, None]
    blocked = dev.occluded(pts, w, length)
    t_bf, _ = oracle.brute_force_hits(tri, pts, w)
    expect = t_bf < length
    close = np.abs(t_bf - length) < 1e-4 * length  # a triangle touching the lamp: either answer
    assert np.all((blocked == expect) | close) and 0.1 < expect.mean() < 0.9


def test_a_tie_goes_to_the_lower_triangle_whatever_the_tree():
    """Each triangle given twice (positions j and j + 400 hold one surface: the same hit distance). The
    closest hit is position j, single rays and packets, for trees of any leaf size over either order of the
    copies — so a group of lamps may trace a BVH over the triangles within its reach alone and find what a
    BVH over the whole scene finds."""
    base = random_soup(400, seed=9).astype(np.float32)
    o, d = random_rays(20000, seed=3)
    t0, prim0, _, _ = DeviceScene(bvh.build(base), base).closest_hits(o, d, np.float32(300.0))
    assert (prim0 >= 0).sum() > 1000
    for order in (np.arange(400), np.arange(400)[::-1]):
        tri = np.concatenate([base[order], base[order]])
        want = np.where(prim0 >= 0, np.argsort(order)[np.maximum(prim0, 0)], prim0)  # base k sits at argsort(order)[k]
        for leaf in (1, 4, 15):
            dev = DeviceScene(bvh.build(tri, leaf_size=leaf), tri)
            for coherent in (False, True):
                t, prim, _, _ = dev.closest_hits(o, d, np.float32(300.0), coherent=coherent)
                assert np.array_equal(prim, want), (leaf, coherent)
