/* Aerial light map L: exact unoccluded direct illuminance of every lamp on the floor.
 *
 * E(P) = I(θ, φ) cos θ / d² = Φ · i(θ, φ) · h / d³ for horizontal distance ≤ r_max,
 * with i in cd/lm (profile_intensity) and h the lamp height, gathered per texel from the
 * lamps whose reach meets its tile (a list per tile the host builds).
 */
/* OCTA > 0: tables are read resampled on an OCTA × OCTA octahedral map ([aerial] lookup = "resampled"),
 * here and in nightbake.h's profile_intensity16 (the facade twin) */
#ifndef OCTA
#define OCTA 0
#endif
#include "nightbake.h"

/* KIND (compile time) is the profile kind of every lamp in a launch: with it fixed, the
 * lamp loop has no branches the compiler cannot flatten */
#ifndef KIND
#define KIND KIND_TABLE
#endif

#if AERIAL_STRIP != 8
#error "a work-item of the aerial kernel sums its strip as one float8: contract.py must have AERIAL_STRIP = 8"
#endif

/* One work-item a strip of AERIAL_STRIP texels along x (a float8: AVX2's vector), one work-group a tile of
 * AERIAL_TILE² texels aligned to the whole map's tile grid: the group loops over its tile's lamps
 * (tile_lamp[tile_start[t] .. tile_start[t + 1]), those whose reach meets the tile, in lamp order); no
 * atomics, and each texel sums the same lamps in the same order however the map is windowed. */
__kernel __attribute__((reqd_work_group_size(AERIAL_TILE / AERIAL_STRIP, AERIAL_TILE, 1)))
void aerial(int width, int height, float x0, float y0, int col0, int row0, float texel, float r_max,
            int tiles_x, int accumulate,
            __global const int *tile_start, __global const int *tile_lamp,
            __global const float4 *lamp_pos,    /* xyz (local, m), w = flux (lm) */
            __global const float *lamp_rot,     /* 9 per lamp */
            __global const int *lamp_prof,
            __global const ProfileHead *prof_head, __global const float4 *prof_param,
            __global const float *prof_data,
            __global float *out)                /* (height, width) lux, row 0 at y0 */
{
    int gx = AERIAL_STRIP * get_global_id(0), gy = get_global_id(1);
    int t = get_group_id(1) * tiles_x + get_group_id(0);
    /* texel centres from the whole map's origin: a window reproduces the same texels exactly */
    float8 px = x0 + (convert_float8(col0 + gx + (int8)(0, 1, 2, 3, 4, 5, 6, 7)) + 0.5f) * texel;
    float py = y0 + ((row0 + gy) + 0.5f) * texel;
    float r2max = r_max * r_max;
    float8 acc = (float8)(0.0f);
    for (int k = tile_start[t]; k < tile_start[t + 1]; ++k) {
        int l = tile_lamp[k];
        float4 q = lamp_pos[l];
        __global const float *m = lamp_rot + 9 * l;
        float8 dx = px - q.x;
        float dy = py - q.y;
        float8 r2 = dx * dx + dy * dy;
        float8 d2 = r2 + q.z * q.z;
        float8 dlx = m[0] * dx + (m[1] * dy - m[2] * q.z), dly = m[3] * dx + (m[4] * dy - m[5] * q.z),
               dlz = m[6] * dx + (m[7] * dy - m[8] * q.z);
#if KIND == KIND_ISOTROPIC
        float8 i = (float8)(0.25f / NB_PI);
#elif KIND == KIND_COSINE
        float8 i = intensity_cosine8(dlx, dly, dlz, prof_param[lamp_prof[l]].x);
#elif OCTA
        float8 i = octahedral8(prof_data + prof_head[lamp_prof[l]].octa, OCTA, dlx, dly, dlz);
#else
        int p = lamp_prof[l];
        float8 i = intensity_table8(prof_head[p], prof_param[p], prof_data, dlx, dly, dlz);
#endif
        acc += select((float8)(0.0f), q.w * q.z * i / (d2 * sqrt(d2)), islessequal(r2, (float8)(r2max)));
    }
    if (gy < height) {
        for (int k = 0; k < AERIAL_STRIP; ++k) {
            int o = gy * width + gx + k;
            if (gx + k < width) out[o] = accumulate ? out[o] + acc[k] : acc[k];
        }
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
