/* The z-buffer's record pass (thesis chapter 5): after a chunk's leaves have written their keys,
   each leaf whose key survived stores its identity (patch and parameter rectangle) as the sample's
   record, for the deferred shading pass. A later chunk's nearer leaf overwrites both.

   Compile-time constants: ZBUF_ATOMIC64 (see zbuffer.h). */
#include "records.h"
#include "zbuffer.h"

/* Two-pass z-buffer only: the least payload among the leaves at the sample's depth. */
__kernel void payload_min(
    __global const work_item* pool, uint first, uint count,
    __global const leaf_slot* slots,
    __global ulong* zbuf)
{
    uint i = get_global_id(0);
    if (i >= count) return;
    leaf_slot slot = slots[i];
    if (slot.sample == NO_SAMPLE) return;
    __global uint* words = (__global uint*)zbuf;
    if (words[2 * slot.sample + 1] == slot.depth_bits) {
        work_item it = pool[first + i];
        atomic_min(words + 2 * slot.sample, item_hash(it.patch, it.u0, it.v0, it.levels));
    }
}

__kernel void commit(
    __global const work_item* pool, uint first, uint count,  /* in: the chunk's items */
    __global const leaf_slot* slots,                          /* in: what each one wrote */
    __global const ulong* zbuf,                               /* in: keys after the chunk */
    __global work_item* zrec)                                 /* out: record of each sample's winner */
{
    uint i = get_global_id(0);
    if (i >= count) return;
    leaf_slot slot = slots[i];
    if (slot.sample == NO_SAMPLE) return;
    work_item it = pool[first + i];
    if (zbuf[slot.sample] == zkey(slot.depth_bits, item_hash(it.patch, it.u0, it.v0, it.levels)))
        zrec[slot.sample] = it;
}
