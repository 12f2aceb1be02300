"""Spot lights and their shadow maps (RenderMan's spotlight and shadowspot; kernels/shading.h).

A shadow map is a depth render of the scene from the light by this renderer's own z-buffer: the
camera at the spot's position looking along its axis, square, its fov the cone's plus a margin
(light_camera); its Z (depth along the light's axis, +inf where nothing) and the map's
raster-homogeneous projection from world space are all shading needs. A map is written and read as
a one-channel EXR (`Z`) with the attribute `patchcl:raster_from_world` (12 floats, row-major 3 x 4:
(X, Y, W) = M (x, y, z, 1), raster (X / W, Y / W) with y down, W the depth), so a map made once
(`write_map`) serves many frames (a scene's `"shadow": {"map": FILE}`).

Spot records (SPOT_FLOATS floats each, kernels/shading.h: spot_light): radiance (3), beam
distribution, position less the eye (3), cos(cone angle), axis (3), cos(cone angle - delta), the
map's offset in the maps buffer and its resolution (uint bits; resolution 0: unshadowed), bias,
blur (the PCF square's side less one texel, in texels), the map's projection from eye-relative
world points (12), PCF points per axis (uint bits), 3 unused.
"""
import dataclasses
import math

import numpy as np
import OpenImageIO as oiio

from .camera import make_view
from .output import WriteError, write_atomic
from .scene import Camera, Light

SPOT_FLOATS = 32
MAP_MARGIN = 1.05    # the map's half fov over the cone's: the cone's edge inside the map
MAP_ATTRIBUTE = "patchcl:raster_from_world"


class ShadowError(ValueError):
    """A shadow map that cannot be made or read: the message names the light or the file."""


@dataclasses.dataclass
class ShadowMap:
    z: np.ndarray                  # (N, N) float32 depth from the light, +inf where nothing
    raster_from_world: np.ndarray  # (3, 4) float64


def light_camera(light):
    """The camera of a spot's shadow map: at the light, looking along its axis, an up vector
    across the axis, fov 2 * MAP_MARGIN * cone angle (below 179 degrees)."""
    axis = np.asarray(light.direction, dtype=np.float64)
    up = np.eye(3)[int(np.argmin(np.abs(axis)))]   # the world axis most across the spot's
    position = np.asarray(light.position, dtype=np.float64)
    fov = min(179.0, 2.0 * MAP_MARGIN * light.cone_angle)
    return Camera(eye=tuple(position), look_at=tuple(position + axis), up=tuple(up), fov_y=fov,
                  near=_map_near(light))


def _map_near(light):
    """The map's near plane: small against the light's distance from the origin and 1 (the depths
    a map resolves are float32's relative to them)."""
    return 1e-4 * max(1.0, float(np.linalg.norm(light.position)))


def make_map(renderer, scene, light, options):
    """Render the shadow map of a spot light of `scene` (Light.shadow.resolution square) with the
    renderer: the scene from the light, untextured (only depth is read), at one sample a pixel;
    returns a ShadowMap."""
    n = light.shadow.resolution
    camera = light_camera(light)
    materials = tuple(dataclasses.replace(m, texture=None) for m in scene.materials)
    # One distant light, whose shading nothing reads: an unlit build trips Oclgrind's interpreter
    # (docs/architecture.md, Known limits in detail), and this pass is checked under it too.
    from_light = dataclasses.replace(scene, camera=camera, lights=(Light(kind="distant", to_light=(0.0, 0.0, 1.0)),),
                                     materials=materials, width=n, height=n, samples=1)
    opts = dataclasses.replace(options, width=n, height=n, samples=1, aovs=(), aa="samples", filter=None,
                               filter_width=None, sampler=None, progress=False)
    result = renderer.render(from_light, opts)
    return ShadowMap(z=np.array(result.z, dtype=np.float32, copy=True),
                     raster_from_world=make_view(camera, n, n).raster_from_world)


def write_map(path, smap):
    """A ShadowMap as a one-channel EXR with its projection (MAP_ATTRIBUTE), written atomically."""
    buf = oiio.ImageBuf(np.ascontiguousarray(smap.z[..., None], dtype=np.float32))
    spec = buf.specmod()
    spec.channelnames = ("Z",)
    spec.z_channel = 0
    spec.attribute(MAP_ATTRIBUTE, oiio.TypeDesc("float[12]"), tuple(float(x) for x in smap.raster_from_world.ravel()))
    spec.attribute("compression", "zip")

    def encode(target):
        if not buf.write(target, fileformat="openexr"):
            raise WriteError(f"{path}: cannot write the shadow map: {buf.geterror() or oiio.geterror()}")
    write_atomic(path, encode=encode)   # whole or not at all, as every image


def read_map(path):
    """A ShadowMap from a file write_map wrote; ShadowError naming the file otherwise."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ShadowError(f"{path}: cannot read the shadow map: {oiio.geterror()}")
    try:
        spec = inp.spec()
        m = spec.getattribute(MAP_ATTRIBUTE)
        if spec.width != spec.height or spec.nchannels != 1 or m is None or len(m) != 12:
            raise ShadowError(f"{path}: not a shadow map (one square Z channel and {MAP_ATTRIBUTE}: "
                              f"{spec.width}x{spec.height}, {spec.nchannels} channels)")
        z = inp.read_image(0, 0, 0, 1, oiio.FLOAT)
    finally:
        inp.close()
    if z is None:
        raise ShadowError(f"{path}: cannot read the shadow map's pixels: {oiio.geterror()}")
    return ShadowMap(z=np.asarray(z, dtype=np.float32).reshape(spec.height, spec.width),
                     raster_from_world=np.asarray(m, dtype=np.float64).reshape(3, 4))


def shadow_maps(renderer, scene, options):
    """{light index: ShadowMap} for the scene's shadowed spot lights, made or read."""
    maps = {}
    for k, light in enumerate(scene.lights):
        if light.kind == "spot" and light.shadow is not None:
            if light.shadow.map:
                smap = read_map(light.shadow.map)
                if light.shadow.map_from_scene is not None:
                    smap.raster_from_world = smap.raster_from_world @ np.asarray(light.shadow.map_from_scene)
                maps[k] = smap
            else:
                maps[k] = make_map(renderer, scene, light, options)
    return maps


def spot_records(lights, eye, maps):
    """(records (K * SPOT_FLOATS,) float32, maps (M,) float32): the spot lights in scene order and
    their maps, concatenated (kernels/shading.h: spot_light)."""
    rows, planes, offset = [], [], 0
    eye = np.asarray(eye, dtype=np.float64)
    to_world = np.eye(4)
    to_world[:3, 3] = eye    # the kernels' points are eye-relative
    for k, light in enumerate(lights):
        if light.kind != "spot":
            continue
        r = np.zeros(SPOT_FLOATS, dtype=np.float32)
        r[0:3] = np.asarray(light.color, dtype=np.float64) * light.intensity
        r[3] = light.beam_distribution
        r[4:7] = np.asarray(light.position, dtype=np.float64) - eye
        r[7] = math.cos(math.radians(light.cone_angle))
        r[8:11] = light.direction
        r[11] = math.cos(math.radians(light.cone_angle - light.cone_delta))
        smap = maps.get(k)
        if smap is not None:
            n = smap.z.shape[0]
            r[12:14] = np.array([offset, n], dtype=np.uint32).view(np.float32)
            r[14] = light.shadow.bias
            r[15] = light.shadow.blur * n
            r[16:28] = (smap.raster_from_world @ to_world).ravel()
            r[28:29] = np.array([light.shadow.samples], dtype=np.uint32).view(np.float32)
            planes.append(np.ascontiguousarray(smap.z, dtype=np.float32).ravel())
            offset += n * n
        rows.append(r)
    records = np.concatenate(rows) if rows else np.zeros(SPOT_FLOATS, dtype=np.float32)
    return records, (np.concatenate(planes) if planes else np.zeros(1, dtype=np.float32))
