/* Direct light gathered per texel: every texel asks the lamp instead of waiting for photons.
 *
 * A texel's value is the mean over a fixed pattern of N sub-texel points (``pattern``, in
 * texel units) of E = Φ i(θ, φ) cos θ_s / d² · V, with i the lamp's profile (cd/lm), θ_s
 * the angle between the surface normal and the direction to the lamp (back-facing: 0), d
 * the distance and V the visibility of the lamp through the buildings. Points beyond the
 * lamp's reach (horizontal distance r_max, the photons' cylinder) receive nothing.
 *
 * Where a shadow edge crosses a texel (some of its points lit, some in shadow), or the lamp is
 * within EDGE_NEAR texels (the light changes fast there), the texel is flagged, and its value
 * becomes the mean over a finer pattern (``edge_pattern``) in a second pass: one work-item per
 * flagged texel, its points sixteen to a packet.
 *
 * A work-item of the first pass owns a 4 × 4 block of texels, sixteen lanes of float16
 * arithmetic; visibility comes from the receiver's shadow polygons (nightbake/shadows.py)
 * or from packets of sixteen shadow rays. Every value is summed in a fixed order by one
 * work-item: the maps do not depend on how lamps are batched.
 */
#include "nightbake.h"

#define LAMP_ARGS __global const float4 *lamp_pos, __global const float *lamp_rot, __global const int *lamp_prof, \
                  __global const ProfileHead *prof_head, __global const float4 *prof_param, \
                  __global const float *prof_data
#define LAMP_PASS lamp_pos, lamp_rot, lamp_prof, prof_head, prof_param, prof_data
#define BVH_ARGS __global const float4 *nodes, __global const float4 *tris, int n_nodes
/* floor slots: slot l covers the global floor texels [origin.x, origin.x + side) × [origin.y, ...), texel
 * (a, b) spanning [a t, (a + 1) t) × [b t, (b + 1) t); state and shadow polygons per slot (see gather_floor);
 * the scalars in one struct (FloorSlots, nightbake/device/contract.py), the buffers beside it */
#define FLOOR_ARGS FloorSlots fs, __global const int2 *slot_origin, __global const float4 *tri_normal, \
                   __global const uchar *state, __global const float4 *poly_edges, __global const int *tile_start, \
                   __global const int *tile_poly
#define FLOOR_PASS fs, slot_origin, tri_normal, state, poly_edges, tile_start, tile_poly
/* facade texels: atlases, owners, charts, and each triangle's vertices and UV → barycentric map */
#define TEXEL_ARGS __global const float4 *tri_normal, __global const float4 *tri_vert, \
                   __global const float4 *tri_uv_inv, __global const int *atlas_w, __global const long *atlas_offset, \
                   __global const int *owner, __global const int *chart, __global const int *chart_rect
#define TEXEL_PASS tri_normal, tri_vert, tri_uv_inv, atlas_w, atlas_offset, owner, chart, chart_rect

#define LANE_X (float16)(0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3)
#define LANE_Y (float16)(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3)
#define LANE_ID (float16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)

/* Lanes whose texel a shadow edge crosses (some of its points lit, some dark) or whose texel (centre p)
 * lies within EDGE_NEAR texels (of size t) of the lamp at q, where the light changes too fast across a
 * texel for a few points to average it: they take the finer pattern. */
inline int16 uneven(float16 lit, float16 dark, float4 q, float16 px, float16 py, float16 pz, float t) {
    float16 dx = px - q.x, dy = py - q.y, dz = pz - q.z;
    float r = EDGE_NEAR * t;
    return (isgreater(lit, (float16)(0.0f)) & isgreater(dark, (float16)(0.0f)))
           | isless(dx * dx + dy * dy + dz * dz, (float16)(r * r));
}

/* Which lanes lie in one of the shadow polygons first..last of a receiver tile: points (x, y) in the
 * receiver's texel frame, polygons as MAX_EDGES half-planes each (nightbake/shadows.py). */
inline int16 shadowed16(float16 x, float16 y, int first, int last, __global const int *tile_poly,
                        __global const float4 *poly_edges, int16 live) {
    int16 blocked = (int16)(0);
    for (int i = first; i < last && any(live & ~blocked); ++i) {
        __global const float4 *e = poly_edges + MAX_EDGES * tile_poly[i];
        int16 in = live & ~blocked;
        for (int j = 0; j < MAX_EDGES; ++j) {
            float4 h = e[j];
            in &= isgreaterequal(h.x * x + h.y * y + h.z, (float16)(0.0f));
        }
        blocked |= in;
    }
    return blocked;
}

/* The light of sixteen floor points of slot l (slot texel frame x, y) and which of them count (points
 * inside a building, sought only where ``beside`` says a building is near, do not). */
inline float16 floor_light16(int l, float16 x, float16 y, int16 live, int16 beside, int tile, int16 *counts,
                             int16 *dark, FLOOR_ARGS, LAMP_ARGS, BVH_ARGS) {
    const float16 zero = (float16)(0.0f), one = (float16)(1.0f);
    float4 q = lamp_pos[l];
    int2 org = slot_origin[l];
    float16 px = ((float)org.x + x) * fs.texel, py = ((float)org.y + y) * fs.texel;
    int16 free = live;
    if (any(beside & live)) { /* beside a building: is the point inside it (a ray up meets a roof from below)? */
        for (int k = 0; k < LANES; ++k) {
            if (!(beside[k] && live[k])) continue;
            Hit h = closest_hit(nodes, tris, n_nodes, (float3)(px[k], py[k], ABOVE_FLOOR), (float3)(0.0f, 0.0f, 1.0f),
                                0.0f, fs.z_top + 1.0f);
            if (h.prim >= 0 && tri_normal[h.prim].z > 0.0f) free[k] = 0;
        }
    }
    *counts = free;
    float16 rx = px - q.x, ry = py - q.y;
    int16 lit = free & islessequal(rx * rx + ry * ry, (float16)(fs.r_max * fs.r_max));
    if (fs.raster) { /* the shadow polygons first: no light to compute where the lamp is hidden */
        *dark = shadowed16(x, y, tile_start[tile], tile_start[tile + 1], tile_poly, poly_edges, lit);
        return direct16(l, px, py, zero, zero, zero, one, fs.r_max * fs.r_max, lit & ~*dark, LAMP_PASS);
    }
    float16 e = direct16(l, px, py, zero, zero, zero, one, fs.r_max * fs.r_max, lit, LAMP_PASS);
    lit &= isgreater(e, zero);
    *dark = occluded16(nodes, tris, n_nodes, toward_lamp16(q, px, py, zero, zero, zero, one, 0.0f), lit);
    return select(zero, e, lit & ~*dark);
}

/* Floor slots. ``state`` per texel: 0 free floor, 1 under a building (value 0, as the photon maps),
 * 2 free floor beside a building, whose points inside the building do not count (the texel holds the
 * illuminance of its free part). Visibility: the slot's shadow polygons (``raster``; slot l's tiles
 * from l · tiles_x²) or shadow rays. Writes each texel's value, and whether it needs the finer pattern. */
__kernel void gather_floor(FLOOR_ARGS, LAMP_ARGS, int n_samples, __global const float2 *pattern, int n_edge,
                           BVH_ARGS, __global float *out, __global uchar *edge)
{
    int bx = get_global_id(0), by = get_global_id(1), l = get_global_id(2);
    if (BLOCK * bx >= fs.side || BLOCK * by >= fs.side || l >= fs.n_slots) return;
    float4 q = lamp_pos[l];
    int2 org = slot_origin[l];
    long base = (long)l * fs.side * fs.side;
    /* the block's nearest point to the lamp: beyond the reach, it is dark */
    float x0 = (org.x + BLOCK * bx) * fs.texel, y0 = (org.y + BLOCK * by) * fs.texel;
    float cx = clamp(q.x, x0, x0 + BLOCK * fs.texel) - q.x, cy = clamp(q.y, y0, y0 + BLOCK * fs.texel) - q.y;
    bool reach = cx * cx + cy * cy <= fs.r_max * fs.r_max;
    int16 valid = (int16)(0), beside = (int16)(0);
    for (int k = 0; k < LANES; ++k) {
        int x = BLOCK * bx + k % BLOCK, y = BLOCK * by + k / BLOCK;
        uchar st = reach && x < fs.side && y < fs.side ? state[base + (long)y * fs.side + x] : 1;
        valid[k] = st != 1 ? -1 : 0;
        beside[k] = st == 2 ? -1 : 0;
    }
    const float16 zero = (float16)(0.0f), one = (float16)(1.0f);
    float16 tx = (float)(BLOCK * bx) + LANE_X, ty = (float)(BLOCK * by) + LANE_Y;
    int tile = l * fs.tiles_x * fs.tiles_x + (BLOCK * by / SHADOW_TILE) * fs.tiles_x + BLOCK * bx / SHADOW_TILE;
    float16 acc = zero, counted = zero, lit = zero, dark = zero;
    for (int s = 0; s < n_samples && any(valid); ++s) {
        float2 f = pattern[s];
        int16 free, shadowed;
        float16 c = floor_light16(l, tx + f.x, ty + f.y, valid, beside, tile, &free, &shadowed, FLOOR_PASS,
                                  LAMP_PASS, nodes, tris, n_nodes);
        acc += c;
        counted += select(zero, one, free);
        lit += select(zero, one, isgreater(c, zero));
        dark += select(zero, one, shadowed);
    }
    float16 value = select(zero, acc / fmax(counted, one), isgreater(counted, zero));
    int16 fine = n_edge > 0 ? valid & uneven(lit, dark, q, ((float)org.x + tx + 0.5f) * fs.texel,
                                             ((float)org.y + ty + 0.5f) * fs.texel, zero, fs.texel) : (int16)(0);
    for (int k = 0; k < LANES; ++k) {
        int x = BLOCK * bx + k % BLOCK, y = BLOCK * by + k / BLOCK;
        if (x < fs.side && y < fs.side) {
            out[base + (long)y * fs.side + x] = value[k];
            edge[base + (long)y * fs.side + x] = fine[k] ? 1 : 0;
        }
    }
}

/* The flagged floor texels again, with the finer pattern: one work-item a texel, its points as lanes. */
__kernel void gather_floor_edges(FLOOR_ARGS, LAMP_ARGS, int n_edge, __global const float2 *edge_pattern, BVH_ARGS,
                                 __global float *out, __global const uchar *edge)
{
    int x = get_global_id(0), y = get_global_id(1), l = get_global_id(2);
    if (x >= fs.side || y >= fs.side || l >= fs.n_slots) return;
    long t = ((long)l * fs.side + y) * fs.side + x;
    if (!edge[t]) return;
    const float16 zero = (float16)(0.0f), one = (float16)(1.0f);
    int16 beside = (int16)(state[t] == 2 ? -1 : 0);
    int tile = l * fs.tiles_x * fs.tiles_x + (y / SHADOW_TILE) * fs.tiles_x + x / SHADOW_TILE;
    float acc = 0.0f, counted = 0.0f;
    for (int s0 = 0; s0 < n_edge; s0 += LANES) {
        float16 fx, fy;
        for (int k = 0; k < LANES; ++k) {
            float2 f = edge_pattern[min(s0 + k, n_edge - 1)];
            fx[k] = f.x; fy[k] = f.y;
        }
        int16 live = islessequal(LANE_ID, (float16)(n_edge - 1 - s0));
        int16 free, shadowed;
        float16 c = floor_light16(l, (float)x + fx, (float)y + fy, live, beside, tile, &free, &shadowed, FLOOR_PASS,
                                  LAMP_PASS, nodes, tris, n_nodes);
        for (int k = 0; k < LANES; ++k) { acc += free[k] ? c[k] : 0.0f; counted += free[k] ? 1.0f : 0.0f; }
    }
    out[t] = counted > 0.0f ? acc / counted : 0.0f;
}

/* A facade texel's surface (atlas texel x, y of chart c): the point at its corner, the steps along the
 * atlas axes, its normal; false for texels of other charts, glass and texels no triangle owns. */
inline bool texel_frame(int c, int x, int y, float3 *p0, float3 *u, float3 *v, float3 *n, TEXEL_ARGS) {
    __global const int *rc = chart_rect + 5 * c;
    int at = rc[0], rx = rc[1], ry = rc[2], rw = rc[3], rh = rc[4];
    long t = atlas_offset[at] + (long)y * atlas_w[at] + x;
    int o = x < rx + rw && y < ry + rh ? owner[t] : -1;
    bool ok = o >= 0 && chart[t] == c && as_int(tri_normal[o].w) != MAT_GLASS;
    o = ok ? o : 0;
    float4 m = tri_uv_inv[2 * o], u0 = tri_uv_inv[2 * o + 1];
    float3 v0 = tri_vert[3 * o].xyz, e1 = tri_vert[3 * o + 1].xyz, e2 = tri_vert[3 * o + 2].xyz;
    float du = x - u0.x, dv = y - u0.y;
    *p0 = v0 + (m.x * du + m.y * dv) * e1 + (m.z * du + m.w * dv) * e2;
    *u = m.x * e1 + m.z * e2;
    *v = m.y * e1 + m.w * e2;
    *n = tri_normal[o].xyz;
    return ok;
}

/* The light of sixteen facade points p (normals n) from lamp l, shadows included. */
inline float16 facade_light16(int l, float16 px, float16 py, float16 pz, float16 nx, float16 ny, float16 nz,
                              int16 live, float r_max, int16 *dark, LAMP_ARGS, BVH_ARGS) {
    const float16 zero = (float16)(0.0f);
    float16 e = direct16(l, px, py, pz, nx, ny, nz, r_max * r_max, live, LAMP_PASS);
    live &= isgreater(e, zero);
    *dark = (int16)(0);
    if (!any(live)) return zero;
    /* shadow rays leave the surface a little, so it does not shadow itself */
    *dark = occluded16(nodes, tris, n_nodes, toward_lamp16(lamp_pos[l], px, py, pz, nx, ny, nz, SHADOW_OFFSET), live);
    return select(zero, e, live & ~*dark);
}

/* Facade texels: block b = (lamp slot, chart, x0, y0) covers atlas texels [x0, x0 + 4) × [y0, y0 + 4),
 * clipped to the chart's rectangle. A sub-texel point is placed on the texel owner's plane through its
 * UV map. Output out[LANES b + k] (and its flag edge[LANES b + k]), lane k = texel
 * (x0 + k % BLOCK, y0 + k / BLOCK). */
__kernel void gather_facade(int n_blocks, __global const int4 *block, float r_max, float texel, LAMP_ARGS,
                            int n_samples, __global const float2 *pattern, int n_edge, BVH_ARGS, TEXEL_ARGS,
                            __global float *out, __global uchar *edge)
{
    int b = get_global_id(0);
    if (b >= n_blocks) return;
    int4 bk = block[b];
    int l = bk.x;
    float16 p0x, p0y, p0z, ux, uy, uz, vx, vy, vz, nx, ny, nz;
    int16 valid;
    for (int k = 0; k < LANES; ++k) {
        float3 p0, u, v, n;
        valid[k] = texel_frame(bk.y, bk.z + k % BLOCK, bk.w + k / BLOCK, &p0, &u, &v, &n, TEXEL_PASS) ? -1 : 0;
        p0x[k] = p0.x; p0y[k] = p0.y; p0z[k] = p0.z; ux[k] = u.x; uy[k] = u.y; uz[k] = u.z;
        vx[k] = v.x; vy[k] = v.y; vz[k] = v.z; nx[k] = n.x; ny[k] = n.y; nz[k] = n.z;
    }
    const float16 zero = (float16)(0.0f);
    float16 acc = zero, lit = zero, dark = zero;
    for (int s = 0; s < n_samples && any(valid); ++s) {
        float2 f = pattern[s];
        int16 shadowed;
        float16 c = facade_light16(l, p0x + f.x * ux + f.y * vx, p0y + f.x * uy + f.y * vy, p0z + f.x * uz + f.y * vz,
                                   nx, ny, nz, valid, r_max, &shadowed, LAMP_PASS, nodes, tris, n_nodes);
        acc += c;
        lit += select(zero, (float16)(1.0f), isgreater(c, zero));
        dark += select(zero, (float16)(1.0f), shadowed);
    }
    int16 fine = n_edge > 0 ? valid & uneven(lit, dark, lamp_pos[l], p0x + 0.5f * (ux + vx), p0y + 0.5f * (uy + vy),
                                             p0z + 0.5f * (uz + vz), texel) : (int16)(0);
    vstore16(acc * (1.0f / (float)n_samples), b, out);
    for (int k = 0; k < LANES; ++k) edge[LANES * b + k] = fine[k] ? 1 : 0;
}

/* The flagged facade texels again, with the finer pattern: one work-item a texel, its points as lanes. */
__kernel void gather_facade_edges(int n_blocks, __global const int4 *block, float r_max, LAMP_ARGS, int n_edge,
                                  __global const float2 *edge_pattern, BVH_ARGS, TEXEL_ARGS, __global float *out,
                                  __global const uchar *edge)
{
    int i = get_global_id(0);
    if (i >= LANES * n_blocks || !edge[i]) return;
    int4 bk = block[i / LANES];
    int k = i % LANES;
    float3 p0, u, v, n;
    texel_frame(bk.y, bk.z + k % BLOCK, bk.w + k / BLOCK, &p0, &u, &v, &n, TEXEL_PASS);
    float acc = 0.0f;
    for (int s0 = 0; s0 < n_edge; s0 += LANES) {
        float16 fx, fy;
        for (int j = 0; j < LANES; ++j) {
            float2 f = edge_pattern[min(s0 + j, n_edge - 1)];
            fx[j] = f.x; fy[j] = f.y;
        }
        int16 live = islessequal(LANE_ID, (float16)(n_edge - 1 - s0)), shadowed;
        float16 c = facade_light16(bk.x, p0.x + fx * u.x + fy * v.x, p0.y + fx * u.y + fy * v.y,
                                   p0.z + fx * u.z + fy * v.z, (float16)(n.x), (float16)(n.y), (float16)(n.z), live,
                                   r_max, &shadowed, LAMP_PASS, nodes, tris, n_nodes);
        for (int j = 0; j < LANES; ++j) acc += live[j] ? c[j] : 0.0f;
    }
    out[i] = acc / (float)n_edge;
}

/* The facade blocks' extents: block b = (chart, x0, y0) → how many of its sixteen texels the chart
 * owns (glass aside) and the box of their centres (xyz min in lo, max in hi; w = count). */
__kernel void facade_block_bounds(int n_blocks, __global const int4 *block, TEXEL_ARGS, __global float4 *lo,
                                  __global float4 *hi)
{
    int b = get_global_id(0);
    if (b >= n_blocks) return;
    int4 bk = block[b];
    float3 mn = (float3)(INFINITY), mx = (float3)(-INFINITY);
    int count = 0;
    for (int k = 0; k < LANES; ++k) {
        float3 p0, u, v, n;
        if (!texel_frame(bk.y, bk.z + k % BLOCK, bk.w + k / BLOCK, &p0, &u, &v, &n, TEXEL_PASS)) continue;
        float3 p = p0 + 0.5f * (u + v);
        mn = fmin(mn, p);
        mx = fmax(mx, p);
        ++count;
    }
    lo[b] = (float4)(mn, (float)count);
    hi[b] = (float4)(mx, 0.0f);
}
