"""Host side of kernels/shade.cl and kernels/shading.h: materials and lights to the device
(shading_args, read by both shading paths) and the deferred shading pass (GPUs: each pixel's
winning hit record shaded)."""
import numpy as np
import pyopencl as cl

from .device import KernelArgs, describe, kernel_work_group_limit
from .frame import background
from .records import MATERIAL
from .subdivide import RenderError
from .shadow import spot_records
from .texture import device_textures, piece_st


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


def shading_args(ctx, scene, pieces, view, defines, options, maps=None):
    """The kernels' SHADING_ARGS (kernels/shading.h) for a frame, by parameter name: materials and
    lights on the device, where TEXTURE the textures (host/texture.py, kernels/texture.h), and where
    N_SPOT the spot lights with their shadow maps (maps: host/shadow.py, shadow_maps)."""
    mf = cl.mem_flags

    def upload(array):
        array = np.ascontiguousarray(array)
        if array.nbytes == 0:
            array = np.zeros(1, dtype=array.dtype)
        return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=array)

    ambient, lights = light_records(scene.lights, view.eye)
    axes = [np.append(row, 0.0).astype(np.float32) for row in view.camera_from_world[:3, :3]]
    textures = {}
    if defines["TEXTURE"]:
        tex = device_textures(scene.materials, set(np.asarray(scene.patch_material).tolist()),
                              options.texture_filter or "area")
        limit, largest = ctx.devices[0].max_mem_alloc_size, max(tex.texels.nbytes, tex.tables.nbytes)
        if largest > limit:
            raise RenderError(f"materials: the textures need {largest / 2**30:.2f} GiB in one buffer; "
                              f"{describe(ctx.devices[0])} allows {limit / 2**30:.2f} GiB: use smaller images, or "
                              f"the nearest filter (no table)")
        textures = dict(tex_info=upload(tex.info), texels=upload(tex.texels), tex_tables=upload(tex.tables),
                        tex_means=upload(tex.means), piece_st=upload(piece_st(scene, pieces)))
    spots = {}
    if defines["N_SPOT"]:
        records, planes = spot_records(scene.lights, view.eye, maps or {})
        spots = dict(spots=upload(records), n_spot=np.int32(sum(l.kind == "spot" for l in scene.lights)),
                     shadow_maps=upload(planes))
    return dict(**textures, **spots, patch_material=upload(scene.patch_material[pieces.patch].astype(np.uint32)),
                materials=upload(material_records(scene.materials)), lights=upload(lights),
                n_distant=np.int32(sum(l.kind == "distant" for l in scene.lights)),
                n_point=np.int32(sum(l.kind == "point" for l in scene.lights)), ambient=ambient,
                focal=np.float32(view.focal_px), right=axes[0], up=axes[1], back=axes[2])


def shade(renderer, kernels, frame, scene):
    """Shade every pixel of a frame.Frame from its winning hit record (deferred, where the leaves
    leave records). Returns the launch's event."""
    queue, w, rows = renderer.queue, frame.width, frame.rows
    kmax = kernel_work_group_limit(kernels.shade, queue.device)
    lx = min(16, kmax)
    ly = max(1, min(4, kmax // lx))
    args = KernelArgs(kernels.shade, zbuf=frame.zbuf, zrec=frame.zrec, patches=frame.world, clip=frame.clip,
                      background=background(scene), width=np.uint32(w), height=np.uint32(frame.height),
                      row0=np.uint32(frame.row0), rows=np.uint32(rows), **frame.shading, **frame.outputs)
    return cl.enqueue_nd_range_kernel(queue, args.kernel, (-(-w // lx) * lx, -(-rows // ly) * ly), (lx, ly))
