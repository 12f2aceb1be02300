/* Deferred shading (thesis chapter 5): one work-item per pixel reads the z-buffer's winning record
   and shades it once with Phong's model (two-sided: the normal is turned towards the viewer for
   shading only). With refinement the record holds the world normal (bound_split.cl evaluates the
   patch at the hit, in lanes) and the point is the sample's ray at the key's depth; otherwise, and where the record has no
   normal (a collapsed edge), the original patch is evaluated at the hit's (u, v).
   At one sample per pixel the resolve stage is this kernel's write; a filter comes with anti-aliasing.

   Compile-time constants (host/device.py: kernel_defines):
     N_DISTANT     int   distant lights; lights[] holds (colour * intensity, unit vector to light);
                         -1: the count is the argument n_distant (the everything-on build)
     N_POINT       int   point lights, after the distant ones: (colour * intensity, position - eye);
                         -1: the argument n_point
     HAS_SPECULAR  0|1   any material with ks > 0 lit by a distant or point light
     SPECULAR_POWER int  the Phong exponent of every material with ks > 0, an integer: rv^e by
                         repeated squaring, unrolled (0: exp2(e log2 rv) with each material's e)
     SPECULAR_CUTOFF float  2^(-100 / SPECULAR_POWER)
     TWO_SIDED     0|1   turn the normal towards the viewer before lighting
     AOV_NORMAL    0|1   write the unflipped world normal
     AOV_UV        0|1   write the piece index and the hit's (u, v) on it (the host maps them to
                         the patch and its (u, v) in float64: host/render.py)
     SORT_TILE, TARGET_CLWB  see zbuffer.h (ZBUF_INDEX), target.h */
#include "target.h"
#include "records.h"
#include "bezier.h"
#include "zbuffer.h"

#if N_DISTANT < 0
#define LIGHTS_DISTANT n_distant
#else
#define LIGHTS_DISTANT N_DISTANT
#endif
#if N_POINT < 0
#define LIGHTS_POINT n_point
#else
#define LIGHTS_POINT N_POINT
#endif

typedef struct { float3 color; float3 vec; } light_rec;

inline light_rec read_light(__global const float* lights, int k)
{
    light_rec l;
    l.color = vload3(2 * k, lights);
    l.vec = vload3(2 * k + 1, lights);
    return l;
}

/* rv^e for rv in (0, 1]. With SPECULAR_POWER, by squaring (a few products, relative error below
   1.2e-7 (log2 e + 1); shade took 0.63x the time with e = 40 on the teapot), 0 where rv^e would be
   below 2^-100 (rv at most SPECULAR_CUTOFF, so that no product is a denormal); else as
   exp2(e log2 rv), 6x faster than powr on PoCL, relative error below 1e-7 e. */
inline float specular_power(float rv, float e)
{
#if SPECULAR_POWER
    if (!(rv > SPECULAR_CUTOFF)) return 0.0f;
    float r = 1.0f;
    for (int k = SPECULAR_POWER;;) {
        if (k & 1) r *= rv;
        if (!(k >>= 1)) return r;
        rv *= rv;
    }
#else
    return exp2(e * log2(rv));
#endif
}

/* One light's diffuse and specular terms, L the unit vector to the light. */
inline float3 phong(float3 n, float3 V, float3 L, float3 radiance, __global const material* m,
                    float3 base, float3 spec_color)
{
    float nl = dot(n, L);
    if (!(nl > 0.0f)) return (float3)(0.0f);
    float3 c = (m->kd * nl) * base;
#if HAS_SPECULAR
    float3 R = 2.0f * nl * n - L;
    float rv = dot(R, V);
    if (rv > 0.0f) c += (m->ks * specular_power(rv, m->exponent)) * spec_color;
#endif
    return c * radiance;
}

__kernel void shade(
    __global const ulong* zbuf,              /* in: winning key per sample (zbuffer.h: ZBUF_INDEX) */
    __global const hit_record* zrec,         /* in: winning record per sample, the same way */
    __global const world_patch* patches,     /* in: patches, eye at the origin, world axes */
    __global const uint* patch_material,     /* in: material index per patch (piece) */
    __global const material* materials,      /* in */
    __global const float* lights,            /* in: distant then point lights, 6 floats each */
    int n_distant, int n_point,              /* light counts, read only where N_DISTANT/N_POINT are -1 */
    float4 ambient,                          /* sum of the ambient lights (colour * intensity) */
    float4 background,                       /* colour of empty pixels (alpha is written as 0) */
    uint width, uint height,
    float focal,                             /* focal length in pixels */
    float4 right, float4 up, float4 back,    /* camera axes in world space (camera_from_world rows) */
    __global float* color                    /* out: linear colour, 3 floats per pixel */
    , __global float* alpha                  /* out: coverage, 1 or 0 */
    , __global float* depth                  /* out: Z, +inf where empty */
#if AOV_NORMAL
    , __global float* normal                 /* out: 3 floats per pixel, 0 where empty */
#endif
#if AOV_UV
    , __global float* patch_uv               /* out: piece index, u, v per pixel; -1, 0, 0 where empty */
#endif
    )
{
    uint x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height) return;
    uint s = y * width + x, z = ZBUF_INDEX(x, y, (width + SORT_TILE - 1u) / SORT_TILE);
    ulong key = zbuf[z];
    if (key == ZBUF_EMPTY) {
        vstore3(background.xyz, s, color);
        alpha[s] = 0.0f;
        depth[s] = INFINITY;
#if AOV_NORMAL
        vstore3((float3)(0.0f), s, normal);
#endif
#if AOV_UV
        vstore3((float3)(-1.0f, 0.0f, 0.0f), s, patch_uv);
#endif
        return;
    }
    hit_record r = zrec[z];
    float u = clamp(r.u, 0.0f, 1.0f), v = clamp(r.v, 0.0f, 1.0f);
    float3 n = vload3(0, r.normal), P;
    float Z = as_float((uint)(key >> 32));
    if (dot(n, n) > 0.0f) {
        float3 ray = (((float)x + 0.5f - 0.5f * (float)width) / focal) * right.xyz
                   - (((float)y + 0.5f - 0.5f * (float)height) / focal) * up.xyz - back.xyz;
        P = Z * ray;
    } else {
        __global const world_patch* p = patches + r.patch;
        float3 c[16];
        for (int k = 0; k < 16; ++k) c[k] = (float3)(p->x[k], p->y[k], p->z[k]);
        patch_jet j = evaluate_jet(c, u, v);
        n = surface_normal(j, u, v, c);
        P = j.p;
    }
    float3 V = normalize(-P);
    float3 ns = n;
#if TWO_SIDED
    if (dot(ns, V) < 0.0f) ns = -ns;
#endif
    __global const material* m = materials + patch_material[r.patch];
    float3 base = vload3(0, m->color), spec_color = vload3(0, m->specular_color);
    float3 col = (m->ka * base) * ambient.xyz;
    for (int k = 0; k < LIGHTS_DISTANT; ++k) {
        light_rec l = read_light(lights, k);
        col += phong(ns, V, l.vec, l.color, m, base, spec_color);
    }
    for (int k = LIGHTS_DISTANT; k < LIGHTS_DISTANT + LIGHTS_POINT; ++k) {
        light_rec l = read_light(lights, k);
        float3 d = l.vec - P;
        float d2 = dot(d, d);
        col += phong(ns, V, d * rsqrt(d2), l.color / d2, m, base, spec_color);
    }
    vstore3(col, s, color);
    alpha[s] = 1.0f;
    depth[s] = Z;
#if AOV_NORMAL
    vstore3(n, s, normal);
#endif
#if AOV_UV
    vstore3((float3)((float)r.patch, u, v), s, patch_uv);
#endif
}

#if TARGET_CLWB
#pragma clang attribute pop
#endif
