/* Aerial light map L: exact unoccluded direct illuminance of every lamp on the floor.
 *
 * E(P) = I(θ, φ) cos θ / d² = Φ · i(θ, φ) · h / d³ for horizontal distance ≤ r_max,
 * with i in cd/lm (profile_intensity) and h the lamp height. A work-item owns a strip
 * of STRIP texels in one row and gathers the lamps binned near its tile: no atomics
 * and a fixed summation order, so the map is deterministic. Lamps are sorted
 * row-major into bins of AERIAL_TILE x AERIAL_TILE texels; bin (bx, by) is tile (bx - reach,
 * by - reach) of the map, so lamps outside the map have bins too.
 */
#include "nightbake.h"

#define STRIP AERIAL_TILE

/* KIND (compile time) is the profile kind of every lamp in a launch: with it fixed, the
 * strip loop has no branches the compiler cannot flatten */
#ifndef KIND
#define KIND KIND_TABLE
#endif

__kernel void aerial(int width, int height, float x0, float y0, int col0, int row0, float texel, float r_max,
                     int bins_x, int bins_y, int reach, int accumulate,
                     __global const int *bin_start,      /* (bins_x*bins_y + 1) CSR into lamps */
                     __global const float4 *lamp_pos,    /* xyz (local, m), w = flux (lm) */
                     __global const float *lamp_rot,     /* 9 per lamp */
                     __global const int *lamp_prof,
                     __global const ProfileHead *prof_head, __global const float4 *prof_param,
                     __global const float *prof_data,
                     __global float *out)                /* (height, width) lux, row 0 at y0 */
{
    int strip = get_global_id(0), gy = get_global_id(1);
    int gx0 = strip * STRIP;
    if (gx0 >= width || gy >= height) return;
    int tbx = gx0 / AERIAL_TILE + reach, tby = gy / AERIAL_TILE + reach;
    /* texel centres from the whole map's origin: a window reproduces the same texels exactly */
    float py = y0 + ((row0 + gy) + 0.5f) * texel;
    float px0 = x0 + ((col0 + gx0) + 0.5f) * texel;
    float r2max = r_max * r_max;
    float acc[STRIP];
    for (int k = 0; k < STRIP; ++k) acc[k] = 0.0f;
    int bx_lo = max(tbx - reach, 0), bx_hi = min(tbx + reach, bins_x - 1);
    for (int by = max(tby - reach, 0); by <= min(tby + reach, bins_y - 1); ++by) {
        int a = bin_start[by * bins_x + bx_lo], b = bin_start[by * bins_x + bx_hi + 1];
        for (int l = a; l < b; ++l) {
            float4 q = lamp_pos[l];
            float dy = py - q.y;
            if (dy * dy > r2max) continue; /* the whole strip is out of reach */
            int p = lamp_prof[l];
            ProfileHead h = prof_head[p];
            float4 pq = prof_param[p];
            __global const float *m = lamp_rot + 9 * l;
            float h2 = q.z * q.z, scale = q.w * q.z;
            for (int k = 0; k < STRIP; ++k) {
                float dx = (x0 + ((col0 + gx0 + k) + 0.5f) * texel) - q.x;
                float r2 = dx * dx + dy * dy;
                float d2 = r2 + h2;
                float3 dl = (float3)(m[0] * dx + m[1] * dy - m[2] * q.z,
                                     m[3] * dx + m[4] * dy - m[5] * q.z,
                                     m[6] * dx + m[7] * dy - m[8] * q.z);
#if KIND == KIND_ISOTROPIC
                float i = 0.25f / NB_PI;
#elif KIND == KIND_COSINE
                float i = intensity_cosine(dl, pq.x);
#else
                float i = intensity_table(h, pq, prof_data, dl);
#endif
                acc[k] += r2 <= r2max ? scale * i / (d2 * sqrt(d2)) : 0.0f;
            }
        }
    }
    for (int k = 0; k < STRIP && gx0 + k < width; ++k) {
        int o = gy * width + gx0 + k;
        out[o] = accumulate ? out[o] + acc[k] : acc[k];
    }
}

/* The facade twin of L: the unoccluded direct illuminance of every lamp within reach, at the centre of
 * each facade texel (no shadows: like L, the light the buildings would get if they hid nothing).
 * Work-item: block b = (chart, x0, y0) of 4 × 4 atlas texels and its lamps
 * lamp_list[lamp_start[b] .. lamp_start[b + 1]), summed in that order; out: the flat atlas array. */
__kernel void aerial_facades(int n_blocks, __global const int4 *block, __global const int *lamp_start,
                             __global const int *lamp_list, float r_max, __global const float4 *lamp_pos,
                             __global const float *lamp_rot, __global const int *lamp_prof,
                             __global const ProfileHead *prof_head, __global const float4 *prof_param,
                             __global const float *prof_data, __global const float4 *tri_normal,
                             __global const float4 *tri_vert, __global const float4 *tri_uv_inv,
                             __global const int *atlas_w, __global const long *atlas_offset,
                             __global const int *owner, __global const int *chart, __global const int *chart_rect,
                             __global float *out)
{
    int b = get_global_id(0);
    if (b >= n_blocks) return;
    int4 bk = block[b];
    int c = bk.y;
    __global const int *rc = chart_rect + 5 * c;
    int at = rc[0], rx = rc[1], ry = rc[2], rw = rc[3], rh = rc[4];
    int W = atlas_w[at];
    long off = atlas_offset[at];
    float16 px, py, pz, nx, ny, nz;
    int16 valid = (int16)(0);
    for (int k = 0; k < LANES; ++k) {
        int x = bk.z + k % BLOCK, y = bk.w + k / BLOCK;
        int o = x < rx + rw && y < ry + rh ? owner[off + (long)y * W + x] : -1;
        bool ok = o >= 0 && chart[off + (long)y * W + x] == c && as_int(tri_normal[o].w) != MAT_GLASS;
        o = ok ? o : 0;
        float4 m = tri_uv_inv[2 * o], u0 = tri_uv_inv[2 * o + 1], n = tri_normal[o];
        float du = x + 0.5f - u0.x, dv = y + 0.5f - u0.y;
        float bu = m.x * du + m.y * dv, bv = m.z * du + m.w * dv;
        float3 p = tri_vert[3 * o].xyz + bu * tri_vert[3 * o + 1].xyz + bv * tri_vert[3 * o + 2].xyz;
        px[k] = p.x; py[k] = p.y; pz[k] = p.z;
        nx[k] = n.x; ny[k] = n.y; nz[k] = n.z;
        valid[k] = ok ? -1 : 0;
    }
    float16 e = (float16)(0.0f);
    for (int i = lamp_start[b]; i < lamp_start[b + 1]; ++i)
        e += direct16(lamp_list[i], px, py, pz, nx, ny, nz, r_max * r_max, valid, lamp_pos, lamp_rot, lamp_prof,
                      prof_head, prof_param, prof_data);
    for (int k = 0; k < LANES; ++k) {
        int x = bk.z + k % BLOCK, y = bk.w + k / BLOCK;
        if (valid[k]) out[off + (long)y * W + x] = e[k];
    }
}
