/* Shading, the last stage of the GPUs' path (thesis chapter 5): shade, deferred where the leaves
   leave hit records (write_leaves.cl, then commit.cl): one work-item per pixel reads the z-buffer's
   winning record and shades it once with Phong's model
   (shading.h; two-sided: the normal is turned towards the viewer for shading only). With
   refinement the record holds the world normal (write_leaves.cl evaluates the patch at the hit, in
   lanes) and the point is the sample's ray at the key's depth; where the record has no normal (a
   collapsed edge) the normal is the patch's there, and without refinement the original patch is
   evaluated at the hit's (u, v) for both. (The CPUs' path shades in write_tiles, after frame.cl's
   clear.) In: the z-buffer, the hit records, the world patches. Out: the output planes.

   Compile-time constants (host/device.py: kernel_defines):
     REFINE        0|1   the leaves were refined (write_leaves.cl): the hit lies on the sample's ray
     N_DISTANT, N_POINT, HAS_SPECULAR, SPECULAR_POWER, SPECULAR_CUTOFF, TWO_SIDED, AOV_NORMAL,
     AOV_UV, HIT_FOOTPRINT, JITTER  see shading.h
     SORT_TILE, TARGET_ARCH  see zbuffer.h (ZBUF_INDEX), target.h */
#include "target.h"
#include "records.h"
#include "bezier.h"
#include "zbuffer.h"
#ifndef PATCHCL_SCALAR_LANES  /* once per program: frame.cl and shade.cl are built together */
#define PATCHCL_SCALAR_LANES
typedef float lanes;
typedef int lane_mask;
#endif
#include "shading.h"

__kernel void shade(
    __global const ulong* zbuf,              /* in: winning key per sample (zbuffer.h: ZBUF_INDEX) */
    __global const hit_record* zrec,         /* in: winning record per sample, the same way */
    __global const world_patch* patches,     /* in: patches, eye at the origin, world axes */
    __global const clip_patch* clip,         /* in: patches, raster-homogeneous (the footprint) */
    float4 background,                       /* colour of empty pixels (alpha is written as 0) */
    uint width, uint height,                 /* sample grid */
    uint row0, uint rows,                    /* the band of sample rows the z-buffer and outputs hold */
    SHADING_ARGS,
    OUTPUT_ARGS)
{
    uint x = get_global_id(0), yb = get_global_id(1), y = row0 + yb;
    if (x >= width || yb >= rows) return;
    const frame_outputs o = OUTPUTS_FROM_ARGS;
    uint s = yb * width + x, z = ZBUF_INDEX(x, yb, (width + SORT_TILE - 1u) / SORT_TILE);
    ulong key = zbuf[z];
    if (key == ZBUF_EMPTY) {
        write_background(&o, s, background.xyz);
        return;
    }
    const shading sh = SHADING_FROM_ARGS(width, height);
    hit_record r = zrec[z];
    float u = clamp(r.u, 0.0f, 1.0f), v = clamp(r.v, 0.0f, 1.0f);
    float3 n = vload3(0, r.normal);
    float Z = as_float((uint)(key >> 32));
    lanes3 P = ray_point(&sh, (float)x + sample_jitter(x, y, 0u), (float)y + sample_jitter(x, y, 1u), Z);
    if (!(dot(n, n) > 0.0f)) {
        float3 c[16], p;
        world_points(patches + r.patch, c);
        n = patch_normal(c, u, v, &p);
#if !REFINE
        P = splat3(p);
#endif
    }
    const material m = materials[patch_material[r.patch]];
    lanes3 col = shade_hit(&sh, &m, (shading_hit){P, splat3(n), r.u, r.v, FOOTPRINT_AT(clip + r.patch, r.u, r.v),
                                                          r.patch, -1});
    write_pixel(&o, s, (float3)(col.x, col.y, col.z), Z, n, r.patch, u, v);
}

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
