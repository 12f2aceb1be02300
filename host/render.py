"""patchcl.render: one frame, from a scene to numpy arrays and statistics.

Renderer owns a device's queue, kernels and buffers; render() is the one-call form on it. The
stages, each launched by the host module named after its kernel file (docs/architecture.md maps
them to the thesis):
  patches.py      world patches -> raster-homogeneous (X, Y, W) and eye-relative world pieces,
                  float64 -> float32
  frame.py        kernels/frame.cl: the frame's buffers and its clear (CPUs), the outputs read back
  subdivide.py    the worklist driver of the subdivide program's stages:
    bound_split.py  kernels/bound_split.cl: Catmull subdivision, chunk by chunk (the pool)
    leaf_sort.py    kernels/leaf_sort.cl: the leaf list by screen tile, nearest first
    write_leaves.py kernels/write_leaves.cl: the leaf writes into the 64-bit z-buffer (write_tiles,
                    shading as it writes; or write_leaves, then commit.py: kernels/commit.cl)
  shade.py        kernels/shade.cl, shading.h: the deferred shading of each pixel's winning record
                  (GPUs), and the shading arguments both paths read
"""
from dataclasses import dataclass
import math
import sys
import threading
import time
import warnings

import numpy as np
import pyopencl as cl

from . import device as devmod
from . import filters, memory
from .bound_split import worklist_bytes
from .camera import make_view
from .options import AOV_NAMES, RenderOptions
from .patches import PIECE_RATIO, RangeError, clip_xyw, make_pieces, surfaces, to_clip, to_world
from .frame import (Frame, FrameClear, PlanePool, Resolve, area_buffers, area_finish, band_margins, bands,
                    host_unified, output_planes, read_outputs)
from .layout import check_layout
from .records import HIT_RECORD
from .scene import FLOAT32_MAX, exposed
from .shade import shade, shading_args
from .shadow import shadow_maps
from .subdivide import RenderError, Subdivision, collect_counts, combine

MAX_FRAME_BYTES_FRACTION = 0.5  # of the device's global memory, for the frame buffers
PROFILE_START, PROFILE_END = cl.profiling_info.START, cl.profiling_info.END


class RenderWarning(UserWarning):
    """A render that finished but left something out (the message says what and how much)."""


@dataclass
class RenderStats:
    device: str
    width: int
    height: int
    patches: int
    pieces: int                           # after the host's float64 splits and culls (patches.make_pieces)
    pieces_culled: int
    zbuffer: str                          # 'atomic64' or 'two-pass'
    defines: dict
    stage_ms: dict                        # stage -> device time from profiling events, summed
    launches: dict                        # stage -> number of launches
    build_ms: float                       # program builds (0 when cached in this process)
    total_ms: float                       # wall time of render(), builds excluded
    device_span_ms: float                 # first command's start to the last one's end: less the stages'
                                          # sum, the device's idle time inside the frame (host round
                                          # trips, thread wake-ups)
    root_level: int                       # each piece started as its 2^L x 2^L subpatches (subdivide.root_level)
    items_per_level: list                 # subpatches processed at each level, from those roots
    counts: dict                          # subpatch classes (records.py: STAT_NAMES)
    chunks: int
    peak_worklist_bytes: int
    budget_bytes: int
    covered_pixels: int
    samples_written: int                  # leaf samples written into the z-buffer (overdraw included)
    samples_rejected: int                 # refine: samples in a leaf's bound its surface misses
    samples_occluded: int                 # samples in a leaf's bound behind nearer keys, skipped (early z,
                                          # before the slabs; a leaf with all behind derives nothing)
    leaf_sorts: int                       # times the leaf list was sorted front to back and written
    error_bound_px: float                 # guaranteed sample-to-surface distance (device.error_bound)
    max_error_px: float                   # the largest such distance measured over written samples
    samples: int = 1                      # per axis: n x n a pixel (render.sampling)
    sampler: str = "grid"                 # 'stratified' where the samples were jittered, 'area' with aa area
    filter: str = "box"                   # the reconstruction filter, and its radius in pixels
    filter_radius: float = 0.5
    bands: int = 1                        # bands of pixel rows the frame was rendered in (frame_budget_mib)
    band_rows: int = 0                    # pixel rows a band (the last may have fewer)

    @property
    def leaves(self):
        return self.counts["leaves"]

    def table(self):
        """The --stats report as text."""
        lines = [f"device       {self.device}",
                 f"image        {self.width}x{self.height}, {self.patches} patches, z-buffer {self.zbuffer}"
                 + (f", {self.samples}x{self.samples} {self.sampler} samples a pixel, {self.filter} filter "
                    f"{2 * self.filter_radius:g} px wide"
                    if self.samples > 1 or self.filter != "box" else "")
                 + (f", in {self.bands} bands of {self.band_rows} pixel rows" if self.bands > 1 else ""),
                 f"pieces       {self.pieces} after the host's float64 splits, {self.pieces_culled} culled there",
                 f"time         {self.total_ms:.2f} ms total"
                 + (f" (program builds {self.build_ms:.1f} ms more, not in it; a first render in a process "
                    f"also compiles each kernel at its first launch on PoCL, inside host+other)" if self.build_ms else
                    " (programs built before)"),
                 "stage          launches    device ms   % of total"]
        for stage, ms in self.stage_ms.items():
            share = 100.0 * ms / self.total_ms if self.total_ms else 0.0
            lines.append(f"  {stage:<12} {self.launches[stage]:>8} {ms:>12.3f} {share:>11.1f}")
        lines.append(f"  {'host+other':<12} {'':>8} {self.total_ms - sum(self.stage_ms.values()):>12.3f}")
        lines.append(f"subpatches per level from {4**self.root_level} per piece: "
                     + " ".join(str(n) for n in self.items_per_level))
        c = self.counts
        lines += [f"leaves       {c['leaves']}, {self.samples_written} samples written"
                  + (f", {self.samples_rejected} rejected by refinement" if self.samples_rejected else "")
                  + (f", {self.samples_occluded} skipped behind nearer surfaces" if self.samples_occluded else "")
                  + f", {self.covered_pixels} {'samples' if self.samples > 1 else 'pixels'} covered",
                  f"error        written sample to its surface point: at most {self.error_bound_px:.3g} px "
                  f"by the settings, {self.max_error_px:.3g} px measured",
                  f"splits       {c['splits']} screen, {c['eye_splits']} at the near plane",
                  f"culled       {c['offscreen']} off screen, {c['behind_eye']} behind the eye, "
                  f"{c['empty']} holding no sample",
                  f"discarded    {c['depth_limit']} at the depth limit, {c['precision_limit']} at float32 "
                  f"precision, {c['eye_discards']} at the eye-split limit",
                  f"worklist     peak {self.peak_worklist_bytes / 2**20:.3g} MiB of "
                  f"{self.budget_bytes / 2**20:.4g} MiB budget, {self.chunks} chunks, leaf list sorted "
                  f"{self.leaf_sorts} times"]
        return "\n".join(lines)


@dataclass
class RenderResult:
    """Images are numpy arrays [row][column][...], row 0 at the top, float32 unless stated."""
    color: np.ndarray            # (H, W, 3) linear RGB; the background colour where alpha is 0
    alpha: np.ndarray            # (H, W) 1 where a surface was hit, else 0
    z: np.ndarray                # (H, W) depth along the view axis, +inf where empty
    normal: np.ndarray | None    # (H, W, 3) world normal dP/du x dP/dv normalised (aov 'normal')
    patch: np.ndarray | None     # (H, W) int32 patch index, -1 where empty (aov 'uv')
    uv: np.ndarray | None        # (H, W, 2) float64 the hit's (u, v) on its patch (aov 'uv')
    stats: RenderStats
    view: object                 # camera.View: the matrices used
    aovs: tuple = ()
    scene_path: str | None = None
    background: tuple = (0.0, 0.0, 0.0)   # the colour where alpha is 0 (image.background, its exposure applied)


_warned_two_pass = set()


def _zbuffer_mode(dev, options):
    has64 = devmod.has_atomic64(dev)
    if options.zbuffer == "atomic64" and not has64:
        raise RenderError(f"zbuffer atomic64: {devmod.describe(dev)} lacks cl_khr_int64_extended_atomics; "
                          "use --zbuffer two-pass or auto")
    atomic64 = has64 if options.zbuffer == "auto" else options.zbuffer == "atomic64"
    if not atomic64 and not dev.endian_little:
        raise RenderError(f"the two-pass z-buffer needs a little-endian device; {devmod.describe(dev)} is not")
    if options.zbuffer == "auto" and not atomic64 and dev.int_ptr not in _warned_two_pass:
        _warned_two_pass.add(dev.int_ptr)
        print(f"patchcl: {devmod.describe(dev)} lacks 64-bit atomics: using the two-pass z-buffer",
              file=sys.stderr)
    return atomic64


def _radiance_bound(scene):
    """An upper bound of any shaded colour (kernels/shading.h: shade_points): the lights' radiance,
    a point light's over its least squared distance to the control points' box (the surface lies
    inside it), times the largest material response. Only past float32 range is the image checked."""
    total, box = 0.0, None
    for light in scene.lights:
        r = max(light.color) * light.intensity
        if light.kind in ("point", "spot") and r > 0:
            if box is None:
                pts = scene.patches.reshape(-1, 3)
                box = (pts.min(0), pts.max(0)) if len(pts) else (np.zeros(3), np.zeros(3))
            gap = np.maximum(0.0, np.maximum(box[0] - light.position, np.asarray(light.position) - box[1]))
            d2 = float(gap @ gap)
            r = r / d2 if d2 > 0 else math.inf
        total += r
    if not total:
        return 0.0
    return total * max(((m.ka + m.kd) * max(m.color) + m.ks * max(m.specular_color) for m in scene.materials),
                       default=0.0)


def _at(scene, key):
    """The place a render error points at: the scene file and key, as scene errors do."""
    return f"{scene.path}: {key}" if scene.path else key


def sampling(scene, options):
    """(n, jitter, filter, radius, resolve) of a render: samples per axis, whether they are
    stratified (the sampler, with more than one sample and refinement: without Newton a leaf's
    samples are listed by their cells' centres), the filter and its radius in pixels (options
    first, then the scene's image keys; a filter named by the options takes its default width
    unless the options give one), and whether samples are resolved into pixels (all but one sample
    per pixel with the box of width 1: the samples are the pixels)."""
    if options.aa == "area":   # one sample, the pixel's area (kernels/area.h)
        return 1, False, "box", 0.5, False
    n = options.samples or scene.samples
    jitter = n > 1 and (options.sampler or scene.sampler) == "stratified" and bool(options.refine)
    name = options.filter or scene.filter
    width = options.filter_width
    if width is None and name == scene.filter:   # the scene's width belongs to the scene's filter
        width = scene.filter_width
    radius = filters.radius_of(name, width)
    return n, jitter, name, radius, not (n == 1 and name == "box" and radius == 0.5)


def check_frame(scene, options, dev, extra_bytes=0, output=None):
    """The checks made before a render allocates anything large, and its bands: its frame buffers
    within the device's memory and a band's samples within frame_budget_mib (RenderError), and the
    host memory of the render, plus `extra_bytes` (the caller's image file, --verify), within what
    the process can have (memory.MemoryLimitError). The messages name where the size came from (the
    scene's image keys or the options). Returns (bands, resolve): the frame.Band list (one band
    where the whole frame's samples fit the budget, else the most pixel rows a band that fit), and
    whether the samples are resolved into pixels (sampling's; always with several bands)."""
    width, height = options.width or scene.width, options.height or scene.height
    size_key = ("width, height (options)" if options.width or options.height
                else _at(scene, "image.width, image.height"))
    cpu = bool(dev.type & cl.device_type.CPU)
    owned = devmod.owned_tiles(options, cpu)
    aovs = options.aovs if options.specialise else AOV_NAMES
    n, jitter, filter_name, radius, resolving = sampling(scene, options)
    what = f"a {width}x{height} image" + (f" of {n}x{n} samples a pixel" if n > 1 else "")
    if n > 1:
        size_key += ", samples" + ("" if options.samples else f" ({_at(scene, 'image.samples')})")
    area = options.aa == "area"
    tile = devmod.sort_tile(devmod.leaf_size_samples(options.leaf_size, n), jitter or area)
    limit = min(dev.global_mem_size * MAX_FRAME_BYTES_FRACTION, dev.max_mem_alloc_size * 4)
    budget = options.frame_budget_mib * 2**20
    k0, weights = filters.weights(filter_name, radius, n)
    above, below = band_margins(n, k0, len(weights))

    def band(pixel_rows, resolve):
        """(sample rows, whether they fit the budget and the device, frame bytes, sample bytes) of
        bands of pixel_rows pixel rows."""
        rows = min(n * height, n * pixel_rows + above + below)
        samples, largest = memory.band_bytes(n * width, rows, len(aovs), owned, tile, area)
        frame, _ = memory.frame_bytes(width, height, len(aovs), owned, tile, n, resolve, rows, area)
        device_ok = (frame <= limit and largest <= dev.max_mem_alloc_size
                     and memory.tiled_samples(n * width, rows, tile) < 2**32)
        return rows, samples <= budget and device_ok, frame, samples

    rows, ok, frame, _ = band(height, resolving)
    pixel_rows = height
    if not ok:   # bands: the most pixel rows whose band fits, by bisection (the bytes grow with the rows)
        resolving, lo, hi = True, 0, height - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if band(mid, True)[1] else (lo, mid - 1)
        if lo == 0:
            rows, _, frame, samples = band(1, True)
            if frame <= limit and samples > budget:
                raise RenderError(f"frame_budget_mib {options.frame_budget_mib:g}: a band of one pixel row of "
                                  f"{what} needs {samples / 2**20:.3f} MiB of samples; use at least that")
            raise RenderError(f"{size_key}: {what} needs {frame / 2**30:.2f} GiB of frame buffers even in bands "
                              f"of one pixel row; {devmod.describe(dev)} allows {limit / 2**30:.2f} GiB")
        pixel_rows = lo
        rows = band(lo, True)[0]
    needed = memory.render_bytes(width, height, len(scene.patches), aovs, worklist_bytes(options, dev),
                                 host_unified(dev), owned, tile, n, resolving, rows, area)
    memory.check(needed + extra_bytes, f"{size_key}: a {width}x{height} render" + (f" of {n}x{n} samples a pixel" if n > 1 else "")
                 + (f" to {output}" if output else ""))
    return bands(width, height, n, k0, len(weights), pixel_rows), resolving


KEEP_BUFFER_BYTES = 2**30  # a Renderer frees its kept buffers after a frame whose buffers exceed this


class Renderer:
    """Renders frames on one OpenCL device: owns its command queue, its kernels and its buffers,
    made once and kept for the next frame (a batch of frames allocates them once). The device's
    context and built programs are shared by every Renderer in the process (a build costs seconds;
    both may be used from any thread). One Renderer serves one thread at a time; two threads render
    at once with a Renderer each.

        renderer = Renderer(options=RenderOptions(width=256, height=256))
        for scene in scenes:
            result = renderer.render(scene)

    device: as RenderOptions.device (default: options.device, then PYOPENCL_CTX, then PoCL);
    options: the default RenderOptions of render() (its device field is not used after this)."""

    def __init__(self, device=None, options=None):
        self.options = (options or RenderOptions()).validated()
        self.device = devmod.select_device(device if device is not None else self.options.device)
        self.context = devmod.shared_context(self.device)
        check_layout(self.context)
        self.traits = devmod.device_traits(self.device)   # what the kernel defines need of it
        self.hold_queue = True   # hold the queue until the first launch (a measurement knob, tools/cpu_report.py)
        self.queue = cl.CommandQueue(self.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        self._kernels = {}   # (program, build options) -> device.Kernels, this Renderer's own
        self._buffers = {}   # role -> cl.Buffer, kept between frames
        self.planes = PlanePool(KEEP_BUFFER_BYTES)   # the result arrays' memory, reused (zero-copy devices)

    def kernels(self, name, defines):
        """The kernels of program `name` (device.PROGRAM_FILES) built for these defines."""
        key = (name, tuple(devmod.build_options(name, defines)))
        k = self._kernels.get(key)
        if k is None:
            k = self._kernels[key] = devmod.Kernels(devmod.build_program(self.context, name, defines))
        return k

    def buffer(self, role, nbytes):
        """A read-write device buffer of at least nbytes for one role in a frame (the z-buffer, the
        worklist pool, an output plane), kept for the next frame: the OS clears a new buffer's
        pages, so a batch allocates each once rather than per frame."""
        buf = self._buffers.get(role)
        if buf is None or buf.size < nbytes:
            self._buffers.pop(role, None)   # the old one is freed before the larger one is made
            buf = self._buffers[role] = cl.Buffer(self.context, cl.mem_flags.READ_WRITE, max(1, int(nbytes)))
        return buf

    def release(self, keep_bytes=0):
        """Free the kept buffers, unless they take at most keep_bytes in all (and, with keep_bytes
        0, the free memory of the result arrays)."""
        if sum(buf.size for buf in self._buffers.values()) > keep_bytes:
            self._buffers.clear()
        if not keep_bytes:
            self.planes.clear()

    def render(self, scene, options=None):
        """Render a scene.Scene with RenderOptions (default: the Renderer's); returns a RenderResult."""
        options = (options or self.options).validated()
        width = options.width or scene.width
        height = options.height or scene.height
        if not abs(scene.camera.near) < FLOAT32_MAX:
            raise RenderError(f"{_at(scene, 'camera.near')}: {scene.camera.near:g} is beyond float32 range")
        dev = self.device
        maps = shadow_maps(self, scene, options)   # first: each a render of its own
        plan, resolving = check_frame(scene, options, dev)
        atomic64 = _zbuffer_mode(dev, options)
        t0 = time.perf_counter()
        n, jitter, filter_name, radius, _ = sampling(scene, options)
        sw, sh = n * width, n * height   # the sample grid: the subdivision's raster
        view = make_view(scene.camera, sw, sh)
        fov_key = _at(scene, "camera.fov_y")
        if not view.focal_px < FLOAT32_MAX / max(sw, sh):
            raise RenderError(f"{fov_key}: {scene.camera.fov_y:g} degrees: the focal length, {view.focal_px:g} "
                              f"pixels, is beyond float32 range")
        pieces = make_pieces(scene.patches, view)
        if pieces.unresolved:
            raise RenderError(f"{fov_key}: {scene.camera.fov_y:g} degrees magnifies the surface beyond what float64 "
                              f"control points resolve: {pieces.unresolved} pieces, split on the host as far as "
                              f"float64 allows, still reach {pieces.worst_ratio:.3g} samples from the view axis per "
                              f"unit of depth, where float32 holds {PIECE_RATIO:g}; use a fov_y of at least about "
                              f"{scene.camera.fov_y * pieces.worst_ratio / PIECE_RATIO:.2g}")
        host_ms = 1e3 * (time.perf_counter() - t0)
        t_build, built = time.perf_counter(), len(devmod._built)
        ctx, queue = self.context, self.queue
        defines = devmod.kernel_defines(scene, options, atomic64, **self.traits, samples=n, jitter=jitter)
        kernels = {name: self.kernels(name, defines) for name in ("subdivide", "commit", "shade")}
        limit = devmod.kernel_work_group_limit(kernels["subdivide"].bound_split, dev)
        if options.work_group_size > limit:
            raise RenderError(f"work_group_size {options.work_group_size}: the subdivision kernel allows at most "
                              f"{limit} on {devmod.describe(dev)}")
        # the programs' builds, 0 where every program was built before in this process
        build_ms = 1e3 * (time.perf_counter() - t_build) if len(devmod._built) > built else 0.0

        t0 = time.perf_counter()
        # The queue is held until the first launch is enqueued (Subdivision.run releases it): on 2
        # cores this thread gets no core while PoCL's two threads run a kernel, so the clear, enqueued
        # early, had kept it from enqueueing the rest until the clear was done.
        hold = cl.UserEvent(ctx)

        piece_w = None
        if scene.patch_weights is not None:   # rational: the weighted points, W = depth * H (docs/architecture.md)
            if not options.refine or options.aa == "area":
                raise RenderError(f"{_at(scene, 'objects')}: rational patches (weights) need refinement and "
                                  f"--aa samples (the depth of a leaf's centre, and area averaging's order, "
                                  f"are not rational)")
            whole = (pieces.rect[:, 2:] == 1.0).all(1)
            pw = scene.patch_weights[pieces.patch]
            rational = (pw != 1.0).any((1, 2))
            if (rational & ~whole).any():
                raise RenderError(f"{fov_key}: {scene.camera.fov_y:g} degrees magnifies a rational patch beyond "
                                  f"float32 (the host would split it, which it does for polynomial patches only)")
            piece_w = pw.reshape(-1, 16)
        try:
            xyw = pieces.xyw
            if piece_w is not None:
                xyw = (clip_xyw(pieces.ctrl, view) if xyw is None else xyw) * piece_w[..., None]
            clip_np = to_clip(pieces.ctrl, view, xyw=xyw)
        except RangeError as e:
            patch = int(pieces.patch[e.index])
            k = next((i for i, o in enumerate(scene.objects) if o.first_patch <= patch < o.first_patch + o.count), None)
            where = _at(scene, f"objects[{k}]" if k is not None else "patches")
            raise ValueError(f"{where}: patch {patch} lies beyond float32 range from the eye (camera.eye "
                             f"{[float(c) for c in view.eye]}) once projected; {e.count} pieces do") from None
        try:
            cl.enqueue_barrier(queue, wait_for=[hold])
            if not self.hold_queue:
                devmod.release(hold)
            world_np = to_world(pieces.ctrl, view)
            if piece_w is not None:
                for c in ("x", "y", "z"):
                    world_np[c] *= piece_w
            mf = cl.mem_flags
            events = []
            clip_g = cl.Buffer(ctx, mf.READ_ONLY, max(1, clip_np.nbytes))
            if len(clip_np):
                events.append(("upload", cl.enqueue_copy(queue, clip_g, clip_np, is_blocking=False)))
            tile, owned = defines["SORT_TILE"], defines["OWNED_TILES"]
            band_rows = max(b.rows for b in plan)
            zbuf_g = self.buffer("zbuf", memory.zbuffer_bytes(sw, band_rows, tile, owned))
            images, pixels_g, outputs_g = output_planes(self, defines, width, height,
                                                        sw * band_rows if resolving else None)
            zrec_g = None if owned else self.buffer("zrec", HIT_RECORD.itemsize * memory.tiled_samples(sw, band_rows, tile))
            world_g = cl.Buffer(ctx, mf.READ_ONLY, max(1, world_np.nbytes))
            if len(world_np):
                events.append(("upload", cl.enqueue_copy(queue, world_g, world_np, is_blocking=False)))
            shading = shading_args(ctx, scene, pieces, view, defines, options, maps)
            area = area_buffers(self, surfaces(scene.patches)[pieces.patch], sw * band_rows) if defines["AA_AREA"] else {}
            cull = {}
            if defines["RATIONAL"]:   # each piece's weights (1 where polynomial)
                w = np.ones((len(pieces.patch), 16)) if piece_w is None else piece_w
                cull["piece_w"] = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                            hostbuf=np.ascontiguousarray(w if len(w) else np.ones((1, 16)), dtype=np.float32))
            if defines["CULL"]:   # each piece's side (Scene.patch_cull), 0 where every patch shows both
                signs = np.zeros(len(pieces.patch), np.int8) if scene.patch_cull is None else scene.patch_cull[pieces.patch]
                cull["piece_cull"] = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(
                    signs if len(signs) else np.zeros(1, np.int8), dtype=np.int8))
            if resolving:
                k0, weights = filters.weights(filter_name, radius, n)
                resolve = Resolve(self, kernels["shade"], outputs_g, pixels_g, n, width, height, k0, weights)
            # Band by band (frame.bands): each subdivides the whole frame's view, scissored to its rows.
            subs = []
            for k, band in enumerate(plan):
                frame = Frame(width=sw, height=sh, row0=band.row0, rows=band.rows, near=view.near, clip=clip_g,
                              world=world_g, n_pieces=len(clip_np), zbuf=zbuf_g, zrec=zrec_g, shading=shading,
                              outputs=outputs_g, area=area, cull=cull)
                clear = FrameClear(self, kernels["shade"], frame, scene, owned,
                                   memory.tiled_samples(sw, band.rows, tile))   # enqueued by run()
                subs.append(Subdivision(self, kernels, defines, frame, options).run(clear, hold))
                if not owned:
                    events.append(("shade", shade(self, kernels["shade"], frame, scene)))
                if area:
                    events.append(("area_finish", area_finish(self, kernels["shade"], frame)))
                if resolving:
                    events.append(("resolve", resolve.enqueue(band)))
                if options.progress and len(plan) > 1:
                    print(f"patchcl: band {k + 1} of {len(plan)} (pixel rows {band.y0}..{band.y1 - 1}) subdivided",
                          file=sys.stderr)
        except BaseException:
            devmod.release(hold)
            queue.finish()   # the clear writes into the result arrays (zero-copy): not freed under it
            self.release(KEEP_BUFFER_BYTES)   # a failed huge frame keeps no huge buffers
            raise
        images, read_events = read_outputs(queue, images, pixels_g)
        sub = combine([collect_counts(s) for s in subs])
        total_ms = host_ms + 1e3 * (time.perf_counter() - t0)
        self.release(KEEP_BUFFER_BYTES)

        stage_ms, launches, first, last = {}, {}, math.inf, 0
        for stage, ev in events + sub.events + read_events:
            # get_profiling_info, not ev.profile.*: a tenth of the host time for the frame's 20-odd events
            start, end = ev.get_profiling_info(PROFILE_START), ev.get_profiling_info(PROFILE_END)
            stage_ms[stage] = stage_ms.get(stage, 0.0) + 1e-6 * (end - start)
            launches[stage] = launches.get(stage, 0) + 1
            first, last = min(start, first), max(end, last)
        stats = RenderStats(
            device=devmod.describe(dev), width=width, height=height, patches=len(scene.patches),
            pieces=len(clip_np), pieces_culled=pieces.culled,
            zbuffer="atomic64" if atomic64 else "two-pass", defines=defines, stage_ms=stage_ms,
            launches=launches, build_ms=build_ms, total_ms=total_ms,
            device_span_ms=1e-6 * (last - first), items_per_level=sub.items_per_level,
            counts=sub.counts, root_level=sub.root_level, chunks=sub.chunks, peak_worklist_bytes=sub.peak_bytes,
            budget_bytes=sub.bytes_budget, covered_pixels=sub.covered,
            samples_written=sub.samples_written, samples_rejected=sub.samples_rejected,
            samples_occluded=sub.samples_occluded, leaf_sorts=sub.leaf_sorts,
            error_bound_px=devmod.error_bound(options, n), max_error_px=sub.max_error_samples,
            samples=n, sampler="area" if options.aa == "area" else "stratified" if jitter else "grid",
            filter=filter_name, filter_radius=radius,
            bands=len(plan), band_rows=plan[0].y1 - plan[0].y0)
        c = sub.counts
        if c["depth_limit"] + c["precision_limit"] + c["eye_discards"]:
            warnings.warn(f"subpatches whose bounds still held several samples were discarded, so the image "
                          f"may have holes there: {c['depth_limit']} at the depth limit (max_level "
                          f"{options.max_level}), {c['precision_limit']} at the limit of float32 precision, "
                          f"{c['eye_discards']} straddling the near plane (max_eye_splits "
                          f"{options.max_eye_splits})", RenderWarning)
        if _radiance_bound(scene) > FLOAT32_MAX / 8 and not np.isfinite(images["color"]).all():
            raise RenderError(f"{_at(scene, 'lights, materials')}: the shaded colour overflows float32 at "
                              f"{int((~np.isfinite(images['color'])).any(-1).sum())} pixels: lower the lights' "
                              f"intensities or the materials' coefficients")
        patch = uv = None
        if "patch_uv" in images:
            # (piece, u, v on the piece) -> (patch, u, v on the patch), in float64.
            puv = images["patch_uv"]
            piece = puv[..., 0].astype(np.int64)
            hit = piece >= 0
            patch = np.where(hit, pieces.patch[np.maximum(piece, 0)] if len(pieces.patch) else -1, -1).astype(np.int32)
            uv = np.zeros(puv.shape[:2] + (2,))
            if hit.any():
                rect = pieces.rect[piece[hit]]
                uv[hit] = rect[:, :2] + rect[:, 2:] * puv[hit][:, 1:].astype(np.float64)
        if scene.exposure != (1.0, 1.0):   # RenderMan's Exposure, on the resolved colour
            np.copyto(images["color"], exposed(images["color"], scene.exposure))
        bg = exposed(np.asarray(scene.background, np.float32), scene.exposure)
        return RenderResult(color=images["color"], alpha=images["alpha"],
                            z=images["depth"], normal=images.get("normal"), patch=patch, uv=uv, stats=stats,
                            view=view, aovs=options.aovs, scene_path=scene.path,
                            background=tuple(float(x) for x in bg))


_renderers = {}   # (thread, device spec) -> the Renderer render() uses there
_renderers_lock = threading.Lock()


def render(scene, options=None):
    """Render a scene.Scene with RenderOptions; returns a RenderResult. The one-call form: a
    Renderer per thread and device, kept for the next call (release_buffers() frees its buffers)."""
    options = (options or RenderOptions()).validated()
    key = (threading.get_ident(), options.device)
    renderer = _renderers.get(key)
    if renderer is None:
        renderer = Renderer(options=options)
        with _renderers_lock:
            _renderers[key] = renderer
    return renderer.render(scene, options)


def release_buffers():
    """Free the device buffers that render()'s Renderers keep between frames."""
    with _renderers_lock:
        for renderer in _renderers.values():
            renderer.release()

