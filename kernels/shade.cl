/* Deferred shading (thesis chapter 5): one work-item per pixel reads the z-buffer's winning record,
   evaluates the original patch at the leaf's parameter centre, and shades it once with Phong's model
   (two-sided: the normal is turned towards the viewer for shading only).
   At one sample per pixel the resolve stage is this kernel's write; a filter comes with anti-aliasing.

   Compile-time constants (host/device.py: kernel_defines):
     N_DISTANT     uint  distant lights; lights[] holds (colour * intensity, unit vector to light)
     N_POINT       uint  point lights, after the distant ones: (colour * intensity, position - eye)
     HAS_SPECULAR  0|1   any material with ks > 0 lit by a distant or point light
     TWO_SIDED     0|1   turn the normal towards the viewer before lighting
     AOV_NORMAL    0|1   write the unflipped world normal
     AOV_UV        0|1   write the patch index and (u, v) */
#include "records.h"
#include "bezier.h"
#include "zbuffer.h"

typedef struct { float3 color; float3 vec; } light_rec;

inline light_rec read_light(__global const float* lights, int k)
{
    light_rec l;
    l.color = vload3(2 * k, lights);
    l.vec = vload3(2 * k + 1, lights);
    return l;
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
    if (rv > 0.0f) c += (m->ks * pow(rv, m->exponent)) * spec_color;
#endif
    return c * radiance;
}

__kernel void shade(
    __global const ulong* zbuf,              /* in: winning key per sample */
    __global const work_item* zrec,          /* in: winning record per sample */
    __global const world_patch* patches,     /* in: patches, eye at the origin, world axes */
    __global const uint* patch_material,     /* in: material index per patch */
    __global const material* materials,      /* in */
    __global const float* lights,            /* in: N_DISTANT + N_POINT records of 6 floats */
    float4 ambient,                          /* sum of the ambient lights (colour * intensity) */
    float4 background,                       /* colour of empty pixels (alpha is written as 0) */
    uint width, uint height,
    __global float4* rgba                    /* out: linear colour, alpha = coverage */
    , __global float* depth                  /* out: Z, +inf where empty */
#if AOV_NORMAL
    , __global float* normal                 /* out: 3 floats per pixel, 0 where empty */
#endif
#if AOV_UV
    , __global float* patch_uv               /* out: patch index, u, v per pixel; -1, 0, 0 where empty */
#endif
    )
{
    uint x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height) return;
    uint s = y * width + x;
    ulong key = zbuf[s];
    if (key == ZBUF_EMPTY) {
        rgba[s] = (float4)(background.xyz, 0.0f);
        depth[s] = INFINITY;
#if AOV_NORMAL
        vstore3((float3)(0.0f), s, normal);
#endif
#if AOV_UV
        vstore3((float3)(-1.0f, 0.0f, 0.0f), s, patch_uv);
#endif
        return;
    }
    work_item r = zrec[s];
    uint lu = LEVEL_U(r.levels), lv = LEVEL_V(r.levels);
    /* The leaf's parameter centre (2 u0 + 1) 2^-(lu + 1), rounded once. */
    float u = ldexp((float)(2u * r.u0 + 1u), -(int)lu - 1);
    float v = ldexp((float)(2u * r.v0 + 1u), -(int)lv - 1);
    __global const world_patch* p = patches + r.patch;
    float3 c[16];
    for (int k = 0; k < 16; ++k) c[k] = (float3)(p->x[k], p->y[k], p->z[k]);
    patch_jet j = evaluate_jet(c, u, v);
    float3 n = surface_normal(j, u, v, c);
    float3 V = normalize(-j.p);
    float3 ns = n;
#if TWO_SIDED
    if (dot(ns, V) < 0.0f) ns = -ns;
#endif
    __global const material* m = materials + patch_material[r.patch];
    float3 base = vload3(0, m->color), spec_color = vload3(0, m->specular_color);
    float3 col = (m->ka * base) * ambient.xyz;
    for (int k = 0; k < N_DISTANT; ++k) {
        light_rec l = read_light(lights, k);
        col += phong(ns, V, l.vec, l.color, m, base, spec_color);
    }
    for (int k = N_DISTANT; k < N_DISTANT + N_POINT; ++k) {
        light_rec l = read_light(lights, k);
        float3 d = l.vec - j.p;
        float d2 = dot(d, d);
        col += phong(ns, V, d * rsqrt(d2), l.color / d2, m, base, spec_color);
    }
    rgba[s] = (float4)(col, 1.0f);
    depth[s] = as_float((uint)(key >> 32));
#if AOV_NORMAL
    vstore3(n, s, normal);
#endif
#if AOV_UV
    vstore3((float3)((float)r.patch, u, v), s, patch_uv);
#endif
}
