/* The frame stage (thesis chapters 5 and 7): clear_frame, on the CPUs' path (write_tiles shades
   the samples it wins at once), before the leaves are written: the z-buffer's written mask reset
   (zbuffer.h: ZBUF_MASK) and the background in every sample's output; and resolve, where a pixel
   has many samples (n x n), after every path: the samples' colour and coverage filtered into
   pixels, depth, normal and (u, v) from the pixel's nearest own sample. At one sample per pixel
   with the box filter the samples are the pixels and resolve does not run.
   In: the background colour; the sample planes. Out: the mask, the output planes. Built with
   shade.cl as one program.

   Compile-time constants: SORT_TILE, AOV_NORMAL, AOV_UV, NONTEMPORAL_STORES, JITTER, TARGET_ARCH (see zbuffer.h, shading.h,
   target.h). */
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

/* The frame before the leaves are written (CPUs): every sample not written (the z-buffer's mask,
   zbuffer.h: ZBUF_MASK; the keys themselves are not touched) and every pixel the background; a
   work-item per run of 8 pixels of a row, in vector stores, non-temporal on x86 CPUs (shading.h:
   STORE8). Those are weakly ordered: each work-group (one thread) ends with one store fence, not
   one per row. */
__kernel void clear_frame(
    __global ulong* zbuf,                    /* out: the z-buffer's mask (zbuffer.h: ZBUF_MASK) */
    float4 background,                       /* colour of empty pixels */
    uint width, uint height,
    OUTPUT_ARGS)
{
    uint x0 = 8u * get_global_id(0), y = get_global_id(1);
    if (x0 < width && y < height) {
        const frame_outputs o = OUTPUTS_FROM_ARGS;
        uint tiles_x = (width + SORT_TILE - 1u) / SORT_TILE;
        for (uint i = x0; i < min(x0 + 8u, width); ++i)  /* the mask words starting in the run */
            if (i % ZBUF_MASK_RUN == 0u)
                ZBUF_MASK(zbuf, width, height)[ZBUF_INDEX(i, y, tiles_x) / ZBUF_MASK_RUN] = 0u;
        if (x0 + 8u <= width)
            write_background8(&o, y * width + x0, background.xyz);
        else
            for (uint i = x0; i < width; ++i)
                write_background(&o, y * width + i, background.xyz);
    }
#if NONTEMPORAL_STORES
    barrier(CLK_GLOBAL_MEM_FENCE);
    if (get_local_id(0) == 0 && get_local_id(1) == 0)
        __builtin_ia32_sfence();
#endif
}

/* The reconstruction filter `kind` (host/filters.py: FILTERS, in order) of `radius` pixels at
   offset d (pixels); its float64 twin is filters.evaluate. */
inline float filter_1d(int kind, float radius, float d)
{
    float x = fabs(d);
    if (kind == 0) return x <= radius ? 1.0f : 0.0f;                       /* box */
    if (!(x < radius)) return 0.0f;
    if (kind == 1) return radius - x;                                      /* triangle */
    if (kind == 2) return fmax(0.0f, exp(-2.0f * x * x) - exp(-2.0f * radius * radius));  /* gaussian, alpha 2 */
    if (kind == 5) {                                                       /* lanczos, tau 3 */
        if (x < 1e-6f) return 1.0f;
        float p = M_PI_F * x;
        return sin(p) / p * (sin(p / 3.0f) / (p / 3.0f));
    }
    float B = kind == 3 ? 1.0f / 3.0f : 0.0f, C = kind == 3 ? 1.0f / 3.0f : 0.5f;   /* mitchell, catmull-rom */
    x = 2.0f * x / radius;
    if (x < 1.0f)
        return ((12.0f - 9.0f * B - 6.0f * C) * x * x * x + (-18.0f + 12.0f * B + 6.0f * C) * x * x + (6.0f - 2.0f * B)) / 6.0f;
    return ((-B - 6.0f * C) * x * x * x + (6.0f * B + 30.0f * C) * x * x + (-12.0f * B - 48.0f * C) * x + (8.0f * B + 24.0f * C)) / 6.0f;
}

/* Pixel (x, y) of a frame of n x n samples per pixel (samples: OUTPUT_ARGS' planes at n width x n
   height, as the leaf writes and shade leave them): colour and alpha the mean of the samples in
   the offsets k0 .. k0 + taps - 1 (each axis) from its first own sample, inside the image, each
   weighted by filter_1d(dx) filter_1d(dy) at its position (shading.h: sample_jitter) and
   normalised by those weights' sum (host/filters.py: resolve, its NumPy twin); depth the least
   among its own n x n samples, normal and (piece, u, v) that sample's (the first in row order at
   equal depth); +inf, 0 and (-1, 0, 0) where none is hit. Depth never blends. */
__kernel void resolve(
    __global const float* s_color, __global const float* s_alpha, __global const float* s_depth,
#if AOV_NORMAL
    __global const float* s_normal,
#endif
#if AOV_UV
    __global const float* s_patch_uv,
#endif
    int kind, float radius, int k0, int taps,         /* the filter, the sample offsets it reaches */
    uint n, uint width, uint height,                  /* samples per axis; the image in pixels */
    OUTPUT_ARGS)                                      /* out: the pixels */
{
    uint x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height) return;
    const frame_outputs o = OUTPUTS_FROM_ARGS;
    int sw = (int)(n * width), sh = (int)(n * height);
    float inv = 1.0f / (float)n, cx = (float)x + 0.5f, cy = (float)y + 0.5f;
    float3 c = (float3)(0.0f);
    float a = 0.0f, wsum = 0.0f;
    for (int ky = 0; ky < taps; ++ky) {
        int sy = (int)(n * y) + k0 + ky;
        if (sy < 0 || sy >= sh) continue;
        for (int kx = 0; kx < taps; ++kx) {
            int sx = (int)(n * x) + k0 + kx;
            if (sx < 0 || sx >= sw) continue;
            float dx = ((float)sx + sample_jitter((uint)sx, (uint)sy, 0u)) * inv - cx;
            float dy = ((float)sy + sample_jitter((uint)sx, (uint)sy, 1u)) * inv - cy;
            float w = filter_1d(kind, radius, dx) * filter_1d(kind, radius, dy);
            if (w == 0.0f) continue;
            uint s = (uint)(sy * sw + sx);
            c += w * vload3(s, s_color);
            a += w * s_alpha[s];
            wsum += w;
        }
    }
    uint p = y * width + x, best = 0u;
    float z = INFINITY;
    for (uint b = 0u; b < n; ++b)
        for (uint i = 0u; i < n; ++i) {
            uint s = (n * y + b) * (uint)sw + n * x + i;
            if (s_depth[s] < z) { z = s_depth[s]; best = s; }
        }
    vstore3(c / wsum, p, o.color);
    o.alpha[p] = a / wsum;
    o.depth[p] = z;
#if AOV_NORMAL
    vstore3(z < INFINITY ? vload3(best, s_normal) : (float3)(0.0f), p, o.normal);
#endif
#if AOV_UV
    vstore3(z < INFINITY ? vload3(best, s_patch_uv) : (float3)(-1.0f, 0.0f, 0.0f), p, o.patch_uv);
#endif
}

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
