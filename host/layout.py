"""Host side of kernels/layout.cl: the compiled record layouts of kernels/records.h checked against
their numpy mirrors (host/records.py), once per context, before a Renderer trusts a buffer."""
import functools

import numpy as np
import pyopencl as cl

from .device import DeviceError, build_program, describe
from .records import expected_layout


@functools.lru_cache(maxsize=None)
def check_layout(ctx):
    """Refuse to run (DeviceError) if the compiled structs of records.h differ from host/records.py."""
    want = expected_layout()
    queue = cl.CommandQueue(ctx)
    out = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, 4 * len(want))
    build_program(ctx, "layout", {}).layout_check(queue, (1,), None, out)
    got = np.empty(len(want), dtype=np.uint32)
    cl.enqueue_copy(queue, got, out)
    if got.tolist() != want:
        raise DeviceError(f"record layouts differ between kernels/records.h {got.tolist()} and "
                          f"host/records.py {want} on {describe(ctx.devices[0])}")
