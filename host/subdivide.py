"""Host side of kernels/bound_split.cl and kernels/sample.cl: the worklist and the z-buffer.

The worklist lives in one pool buffer inside the memory budget. Live items form a stack of
segments, one per level in flight. The host pops the top segment and processes a chunk from its end
(as much as the free space above holds, its children taking up to twice its size), then moves the
children down over the consumed chunk, so live items stay contiguous. The children are processed
before the rest of their level (depth first over chunks), so peak memory is bounded by the budget
whatever the image size, and no work is ever dropped. One counter (the pool top) is read per chunk.
"""
from dataclasses import dataclass, field
import sys

import numpy as np
import pyopencl as cl

from .records import LEAF_SLOT, STAT_NAMES, WORK_ITEM

MIN_BUDGET_ITEMS = 4096


class BudgetError(RuntimeError):
    """The worklist budget cannot hold the work (the message says what to raise it to)."""


@dataclass
class SubdivisionStats:
    items_per_level: list = field(default_factory=list)   # subpatches processed at each level
    counts: dict = field(default_factory=dict)            # STAT_NAMES -> count
    chunks: int = 0
    peak_items: int = 0
    pool_capacity: int = 0
    bytes_budget: int = 0
    peak_bytes: int = 0
    events: list = field(default_factory=list)            # (stage, cl.Event)


def _round_up(n, m):
    return (n + m - 1) // m * m


def pool_capacity(budget_bytes):
    """Items in the pool: each costs its 16 bytes plus half a leaf slot (8 bytes per chunk item,
    and a chunk is at most half the pool)."""
    return int(budget_bytes) // (WORK_ITEM.itemsize + LEAF_SLOT.itemsize // 2)


def subdivide(queue, programs, clip_g, n_patches, ws, hs, near, zbuf_g, zrec_g, options):
    """Run Catmull subdivision of every patch into the z-buffer (zbuf_g: ws*hs keys, zrec_g: records).

    Returns SubdivisionStats. Raises BudgetError if the budget holds less than the work needs."""
    ctx = queue.context
    stats = SubdivisionStats(bytes_budget=int(options.budget_mib * 2**20))
    capacity = pool_capacity(stats.bytes_budget)
    max_chunk = capacity // 2
    if capacity < MIN_BUDGET_ITEMS or 3 * n_patches > capacity:
        need = max(MIN_BUDGET_ITEMS, 3 * n_patches) * (WORK_ITEM.itemsize + LEAF_SLOT.itemsize // 2)
        raise BudgetError(f"budget_mib {options.budget_mib:g} is too small for {n_patches} patches: "
                          f"use at least {need / 2**20:.3f}")
    stats.pool_capacity = capacity
    stats.counts = dict.fromkeys(STAT_NAMES, 0)
    if n_patches == 0:
        return stats

    mf = cl.mem_flags
    pool_g = cl.Buffer(ctx, mf.READ_WRITE, capacity * WORK_ITEM.itemsize)
    slots_g = cl.Buffer(ctx, mf.READ_WRITE, max(1, max_chunk) * LEAF_SLOT.itemsize)
    top_g = cl.Buffer(ctx, mf.READ_WRITE, 4)
    stats_g = cl.Buffer(ctx, mf.READ_WRITE, 4 * len(STAT_NAMES))
    cl.enqueue_fill_buffer(queue, stats_g, np.uint32(0), 0, 4 * len(STAT_NAMES))

    roots = np.zeros(n_patches, dtype=WORK_ITEM)
    roots["patch"] = np.arange(n_patches, dtype=np.uint32)
    stats.events.append(("upload", cl.enqueue_copy(queue, pool_g, roots)))

    bound_split = programs["bound_split"].bound_split
    commit = programs["sample"].commit
    payload_min = None if programs["atomic64"] else programs["sample"].payload_min
    wg = options.work_group_size
    item = WORK_ITEM.itemsize
    top_np = np.zeros(1, dtype=np.uint32)

    segments = [(0, n_patches, 0)]  # (offset, count, level); the last one ends at the pool top
    while segments:
        off, n, level = segments.pop()
        top = off + n
        k = min(n, (capacity - top) // 2, max_chunk)
        if k < 1:
            raise BudgetError(f"budget_mib {options.budget_mib:g} ran out at subdivision level {level} "
                              f"with {top} live subpatches: raise the budget")
        first = top - k
        top_np[0] = top
        cl.enqueue_copy(queue, top_g, top_np)
        gsize = _round_up(k, wg)
        u32 = np.uint32
        stats.events.append(("bound_split", bound_split(
            queue, (gsize,), (wg,), clip_g, pool_g, u32(first), u32(k), top_g,
            u32(capacity), slots_g, zbuf_g, stats_g, u32(ws), u32(hs), np.float32(near))))
        if payload_min is not None:
            stats.events.append(("payload_min", payload_min(
                queue, (gsize,), (wg,), pool_g, u32(first), u32(k), slots_g, zbuf_g)))
        stats.events.append(("commit", commit(
            queue, (gsize,), (wg,), pool_g, u32(first), u32(k), slots_g, zbuf_g, zrec_g)))
        cl.enqueue_copy(queue, top_np, top_g)  # blocking: the one counter read per chunk
        children = min(int(top_np[0]), capacity) - top

        while len(stats.items_per_level) <= level:
            stats.items_per_level.append(0)
        stats.items_per_level[level] += k
        stats.chunks += 1
        stats.peak_items = max(stats.peak_items, top + children)
        if options.progress:
            print(f"patchcl: level {level}: {k} subpatches, {children} children", file=sys.stderr)

        # Move the children down over the consumed chunk, in pieces that do not overlap.
        for done in range(0, children, k):
            piece = min(k, children - done)
            stats.events.append(("compact", cl.enqueue_copy(
                queue, pool_g, pool_g, byte_count=piece * item,
                src_offset=(top + done) * item, dst_offset=(first + done) * item)))
        if n > k:
            segments.append((off, n - k, level))
        if children:
            segments.append((first, children, level + 1))

    counts = np.empty(len(STAT_NAMES), dtype=np.uint32)
    cl.enqueue_copy(queue, counts, stats_g)
    stats.counts = dict(zip(STAT_NAMES, (int(c) for c in counts)))
    if stats.counts["overflow"]:
        raise RuntimeError(f"internal error: {stats.counts['overflow']} subpatches overflowed the pool")
    stats.peak_bytes = stats.peak_items * item + min(max_chunk, stats.peak_items) * LEAF_SLOT.itemsize
    return stats
