"""Host side of kernels/frame.cl and the frame's buffers: the output planes (only those a render
asks for, zero-copy where the device shares the host's memory), the z-buffer and hit records, the
frame's clear, and the outputs read back."""
from dataclasses import dataclass
import mmap
import threading
import weakref

import numpy as np
import pyopencl as cl

from .device import KernelArgs


@dataclass
class Frame:
    """One frame's inputs and buffers, as the stages read them: the sample grid (width x height)
    and the band of its sample rows the buffers hold (row0 .. row0 + rows - 1), the pieces (clip:
    raster-homogeneous, world: eye-relative world axes; n_pieces of them), the z-buffer (zbuf) and
    hit records (zrec, None where write_tiles shades as it writes), and the kernels' SHADING_ARGS,
    OUTPUT_ARGS (kernels/shading.h) and AREA_ARGS (kernels/area.h: empty but for Catmull's area
    averaging) by parameter name, for the band's samples, and CULL_ARG (kernels/write_leaves.cl)."""
    width: int
    height: int
    row0: int
    rows: int
    near: float
    clip: object
    world: object
    n_pieces: int
    zbuf: object
    zrec: object
    shading: dict
    outputs: dict
    area: dict
    cull: dict   # the pieces' per-piece arguments where compiled in: piece_cull (CULL), piece_w (RATIONAL)


def output_planes(renderer, defines, w, h, samples=None):
    """The output planes a render asks for: ({name: numpy array [row][column][...] float32}, {name:
    buffer of the pixels}, {name: buffer of the samples}), in the order of the kernels' OUTPUT_ARGS
    (kernels/shading.h): color (3), alpha, depth, then normal (3) and patch_uv (3: piece, u, v)
    where AOV_NORMAL, AOV_UV. samples: where the samples are resolved into pixels (resolve), the
    samples a band holds: the samples' planes are then device buffers of their own, else the
    pixels'."""
    ctx = renderer.context
    outputs = {"color": (3,), "alpha": (), "depth": ()}
    if defines["AOV_NORMAL"]:
        outputs["normal"] = (3,)
    if defines["AOV_UV"]:
        outputs["patch_uv"] = (3,)
    # On a device sharing the host's memory (PoCL) the kernels write straight into the result arrays
    # (CL_MEM_USE_HOST_PTR over page-aligned arrays; mapping them for reading copies nothing):
    # 20 MB of copying at 1024x1024 saved. Elsewhere the planes are device buffers read back.
    zero_copy = host_unified(renderer.device)
    result = {name: renderer.planes.array((h, w) + shape) if zero_copy else np.empty((h, w) + shape, np.float32)
              for name, shape in outputs.items()}
    mf = cl.mem_flags
    if zero_copy:
        buffers = {name: cl.Buffer(ctx, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=a) for name, a in result.items()}
    else:
        buffers = {name: renderer.buffer(name, a.nbytes) for name, a in result.items()}
    if samples is None:
        return result, buffers, buffers
    per = {name: a.size // (w * h) if w * h else 1 for name, a in result.items()}
    return result, buffers, {name: renderer.buffer("sample_" + name, 4 * samples * per[name]) for name in result}


@dataclass(frozen=True)
class Band:
    """A band of a frame: pixel rows y0 .. y1 - 1, from the sample rows row0 .. row0 + rows - 1 (its
    own and every other row its filter reaches inside the image)."""
    y0: int
    y1: int
    row0: int
    rows: int


def band_margins(n, k0, taps):
    """(above, below): the sample rows a band's filter reaches beyond its own, (k0, taps) as
    filters.weights gives them."""
    return max(0, -k0), max(0, k0 + taps - n)


def bands(width, height, n, k0, taps, pixel_rows):
    """The bands of at most pixel_rows pixel rows that make a height-row image of n x n samples a
    pixel, filtered by a table (k0, taps) (filters.weights)."""
    above, below = band_margins(n, k0, taps)
    out = []
    for y0 in range(0, height, pixel_rows):
        y1 = min(height, y0 + pixel_rows)
        lo, hi = max(0, n * y0 - above), min(n * height, n * y1 + below)
        out.append(Band(y0, y1, lo, hi - lo))
    return out


class Resolve:
    """kernels/frame.cl: resolve, the samples of a band of a frame (n x n a pixel; `samples`, the
    sample planes by name) filtered into the pixels' buffers (host/filters.py: the weights, and the
    NumPy twin); enqueue(band) resolves a frame.Band once its samples are written."""

    def __init__(self, renderer, kernels, samples, pixels, n, w, h, k0, weights):
        self.queue, self.w = renderer.queue, w
        self.weights = cl.Buffer(renderer.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                 hostbuf=np.ascontiguousarray(weights, dtype=np.float32))
        samples = {"s_" + name: buf for name, buf in samples.items()}
        zero = np.uint32(0)
        self.args = KernelArgs(kernels.resolve, weights=self.weights, k0=np.int32(k0), taps=np.int32(len(weights)),
                               n=np.uint32(n), width=np.uint32(w), height=np.uint32(h), y0=zero, y1=zero, row0=zero,
                               **samples, **pixels)

    def enqueue(self, band):
        self.args.set(y0=np.uint32(band.y0), y1=np.uint32(band.y1), row0=np.uint32(band.row0))
        lx, ly, rows = 16, 4, band.y1 - band.y0
        return cl.enqueue_nd_range_kernel(self.queue, self.args.kernel, (-(-self.w // lx) * lx, -(-rows // ly) * ly),
                                          None)


def background(scene):
    """The background colour as the kernels' float4."""
    out = np.zeros(4, dtype=np.float32)
    out[:3] = scene.background
    return out


class FrameClear:
    """The frame stage before the leaves are written (kernels/frame.cl): where write_tiles owns the
    tiles, the z-buffer's written mask reset (kernels/zbuffer.h: ZBUF_MASK; the keys are left as
    they are) and every pixel the background; elsewhere the keys set empty. enqueue() returns the
    launch's event."""

    def __init__(self, renderer, kernels, frame, scene, owned, tiled):
        self.queue, self.frame, self.owned, self.tiled = renderer.queue, frame, owned, tiled
        if owned:
            self.args = KernelArgs(kernels.clear_frame, zbuf=frame.zbuf, background=background(scene),
                                   width=np.uint32(frame.width), height=np.uint32(frame.rows), **frame.outputs)

    def enqueue(self):
        if self.frame.area:   # no run in any pixel (kernels/area.h: AREA_NONE)
            cl.enqueue_fill_buffer(self.queue, self.frame.area["area_code"], np.uint32(0xFFFFFFFF), 0,
                                   4 * self.frame.width * self.frame.rows)
        if not self.owned:
            return cl.enqueue_fill_buffer(self.queue, self.frame.zbuf, np.uint8(0xFF), 0, 8 * self.tiled)
        return cl.enqueue_nd_range_kernel(self.queue, self.args.kernel, (-(-self.frame.width // 8), self.frame.rows),
                                          None)


def area_buffers(renderer, surfaces, pixels):
    """AREA_ARGS (kernels/area.h) for frames of `pixels` pixels a band: each pixel's run, code and
    last piece, and each piece's surface (host/patches.py: surfaces, per piece)."""
    mf = cl.mem_flags
    return dict(area_run=renderer.buffer("area_run", 16 * pixels), area_code=renderer.buffer("area_code", 4 * pixels),
                area_piece=renderer.buffer("area_piece", 4 * pixels), surface=cl.Buffer(renderer.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                  hostbuf=np.ascontiguousarray(np.append(surfaces, 0), dtype=np.uint32)))


def area_finish(renderer, kernels, frame):
    """kernels/frame.cl: area_finish over a band of a frame.Frame; returns the launch's event."""
    args = KernelArgs(kernels.area_finish, area_run=frame.area["area_run"], area_code=frame.area["area_code"],
                      width=np.uint32(frame.width), rows=np.uint32(frame.rows), color=frame.outputs["color"],
                      alpha=frame.outputs["alpha"])
    return cl.enqueue_nd_range_kernel(renderer.queue, args.kernel, (-(-frame.width // 16) * 16, -(-frame.rows // 4) * 4),
                                      None)


def read_outputs(queue, result, buffers):
    """The output planes into host memory once the kernels have written them: (result, [(stage,
    event)])."""
    zero_copy = host_unified(queue.device)
    events, maps = [], []
    for name, a in result.items():
        if zero_copy:   # not blocking: one wait for all the maps (each blocking map was a round trip)
            mapped, ev = cl.enqueue_map_buffer(queue, buffers[name], cl.map_flags.READ, 0, a.shape, a.dtype,
                                               is_blocking=False)
            maps.append(mapped)
        else:
            ev = cl.enqueue_copy(queue, a, buffers[name], is_blocking=False)
        events.append(("readback", ev))
    queue.finish()
    for mapped in maps:
        mapped.base.release(queue)
    return result, events


PAGE = 4096


def host_unified(dev):
    """Whether the device works in the host's memory (PoCL): its buffers are then host memory."""
    try:
        return bool(dev.host_unified_memory)   # deprecated since OpenCL 2.0; absent on some runtimes
    except cl.Error:
        return False


class PlanePool:
    """Page-aligned float32 arrays for the output planes, whose memory is reused once every array
    of a frame that views it is gone. New memory costs a page fault per 4 KiB at its first write
    (the clear's), 3.7 us each on the 2-core development machine, 19 ms per 20 MB, and more where
    two threads fault at once; malloc reuses freed blocks only below its mmap threshold (at most 32
    MiB, a 2048x2048 colour plane is 48 MiB). A frame whose arrays the caller keeps gets new memory,
    as before. At most keep_bytes of free blocks are kept."""

    def __init__(self, keep_bytes=2**30):
        self.keep_bytes, self._free, self._lock = keep_bytes, {}, threading.Lock()

    def array(self, shape):
        nbytes = 4 * int(np.prod(shape, dtype=np.int64))
        size = max(PAGE, -(-nbytes // PAGE) * PAGE)
        with self._lock:
            blocks = self._free.get(size)
            block = blocks.pop() if blocks else None
        if block is None:
            block = mmap.mmap(-1, size)   # anonymous, page-aligned
        raw = np.frombuffer(block, dtype=np.float32, count=nbytes // 4)
        weakref.finalize(raw, self._give_back, size, block)   # raw: the base of every view of it
        return raw.reshape(shape)

    def _give_back(self, size, block):
        with self._lock:
            if sum(k * len(v) for k, v in self._free.items()) + size <= self.keep_bytes:
                self._free.setdefault(size, []).append(block)
                return
        _close(block)

    def clear(self):
        with self._lock:
            blocks, self._free = [b for v in self._free.values() for b in v], {}
        for b in blocks:
            _close(b)


def _close(block):
    try:
        block.close()
    except BufferError:   # an array dying right now still exports it: freed with it
        pass
