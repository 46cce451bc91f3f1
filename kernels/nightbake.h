/* nightbake shared kernel header: geometry, BVH traversal, lamp photometry.
 *
 * Units: metres, local frame (world - scene origin), z up, floor z = 0.
 * BVH: 4-wide nodes of seven float4 each (nightbake/bvh.py, widen): rows 0-2 the four
 *   children's box minima (x, y, z), rows 3-5 their maxima, row 6 the children as int bits:
 *   a node index, or -1 - (first << LEAF_BITS | count) for a leaf; empty slots have a point box at 1e30.
 * Triangle k (BVH order) = three float4 at tris[3k..3k+2]: v0, e1 = v1 - v0, e2 = v2 - v0;
 *   v0.w = as_float(original triangle index).
 * Profiles (see nightbake/photometry/profile.py, pack): a ProfileHead per profile gives offsets
 *   into one float array: theta[nt], phi[np] (radians), candela[nt * np] (cd per lm, row-major),
 *   interval lookup tables for theta and phi, the cells' alias table (keep-probabilities,
 *   aliases), cos(theta)[nt], the cells' probabilities[(nt-1) * (np-1)] and, for the aerial kernel's
 *   resampled lookup (OCTA = n), the candela at the (n+1)² nodes of an octahedral map (head field octa);
 *   param[p] = (cosine exponent, theta LUT bins per radian,
 *   phi LUT bins per radian, 0).
 * Constants (PRIM_*, MAT_*, KIND_*, tolerances, sizes) and structs (ProfileHead, PhotonScene,
 *   FloorSlots) are not defined here: every build gets them from nightbake/device/contract.py.
 */
#ifndef NIGHTBAKE_H
#define NIGHTBAKE_H

#ifndef NB_CONTRACT
#error "NB_CONTRACT is missing: build through nightbake.device.runtime, which passes nightbake/device/contract.py"
#endif
#if LANES != 16 || BLOCK * BLOCK != LANES
#error "the kernels' packets and texel blocks are float16 vectors: contract.py must have LANES = BLOCK * BLOCK = 16"
#endif

/* clang notes that a float16 argument passes differently without AVX-512: that concerns calls between
 * separately compiled objects, which one OpenCL program never makes (PoCL refuses -Wno-psabi) */
#pragma clang diagnostic ignored "-Wpsabi"

#define NB_PI 3.14159265358979323846f
#define NB_INF INFINITY

typedef struct {
    float t;
    int prim;   /* original triangle index, PRIM_FLOOR or PRIM_SKY */
    float u, v; /* barycentrics of the hit on a triangle */
} Hit;

/* 1/d with zeros replaced by a huge finite value: slabs never see 0 * inf = NaN. */
inline float3 safe_inv(float3 d) {
    const float big = HUGE;
    float3 r;
    r.x = fabs(d.x) > TINY ? 1.0f / d.x : copysign(big, d.x);
    r.y = fabs(d.y) > TINY ? 1.0f / d.y : copysign(big, d.y);
    r.z = fabs(d.z) > TINY ? 1.0f / d.z : copysign(big, d.z);
    return r;
}

/* Möller–Trumbore; accepts hits with tmin < t < tmax. */
inline bool ray_tri(float3 o, float3 d, float3 v0, float3 e1, float3 e2, float tmin, float tmax,
                    float *t, float *u, float *v) {
    float3 p = cross(d, e2);
    float det = dot(e1, p);
    if (fabs(det) < DET_EPS) return false; /* parallel to the plane, or degenerate */
    float inv = 1.0f / det;
    float3 s = o - v0;
    float uu = dot(s, p) * inv;
    if (uu < -BARY_EPS || uu > 1.0f + BARY_EPS) return false;
    float3 q = cross(s, e1);
    float vv = dot(d, q) * inv;
    if (vv < -BARY_EPS || uu + vv > 1.0f + BARY_EPS) return false;
    float tt = dot(e2, q) * inv;
    if (!(tt > tmin && tt < tmax)) return false;
    *t = tt; *u = uu; *v = vv;
    return true;
}

/* Closest hit against the buildings (if any) and the analytic floor z = 0, for t in (tmin, tmax).
 * The BVH is 4-wide: one visit tests a node's four child boxes with float4 arithmetic. */
inline Hit closest_hit(__global const float4 *nodes, __global const float4 *tris, int n_nodes,
                       float3 o, float3 d, float tmin, float tmax) {
    Hit h;
    h.t = tmax; h.prim = PRIM_SKY; h.u = 0.0f; h.v = 0.0f;
    if (d.z < 0.0f) { /* the floor sits FLOOR_EPS below z = 0, so buildings' undersides win the tie */
        float tf = -(o.z + FLOOR_EPS) / d.z;
        if (tf > tmin && tf < h.t) { h.t = tf; h.prim = PRIM_FLOOR; }
    }
    if (n_nodes == 0) return h;
    float3 inv = safe_inv(d);
    float4 ox = (float4)(o.x), oy = (float4)(o.y), oz = (float4)(o.z);
    float4 ix = (float4)(inv.x), iy = (float4)(inv.y), iz = (float4)(inv.z);
    int stack_ref[BVH_STACK];
    float stack_t[BVH_STACK];
    int sp = 0;
    stack_ref[sp] = 0; stack_t[sp] = 0.0f; ++sp;
    while (sp > 0) {
        --sp;
        if (stack_t[sp] > h.t) continue;
        int ref = stack_ref[sp];
        if (ref < 0) { /* a leaf: -1 - (first << LEAF_BITS | count) */
            int code = -1 - ref, first = code >> LEAF_BITS, count = code & ((1 << LEAF_BITS) - 1);
            for (int k = first; k < first + count; ++k) {
                float4 v0 = tris[3 * k], e1 = tris[3 * k + 1], e2 = tris[3 * k + 2];
                int id = as_int(v0.w);
                /* a tie goes to the lower index: the hit depends on the triangles alone, not on the BVH */
                float lim = (h.prim >= 0 && id < h.prim) ? nextafter(h.t, NB_INF) : h.t;
                float t, u, v;
                if (ray_tri(o, d, v0.xyz, e1.xyz, e2.xyz, tmin, lim, &t, &u, &v)) {
                    h.t = t; h.prim = id; h.u = u; h.v = v;
                }
            }
            continue;
        }
        __global const float4 *nd = nodes + 7 * ref;
        float4 ax = (nd[0] - ox) * ix, bx = (nd[3] - ox) * ix;
        float4 ay = (nd[1] - oy) * iy, by = (nd[4] - oy) * iy;
        float4 az = (nd[2] - oz) * iz, bz = (nd[5] - oz) * iz;
        float4 tn = fmax(fmax(fmin(ax, bx), fmin(ay, by)), fmax(fmin(az, bz), (float4)(0.0f)));
        float4 tf = fmin(fmin(fmax(ax, bx), fmax(ay, by)), fmin(fmax(az, bz), (float4)(h.t)));
        int4 hit = islessequal(tn, tf);
        int4 child = as_int4(nd[6]);
        /* push the hit children farthest first, so the nearest is visited next */
        float kt[4];
        int kr[4], m = 0;
        if (hit.x) { kt[m] = tn.x; kr[m] = child.x; ++m; }
        if (hit.y) { kt[m] = tn.y; kr[m] = child.y; ++m; }
        if (hit.z) { kt[m] = tn.z; kr[m] = child.z; ++m; }
        if (hit.w) { kt[m] = tn.w; kr[m] = child.w; ++m; }
        for (int a = 1; a < m; ++a) { /* insertion sort, descending t */
            float tv = kt[a];
            int rv = kr[a], b = a - 1;
            while (b >= 0 && kt[b] < tv) { kt[b + 1] = kt[b]; kr[b + 1] = kr[b]; --b; }
            kt[b + 1] = tv; kr[b + 1] = rv;
        }
        for (int a = 0; a < m && sp < BVH_STACK; ++a) { stack_ref[sp] = kr[a]; stack_t[sp] = kt[a]; ++sp; }
    }
    return h;
}

/* ----------------------------------------------------------------------------- packets
 * Sixteen rays at once in float16 lanes (one AVX-512 register, two AVX2 ones): coherent rays
 * (the shadow rays of neighbouring texels toward one lamp) visit nearly the same nodes, so one
 * traversal serves all sixteen and every box and triangle test is one vector instruction. */

typedef struct {
    float16 ox, oy, oz;   /* origins */
    float16 dx, dy, dz;   /* unit directions */
    float16 tmax;         /* segment lengths: hits at 0 < t < tmax count */
} Packet16;

/* 1/d per lane, a huge number of d's sign where d is (nearly) 0: slab tests stay finite. */
inline float16 inverse16(float16 d) {
    return select(1.0f / d, copysign((float16)(HUGE), d), isless(fabs(d), (float16)(TINY)));
}

/* Entry and exit distances of each lane through a box (clamped to [0, tmax]); it is crossed where tn ≤ tf. */
inline void slab16(Packet16 r, float lx, float ly, float lz, float hx, float hy, float hz, float16 ix,
                   float16 iy, float16 iz, float16 tmax, float16 *tn, float16 *tf) {
    float16 ax = (lx - r.ox) * ix, bx = (hx - r.ox) * ix;
    float16 ay = (ly - r.oy) * iy, by = (hy - r.oy) * iy;
    float16 az = (lz - r.oz) * iz, bz = (hz - r.oz) * iz;
    *tn = fmax(fmax(fmin(ax, bx), fmin(ay, by)), fmax(fmin(az, bz), (float16)(0.0f)));
    *tf = fmin(fmin(fmax(ax, bx), fmax(ay, by)), fmin(fmax(az, bz), tmax));
}

/* Möller–Trumbore for sixteen rays against one triangle (tri: v0, e1, e2): the lanes that hit it
 * at 0 < t < tmax, with t and the barycentrics u, v. */
inline int16 triangle16(Packet16 r, __global const float4 *tri, float16 tmax, float16 *t, float16 *u,
                        float16 *v) {
    float4 v0 = tri[0], e1 = tri[1], e2 = tri[2];
    float16 px = r.dy * e2.z - r.dz * e2.y, py = r.dz * e2.x - r.dx * e2.z;
    float16 pz = r.dx * e2.y - r.dy * e2.x;
    float16 det = e1.x * px + e1.y * py + e1.z * pz;
    float16 inv = 1.0f / det;
    float16 sx = r.ox - v0.x, sy = r.oy - v0.y, sz = r.oz - v0.z;
    *u = (sx * px + sy * py + sz * pz) * inv;
    float16 qx = sy * e1.z - sz * e1.y, qy = sz * e1.x - sx * e1.z, qz = sx * e1.y - sy * e1.x;
    *v = (r.dx * qx + r.dy * qy + r.dz * qz) * inv;
    *t = (e2.x * qx + e2.y * qy + e2.z * qz) * inv;
    return isgreater(fabs(det), (float16)(DET_EPS)) & isgreaterequal(*u, (float16)(-BARY_EPS))
           & isgreaterequal(*v, (float16)(-BARY_EPS)) & islessequal(*u + *v, (float16)(1.0f + BARY_EPS))
           & isgreater(*t, (float16)(0.0f)) & isless(*t, tmax);
}

/* Which lanes of ``active`` have a triangle on their segment (any-hit, early exit per lane:
 * a lane stops once blocked, the packet once every lane is). */
inline int16 occluded16(__global const float4 *nodes, __global const float4 *tris, int n_nodes, Packet16 r,
                        int16 active) {
    int16 blocked = (int16)(0);
    if (n_nodes == 0 || !any(active)) return blocked;
    float16 ix = inverse16(r.dx), iy = inverse16(r.dy), iz = inverse16(r.dz);
    int16 live = active;
    int stack[BVH_STACK];
    int sp = 0;
    stack[sp++] = 0;
    while (sp > 0) {
        int ref = stack[--sp];
        if (ref < 0) { /* a leaf: -1 - (first << LEAF_BITS | count) */
            int code = -1 - ref, first = code >> LEAF_BITS, count = code & ((1 << LEAF_BITS) - 1);
            for (int k = first; k < first + count; ++k) {
                float16 t, u, v;
                int16 h = triangle16(r, tris + 3 * k, r.tmax, &t, &u, &v);
                blocked |= h & live;
                live &= ~h;
            }
            if (!any(live)) return blocked;
            continue;
        }
        __global const float4 *nd = nodes + 7 * ref;
        float4 lox = nd[0], loy = nd[1], loz = nd[2], hix = nd[3], hiy = nd[4], hiz = nd[5];
        int4 child = as_int4(nd[6]);
        for (int c = 3; c >= 0; --c) {
            float16 tn, tf;
            slab16(r, lox[c], loy[c], loz[c], hix[c], hiy[c], hiz[c], ix, iy, iz, r.tmax, &tn, &tf);
            if (any(live & islessequal(tn, tf)) && sp < BVH_STACK) stack[sp++] = child[c];
        }
    }
    return blocked;
}

typedef struct {
    float16 t;   /* distance (tmax of the packet where nothing was hit) */
    int16 prim;  /* original triangle index, PRIM_FLOOR or PRIM_SKY */
    float16 u, v;
} Hits16;

/* Closest hits of sixteen rays against the buildings and the analytic floor, for 0 < t < r.tmax,
 * lanes of ``active`` only (the others report PRIM_SKY). Children are visited nearest first (by
 * the packet's nearest entry), and a subtree is skipped once no lane can find a nearer hit in it. */
inline Hits16 closest16(__global const float4 *nodes, __global const float4 *tris, int n_nodes, Packet16 r,
                        int16 active) {
    Hits16 h;
    h.t = r.tmax; h.prim = (int16)(PRIM_SKY); h.u = (float16)(0.0f); h.v = (float16)(0.0f);
    /* the floor sits FLOOR_EPS below z = 0, so buildings' undersides win the tie */
    float16 tf = -(r.oz + FLOOR_EPS) / r.dz;
    int16 floor_hit = active & isless(r.dz, (float16)(0.0f)) & isgreater(tf, (float16)(0.0f)) & isless(tf, h.t);
    h.t = select(h.t, tf, floor_hit);
    h.prim = select(h.prim, (int16)(PRIM_FLOOR), floor_hit);
    if (n_nodes == 0 || !any(active)) return h;
    float16 ix = inverse16(r.dx), iy = inverse16(r.dy), iz = inverse16(r.dz);
    int stack_ref[BVH_STACK];
    float stack_t[BVH_STACK];
    int sp = 0;
    stack_ref[sp] = 0; stack_t[sp] = 0.0f; ++sp;
    while (sp > 0) {
        --sp;
        /* the farthest lane's current hit: nothing beyond it matters */
        float reach = -INFINITY;
        for (int k = 0; k < LANES; ++k) if (active[k]) reach = fmax(reach, h.t[k]);
        if (stack_t[sp] > reach) continue;
        int ref = stack_ref[sp];
        if (ref < 0) {
            int code = -1 - ref, first = code >> LEAF_BITS, count = code & ((1 << LEAF_BITS) - 1);
            for (int k = first; k < first + count; ++k) {
                float16 t, u, v;
                int16 id = (int16)(as_int(tris[3 * k].w));
                /* a tie goes to the lower index, as in closest_hit */
                float16 lim = select(h.t, nextafter(h.t, (float16)(NB_INF)), (h.prim >= 0) & (id < h.prim));
                int16 hit = active & triangle16(r, tris + 3 * k, lim, &t, &u, &v);
                h.t = select(h.t, t, hit);
                h.u = select(h.u, u, hit);
                h.v = select(h.v, v, hit);
                h.prim = select(h.prim, id, hit);
            }
            continue;
        }
        __global const float4 *nd = nodes + 7 * ref;
        float4 lox = nd[0], loy = nd[1], loz = nd[2], hix = nd[3], hiy = nd[4], hiz = nd[5];
        int4 child = as_int4(nd[6]);
        float kt[4];
        int kr[4], m = 0;
        for (int c = 0; c < 4; ++c) {
            float16 tn, tx;
            slab16(r, lox[c], loy[c], loz[c], hix[c], hiy[c], hiz[c], ix, iy, iz, h.t, &tn, &tx);
            int16 in = active & islessequal(tn, tx);
            if (!any(in)) continue;
            float16 entry = select((float16)(INFINITY), tn, in);
            float e8 = fmin(fmin(fmin(entry.s0, entry.s1), fmin(entry.s2, entry.s3)),
                            fmin(fmin(entry.s4, entry.s5), fmin(entry.s6, entry.s7)));
            float e16 = fmin(fmin(fmin(entry.s8, entry.s9), fmin(entry.sa, entry.sb)),
                             fmin(fmin(entry.sc, entry.sd), fmin(entry.se, entry.sf)));
            kt[m] = fmin(e8, e16); kr[m] = child[c]; ++m;
        }
        for (int a = 1; a < m; ++a) { /* insertion sort, farthest first: the nearest is popped next */
            float tv = kt[a];
            int rv = kr[a], b = a - 1;
            while (b >= 0 && kt[b] < tv) { kt[b + 1] = kt[b]; kr[b + 1] = kr[b]; --b; }
            kt[b + 1] = tv; kr[b + 1] = rv;
        }
        for (int a = 0; a < m && sp < BVH_STACK; ++a) { stack_ref[sp] = kr[a]; stack_t[sp] = kt[a]; ++sp; }
    }
    return h;
}

/* ----------------------------------------------------------------------------- fast math
 * PoCL's atan2/pow/log2/exp2 cost 25-65 ns a call on the CPU; these branch-free versions
 * (nb_math.h, for float and float8) vectorise and are accurate to ~3e-7 rad (atan2) and
 * ~2e-6 relative (exp2, log2). */

#define NB_T float
#define NB_IT int
#include "nb_math.h"
#define NB_T float8
#define NB_IT int8
#include "nb_math.h"

/* sin and cos of x (|x| < 1e5): Cody–Waite reduction to [-π/4, π/4], Cephes polynomials; ~1e-7 */
inline float2 nb_sincos(float x) {
    float j = rint(x * 0.63661977236f);
    float r = (x - j * 1.5707963705062866f) - j * (-4.37113900018624e-8f);
    float r2 = r * r;
    float s = r + r * r2 * (-1.6666654611e-1f + r2 * (8.3321608736e-3f + r2 * -1.9515295891e-4f));
    float c = 1.0f - 0.5f * r2 + r2 * r2 * (4.166664568298827e-2f + r2 * (-1.388731625493765e-3f
              + r2 * 2.443315711809948e-5f));
    int q = ((int)j) & 3;
    float sn = q == 0 ? s : q == 1 ? c : q == 2 ? -s : -c;
    float cs = q == 0 ? c : q == 1 ? -s : q == 2 ? -c : s;
    return (float2)(sn, cs);
}

/* ----------------------------------------------------------------------------- photometry */

/* interval i with a[i] <= x < a[i+1], clamped to [0, n-2]: a uniform-bin lookup table gives
 * i or i - 1 (its bins are no wider than the narrowest interval), one compare settles it; a bin's
 * row is (i, a[i + 1], a[i], a[i + 2]) */
inline int lut_interval(int n, __global const float *lut, int n_lut, float inv_bin, float x) {
    float4 row = vload4(clamp((int)(x * inv_bin), 0, n_lut - 1), lut);
    int i = (int)row.x;
    return i + ((i < n - 2) && (x >= row.y));
}

inline float intensity_cosine(float3 dl, float n) {
    float c = -dl.z * rsqrt(dot(dl, dl));
    return c > 0.0f ? (n + 1.0f) / (2.0f * NB_PI) * nb_pow_pos(c, n) : 0.0f;
}

/* bilinear in the measured (θ, φ) grid at angles (radians), 0 outside the measured θ range;
 * also returns the grid cell (i, j) the direction falls in */
inline float table_at(ProfileHead h, float4 q, __global const float *data, float theta, float phi, int *ci,
                      int *cj) {
    __global const float *th = data + h.theta;
    __global const float *ph = data + h.phi;
    __global const float *cd = data + h.cd;
    int i = lut_interval(h.nt, data + h.lut_t, h.n_lut_t, q.y, theta);
    int j = lut_interval(h.np, data + h.lut_p, h.n_lut_p, q.z, phi);
    float ft = clamp((theta - th[i]) / (th[i + 1] - th[i]), 0.0f, 1.0f);
    float fp = clamp((phi - ph[j]) / (ph[j + 1] - ph[j]), 0.0f, 1.0f);
    int np = h.np;
    float a = mix(cd[i * np + j], cd[i * np + j + 1], fp);
    float b = mix(cd[(i + 1) * np + j], cd[(i + 1) * np + j + 1], fp);
    float inside = (theta >= th[0] - THETA_SLACK) && (theta <= th[h.nt - 1] + THETA_SLACK);
    *ci = i; *cj = j;
    return inside * mix(a, b, ft);
}

inline float2 table_angles(float3 dl) { /* (θ from the nadir, φ in [0, 2π)) of a luminaire-frame direction */
    float theta = nb_atan2(sqrt(dl.x * dl.x + dl.y * dl.y), -dl.z);
    float phi = nb_atan2(dl.y, dl.x);
    return (float2)(theta, phi < 0.0f ? phi + 2.0f * NB_PI : phi);
}

inline float intensity_table(ProfileHead h, float4 q, __global const float *data, float3 dl) {
    float2 a = table_angles(dl);
    int i, j;
    return table_at(h, q, data, a.x, a.y, &i, &j);
}

/* ---- eight lanes: AVX2's width, so that no float8 crosses a function boundary through memory
 * (a float16 does without AVX-512), and the table reads are eight loads each */

/* the interval of eight angles x (as lut_interval) and its ends: one row of the LUT per lane */
inline int8 interval8(int n, __global const float *lut, int n_lut, float inv_bin, float8 x, float8 *lo,
                      float8 *hi) {
    int8 k = clamp(convert_int8(x * inv_bin), 0, n_lut - 1);
    float4 r0 = vload4(k.s0, lut), r1 = vload4(k.s1, lut), r2 = vload4(k.s2, lut), r3 = vload4(k.s3, lut),
           r4 = vload4(k.s4, lut), r5 = vload4(k.s5, lut), r6 = vload4(k.s6, lut), r7 = vload4(k.s7, lut);
    int8 i = convert_int8((float8)(r0.x, r1.x, r2.x, r3.x, r4.x, r5.x, r6.x, r7.x));
    float8 next = (float8)(r0.y, r1.y, r2.y, r3.y, r4.y, r5.y, r6.y, r7.y);
    float8 at = (float8)(r0.z, r1.z, r2.z, r3.z, r4.z, r5.z, r6.z, r7.z);
    float8 after = (float8)(r0.w, r1.w, r2.w, r3.w, r4.w, r5.w, r6.w, r7.w);
    int8 up = (i < n - 2) & isgreaterequal(x, next); /* a true lane is -1 */
    *lo = select(at, next, up);
    *hi = select(next, after, up);
    return i - up;
}

/* table_at for eight directions given by their angles */
inline float8 table_at8(ProfileHead h, float4 q, __global const float *data, float8 theta, float8 phi) {
    float8 t0, t1, p0, p1;
    int8 i = interval8(h.nt, data + h.lut_t, h.n_lut_t, q.y, theta, &t0, &t1);
    int8 j = interval8(h.np, data + h.lut_p, h.n_lut_p, q.z, phi, &p0, &p1);
    float8 ft = clamp((theta - t0) / (t1 - t0), 0.0f, 1.0f);
    float8 fp = clamp((phi - p0) / (p1 - p0), 0.0f, 1.0f);
    int8 c = i * h.np + j;
    __global const float *cd4 = data + h.cd4;
    float4 c0 = vload4(c.s0, cd4), c1 = vload4(c.s1, cd4), c2 = vload4(c.s2, cd4), c3 = vload4(c.s3, cd4),
           c4 = vload4(c.s4, cd4), c5 = vload4(c.s5, cd4), c6 = vload4(c.s6, cd4), c7 = vload4(c.s7, cd4);
    float8 a = mix((float8)(c0.x, c1.x, c2.x, c3.x, c4.x, c5.x, c6.x, c7.x),
                   (float8)(c0.y, c1.y, c2.y, c3.y, c4.y, c5.y, c6.y, c7.y), fp);
    float8 b = mix((float8)(c0.z, c1.z, c2.z, c3.z, c4.z, c5.z, c6.z, c7.z),
                   (float8)(c0.w, c1.w, c2.w, c3.w, c4.w, c5.w, c6.w, c7.w), fp);
    __global const float *th = data + h.theta;
    int8 inside = isgreaterequal(theta, (float8)(th[0] - THETA_SLACK))
                  & islessequal(theta, (float8)(th[h.nt - 1] + THETA_SLACK));
    return select((float8)(0.0f), mix(a, b, ft), inside);
}

/* cd/lm of a table profile toward eight luminaire-frame directions (any length > 0) */
inline float8 intensity_table8(ProfileHead h, float4 q, __global const float *data, float8 dlx, float8 dly,
                               float8 dlz) {
    float8 theta = nb_atan2(sqrt(dlx * dlx + dly * dly), -dlz);
    float8 phi = nb_atan2(dly, dlx);
    return table_at8(h, q, data, theta, select(phi, phi + 2.0f * NB_PI, isless(phi, (float8)(0.0f))));
}

/* a[k] for eight indices k */
inline float8 gather8(__global const float *a, int8 k) {
    return (float8)(a[k.s0], a[k.s1], a[k.s2], a[k.s3], a[k.s4], a[k.s5], a[k.s6], a[k.s7]);
}

/* cd/lm of a table profile resampled on an n × n octahedral map of the luminaire-frame sphere (nadir at
 * its centre; photometry/profile.py: octahedral_coords), bilinear between its (n + 1)² nodes (row-major,
 * the profile's ``octa`` part of the data), toward eight directions: no angle, no search */
inline float8 octahedral8(__global const float *nodes, int n, float8 dlx, float8 dly, float8 dlz) {
    float8 w = -dlz;
    float8 a = 1.0f / (fabs(dlx) + fabs(dly) + fabs(w));
    float8 u = dlx * a, v = dly * a;
    int8 up = isless(w, (float8)(0.0f)); /* the upper hemisphere, folded into the map's corners */
    float8 s = select(u, (1.0f - fabs(v)) * copysign((float8)(1.0f), u), up);
    float8 t = select(v, (1.0f - fabs(u)) * copysign((float8)(1.0f), v), up);
    float8 fu = (s + 1.0f) * (0.5f * n), fv = (t + 1.0f) * (0.5f * n);
    int8 i = clamp(convert_int8(fu), 0, n - 1), j = clamp(convert_int8(fv), 0, n - 1); /* fu, fv >= 0 */
    float8 tu = fu - convert_float8(i), tv = fv - convert_float8(j);
    int8 c = j * (n + 1) + i;
    float8 lo = mix(gather8(nodes, c), gather8(nodes + 1, c), tu);
    float8 hi = mix(gather8(nodes + n + 1, c), gather8(nodes + n + 2, c), tu);
    return mix(lo, hi, tv);
}

inline float8 intensity_cosine8(float8 dlx, float8 dly, float8 dlz, float n) {
    float8 c = -dlz * rsqrt(dlx * dlx + dly * dly + dlz * dlz);
    float8 lobe = (n + 1.0f) / (2.0f * NB_PI) * nb_pow_pos(fmax(c, (float8)(TINY)), (float8)(n));
    return select((float8)(0.0f), lobe, isgreater(c, (float8)(0.0f)));
}

/* Intensity per lumen (cd/lm) of profile p toward direction dl (luminaire frame, any length > 0). */
inline float profile_intensity(int p, float3 dl, __global const ProfileHead *head, __global const float4 *param,
                               __global const float *data) {
    ProfileHead h = head[p];
    if (h.kind == KIND_ISOTROPIC) return 0.25f / NB_PI;
    if (h.kind == KIND_COSINE) return intensity_cosine(dl, param[p].x);
    return intensity_table(h, param[p], data, dl);
}

/* The same for sixteen directions at once (dl: the directions' components, any length > 0), as two
 * halves of eight. */
inline float16 profile_intensity16(int p, float16 dlx, float16 dly, float16 dlz,
                                   __global const ProfileHead *head, __global const float4 *param,
                                   __global const float *data) {
    ProfileHead h = head[p];
    if (h.kind == KIND_ISOTROPIC) return (float16)(0.25f / NB_PI);
#if defined(OCTA) && OCTA /* the aerial program's resampled lookup */
    if (h.kind == KIND_TABLE)
        return (float16)(octahedral8(data + h.octa, OCTA, dlx.lo, dly.lo, dlz.lo),
                         octahedral8(data + h.octa, OCTA, dlx.hi, dly.hi, dlz.hi));
#endif
    float4 q = param[p];
    if (h.kind == KIND_COSINE)
        return (float16)(intensity_cosine8(dlx.lo, dly.lo, dlz.lo, q.x),
                         intensity_cosine8(dlx.hi, dly.hi, dlz.hi, q.x));
    return (float16)(intensity_table8(h, q, data, dlx.lo, dly.lo, dlz.lo),
                     intensity_table8(h, q, data, dlx.hi, dly.hi, dlz.hi));
}

/* Unoccluded direct illuminance (lux) from lamp l at sixteen points p of surfaces with normals n:
 * Φ i(θ, φ) cos θ_s / d², 0 beyond the lamp's reach (horizontal distance² > r2max), where the
 * surface faces away and in lanes not ``active``. lamp_pos: xyz and flux; lamp_rot: 9 per lamp,
 * world → luminaire frame. */
inline float16 direct16(int l, float16 px, float16 py, float16 pz, float16 nx, float16 ny, float16 nz, float r2max,
                        int16 active,
                        __global const float4 *lamp_pos, __global const float *lamp_rot, __global const int *lamp_prof,
                        __global const ProfileHead *head, __global const float4 *param, __global const float *data) {
    float4 q = lamp_pos[l];
    float16 wx = q.x - px, wy = q.y - py, wz = q.z - pz; /* surface → lamp */
    float16 r2 = wx * wx + wy * wy;
    float16 d2 = r2 + wz * wz;
    float16 c = nx * wx + ny * wy + nz * wz;
    __global const float *m = lamp_rot + 9 * l;
    float16 dlx = -(m[0] * wx + m[1] * wy + m[2] * wz), dly = -(m[3] * wx + m[4] * wy + m[5] * wz);
    float16 dlz = -(m[6] * wx + m[7] * wy + m[8] * wz);
    int16 lit = active & islessequal(r2, (float16)(r2max)) & isgreater(c, (float16)(0.0f))
                & isgreater(d2, (float16)(0.0f));
    if (!any(lit)) return (float16)(0.0f);
    float16 e = q.w * profile_intensity16(lamp_prof[l], dlx, dly, dlz, head, param, data) * c / (d2 * sqrt(d2));
    return select((float16)(0.0f), e, lit);
}

/* A packet of shadow rays from sixteen points toward the lamp at q (origins lifted by ``lift`` along n). */
inline Packet16 toward_lamp16(float4 q, float16 px, float16 py, float16 pz, float16 nx, float16 ny, float16 nz,
                              float lift) {
    Packet16 r;
    float16 wx = q.x - px, wy = q.y - py, wz = q.z - pz;
    float16 len = sqrt(wx * wx + wy * wy + wz * wz);
    float16 inv = 1.0f / fmax(len, (float16)(TINY));
    r.ox = px + lift * nx; r.oy = py + lift * ny; r.oz = pz + lift * nz;
    r.dx = wx * inv; r.dy = wy * inv; r.dz = wz * inv;
    r.tmax = len * (1.0f - LAMP_GAP);
    return r;
}

#endif
