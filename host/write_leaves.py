"""Host side of kernels/write_leaves.cl: the leaf writes, on one of its two paths
(RenderOptions.leaf_writes; device.owned_tiles):
  WriteTiles   write_tiles (CPUs): a row of tiles (or a band of one: tile_band) a work-item, in
               launches of rows two apart, each sample it wins shaded at once;
  WriteLeaves  write_leaves (GPUs): the sorted list in pieces of at most LEAF_CHUNK leaves into leaf
               slots, each piece followed by commit.py's record pass.
"""
import numpy as np
import pyopencl as cl

from .device import KernelArgs
from .records import LEAF_SLOT

LEAF_CHUNK = 8192  # write_leaves takes at most this many leaves a launch (their slots: 76 MB at t = 16)
TILE_GROUP = 1  # write_tiles work-items per group: a launch has tens to hundreds, of uneven work
WRITE_TILES_PER_UNIT = 4  # write_tiles work-items a launch should have per compute unit (tile_band)


def tile_band(tiles_x, tiles_y, compute_units):
    """Tiles a write_tiles work-item takes along its row: whole rows (two launches, even rows then
    odd) while a launch still has WRITE_TILES_PER_UNIT work-items per compute unit, else bands of
    the row, in four launches (even bands, odd bands). Consecutive tiles of a row share the keys
    and output lines their leaves reach across, so whole rows are preferred (docs/experiments.md)."""
    rows = -(-tiles_y // 2)
    per_row = -(-WRITE_TILES_PER_UNIT * compute_units // rows)   # work-items a row must give a launch
    bands = 1 if per_row <= 1 else 2 * per_row
    return max(1, -(-tiles_x // bands))


def _frame_args(frame, stats_g):
    """The arguments both paths share: the patches, the z-buffer, the sample grid and its band."""
    return dict(patches=frame.clip, world=frame.world, zbuf=frame.zbuf, stats=stats_g, ws=np.uint32(frame.width),
                hs=np.uint32(frame.height), row0=np.uint32(frame.row0), rows=np.uint32(frame.rows),
                near=np.float32(frame.near), **frame.cull)


class WriteTiles:
    """write_tiles over the sorted leaf list: write(n) writes the n listed leaves, shading and
    writing the frame's outputs (frame.shading, frame.outputs) as it goes."""

    def __init__(self, renderer, kernels, leaf_list, frame, stats_g, events):
        self.queue, self.events = renderer.queue, events
        self.tiles_x, self.tiles_y = leaf_list.tiles_x, leaf_list.tiles_y
        self.band = tile_band(self.tiles_x, self.tiles_y, self.queue.device.max_compute_units)
        zero = np.uint32(0)
        self.args = KernelArgs(kernels.write_tiles, leaves=leaf_list.leaves, tile_keys=leaf_list.tile_keys,
                               tile_start=leaf_list.tile_start, tile_end=leaf_list.tile_end, cx=zero, cy=zero,
                               band=np.uint32(self.band), **_frame_args(frame, stats_g), **frame.shading,
                               **frame.outputs, **frame.area)

    slots_bytes = 0

    def write(self, n):
        """One launch per colour of bands (band % 2, tile row % 2): no two work-items of a launch
        share a sample (write_leaves.cl: write_tiles)."""
        bands = -(-self.tiles_x // self.band)
        for cy in range(min(2, self.tiles_y)):
            for cx in range(min(2, bands)):
                self.args.set(cx=np.uint32(cx), cy=np.uint32(cy))
                count = (bands - cx + 1) // 2 * ((self.tiles_y - cy + 1) // 2)
                self.events.append(("write_tiles", cl.enqueue_nd_range_kernel(
                    self.queue, self.args.kernel, (-(-count // TILE_GROUP) * TILE_GROUP,), (TILE_GROUP,))))


class WriteLeaves:
    """write_leaves over the sorted leaf list, then commit: write(n) writes the n listed leaves in
    pieces of at most min(max_chunk, LEAF_CHUNK), their slots grown as a piece needs."""

    def __init__(self, renderer, kernels, leaf_list, frame, stats_g, commit, slots_per_item, max_chunk,
                 work_group_size, events):
        self.renderer, self.queue, self.events, self.wg = renderer, renderer.queue, events, work_group_size
        self.commit, self.step = commit, min(max_chunk, LEAF_CHUNK)
        self.slot_bytes = slots_per_item * LEAF_SLOT.itemsize
        self.slots_cap, self.slots = 0, None
        zero = np.uint32(0)
        self.args = KernelArgs(kernels.write_leaves, leaves=leaf_list.leaves, tile_keys=leaf_list.tile_keys,
                               first=zero, count=zero, slots=None, **_frame_args(frame, stats_g))

    @property
    def slots_bytes(self):
        return self.slots_cap * self.slot_bytes

    def write(self, n):
        for first in range(0, n, self.step):
            k = min(self.step, n - first)
            if k > self.slots_cap:
                self.slots_cap = min(self.step, max(k, 2 * self.slots_cap, 1))
                self.slots = self.renderer.buffer("slots", self.slots_cap * self.slot_bytes)
            self.args.set(first=np.uint32(first), count=np.uint32(k), slots=self.slots)
            size = -(-k // self.wg) * self.wg
            self.events.append(("write_leaves", cl.enqueue_nd_range_kernel(self.queue, self.args.kernel, (size,),
                                                                           (self.wg,))))
            self.commit.enqueue(first, k, self.slots)
