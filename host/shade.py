"""Host side of the shade program (kernels/frame.cl, shade.cl) and kernels/shading.h: materials and lights to the device, the
output buffers (only those a render asks for), the frame's clear (CPUs, where write_tiles shades)
or the deferred shading pass (GPUs), and the outputs read back."""
import numpy as np
import pyopencl as cl

from .device import KernelArgs, kernel_work_group_limit
from .records import MATERIAL


def material_records(materials):
    out = np.zeros(max(1, len(materials)), dtype=MATERIAL)
    for k, m in enumerate(materials):
        out[k] = (m.color, m.ka, m.kd, m.ks, m.specular_color, m.exponent)
    return out


def light_records(lights, eye):
    """(ambient float4, lights float32 array): distant lights, then point lights (relative to the eye)."""
    ambient = np.zeros(4, dtype=np.float32)
    rows = []
    for kind in ("distant", "point"):
        for light in lights:
            radiance = np.asarray(light.color, dtype=np.float64) * light.intensity
            if light.kind == kind == "distant":
                rows.append(np.concatenate([radiance, light.to_light]))
            elif light.kind == kind == "point":
                rows.append(np.concatenate([radiance, np.asarray(light.position) - eye]))
    for light in lights:
        if light.kind == "ambient":
            ambient[:3] += np.asarray(light.color, dtype=np.float32) * np.float32(light.intensity)
    packed = np.array(rows, dtype=np.float32).reshape(-1) if rows else np.zeros(6, dtype=np.float32)
    return ambient, packed


def output_planes(renderer, defines, w, h):
    """The output planes a render asks for: ({name: numpy array [row][column][...] float32}, {name:
    buffer}), in the order of the kernels' OUTPUT_ARGS (kernels/shading.h): color (3), alpha, depth,
    then normal (3) and patch_uv (3: piece, u, v) where AOV_NORMAL, AOV_UV."""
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
    result = {name: _page_aligned((h, w) + shape) if zero_copy else np.empty((h, w) + shape, np.float32)
              for name, shape in outputs.items()}
    mf = cl.mem_flags
    if zero_copy:
        buffers = {name: cl.Buffer(ctx, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=a) for name, a in result.items()}
    else:
        buffers = {name: renderer.buffer(name, a.nbytes) for name, a in result.items()}
    return result, buffers


def shading_args(ctx, scene, pieces, view):
    """The kernels' SHADING_ARGS (kernels/shading.h) for a frame, by parameter name: materials and
    lights on the device."""
    mf = cl.mem_flags

    def upload(array):
        array = np.ascontiguousarray(array)
        if array.nbytes == 0:
            array = np.zeros(1, dtype=array.dtype)
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=array)

    ambient, lights = light_records(scene.lights, view.eye)
    axes = [np.append(row, 0.0).astype(np.float32) for row in view.camera_from_world[:3, :3]]
    return dict(patch_material=upload(scene.patch_material[pieces.patch].astype(np.uint32)),
                materials=upload(material_records(scene.materials)), lights=upload(lights),
                n_distant=np.int32(sum(l.kind == "distant" for l in scene.lights)),
                n_point=np.int32(sum(l.kind == "point" for l in scene.lights)), ambient=ambient,
                focal=np.float32(view.focal_px), right=axes[0], up=axes[1], back=axes[2])


def _background(scene):
    background = np.zeros(4, dtype=np.float32)
    background[:3] = scene.background
    return background


class FrameClear:
    """The frame stage before the leaves are written (kernels/frame.cl): where write_tiles owns the
    tiles, the z-buffer's written mask reset (kernels/zbuffer.h: ZBUF_MASK; the keys are left as
    they are) and every pixel the background; elsewhere the keys set empty. enqueue() returns the
    launch's event."""

    def __init__(self, queue, program, zbuf_g, scene, w, h, buffers, owned, tiled):
        self.queue, self.w, self.h, self.zbuf_g, self.owned, self.tiled = queue, w, h, zbuf_g, owned, tiled
        if owned:
            self.args = KernelArgs(program.clear_frame, zbuf=zbuf_g, background=_background(scene),
                                   width=np.uint32(w), height=np.uint32(h), **buffers)

    def enqueue(self):
        if not self.owned:
            return cl.enqueue_fill_buffer(self.queue, self.zbuf_g, np.uint8(0xFF), 0, 8 * self.tiled)
        return cl.enqueue_nd_range_kernel(self.queue, self.args.kernel, (-(-self.w // 8), self.h), None)


def shade(queue, program, zbuf_g, zrec_g, world_g, scene, w, h, shading, buffers):
    """Shade every pixel from its winning hit record (deferred, where the leaves leave records).
    Returns the launch's event."""
    kmax = kernel_work_group_limit(program.shade, queue.device)
    lx = min(16, kmax)
    ly = max(1, min(4, kmax // lx))
    args = KernelArgs(program.shade, zbuf=zbuf_g, zrec=zrec_g, patches=world_g, background=_background(scene),
                      width=np.uint32(w), height=np.uint32(h), **shading, **buffers)
    return cl.enqueue_nd_range_kernel(queue, args.kernel, (-(-w // lx) * lx, -(-h // ly) * ly), (lx, ly))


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


def _page_aligned(shape):
    """An empty float32 array of `shape` whose data starts on a page boundary."""
    nbytes = 4 * int(np.prod(shape, dtype=np.int64))
    raw = np.empty(nbytes + PAGE, dtype=np.uint8)
    start = -raw.ctypes.data % PAGE
    return raw[start:start + nbytes].view(np.float32).reshape(shape)
