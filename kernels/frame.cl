/* The frame stage (thesis chapter 5's frame buffer): clear_frame, on the CPUs' path (write_tiles
   shades the samples it wins at once), before the leaves are written: the z-buffer's written mask
   reset (zbuffer.h: ZBUF_MASK) and the background in every output. The resolve of many samples
   into pixels comes here with anti-aliasing; at one sample per pixel the writes are the resolve.
   In: the background colour. Out: the mask, the output planes. Built with shade.cl as one program.

   Compile-time constants: SORT_TILE, AOV_NORMAL, AOV_UV, NONTEMPORAL_STORES, TARGET_ARCH (see zbuffer.h, shading.h,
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

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
