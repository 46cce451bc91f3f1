/* Photon tracing: emission from a lamp's profile, closest-hit tracing, splatting.
 *
 * Random numbers are Philox4x32-10 keyed by (seed, lamp key 0) with counter
 * (photon index, lamp key 1, draw, 0): a photon's path depends only on who it is,
 * never on the batch, the order of lamps or the number of work-items.
 *
 * Energies are accumulated as 64-bit integers in units of a per-lamp quantum q
 * (atomic integer adds are associative): maps and ledgers are bit-identical
 * however the work is split. q is chosen on the host so that no sum can overflow.
 *
 * Hit records: D = 1 + diffuse_bounces slots per photon; slot = (a, b, 0, energy)
 * with prim = PRIM_FLOOR (a, b = x, y) or a triangle index (a, b = barycentrics u, v),
 * PRIM_SKY for an unused slot. Ledger per photon (LEDGER of nightbake/device/contract.py, column
 * L_<NAME>), in quanta: emitted, absorbed, escaped, outside, bounced, stored, direct (first diffuse
 * hits not stored because the gather computes direct light); then the numbers of floor and facade
 * records.
 */
#include "nightbake.h"
#include <pyopencl-random123/philox.cl>

/* Work item i of a launch → (lamp slot, photon index) through the launch's chunk table:
 * chunk c covers items [start[c], start[c+1]) = photons info[c].y ... of lamp info[c].x. */
inline int2 photon_of(int i, int n_chunks, __global const int *start, __global const int2 *info) {
    int lo = 0, hi = n_chunks;
    while (hi - lo > 1) {
        int mid = (lo + hi) >> 1;
        if (start[mid] <= i) lo = mid; else hi = mid;
    }
    return (int2)(info[lo].x, info[lo].y + (i - start[lo]));
}

inline float4 uniforms(uint seed, uint2 key, uint photon, uint draw) {
    philox4x32_key_t k = {{seed, key.x}};
    philox4x32_ctr_t c = {{photon, key.y, draw, 0u}};
    philox4x32_ctr_t r = philox4x32(c, k);
    /* 24-bit uniforms strictly inside (0, 1) */
    return (float4)((r.v[0] >> 8) + 0.5f, (r.v[1] >> 8) + 0.5f, (r.v[2] >> 8) + 0.5f, (r.v[3] >> 8) + 0.5f)
           * (1.0f / 16777216.0f);
}

inline float3 from_angles(float cos_t, float phi) { /* θ from the nadir: z = -cos θ */
    float s = sqrt(fmax(0.0f, 1.0f - cos_t * cos_t));
    float2 sc = nb_sincos(phi);
    return (float3)(s * sc.y, s * sc.x, -cos_t);
}

/* A direction in the luminaire frame, its intensity (cd/lm) and its sampling density
 * (mirrors Profile.sample, Profile.pdf and Profile.intensity). */
inline float3 sample_profile(int p, float4 u, __global const ProfileHead *head, __global const float4 *param,
                             __global const float *data, float *intensity, float *pdf) {
    ProfileHead h = head[p];
    float4 q = param[p];
    const float uniform_pdf = 0.25f / NB_PI;
    if (h.kind == KIND_ISOTROPIC) {
        *pdf = uniform_pdf;
        *intensity = uniform_pdf;
        return from_angles(1.0f - 2.0f * u.x, 2.0f * NB_PI * u.y);
    }
    float cos_t, phi;
    if (u.x < DEFENSIVE) {
        cos_t = 1.0f - 2.0f * (u.x / DEFENSIVE);
        phi = 2.0f * NB_PI * u.y;
    } else {
        float ux = fmin((u.x - DEFENSIVE) / (1.0f - DEFENSIVE), 0.99999994f);
        if (h.kind == KIND_COSINE) {
            cos_t = nb_pow_pos(1.0f - ux, 1.0f / (q.x + 1.0f));
            phi = 2.0f * NB_PI * u.y;
        } else { /* an alias-table cell, then uniform in (cos θ, φ) within it */
            int cells = (h.nt - 1) * (h.np - 1);
            int k = min((int)(ux * cells), cells - 1);
            int cell = u.y < data[h.alias_p + k] ? k : (int)data[h.alias_i + k];
            int i = cell / (h.np - 1), j = cell - i * (h.np - 1);
            __global const float *ct = data + h.cos_theta;
            __global const float *ph = data + h.phi;
            cos_t = ct[i] + u.z * (ct[i + 1] - ct[i]);
            phi = ph[j] + u.w * (ph[j + 1] - ph[j]);
        }
    }
    float3 dl = from_angles(cos_t, phi);
    float lobe;
    if (h.kind == KIND_COSINE) {
        lobe = intensity_cosine(dl, q.x);
        *intensity = lobe;
    } else {
        int i, j;
        float theta = nb_atan2(sqrt(fmax(0.0f, 1.0f - cos_t * cos_t)), cos_t);
        *intensity = table_at(h, q, data, theta, phi, &i, &j);
        __global const float *ct = data + h.cos_theta;
        __global const float *ph = data + h.phi;
        float omega = (ct[i] - ct[i + 1]) * (ph[j + 1] - ph[j]);
        bool in_range = theta >= data[h.theta] && theta <= data[h.theta + h.nt - 1];
        lobe = in_range && omega > 0.0f ? data[h.cell_p + i * (h.np - 1) + j] / omega : 0.0f;
    }
    *pdf = (1.0f - DEFENSIVE) * lobe + DEFENSIVE * uniform_pdf;
    return dl;
}

/* Photon k of lamp l: origin (w = energy, lm) and world direction. */
inline void emit_photon(int l, uint k, uint seed, __global const float4 *lamp_pos, __global const float *lamp_rot,
                        __global const int *lamp_prof, __global const uint2 *lamp_key,
                        __global const float *lamp_inv_n, __global const ProfileHead *prof_head,
                        __global const float4 *prof_param, __global const float *prof_data, float4 *o, float4 *d) {
    float4 u = uniforms(seed, lamp_key[l], k, 0u);
    float pdf, intensity;
    float3 dl = sample_profile(lamp_prof[l], u, prof_head, prof_param, prof_data, &intensity, &pdf);
    float energy = lamp_pos[l].w * intensity * lamp_inv_n[l] / pdf;
    __global const float *m = lamp_rot + 9 * l; /* world = transpose(m) · local */
    float3 dw = (float3)(m[0] * dl.x + m[3] * dl.y + m[6] * dl.z,
                         m[1] * dl.x + m[4] * dl.y + m[7] * dl.z,
                         m[2] * dl.x + m[5] * dl.y + m[8] * dl.z);
    *o = (float4)(lamp_pos[l].xyz, energy);
    *d = (float4)(dw, 0.0f);
}

#define LAMP_ARGS __global const float4 *lamp_pos, __global const float *lamp_rot, __global const int *lamp_prof, \
                  __global const uint2 *lamp_key, __global const float *lamp_inv_n, \
                  __global const ProfileHead *prof_head, __global const float4 *prof_param, \
                  __global const float *prof_data
#define LAMP_PASS lamp_pos, lamp_rot, lamp_prof, lamp_key, lamp_inv_n, prof_head, prof_param, prof_data

__kernel void emit(int n, int n_chunks, __global const int *chunk_start, __global const int2 *chunk_info, uint seed,
                   LAMP_ARGS, __global float4 *ray_o, __global float4 *ray_d)
{
    int i = get_global_id(0);
    if (i >= n) return;
    int2 id = photon_of(i, n_chunks, chunk_start, chunk_info);
    float4 o, d;
    emit_photon(id.x, (uint)id.y, seed, LAMP_PASS, &o, &d);
    ray_o[i] = o;
    ray_d[i] = d;
}

/* ray parameter where the photon leaves the lamp's reach (a vertical cylinder of radius r) */
inline float reach_exit(float3 o, float3 d, float2 c, float r) {
    float2 p = o.xy - c, v = d.xy;
    float a = dot(v, v);
    if (a < VERTICAL_EPS2) return NB_INF;
    float b = dot(p, v), cc = dot(p, p) - r * r;
    float disc = b * b - a * cc;
    return disc <= 0.0f ? 0.0f : fmax((-b + sqrt(disc)) / a, 0.0f);
}

inline float fresnel(float cos_i, float ior) {
    float c = fmin(fabs(cos_i), 1.0f), s2 = 1.0f - c * c;
    float ct = sqrt(fmax(1.0f - s2 / (ior * ior), 0.0f));
    float rs = (c - ior * ct) / (c + ior * ct), rp = (ior * c - ct) / (ior * c + ct);
    return 0.5f * (rs * rs + rp * rp);
}

inline float3 cosine_around(float3 n, float u1, float u2) { /* cosine-weighted, Duff et al. basis */
    float sg = n.z >= 0.0f ? 1.0f : -1.0f;
    float a = -1.0f / (sg + n.z), b = n.x * n.y * a;
    float3 t = (float3)(1.0f + sg * n.x * n.x * a, sg * b, -sg * n.x);
    float3 bt = (float3)(b, sg + n.y * n.y * a, -n.y);
    float r = sqrt(u1);
    float2 sc = nb_sincos(2.0f * NB_PI * u2);
    return r * sc.y * t + r * sc.x * bt + sqrt(fmax(0.0f, 1.0f - u1)) * n;
}

inline long quanta(float e, double inv_q) { return (long)rint((double)e * inv_q); }

/* the scene's scalars in one struct (PhotonScene, nightbake/device/contract.py), its buffers beside it */
#define SCENE_ARGS PhotonScene sc, __global const float4 *nodes, __global const float4 *tris, \
                   __global const float4 *tri_normal, __global const float *albedo
#define SCENE_PASS sc, nodes, tris, tri_normal, albedo

/* Follow photon i (lamp l, index k) from o along d with energy w; writes its hit records and ledger. */
inline void trace_photon(int i, int l, uint k, float3 o, float3 d, float w, float2 centre, double inv_q,
                         __global const uint2 *lamp_key, SCENE_ARGS,
                         __global float4 *hit_a, __global int *hit_prim, __global long *ledger) {
    const int D = 1 + sc.diffuse_bounces;
    long led[LEDGER] = {0};
    led[L_EMITTED] = quanta(w, inv_q);
    for (int s = 0; s < D; ++s) hit_prim[i * D + s] = PRIM_SKY;
    int rec = 0, spec = 0, bounce = 0;
    while (true) {
        float t_exit = reach_exit(o, d, centre, sc.r_max);
        Hit h = closest_hit(nodes, tris, sc.n_nodes, o, d, 0.0f, t_exit);
        if (h.prim == PRIM_SKY) { /* nothing within reach */
            led[d.z < 0.0f && t_exit < NB_INF ? L_OUTSIDE : L_ESCAPED] += quanta(w, inv_q);
            break;
        }
        float3 p = o + h.t * d, n;
        float rho;
        int mat;
        if (h.prim == PRIM_FLOOR) {
            p.z = 0.0f;
            n = (float3)(0.0f, 0.0f, 1.0f);
            mat = -1;
            hit_a[i * D + rec] = (float4)(p.x, p.y, 0.0f, w);
            int ix = (int)floor((p.x - sc.ax0) / sc.atx) - sc.ac0, iy = (int)floor((p.y - sc.ay0) / sc.aty) - sc.ar0;
            rho = (sc.aw > 0 && ix >= 0 && iy >= 0 && ix < sc.aw && iy < sc.ah) ? albedo[iy * sc.aw + ix]
                                                                            : sc.floor_albedo;
        } else {
            float4 nm = tri_normal[h.prim];
            n = nm.xyz;
            mat = as_int(nm.w);
            if (dot(d, n) > 0.0f) { /* from behind: inside a building */
                led[L_ABSORBED] += quanta(w, inv_q);
                break;
            }
            if (mat == MAT_GLASS) {
                float f = fresnel(dot(d, n), sc.glass_ior);
                float kept = w * f;
                led[L_ABSORBED] += quanta(w - kept, inv_q);
                w = kept;
                if (spec >= sc.specular_depth) { led[L_ABSORBED] += quanta(w, inv_q); break; }
                d = d - 2.0f * dot(d, n) * n;
                o = p + SPAWN_OFFSET * n;
                ++spec;
                continue;
            }
            hit_a[i * D + rec] = (float4)(h.u, h.v, 0.0f, w);
            if (mat == MAT_ROOF && sc.roof_albedo < 0.0f) {
                int ix = (int)floor((p.x - sc.ax0) / sc.atx) - sc.ac0, iy = (int)floor((p.y - sc.ay0) / sc.aty) - sc.ar0;
                rho = (sc.aw > 0 && ix >= 0 && iy >= 0 && ix < sc.aw && iy < sc.ah) ? albedo[iy * sc.aw + ix]
                                                                                : sc.floor_albedo;
            } else {
                rho = mat == MAT_ROOF ? sc.roof_albedo : sc.facade_albedo;
            }
        }
        if (sc.store_direct || spec > 0 || bounce > 0) {
            hit_prim[i * D + rec] = h.prim;
            led[L_STORED] += quanta(w, inv_q);
            led[h.prim == PRIM_FLOOR ? L_N_FLOOR : L_N_FACADE] += 1;
            ++rec;
        } else { /* direct light: the gather has it */
            led[L_DIRECT] += quanta(w, inv_q);
        }
        if (bounce >= sc.diffuse_bounces) break;
        /* diffuse bounce: Russian roulette on the reflectance keeps the energy of survivors */
        float4 u = uniforms(sc.seed, lamp_key[l], k, (uint)(1 + bounce));
        if (u.z >= rho) break;
        led[L_BOUNCED] += quanta(w, inv_q);
        d = cosine_around(n, u.x, u.y);
        o = p + SPAWN_OFFSET * n;
        ++bounce;
    }
    for (int c = 0; c < LEDGER; ++c) ledger[i * LEDGER + c] = led[c];
}


__kernel void trace(int n, int n_chunks, __global const int *chunk_start, __global const int2 *chunk_info,
                    __global const float4 *ray_o, __global const float4 *ray_d,
                    __global const float4 *lamp_pos, __global const double *lamp_inv_q, __global const uint2 *lamp_key,
                    SCENE_ARGS, __global float4 *hit_a, __global int *hit_prim, __global long *ledger)
{
    int i = get_global_id(0);
    if (i >= n) return;
    int2 id = photon_of(i, n_chunks, chunk_start, chunk_info);
    trace_photon(i, id.x, (uint)id.y, ray_o[i].xyz, ray_d[i].xyz, ray_o[i].w, lamp_pos[id.x].xy,
                 lamp_inv_q[id.x], lamp_key, SCENE_PASS, hit_a, hit_prim, ledger);
}

/* Emission and tracing in one pass (the rays never go to memory). */
__kernel void emit_trace(int n, int n_chunks, __global const int *chunk_start, __global const int2 *chunk_info,
                         LAMP_ARGS, __global const double *lamp_inv_q, SCENE_ARGS,
                         __global float4 *hit_a, __global int *hit_prim, __global long *ledger)
{
    int i = get_global_id(0);
    if (i >= n) return;
    int2 id = photon_of(i, n_chunks, chunk_start, chunk_info);
    float4 o, d;
    emit_photon(id.x, (uint)id.y, sc.seed, LAMP_PASS, &o, &d);
    trace_photon(i, id.x, (uint)id.y, o.xyz, d.xyz, o.w, lamp_pos[id.x].xy, lamp_inv_q[id.x], lamp_key,
                 SCENE_PASS, hit_a, hit_prim, ledger);
}

/* Integer sums of the per-photon ledger over groups of photons [range[g].x, range[g].y). */
__kernel void reduce_ledger(int n_groups, __global const int2 *range, __global const long *ledger,
                            __global long *partial)
{
    int g = get_global_id(0);
    if (g >= n_groups) return;
    long acc[LEDGER] = {0};
    for (int i = range[g].x; i < range[g].y; ++i)
        for (int c = 0; c < LEDGER; ++c) acc[c] += ledger[i * LEDGER + c];
    for (int c = 0; c < LEDGER; ++c) partial[g * LEDGER + c] = acc[c];
}

/* ------------------------------------------------------------------------------- floor
 * The floor texel grid is global: texel (i, j) has its centre at ((i + 0.5) t, (j + 0.5) t).
 * A floor hit is binned into the texel that holds it, with energy w / S; the spread pass then
 * gives every free texel u the sum of K(u - t) D_t over its footprint, K = splat_weight (from
 * nightbake/device/contract.py): K(d) = max(0, 1 - d²/r²).
 * S_t = sum of K over the free texels around t, so each hit keeps exactly its energy on the
 * free floor (nothing leaks under the buildings); where no free texel is in reach (S = 0) the
 * texel keeps its own deposit. */

/* 1 where the texel centre, origin + (region + i + ½) texel, lies under a building: the first surface
 * straight above it is a building's roof seen from below (a vertical ray would meet it from behind).
 * Walls have no extent seen from above; the other triangles over the region (region_tri[region_start[s]
 * ..]) are tested in xy, the lowest one above z = ABOVE_FLOOR decides. One work-item: a BLOCK × BLOCK
 * block of texels of a region. */
__kernel void floor_mask(int n_regions, int side, __global const int2 *region, float texel, float2 origin,
                         __global const int *region_start, __global const int *region_tri,
                         __global const float4 *tri_vert, __global const float4 *tri_normal, __global uchar *mask)
{
    int bx = get_global_id(0), by = get_global_id(1), s = get_global_id(2);
    if (BLOCK * bx >= side || BLOCK * by >= side || n_regions <= s) return;
    float x[LANES], y[LANES], zbest[LANES];
    int up[LANES];
    for (int k = 0; k < LANES; ++k) {
        x[k] = origin.x + (region[s].x + BLOCK * bx + k % BLOCK + 0.5f) * texel;
        y[k] = origin.y + (region[s].y + BLOCK * by + k / BLOCK + 0.5f) * texel;
        zbest[k] = INFINITY;
        up[k] = 0;
    }
    for (int i = region_start[s]; i < region_start[s + 1]; ++i) {
        int t = region_tri[i];
        float3 v0 = tri_vert[3 * t].xyz, e1 = tri_vert[3 * t + 1].xyz, e2 = tri_vert[3 * t + 2].xyz;
        float det = e1.x * e2.y - e1.y * e2.x;
        if (fabs(det) < XY_DET_EPS) continue; /* vertical: no extent seen from above */
        float inv = 1.0f / det, nz = tri_normal[t].z;
        for (int k = 0; k < LANES; ++k) {
            float px = x[k] - v0.x, py = y[k] - v0.y;
            float u = (px * e2.y - py * e2.x) * inv, v = (e1.x * py - e1.y * px) * inv;
            if (u < -BARY_EPS || v < -BARY_EPS || u + v > 1.0f + BARY_EPS) continue;
            float z = v0.z + u * e1.z + v * e2.z;
            if (z > ABOVE_FLOOR && z < zbest[k]) { zbest[k] = z; up[k] = nz > 0.0f; }
        }
    }
    for (int k = 0; k < LANES; ++k) {
        int gx = BLOCK * bx + k % BLOCK, gy = BLOCK * by + k / BLOCK;
        if (gx < side && gy < side) mask[((long)s * side + gy) * side + gx] = up[k];
    }
}

/* S over the inner (side - 2R)² texels of each mask region (side²). */
__kernel void floor_normaliser(int n_regions, int side, int R, float kr2, __global const uchar *mask,
                               __global float *norm)
{
    int inner = side - 2 * R;
    int gx = get_global_id(0), gy = get_global_id(1), s = get_global_id(2);
    if (gx >= inner || gy >= inner || s >= n_regions) return;
    __global const uchar *m = mask + (long)s * side * side;
    float sum = 0.0f;
    for (int dy = -R; dy <= R; ++dy)
        for (int dx = -R; dx <= R; ++dx) {
            float k = splat_weight(dx * dx + dy * dy, kr2);
            sum += m[(gy + R + dy) * side + gx + R + dx] ? 0.0f : k;
        }
    norm[((long)s * inner + gy) * inner + gx] = sum;
}

/* Bin floor hits: one integer add per hit into its texel of the lamp's slot. */
__kernel void bin_floor(int n_rec, int D, int n_chunks, __global const int *chunk_start,
                        __global const int2 *chunk_info, __global const float4 *hit_a,
                        __global const int *hit_prim, __global const int2 *slot_origin, /* texel index */
                        __global const double *lamp_inv_q, int side, float texel,
                        __global const float *norm, __global long *acc)
{
    int r = get_global_id(0);
    if (r >= n_rec || hit_prim[r] != PRIM_FLOOR) return;
    int l = photon_of(r / D, n_chunks, chunk_start, chunk_info).x;
    float4 a = hit_a[r];
    int x = clamp((int)floor(a.x / texel) - slot_origin[l].x, 0, side - 1);
    int y = clamp((int)floor(a.y / texel) - slot_origin[l].y, 0, side - 1);
    long t = ((long)l * side + y) * side + x;
    float s = norm[t];
    double e = (double)a.w / (s > 0.0f ? (double)s : 1.0) * lamp_inv_q[l];
    atom_add(&acc[t], (long)rint(e));
}

/* Integer deposits → energies (lm) in float, once per texel, for the spread pass to gather. */
__kernel void deposits_energy(int n_slots, int side, __global const double *lamp_q, __global const long *acc,
                              __global float *energy)
{
    int gx = get_global_id(0), gy = get_global_id(1), l = get_global_id(2);
    if (gx >= side || gy >= side || l >= n_slots) return;
    long u = ((long)l * side + gy) * side + gx;
    energy[u] = (float)((double)acc[u] * lamp_q[l]);
}

/* Spread the binned deposits: lux at every texel of every slot. */
__kernel void spread_floor(int n_slots, int side, int R, float kr2, float inv_area,
                           __global const uchar *mask, __global const float *norm, __global const float *energy,
                           __global float *lux)
{
    int gx = get_global_id(0), gy = get_global_id(1), l = get_global_id(2);
    if (gx >= side || gy >= side || l >= n_slots) return;
    long base = (long)l * side * side;
    long u = base + gy * side + gx;
    float sum = 0.0f;
    if (!mask[u]) {
        for (int y = max(gy - R, 0); y <= min(gy + R, side - 1); ++y) {
            __global const float *row = energy + base + y * side;
            float dy2 = (float)((y - gy) * (y - gy));
            for (int x = max(gx - R, 0); x <= min(gx + R, side - 1); ++x) {
                float dx = (float)(x - gx);
                sum += splat_weight(dx * dx + dy2, kr2) * row[x];
            }
        }
    }
    if (!(norm[u] > 0.0f)) sum += energy[u];
    lux[u] = sum * inv_area;
}

/* ------------------------------------------------------------------------------- facades
 * Like the floor, a facade hit lands on the texel that holds it and spreads over the texels of
 * its own chart within the splat radius, normalised by S (that chart's kernel sum there). */

/* S for every texel of the scene's atlases (chart-aware). */
__kernel void facade_normaliser(long n_texels, __global const int *texel_atlas, __global const int *atlas_w,
                                __global const int *atlas_h, __global const long *atlas_offset,
                                __global const int *chart, int R, float kr2, __global float *norm)
{
    long t = get_global_id(0);
    if (t >= n_texels) return;
    int c = chart[t];
    if (c < 0) { norm[t] = 0.0f; return; }
    int at = texel_atlas[t], W = atlas_w[at], H = atlas_h[at];
    long rel = t - atlas_offset[at];
    int x = (int)(rel % W), y = (int)(rel / W);
    float sum = 0.0f;
    for (int v = max(y - R, 0); v <= min(y + R, H - 1); ++v)
        for (int u = max(x - R, 0); u <= min(x + R, W - 1); ++u) {
            float k = splat_weight((u - x) * (u - x) + (v - y) * (v - y), kr2);
            if (chart[atlas_offset[at] + (long)v * W + u] == c) sum += k;
        }
    norm[t] = sum;
}

/* Splat facade hits into the lamp's facade accumulator.
 * chart_local[l * n_charts + c] = start of chart c's texel rectangle in lamp l's accumulator
 * (-1: not in reach); chart_rect[c] = (atlas, x0, y0, width, height). */
__kernel void splat_facade(int n_rec, int D, int n_chunks, __global const int *chunk_start,
                           __global const int2 *chunk_info, __global const float4 *hit_a,
                           __global const int *hit_prim, __global const double *lamp_inv_q,
                           __global const float *tri_uv, __global const int *tri_chart,
                           __global const float *tri_texel_area, __global const int *atlas_w,
                           __global const long *atlas_offset, __global const int *chart,
                           __global const int *chart_rect, __global const float *norm, int n_charts,
                           __global const long *chart_local, int R, float kr2, __global long *acc)
{
    int r = get_global_id(0);
    if (r >= n_rec) return;
    int t = hit_prim[r];
    if (t < 0) return;
    int c = tri_chart[t];
    if (c < 0) return;
    int l = photon_of(r / D, n_chunks, chunk_start, chunk_info).x;
    long start = chart_local[(long)l * n_charts + c];
    if (start < 0) return;
    __global const int *rc = chart_rect + 5 * c;
    int at = rc[0], rx = rc[1], ry = rc[2], rw = rc[3], rh = rc[4];
    int W = atlas_w[at];
    long off = atlas_offset[at];
    float4 a = hit_a[r];
    __global const float *uv = tri_uv + 6 * t;
    float w0 = 1.0f - a.x - a.y;
    /* the texel holding the hit, kept inside the chart's rectangle */
    int cx = clamp((int)floor(w0 * uv[0] + a.x * uv[2] + a.y * uv[4]), rx, rx + rw - 1);
    int cy = clamp((int)floor(w0 * uv[1] + a.x * uv[3] + a.y * uv[5]), ry, ry + rh - 1);
    long home = off + (long)cy * W + cx;
    float s = chart[home] == c ? norm[home] : 0.0f;
    double scale = (double)a.w / tri_texel_area[t] * lamp_inv_q[l];
    if (!(s > 0.0f)) { /* the hit's texel is not the chart's (a sliver at its edge): it keeps it all */
        atom_add(&acc[start + (cy - ry) * rw + (cx - rx)], (long)rint(scale));
        return;
    }
    scale /= s;
    for (int y = max(cy - R, ry); y <= min(cy + R, ry + rh - 1); ++y)
        for (int x = max(cx - R, rx); x <= min(cx + R, rx + rw - 1); ++x) {
            float k = splat_weight((x - cx) * (x - cx) + (y - cy) * (y - cy), kr2);
            if (k > 0.0f && chart[off + (long)y * W + x] == c)
                atom_add(&acc[start + (y - ry) * rw + (x - rx)], (long)rint(scale * k));
        }
}
