/* Closest hits of arbitrary rays against the buildings BVH and the floor (compose, tests). */
#include "nightbake.h"

__kernel void closest_hits(__global const float4 *nodes, __global const float4 *tris, int n_nodes,
                           __global const float4 *origin,  /* xyz, w = tmax */
                           __global const float4 *dir,     /* xyz (need not be unit), w unused */
                           int n,
                           __global float4 *out)           /* t, as_float(prim), u, v */
{
    int i = get_global_id(0);
    if (i >= n) return;
    float4 o = origin[i];
    Hit h = closest_hit(nodes, tris, n_nodes, o.xyz, dir[i].xyz, 0.0f, o.w);
    out[i] = (float4)(h.t, as_float(h.prim), h.u, h.v);
}

/* Rays first .. first + LANES - 1 as a packet (origin.w: the segment's length); lanes past n repeat the
 * last ray and are inactive. */
inline int16 load16(__global const float4 *origin, __global const float4 *dir, int n, int first, Packet16 *r) {
    int16 active;
    for (int k = 0; k < LANES; ++k) {
        int i = min(first + k, n - 1);
        float4 o = origin[i], d = dir[i];
        r->ox[k] = o.x; r->oy[k] = o.y; r->oz[k] = o.z; r->tmax[k] = o.w;
        r->dx[k] = d.x; r->dy[k] = d.y; r->dz[k] = d.z;
        active[k] = first + k < n ? -1 : 0;
    }
    return active;
}

/* The same for coherent rays (neighbouring pixels): LANES consecutive rays in one packet. */
__kernel void closest_hits16(__global const float4 *nodes, __global const float4 *tris, int n_nodes,
                             __global const float4 *origin, __global const float4 *dir, int n,
                             __global float4 *out)
{
    int g = get_global_id(0);
    if (LANES * g >= n) return;
    Packet16 r;
    int16 active = load16(origin, dir, n, LANES * g, &r);
    Hits16 h = closest16(nodes, tris, n_nodes, r, active);
    for (int k = 0; k < LANES && LANES * g + k < n; ++k)
        out[LANES * g + k] = (float4)(h.t[k], as_float(h.prim[k]), h.u[k], h.v[k]);
}

/* Shadow rays: whether anything blocks each segment origin → origin + tmax · dir (LANES consecutive
 * rays, coherent, in one packet); out: 1 blocked, 0 free. */
__kernel void any_hits16(__global const float4 *nodes, __global const float4 *tris, int n_nodes,
                         __global const float4 *origin, __global const float4 *dir, int n, __global uchar *out)
{
    int g = get_global_id(0);
    if (LANES * g >= n) return;
    Packet16 r;
    int16 active = load16(origin, dir, n, LANES * g, &r);
    int16 blocked = occluded16(nodes, tris, n_nodes, r, active);
    for (int k = 0; k < LANES && LANES * g + k < n; ++k) out[LANES * g + k] = blocked[k] ? 1 : 0;
}
