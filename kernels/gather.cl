/* Direct light gathered per texel: every texel asks the lamp instead of waiting for photons.
 *
 * A texel's value is the mean over a fixed pattern of N sub-texel points (``pattern``, in
 * texel units) of E = Φ i(θ, φ) cos θ_s / d² · V, with i the lamp's profile (cd/lm), θ_s
 * the angle between the surface normal and the direction to the lamp (back-facing: 0), d
 * the distance and V the visibility of the lamp through the buildings. Points beyond the
 * lamp's reach (horizontal distance r_max, the photons' cylinder) receive nothing.
 *
 * A work-item owns a 4 × 4 block of texels, sixteen lanes of float16 arithmetic; visibility
 * comes from the receiver's shadow polygons (nightbake/shadows.py) or from a packet of
 * sixteen shadow rays. One work-item sums its points in a fixed order: the maps do not depend
 * on how lamps are batched.
 */
#include "nightbake.h"

#define LAMP_ARGS __global const float4 *lamp_pos, __global const float *lamp_rot, __global const int *lamp_prof, \
                  __global const ProfileHead *prof_head, __global const float4 *prof_param, \
                  __global const float *prof_data
#define LAMP_PASS lamp_pos, lamp_rot, lamp_prof, prof_head, prof_param, prof_data
#define BVH_ARGS __global const float4 *nodes, __global const float4 *tris, int n_nodes

#define LANE_X (float16)(0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3)
#define LANE_Y (float16)(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3)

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

/* Floor slots: slot l covers the global floor texels [origin.x, origin.x + side) × [origin.y, ...),
 * texel (a, b) spanning [a t, (a + 1) t) × [b t, (b + 1) t). ``state`` per texel: 0 free floor,
 * 1 under a building (value 0, as the photon maps), 2 free floor beside a building, whose points
 * inside the building do not count (the texel holds the illuminance of its free part).
 * Visibility: the slot's shadow polygons (``raster``; slot l's tiles from l · tiles_x²) or shadow rays. */
__kernel void gather_floor(int n_slots, int side, float texel, float r_max, __global const int2 *slot_origin,
                           LAMP_ARGS, int n_samples, __global const float2 *pattern, BVH_ARGS,
                           __global const float4 *tri_normal, float z_top, __global const uchar *state,
                           int raster, __global const float4 *poly_edges, __global const int *tile_start,
                           __global const int *tile_poly, int tiles_x, __global float *out)
{
    int bx = get_global_id(0), by = get_global_id(1), l = get_global_id(2);
    if (4 * bx >= side || 4 * by >= side || l >= n_slots) return;
    float4 q = lamp_pos[l];
    int2 org = slot_origin[l];
    long base = (long)l * side * side;
    /* the block's nearest point to the lamp: beyond the reach, it is dark */
    float x0 = (org.x + 4 * bx) * texel, y0 = (org.y + 4 * by) * texel;
    float cx = clamp(q.x, x0, x0 + 4 * texel) - q.x, cy = clamp(q.y, y0, y0 + 4 * texel) - q.y;
    bool reach = cx * cx + cy * cy <= r_max * r_max;
    int16 valid = (int16)(0), edge = (int16)(0);
    for (int k = 0; k < 16; ++k) {
        int x = 4 * bx + (k & 3), y = 4 * by + (k >> 2);
        uchar st = reach && x < side && y < side ? state[base + (long)y * side + x] : 1;
        valid[k] = st != 1 ? -1 : 0;
        edge[k] = st == 2 ? -1 : 0;
    }
    float16 acc = (float16)(0.0f), counted = (float16)(0.0f);
    if (any(valid)) {
        float16 tx = (float)(4 * bx) + LANE_X, ty = (float)(4 * by) + LANE_Y;
        const float16 zero = (float16)(0.0f), one = (float16)(1.0f);
        int tile = l * tiles_x * tiles_x + (4 * by / SHADOW_TILE) * tiles_x + 4 * bx / SHADOW_TILE;
        for (int s = 0; s < n_samples; ++s) {
            float2 f = pattern[s];
            float16 x = tx + f.x, y = ty + f.y;
            float16 px = ((float)org.x + x) * texel, py = ((float)org.y + y) * texel;
            int16 free = valid;
            if (any(edge)) { /* beside a building: is the point inside it (a ray up meets a roof from below)? */
                for (int k = 0; k < 16; ++k) {
                    if (!edge[k]) continue;
                    Hit h = closest_hit(nodes, tris, n_nodes, (float3)(px[k], py[k], 1e-3f),
                                        (float3)(0.0f, 0.0f, 1.0f), 0.0f, z_top + 1.0f);
                    if (h.prim >= 0 && tri_normal[h.prim].z > 0.0f) free[k] = 0;
                }
            }
            counted += select(zero, one, free);
            float16 rx = px - q.x, ry = py - q.y;
            int16 live = free & islessequal(rx * rx + ry * ry, (float16)(r_max * r_max));
            if (raster) { /* the shadow polygons first: no light to compute where the lamp is hidden */
                live &= ~shadowed16(x, y, tile_start[tile], tile_start[tile + 1], tile_poly, poly_edges, live);
                acc += direct16(l, px, py, zero, zero, zero, one, r_max * r_max, live, LAMP_PASS);
            } else {
                float16 e = direct16(l, px, py, zero, zero, zero, one, r_max * r_max, live, LAMP_PASS);
                live &= isgreater(e, zero);
                int16 blocked = occluded16(nodes, tris, n_nodes, toward_lamp16(q, px, py, zero, zero, zero, one, 0.0f),
                                           live);
                acc += select(zero, e, live & ~blocked);
            }
        }
    }
    float16 value = select((float16)(0.0f), acc / fmax(counted, 1.0f), isgreater(counted, (float16)(0.0f)));
    for (int k = 0; k < 16; ++k) {
        int x = 4 * bx + (k & 3), y = 4 * by + (k >> 2);
        if (x < side && y < side) out[base + (long)y * side + x] = value[k];
    }
}

/* Facade texels: block b = (lamp slot, chart, x0, y0) covers atlas texels [x0, x0 + 4) × [y0, y0 + 4),
 * clipped to the chart's rectangle; texels of other charts, glass and texels no triangle owns stay 0.
 * A sub-texel point is placed on the texel owner's plane through its UV map. Output: out[16 b + k],
 * lane k = texel (x0 + k % 4, y0 + k / 4). */
__kernel void gather_facade(int n_blocks, __global const int4 *block, float r_max, LAMP_ARGS, int n_samples,
                            __global const float2 *pattern, BVH_ARGS, __global const float4 *tri_normal,
                            __global const float4 *tri_vert, __global const float4 *tri_uv_inv,
                            __global const int *atlas_w, __global const long *atlas_offset,
                            __global const int *owner, __global const int *chart, __global const int *chart_rect,
                            __global float *out)
{
    int b = get_global_id(0);
    if (b >= n_blocks) return;
    int4 bk = block[b];
    int l = bk.x, c = bk.y;
    __global const int *rc = chart_rect + 5 * c;
    int at = rc[0], rx = rc[1], ry = rc[2], rw = rc[3], rh = rc[4];
    int W = atlas_w[at];
    long off = atlas_offset[at];
    float4 q = lamp_pos[l];
    /* each lane's surface: the point at its texel's corner and the steps along the atlas axes */
    float16 p0x, p0y, p0z, ux, uy, uz, vx, vy, vz, nx, ny, nz;
    int16 valid = (int16)(0);
    for (int k = 0; k < 16; ++k) {
        int x = bk.z + (k & 3), y = bk.w + (k >> 2);
        int o = x < rx + rw && y < ry + rh ? owner[off + (long)y * W + x] : -1;
        bool ok = o >= 0 && chart[off + (long)y * W + x] == c && as_int(tri_normal[o].w) != MAT_GLASS;
        o = ok ? o : 0;
        float4 m = tri_uv_inv[2 * o], u0 = tri_uv_inv[2 * o + 1];
        float4 v0 = tri_vert[3 * o], e1 = tri_vert[3 * o + 1], e2 = tri_vert[3 * o + 2], n = tri_normal[o];
        float du = x - u0.x, dv = y - u0.y;
        float bu = m.x * du + m.y * dv, bv = m.z * du + m.w * dv;
        p0x[k] = v0.x + bu * e1.x + bv * e2.x; p0y[k] = v0.y + bu * e1.y + bv * e2.y; p0z[k] = v0.z + bu * e1.z + bv * e2.z;
        ux[k] = m.x * e1.x + m.z * e2.x; uy[k] = m.x * e1.y + m.z * e2.y; uz[k] = m.x * e1.z + m.z * e2.z;
        vx[k] = m.y * e1.x + m.w * e2.x; vy[k] = m.y * e1.y + m.w * e2.y; vz[k] = m.y * e1.z + m.w * e2.z;
        nx[k] = n.x; ny[k] = n.y; nz[k] = n.z;
        valid[k] = ok ? -1 : 0;
    }
    float16 acc = (float16)(0.0f);
    const float16 zero = (float16)(0.0f);
    if (any(valid)) {
        for (int s = 0; s < n_samples; ++s) {
            float2 f = pattern[s];
            float16 px = p0x + f.x * ux + f.y * vx, py = p0y + f.x * uy + f.y * vy, pz = p0z + f.x * uz + f.y * vz;
            float16 e = direct16(l, px, py, pz, nx, ny, nz, r_max * r_max, valid, LAMP_PASS);
            int16 live = valid & isgreater(e, zero);
            if (!any(live)) continue;
            /* off the surface, so it does not shadow itself */
            int16 blocked = occluded16(nodes, tris, n_nodes, toward_lamp16(q, px, py, pz, nx, ny, nz, SHADOW_OFFSET),
                                       live);
            acc += select(zero, e, live & ~blocked);
        }
    }
    vstore16(acc * (1.0f / (float)n_samples), b, out);
}

/* The facade blocks' extents: block b = (chart, x0, y0) → how many of its sixteen texels the chart
 * owns (glass aside) and the box of their centres (xyz min in lo, max in hi; w = count). */
__kernel void facade_block_bounds(int n_blocks, __global const int4 *block, __global const float4 *tri_normal,
                                  __global const float4 *tri_vert, __global const float4 *tri_uv_inv,
                                  __global const int *atlas_w, __global const long *atlas_offset,
                                  __global const int *owner, __global const int *chart, __global const int *chart_rect,
                                  __global float4 *lo, __global float4 *hi)
{
    int b = get_global_id(0);
    if (b >= n_blocks) return;
    int4 bk = block[b];
    int c = bk.y;
    __global const int *rc = chart_rect + 5 * c;
    int at = rc[0], rx = rc[1], ry = rc[2], rw = rc[3], rh = rc[4];
    int W = atlas_w[at];
    long off = atlas_offset[at];
    float3 mn = (float3)(INFINITY), mx = (float3)(-INFINITY);
    int n = 0;
    for (int k = 0; k < 16; ++k) {
        int x = bk.z + (k & 3), y = bk.w + (k >> 2);
        if (x >= rx + rw || y >= ry + rh) continue;
        long t = off + (long)y * W + x;
        int o = owner[t];
        if (o < 0 || chart[t] != c || as_int(tri_normal[o].w) == MAT_GLASS) continue;
        float4 m = tri_uv_inv[2 * o], u0 = tri_uv_inv[2 * o + 1];
        float du = x + 0.5f - u0.x, dv = y + 0.5f - u0.y;
        float bu = m.x * du + m.y * dv, bv = m.z * du + m.w * dv;
        float3 p = tri_vert[3 * o].xyz + bu * tri_vert[3 * o + 1].xyz + bv * tri_vert[3 * o + 2].xyz;
        mn = fmin(mn, p);
        mx = fmax(mx, p);
        ++n;
    }
    lo[b] = (float4)(mn, (float)n);
    hi[b] = (float4)(mx, 0.0f);
}
