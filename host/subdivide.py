"""Host side of the subdivide program (kernels/bound_split.cl, leaf_sort.cl, write_leaves.cl) and
kernels/commit.cl: the worklist, the leaf list and the z-buffer.

The worklist lives in one pool buffer inside the memory budget. Live items form a stack of
segments, one per level in flight. The host pops the top segment and processes a chunk of at most
K items from its end; bound_split takes each item three levels down (the item, its halves and
theirs), so its children (at most 8K, three levels down) go on top, and the children are processed
before the rest of their level (depth first over chunks). The chunk's place stays a hole below them
until the pool would overflow; then every segment moves down over the holes (compaction).
Compacted, each segment below the top holds at most 7K items (the roots excepted), the top at most
8K plus its chunk's 8K children, and there are at most 2 max_level // 3 + 1 segments (every third
level of 0..2 max_level), so with K = (capacity - roots) / (7 (2 max_level // 3 + 1) + 16) the pool
never runs out, whatever the image size, and no work is ever dropped. Four counters (children
appended, leaves listed, halves and quarters classified) are read per chunk; arguments that stay
for the frame are set once.

Leaves go to a list of LEAF_LIST_CHUNKS * K items. When the next chunk could overflow it, and at the
end, the device buckets the list by screen tile and orders each tile's leaves by their least
depth (nearest first; bound_split.cl: leaf_nearest, bucket_*), with no host round trip, so that
hidden leaves find their samples covered and skip Newton (early z). On CPUs write_tiles then takes
a row of tiles (or a band of one: tile_band) a work-item, in launches of rows two apart, and shades
each sample it wins; elsewhere write_leaves runs over the list in pieces of at most LEAF_CHUNK
leaves, each followed by commit.
"""
from dataclasses import dataclass, field
import math
import struct
import sys
import time

import numpy as np
import pyopencl as cl

from .device import KernelArgs, leaf_samples, release
from .records import EXTRA_STATS, LEAF_RECORD, LEAF_SLOT, STAT_NAMES, WORK_ITEM, root_items, root_level

PROGRESS_SECONDS = 0.5  # --progress prints at most this often
MIN_BUDGET_ITEMS = 4096  # the smallest pool worth launching kernels for
POOL_MEMORY_FRACTION = 0.4  # of the device's global memory at most (the frame buffers take up to 0.5)
LEAF_LIST_CHUNKS = 8  # the leaf list holds this many chunks' worth of leaves between sorts (a chunk
                      # lists at most 4 leaves an item)
LEAF_CHUNK = 8192  # write_leaves takes at most this many leaves a launch (their slots: 76 MB at t = 16)
BUCKET_GROUP = 256  # bucket_count, bucket_scatter, bucket_sort: the grid in multiples of this (the runtime
                    # picks the work-group size)
SORT_GROUP = 16  # bucket_sort's work-group: a few hundred tiles, of uneven work
TILE_GROUP = 1  # write_tiles work-items per group: a launch has tens to hundreds, of uneven work
WRITE_TILES_PER_UNIT = 4  # write_tiles work-items a launch should have per compute unit (tile_band)
LEAF_BYTES = LEAF_RECORD.itemsize + 20  # a listed leaf, its key (8 bytes), its rank in its tile (4) and
                                        # its key in its tile's range (8)


class RenderError(RuntimeError):
    """A render that cannot be done as asked (the message says why and what to change)."""


class BudgetError(RenderError):
    """The worklist budget cannot hold the work (the message says what to raise it to)."""



@dataclass
class SubdivisionStats:
    items_per_level: list = field(default_factory=list)   # subpatches processed at each level
    counts: dict = field(default_factory=dict)            # STAT_NAMES -> count
    samples_written: int = 0                              # leaf samples written into the z-buffer
    samples_rejected: int = 0                             # refine: samples a leaf's surface misses
    samples_occluded: int = 0                             # samples skipped behind nearer keys
    covered: int = 0                                      # samples covered (each counted at its first write)
    leaf_sorts: int = 0                                   # times the leaf list was sorted and written
    max_error_samples: float = 0.0                        # largest sample-to-surface-point distance
    chunks: int = 0
    root_level: int = 0                                   # each patch started as 4^root_level subpatches
    peak_items: int = 0
    pool_capacity: int = 0
    bytes_budget: int = 0
    peak_bytes: int = 0
    events: list = field(default_factory=list)            # (stage, cl.Event)
    _counts: object = field(default=None, repr=False)     # the counters being read (collect_counts)
    _counts_event: object = field(default=None, repr=False)


def _round_up(n, m):
    return (n + m - 1) // m * m




def tile_band(tiles_x, tiles_y, compute_units):
    """Tiles a write_tiles work-item takes along its row: whole rows (two launches, even rows then
    odd) while a launch still has WRITE_TILES_PER_UNIT work-items per compute unit, else bands of
    the row, in four launches (even bands, odd bands). Consecutive tiles of a row share the keys
    and output lines their leaves reach across, so whole rows are preferred (docs/experiments.md)."""
    rows = -(-tiles_y // 2)
    per_row = -(-WRITE_TILES_PER_UNIT * compute_units // rows)   # work-items a row must give a launch
    bands = 1 if per_row <= 1 else 2 * per_row
    return max(1, -(-tiles_x // bands))


def chunk_item_bytes(slots_per_item):
    """Bytes per chunk item beside the pool: its leaf slots (records.LEAF_SLOT, 32 bytes each) and
    LEAF_LIST_CHUNKS places in the leaf list."""
    return slots_per_item * LEAF_SLOT.itemsize + LEAF_LIST_CHUNKS * LEAF_BYTES


def worklist_bytes(options, dev):
    """The worklist's bytes: the budget, within a share of the device's memory too (next to the
    frame buffers)."""
    return min(int(options.budget_mib * 2**20), int(POOL_MEMORY_FRACTION * dev.global_mem_size))


def schedule_depth(max_level):
    """Pool items per chunk item the schedule keeps room for (the module's docstring)."""
    return 7 * (2 * max_level // 3 + 1) + 16


def schedule(budget_bytes, max_alloc, n_patches, max_level, slots_per_item=1):
    """(pool capacity, chunk size K) for a budget: 16 bytes per pool item plus chunk_item_bytes per
    chunk item; the pool, the slots and the leaf list each at most what one device allocation and a
    uint index hold."""
    depth = schedule_depth(max_level)
    slot_bytes = slots_per_item * LEAF_SLOT.itemsize
    capacity = int(budget_bytes) * depth // (WORK_ITEM.itemsize * depth + chunk_item_bytes(slots_per_item))
    capacity = min(capacity, max_alloc // WORK_ITEM.itemsize, 2**31)
    chunk = (capacity - n_patches) // depth
    return capacity, min(chunk, max_alloc // max(slot_bytes, 1), max_alloc // (LEAF_LIST_CHUNKS * LEAF_RECORD.itemsize))


def compaction(segments):
    """The pool's segments [(offset, count, level)], in order, moved down over the holes between
    them: (the moved segments, [(source, destination, count)] copies, in order, none overlapping
    its destination, as clEnqueueCopyBuffer requires)."""
    moved, moves, end = [], [], 0
    for off, n, level in segments:
        gap = off - end
        for done in range(0, n if gap else 0, max(gap, 1)):
            moves.append((off + done, end + done, min(gap, n - done)))
        moved.append((end, n, level))
        end += n
    return moved, moves


def subdivide(renderer, programs, clip_g, world_g, n_patches, ws, hs, near, zbuf_g, zrec_g, frame_args, options,
              clear, hold):
    """Run Catmull subdivision of every patch into the z-buffer (zbuf_g: ws*hs keys, zrec_g: hit
    records for commit, None where write_tiles shades as it writes); clip_g and world_g: the patches
    raster-homogeneous and in world axes (for the normals); frame_args: write_tiles' SHADING_ARGS and
    OUTPUT_ARGS (kernels/shading.h) by parameter name; clear: the frame's clear (shade.FrameClear),
    enqueued behind the first launch, which reads neither the z-buffer nor the outputs; hold: the
    user event the caller holds the queue behind, released (device.release) once the first launch,
    the clear and the first counter read are enqueued, so that they run back to back.

    Returns SubdivisionStats. Raises BudgetError if the budget holds less than the work needs."""
    ctx, queue = renderer.context, renderer.queue
    owned = programs["owned_tiles"]  # write_tiles: no slots, no commit (bound_split.cl: OWNED_TILES)
    slots_per_item = 0 if owned else leaf_samples(options.leaf_size)
    stats = SubdivisionStats(bytes_budget=worklist_bytes(options, ctx.devices[0]))
    capped = stats.bytes_budget < int(options.budget_mib * 2**20)
    stats.root_level = root_level(n_patches, options.max_level, ws * hs)
    n_roots = n_patches * 4**stats.root_level
    capacity, max_chunk = schedule(stats.bytes_budget, ctx.devices[0].max_mem_alloc_size, n_roots,
                                   options.max_level, slots_per_item)
    if capacity < MIN_BUDGET_ITEMS + n_roots or max_chunk < 1:
        depth = schedule_depth(options.max_level)
        need = (MIN_BUDGET_ITEMS + n_roots) * (WORK_ITEM.itemsize + chunk_item_bytes(slots_per_item) / depth)
        need_mib = math.ceil(need / 2**20 * 1000 + 1) / 1000
        if capped:
            raise BudgetError(f"{n_patches} pieces need a worklist of at least {need_mib:.3f} MiB, more than "
                              f"{POOL_MEMORY_FRACTION:g} of the device's memory allows")
        raise BudgetError(f"budget_mib {options.budget_mib:g} is too small for {n_patches} pieces: "
                          f"use at least {need_mib:.3f}")
    # Subdivision that examines more subpatches than this has lost its way (bounds that float32
    # cannot shrink); it stops with RenderError rather than running on. Each layer of surface over
    # the frame costs about 2.5 subpatches per sample.
    max_items = options.max_subpatches_per_sample * ws * hs + 16 * n_patches + 2**22
    stats.pool_capacity = capacity
    stats.counts = dict.fromkeys(STAT_NAMES, 0)
    if n_patches == 0:
        stats.events.append(("clear", clear.enqueue()))
        release(hold)
        return stats

    mf = cl.mem_flags
    pool_g = renderer.buffer("pool", capacity * WORK_ITEM.itemsize)
    slot_bytes = slots_per_item * LEAF_SLOT.itemsize
    slots_cap = 0  # grown as leaf chunks need, up to LEAF_CHUNK
    slots_g = None
    tile = programs["sort_tile"]   # the side of the tiles the leaf list is sorted by
    tiles_x = -(-ws // tile)
    tiles_y = -(-hs // tile)
    n_tiles = tiles_x * tiles_y
    band = tile_band(tiles_x, tiles_y, ctx.devices[0].max_compute_units)
    tile_count_g = renderer.buffer("tile_count", 4 * n_tiles)
    tile_start_g = renderer.buffer("tile_start", 4 * n_tiles)
    tile_end_g = renderer.buffer("tile_end", 4 * n_tiles)
    cl.enqueue_fill_buffer(queue, tile_count_g, np.uint32(0), 0, 4 * n_tiles)
    # children appended so far, leaves listed, halves and quarters classified (bound_split.cl)
    appended_g = cl.Buffer(ctx, mf.READ_WRITE, 16)
    cl.enqueue_fill_buffer(queue, appended_g, np.uint32(0), 0, 16)
    leaf_cap = LEAF_LIST_CHUNKS * max_chunk
    leaves_g = renderer.buffer("leaves", leaf_cap * LEAF_RECORD.itemsize)
    keys_g = renderer.buffer("leaf_keys", leaf_cap * 8)
    rank_g = renderer.buffer("leaf_rank", leaf_cap * 4)
    tile_keys_g = renderer.buffer("tile_keys", leaf_cap * 8)
    n_stats = len(STAT_NAMES) + len(EXTRA_STATS)
    stats_g = cl.Buffer(ctx, mf.READ_WRITE, 4 * n_stats)
    cl.enqueue_fill_buffer(queue, stats_g, np.uint32(0), 0, 4 * n_stats)

    roots = root_items(n_patches, stats.root_level)   # kept alive until the first counter read
    stats.events.append(("upload", cl.enqueue_copy(queue, pool_g, roots, is_blocking=False)))

    bound_split = programs["subdivide"].bound_split
    bucket_count, bucket_scan, bucket_scatter, bucket_sort = (
        getattr(programs["subdivide"], "bucket_" + name) for name in ("count", "scan", "scatter", "sort"))
    scan_group = bucket_scan.get_work_group_info(cl.kernel_work_group_info.COMPILE_WORK_GROUP_SIZE, ctx.devices[0])[0]
    if owned:
        write_tiles = programs["subdivide"].write_tiles
    else:
        write_leaves = programs["subdivide"].write_leaves
        commit = programs["commit"].commit
        payload_min = None if programs["atomic64"] else programs["commit"].payload_min
    wg = options.work_group_size
    item = WORK_ITEM.itemsize
    counters = np.zeros(4, dtype=np.uint32)
    appended = listed = halves = quarters = 0
    u32 = np.uint32
    # Each kernel's arguments for the frame, by parameter name (device.KernelArgs: a change sets
    # them all again, in one typed call).
    frame = dict(leaves=leaves_g, tile_keys=tile_keys_g, zbuf=zbuf_g, ws=u32(ws), hs=u32(hs), near=np.float32(near))
    zero = u32(0)   # a scalar's place until its value for a launch is set (the types are fixed by the first)
    split_args = KernelArgs(bound_split, patches=clip_g, pool=pool_g, first=zero, count=zero, top=zero,
                            appended=appended_g, appended0=zero, capacity=u32(capacity),
                            leaves=leaves_g, leaf_keys=keys_g, stats=stats_g, ws=u32(ws), hs=u32(hs),
                            near=np.float32(near))
    count_args = KernelArgs(bucket_count, leaf_keys=keys_g, n=zero, tile_count=tile_count_g, rank=rank_g)
    scan_args = KernelArgs(bucket_scan, tile_count=tile_count_g, n_tiles=u32(n_tiles), tile_start=tile_start_g,
                           tile_end=tile_end_g)
    scatter_args = KernelArgs(bucket_scatter, leaf_keys=keys_g, n=zero, tile_start=tile_start_g, rank=rank_g,
                              tile_keys=tile_keys_g)
    sort_args = KernelArgs(bucket_sort, tile_keys=tile_keys_g, tile_start=tile_start_g, tile_end=tile_end_g,
                           n_tiles=u32(n_tiles))
    if owned:
        tiles_args = KernelArgs(write_tiles, patches=clip_g, tile_start=tile_start_g, tile_end=tile_end_g,
                                cx=zero, cy=zero, band=u32(band), stats=stats_g, world=world_g, **frame, **frame_args)
    else:
        chunk = dict(first=zero, count=zero, slots=None)
        chunk_args = [KernelArgs(write_leaves, patches=clip_g, stats=stats_g, world=world_g, **frame, **chunk),
                      KernelArgs(commit, leaves=leaves_g, tile_keys=tile_keys_g, zbuf=zbuf_g, zrec=zrec_g, **chunk)]
        if payload_min is not None:
            chunk_args.insert(1, KernelArgs(payload_min, leaves=leaves_g, tile_keys=tile_keys_g, zbuf=zbuf_g, **chunk))

    def write_listed(n):
        """Bucket the n listed leaves by tile, nearest first in each (bound_split.cl: leaf_key,
        bucket_*), on the device, and write them; empties the list."""
        nonlocal slots_cap, slots_g
        gsize = _round_up(n, BUCKET_GROUP)
        for a in (count_args, scatter_args):
            a.set(n=u32(n))
        for a, size, local in ((count_args, gsize, None), (scan_args, scan_group, (scan_group,)),
                               (scatter_args, gsize, None), (sort_args, _round_up(n_tiles, SORT_GROUP), (SORT_GROUP,))):
            stats.events.append(("leaf_sort", cl.enqueue_nd_range_kernel(queue, a.kernel, (size,), local)))
        cl.enqueue_fill_buffer(queue, appended_g, np.uint32(0), 4, 4)
        stats.leaf_sorts += 1
        if owned:
            # write_tiles over the bands of each colour (band % 2, tile row % 2), one launch each
            bands = -(-tiles_x // band)
            for cy in range(min(2, tiles_y)):
                for cx in range(min(2, bands)):
                    tiles_args.set(cx=u32(cx), cy=u32(cy))
                    count = (bands - cx + 1) // 2 * ((tiles_y - cy + 1) // 2)
                    stats.events.append(("write_tiles", cl.enqueue_nd_range_kernel(
                        queue, write_tiles, (_round_up(count, TILE_GROUP),), (TILE_GROUP,))))
            return
        step = min(max_chunk, LEAF_CHUNK)
        for first in range(0, n, step):
            k = min(step, n - first)
            if k > slots_cap:
                slots_cap = min(step, max(k, 2 * slots_cap, 1))
                slots_g = renderer.buffer("slots", slots_cap * slot_bytes)
            gsize = _round_up(k, wg)
            for a in chunk_args:   # write_leaves, payload_min (two-pass z-buffer), commit
                a.set(first=u32(first), count=u32(k), slots=slots_g)
                stats.events.append((a.kernel.function_name, cl.enqueue_nd_range_kernel(queue, a.kernel, (gsize,), (wg,))))

    def compact(current):
        """Move every segment, and the one being processed, down over the holes below them;
        returns the current one's new offset."""
        moved, moves = compaction(segments + [current])
        for src, dst, count in moves:
            stats.events.append(("compact", cl.enqueue_copy(queue, pool_g, pool_g, byte_count=count * item,
                                                            src_offset=src * item, dst_offset=dst * item)))
        segments[:] = moved[:-1]
        return moved[-1][0]

    next_report = time.monotonic()
    # (offset, count, level); the last one ends at the pool top. A chunk's children go on top of it
    # and the chunk's place stays a hole below them until the pool would overflow; then every
    # segment moves down (compact): not a copy, and idle device, per chunk.
    segments = [(0, n_roots, 0)]
    while segments:
        off, n, level = segments.pop()
        k = min(n, max_chunk)
        if off + n + 8 * k > capacity:
            off = compact((off, n, level))
        top = off + n
        if top + 8 * k > capacity:
            raise RuntimeError(f"internal error: the chunk schedule overran the pool at level {level}")
        first = top - k
        if listed + 4 * k > leaf_cap:
            write_listed(listed)
            listed = 0
        gsize = _round_up(k, wg)
        split_args.set(first=u32(first), count=u32(k), top=u32(top), appended0=u32(appended))
        stats.events.append(("bound_split", cl.enqueue_nd_range_kernel(queue, bound_split, (gsize,), (wg,))))
        if not stats.chunks:
            stats.events.append(("clear", clear.enqueue()))
        read = cl.enqueue_copy(queue, counters, appended_g, is_blocking=False)  # the one read per chunk
        if not stats.chunks:
            release(hold)
        read.wait()
        children = (int(counters[0]) - appended) % 2**32
        second = (int(counters[2]) - halves) % 2**32
        third = (int(counters[3]) - quarters) % 2**32
        appended, listed, halves, quarters = (int(c) for c in counters)
        if top + children > capacity:
            raise RuntimeError(f"internal error: the pool overflowed at level {level}")

        while len(stats.items_per_level) <= level + 2:
            stats.items_per_level.append(0)
        stats.items_per_level[level] += k
        stats.items_per_level[level + 1] += second
        stats.items_per_level[level + 2] += third
        stats.chunks += 1
        if sum(stats.items_per_level) > max_items:
            raise RenderError(f"subdivision stopped after {max_items} subpatches (max_subpatches_per_sample "
                              f"{options.max_subpatches_per_sample}): either the view magnifies the scene "
                              f"beyond float32 precision (a tiny fov_y, or patches huge against their "
                              f"distance from the eye), or the surface lies in about "
                              f"{options.max_subpatches_per_sample // 2.5:.0f} layers over the frame; "
                              f"raise --max-subpatches-per-sample for the latter")
        stats.peak_items = max(stats.peak_items, top + children)
        if options.progress and (time.monotonic() >= next_report or not segments and not children):
            next_report = time.monotonic() + PROGRESS_SECONDS
            print(f"patchcl: {sum(stats.items_per_level)} subpatches examined, level {level}, "
                  f"{sum(c for _, c, _ in segments) + n - k + children} live, {stats.chunks} chunks",
                  file=sys.stderr)

        if n > k:
            segments.append((off, n - k, level))
        if children:
            segments.append((top, children, level + 3))

    while stats.items_per_level and not stats.items_per_level[-1]:
        stats.items_per_level.pop()   # last levels of halves or quarters that held none
    if listed:
        write_listed(listed)
    # The counters are read without waiting: the caller enqueues shading first (collect_counts).
    stats._counts = np.empty(n_stats, dtype=np.uint32)
    stats._counts_event = cl.enqueue_copy(queue, stats._counts, stats_g, is_blocking=False)
    stats.peak_bytes = stats.peak_items * item + slots_cap * slot_bytes + leaf_cap * LEAF_BYTES
    return stats


def collect_counts(stats):
    """Fill stats' counters from the device once subdivide's last read has finished."""
    if stats._counts_event is None:
        return stats
    stats._counts_event.wait()
    counts, stats._counts_event = stats._counts.tolist(), None   # Python ints: no numpy per counter
    stats.counts = dict(zip(STAT_NAMES, counts))
    extra = dict(zip(EXTRA_STATS, counts[len(STAT_NAMES):]))
    stats.samples_written = extra["samples_written"]
    stats.samples_rejected = extra["samples_rejected"]
    stats.samples_occluded = extra["samples_occluded"]
    stats.covered = extra["samples_covered"]
    stats.max_error_samples = struct.unpack("=f", struct.pack("=I", extra["max_error_bits"]))[0]
    return stats
