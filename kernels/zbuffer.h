/* The z-buffer (thesis chapter 5): one 64-bit key per sample,
       key = (float depth bits << 32) | payload,
   so that one atomic min keeps the nearest leaf, and equal depths are decided by the payload, a
   hash of the leaf's identity: the frame is the same whatever order the leaves arrive in.
   An empty sample holds ZBUF_EMPTY (above every key, since depths are finite and positive); where
   write_tiles owns the samples, one whose bit in the written mask is clear is empty whatever its
   key holds (ZBUF_MASK).

   Compile-time constants:
     OWNED_TILES    0|1  1: each sample is written by one work-item at a time (bound_split.cl:
                         write_tiles), so plain loads and stores keep the least key; 0: atomics
     ZBUF_RELAXED_LOAD 0|1  see zbuffer_depth_bits (host/device.py: has_relaxed_loads)
     ZBUF_ATOMIC64  0|1  1: one 64-bit atom_min per write (cl_khr_int64_extended_atomics).
                         0: devices without it. 32-bit atomic_min on the depth word; a write that
                         lowers the depth clears the payload word; then kernel payload_min takes the
                         least payload among the leaves at that depth. Both leave the same keys
                         (little-endian: the payload is word 2s, the depth word 2s+1). */
#ifndef PATCHCL_ZBUFFER_H
#define PATCHCL_ZBUFFER_H

#if ZBUF_ATOMIC64
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable
#endif

#define ZBUF_EMPTY 0xffffffffffffffffUL

/* Where sample (i, j) of a grid tiles_x SORT_TILE-sample tiles wide lives (scalars or vectors):
   tile by tile, row-major within and between tiles, so that a tile's keys and records are
   contiguous (write_tiles takes one tile at a time). The host pads the buffers to whole tiles. */
#define ZBUF_INDEX(i, j, tiles_x) \
    (((j) / SORT_TILE * (tiles_x) + (i) / SORT_TILE) * (SORT_TILE * SORT_TILE) + (j) % SORT_TILE * SORT_TILE + (i) % SORT_TILE)

inline ulong zkey(uint depth_bits, uint payload)
{
    return ((ulong)depth_bits << 32) | (ulong)payload;
}

#ifdef SORT_TILE  /* the files that index the z-buffer by tile (ZBUF_INDEX) */
/* Where the caller owns its samples (OWNED_TILES: bound_split.cl: write_tiles; shade.cl:
   clear_frame), a written mask follows the keys: a word per ZBUF_MASK_RUN consecutive samples of a
   tile's row (word ZBUF_INDEX / ZBUF_MASK_RUN, bit ZBUF_INDEX % ZBUF_MASK_RUN: no word is shared
   by two tiles, so by two owners), a bit set once the sample's key is written in this frame. The
   clear writes only the mask (1/64 of the keys), and a key whose bit is clear is empty whatever
   it holds and is never read, so the clear writes 1/64 of the bytes and a leaf lists a box's
   unwritten runs without reading their keys (host/render.py allocates the mask). */
#define ZBUF_MASK_RUN (SORT_TILE < 32 ? SORT_TILE : 32)
#define ZBUF_MASK(zbuf, ws, hs) \
    ((__global uint*)((zbuf) + (size_t)(((ws) + SORT_TILE - 1u) / SORT_TILE) * (((hs) + SORT_TILE - 1u) / SORT_TILE) \
                               * (SORT_TILE * SORT_TILE)))

/* Writes the key where it is less than the sample's (a plain compare and store: the caller owns the
   sample); returns the sample's key before (ZBUF_EMPTY where not written yet). */
inline ulong zbuffer_write_owned(__global ulong* zbuf, __global uint* mask, uint s, uint depth_bits, uint payload)
{
    uint bit = 1u << (s % ZBUF_MASK_RUN), m = mask[s / ZBUF_MASK_RUN];
    ulong key = zkey(depth_bits, payload), old = m & bit ? zbuf[s] : ZBUF_EMPTY;
    if (key < old) {
        zbuf[s] = key;
        mask[s / ZBUF_MASK_RUN] = m | bit;
    }
    return old;
}
#endif

#define ZBUF_MAY_WIN   1  /* zbuffer_write: the sample held no nearer key */
#define ZBUF_WAS_EMPTY 2  /* zbuffer_write: the sample was empty (the first write of a covered pixel) */

/* Returns ZBUF_MAY_WIN unless the sample already held a nearer key (then the writer cannot be its
   winner, keys only decrease, so it keeps no slot for commit), and ZBUF_WAS_EMPTY. */
inline int zbuffer_write(__global ulong* zbuf, uint s, uint depth_bits, uint payload)
{
#if ZBUF_ATOMIC64
    ulong key = zkey(depth_bits, payload), old = atom_min(zbuf + s, key);
    return (old >= key ? ZBUF_MAY_WIN : 0) | (old == ZBUF_EMPTY ? ZBUF_WAS_EMPTY : 0);
#else
    __global uint* words = (__global uint*)zbuf;
    uint old = atomic_min(words + 2 * s + 1, depth_bits);
    if (old > depth_bits)
        atomic_xchg(words + 2 * s, 0xffffffffu);
    /* an equal depth: payload_min decides; no depth has the empty word's bits (a NaN) */
    return (old >= depth_bits ? ZBUF_MAY_WIN : 0) | (old == 0xffffffffu ? ZBUF_WAS_EMPTY : 0);
#endif
}

/* The depth bits of sample s's key, read atomically (other work-items write the z-buffer
   meanwhile): with ZBUF_RELAXED_LOAD (OpenCL C 3.0 with device-scope atomics, the program built
   with -cl-std=CL3.0) a relaxed atomic load, a plain load on x86; else an OR of nothing, which
   compilers turn into a fence and a load (slower; hence the relaxed load where available). */
inline uint zbuffer_depth_bits(__global ulong* zbuf, uint s)
{
#if OWNED_TILES
    return (uint)(zbuf[s] >> 32);
#elif ZBUF_RELAXED_LOAD && ZBUF_ATOMIC64
    return (uint)(atomic_load_explicit((volatile __global atomic_ulong*)(zbuf + s), memory_order_relaxed,
                                       memory_scope_device) >> 32);
#elif ZBUF_RELAXED_LOAD
    return atomic_load_explicit((volatile __global atomic_uint*)zbuf + 2 * s + 1, memory_order_relaxed,
                                memory_scope_device);
#elif ZBUF_ATOMIC64
    return (uint)(atom_or(zbuf + s, 0UL) >> 32);
#else
    return atomic_or((__global uint*)zbuf + 2 * s + 1, 0u);
#endif
}

/* A subpatch's parameter rectangle on its patch, [u0, u0 + su] x [v0, v0 + sv], and the hit record
   of its point (s, t) ([0, 1]^2 is the subpatch) with the normal n. u = (u0 + s) 2^-lu from two
   exact terms, rounded once (a product with a power of two, not ldexp, which PoCL compiles to a
   call). */
typedef struct { float u0, v0, su, sv; } item_rect;

inline item_rect rect_of(work_item it)
{
    float su = ldexp(1.0f, -(int)LEVEL_U(it.levels)), sv = ldexp(1.0f, -(int)LEVEL_V(it.levels));
    return (item_rect){(float)it.u0 * su, (float)it.v0 * sv, su, sv};
}

inline hit_record hit_at(work_item it, item_rect r, float s, float t, float nx, float ny, float nz)
{
    return (hit_record){it.patch, r.u0 + s * r.su, r.v0 + t * r.sv, it.levels, {nx, ny, nz}, 0u};
}

/* A 32-bit hash of a subpatch's identity: the z-buffer payload that breaks depth ties, the same
   whatever order the leaves arrive in. Mirrored by host/records.py: item_hash. */
inline uint fmix32(uint h)
{
    h ^= h >> 16; h *= 0x85ebca6bu; h ^= h >> 13; h *= 0xc2b2ae35u; h ^= h >> 16;
    return h;
}

inline uint item_hash(uint patch, uint u0, uint v0, uint levels)
{
    uint h = fmix32(levels ^ 0x9e3779b9u);
    h = fmix32(h ^ (v0 * 0x85ebca77u));
    h = fmix32(h ^ (u0 * 0xc2b2ae3du));
    return fmix32(h ^ (patch * 0x27d4eb2fu));
}

#endif
