/* The z-buffer's record pass, the GPUs' path (thesis chapter 5): after a chunk of leaves has written its keys,
   each sample whose key a leaf of the chunk holds stores that leaf's hit record (patch, (u, v),
   levels) for the deferred shading pass. A later chunk's nearer leaf overwrites both.

   Only where the leaves are written with atomics (OWNED_TILES 0, write_leaves.cl: write_leaves);
   write_tiles shades the samples it wins itself. In: the leaf slots, the z-buffer. Out: the hit
   records (for shade.cl).

   Compile-time constants: LEAF_SAMPLES (slots per chunk item, see write_leaves.cl), ZBUF_ATOMIC64
   (see zbuffer.h), TARGET_ARCH (see target.h). */
#include "target.h"
#include "records.h"
#include "zbuffer.h"

/* Leaf first + i of the chunk: its slots, or NULL where it wrote none (or i is past the chunk);
   its item and z-buffer payload. */
inline __global const leaf_slot* chunk_leaf(__global const leaf_record* leaves, __global const ulong* tile_keys,
                                            uint first, uint count, __global const leaf_slot* slots, uint i,
                                            work_item* it, uint* payload)
{
    if (i >= count) return 0;
    __global const leaf_slot* mine = slots + (size_t)LEAF_SAMPLES * i;
    if (mine->sample == NO_SAMPLE) return 0;
    *it = leaves[(uint)tile_keys[first + i]].item;
    *payload = item_hash(it->patch, it->u0, it->v0, it->levels);
    return mine;
}

/* Two-pass z-buffer only: the least payload among the leaves at the sample's depth. */
__kernel void payload_min(
    __global const leaf_record* leaves, __global const ulong* tile_keys, uint first, uint count,
    __global const leaf_slot* slots,
    __global ulong* zbuf)
{
    work_item it;
    uint payload;
    __global const leaf_slot* mine = chunk_leaf(leaves, tile_keys, first, count, slots, get_global_id(0), &it, &payload);
    if (!mine) return;
    __global uint* words = (__global uint*)zbuf;
    for (uint k = 0; k < LEAF_SAMPLES && mine[k].sample != NO_SAMPLE; ++k)
        if (words[2 * mine[k].sample + 1] == mine[k].depth_bits)
            atomic_min(words + 2 * mine[k].sample, payload);
}

__kernel void commit(
    __global const leaf_record* leaves,                       /* in: the leaf list */
    __global const ulong* tile_keys, uint first, uint count,  /* in: the chunk's leaves, the low words of
                                                                 tile_keys[first + i] (bucket_sort) */
    __global const leaf_slot* slots,                          /* in: what each one wrote */
    __global const ulong* zbuf,                               /* in: keys after the chunk */
    __global hit_record* zrec)                                /* out: record of each sample's winner */
{
    work_item it;
    uint payload;
    __global const leaf_slot* mine = chunk_leaf(leaves, tile_keys, first, count, slots, get_global_id(0), &it, &payload);
    if (!mine) return;
    item_rect rect = rect_of(it);
    for (uint k = 0; k < LEAF_SAMPLES && mine[k].sample != NO_SAMPLE; ++k) {
        leaf_slot slot = mine[k];
        if (zbuf[slot.sample] == zkey(slot.depth_bits, payload))
            zrec[slot.sample] = hit_at(it, rect, slot.s, slot.t, slot.normal[0], slot.normal[1], slot.normal[2]);
    }
}

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
