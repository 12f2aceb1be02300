"""Host side of kernels/shade.cl: materials and lights to the device, and the output buffers
(only those a render asks for)."""
import numpy as np
import pyopencl as cl

from .device import kernel_work_group_limit, launch, scratch_buffer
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


def shade(queue, program, defines, zbuf_g, zrec_g, world_g, pieces, scene, view):
    """Shade every pixel. Returns ({output name: numpy array [row][column][...]}, [(stage, event)])."""
    ctx = queue.context
    mf = cl.mem_flags
    w, h = view.width, view.height
    n = w * h
    events = []

    def upload(array):
        array = np.ascontiguousarray(array)
        if array.nbytes == 0:
            array = np.zeros(1, dtype=array.dtype)
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=array)

    material_g = upload(scene.patch_material[pieces.patch].astype(np.uint32))
    materials_g = upload(material_records(scene.materials))
    ambient, lights = light_records(scene.lights, view.eye)
    lights_g = upload(lights)
    background = np.zeros(4, dtype=np.float32)
    background[:3] = scene.background

    outputs = {"color": (3,), "alpha": (), "depth": ()}
    if defines["AOV_NORMAL"]:
        outputs["normal"] = (3,)
    if defines["AOV_UV"]:
        outputs["patch_uv"] = (3,)
    buffers = {name: scratch_buffer(ctx, name, 4 * n * int(np.prod(shape, dtype=int)))
               for name, shape in outputs.items()}
    axes = [np.append(row, 0.0).astype(np.float32) for row in view.camera_from_world[:3, :3]]
    kmax = kernel_work_group_limit(program.shade, queue.device)
    lx = min(16, kmax)
    ly = max(1, min(4, kmax // lx))
    events.append(("shade", launch(
        queue, program.shade, (-(-w // lx) * lx, -(-h // ly) * ly), (lx, ly), zbuf_g, zrec_g, world_g, material_g, materials_g, lights_g,
        np.int32(sum(l.kind == "distant" for l in scene.lights)),
        np.int32(sum(l.kind == "point" for l in scene.lights)), ambient, background, np.uint32(w), np.uint32(h),
        np.float32(view.focal_px), *axes, *buffers.values())))
    result = {}
    for name, shape in outputs.items():
        result[name] = np.empty((h, w) + shape, dtype=np.float32)
        events.append(("readback", cl.enqueue_copy(queue, result[name], buffers[name], is_blocking=False)))
    queue.finish()
    return result, events
