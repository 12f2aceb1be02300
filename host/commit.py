"""Host side of kernels/commit.cl: the record pass of the atomic leaf writes (write_leaves.py's
WriteLeaves): after each chunk of leaves, the hit record of every sample a leaf of the chunk won
(and, in the two-pass z-buffer, the least payload at each sample's depth first)."""
import numpy as np
import pyopencl as cl

from .device import KernelArgs


class Commit:
    """The commit stage: enqueue(first, count, slots) after write_leaves wrote leaves [first,
    first + count) of the tile order into `slots`. Launches append to `events`."""

    def __init__(self, renderer, kernels, leaf_list, frame, atomic64, work_group_size, events):
        self.queue, self.events, self.wg = renderer.queue, events, work_group_size
        chunk = dict(first=np.uint32(0), count=np.uint32(0), slots=None)
        lst = dict(leaves=leaf_list.leaves, tile_keys=leaf_list.tile_keys, zbuf=frame.zbuf)
        self.args = [] if atomic64 else [KernelArgs(kernels.payload_min, **lst, **chunk)]
        self.args.append(KernelArgs(kernels.commit, **lst, zrec=frame.zrec, **chunk))

    def enqueue(self, first, count, slots):
        size = -(-count // self.wg) * self.wg
        for a in self.args:   # payload_min (two-pass z-buffer), commit
            a.set(first=np.uint32(first), count=np.uint32(count), slots=slots)
            self.events.append((a.kernel.function_name, cl.enqueue_nd_range_kernel(self.queue, a.kernel, (size,),
                                                                                   (self.wg,))))
