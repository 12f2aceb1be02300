"""Scene files: a JSON description of what to render, and the Newell ``.bpt`` patch format.

A scene is one JSON object. It names the image size, the camera, the lights, the materials and the
objects, each object being a set of bicubic Bezier patches that come from a ``.bpt`` file or are
written inline. `load_scene` reads a scene file and returns a validated `Scene` whose patches are
already in world space; any mistake raises `SceneError` with a message that names the file, the key
path and the reason, for example::

    scenes/x.json: objects[2].transform.scale: expected 3 numbers, got 2
    scenes/x.json: camera.fov_y: expected a number in (0, 180), got "wide"
    scenes/x.json: objects[0].material: unknown material 'gold' (known: glaze)
    scenes/x.json:3:15: invalid JSON: Expecting ',' delimiter
    scenes/teapot.bpt:17: expected 3 numbers, got 2

Unknown keys are not errors: each one gives a `SceneWarning` (``objects[0].colour: unknown key
(ignored)``) and is listed in `Scene.warnings`.

The format, key by key, with an example and the ``.bpt`` format: docs/scene-format.md (the one
place it is documented).
"""
from __future__ import annotations

import json
import math
import numbers
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .bases import BASES, PATCH_TYPES, BasisError, basis_matrix, bilinear_to_bezier, mesh_patches, to_bezier
from .filters import FILTERS
from .texture import DEFAULT_ST, TEXTURE_FILTERS, WRAP_MODES, TextureError, check_header
from .options import MAX_FILTER_WIDTH, MAX_SAMPLES, SAMPLERS

__all__ = [
    "SceneError",
    "SceneWarning",
    "Camera",
    "Light",
    "Material",
    "ObjectInfo",
    "Scene",
    "load_scene",
    "scene_from_dict",
    "load_bpt",
    "LIGHT_KINDS",
    "DEFAULT_MATERIAL",
]

Vec3 = tuple[float, float, float]

#: The file name used in messages for scenes that come from a dict rather than a file.
DICT_LABEL = "<scene>"


class SceneError(ValueError):
    """A user mistake in a scene; str() is the full message, starting with the file name."""


class SceneWarning(UserWarning):
    """Something in a scene that is ignored rather than refused, such as an unknown key."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; `up` is as given (not normalised or orthogonalised)."""

    eye: Vec3
    look_at: Vec3
    up: Vec3
    fov_y: float  # degrees, in (0, 180) exclusive
    near: float  # > 0, distance along the view axis


@dataclass(frozen=True)
class Shadow:
    """A spot light's shadow map (host/shadow.py): made by the renderer at `resolution` (map None)
    or read from the file `map`; looked up by percentage-closer filtering of samples x samples
    points over a square of 1 + blur * resolution texels, a point shadowed where its depth from the
    light less `bias` (scene units) is beyond the map's."""

    resolution: int = 512
    bias: float = 0.0
    blur: float = 0.0
    samples: int = 4   # per axis
    map: str | None = None
    map_from_scene: tuple | None = None  # 4 x 4: the map file's world from the scene's (None: the same)


@dataclass(frozen=True)
class Light:
    """A light source; which of `to_light`, `position` and the spot's keys are set depends on `kind`."""

    kind: str  # 'ambient' | 'distant' | 'point' | 'spot'
    color: Vec3 = (1.0, 1.0, 1.0)  # each >= 0
    intensity: float = 1.0  # >= 0
    to_light: Vec3 | None = None  # distant only: unit vector from the surface towards the light
    position: Vec3 | None = None  # point and spot (inverse-square falloff, done by the renderer)
    direction: Vec3 | None = None  # spot: unit vector of its axis, from the light outwards
    cone_angle: float = 30.0  # spot: degrees from the axis to the cone's edge (RenderMan's coneangle)
    cone_delta: float = 5.0  # spot: degrees over which the edge fades (conedeltaangle)
    beam_distribution: float = 2.0  # spot: the falloff cos(angle)^beam_distribution towards the edge
    shadow: Shadow | None = None  # spot: its shadow map, or none


@dataclass(frozen=True)
class Material:
    """Phong shading parameters, used with the lights as the field comments say."""

    name: str
    color: Vec3 = (0.8, 0.8, 0.8)  # base colour
    ka: float = 1.0  # ambient coefficient (times ambient lights, times color)
    kd: float = 1.0  # diffuse coefficient (times color)
    ks: float = 0.0  # specular coefficient (times specular_color)
    specular_color: Vec3 = (1.0, 1.0, 1.0)
    exponent: float = 20.0  # Phong exponent, > 0
    texture: str | None = None  # an image multiplying color (host/texture.py), its path
    texture_wrap: str = "periodic"  # texture.WRAP_MODES
    texture_filter: str | None = None  # texture.TEXTURE_FILTERS; None: the options', else area


@dataclass(frozen=True)
class ObjectInfo:
    """Where one scene object's patches lie in `Scene.patches`."""

    name: str  # the object's "name" key, or "objects[i]"
    first_patch: int  # index of its first patch in Scene.patches
    count: int
    material: int  # index into Scene.materials


@dataclass
class Scene:
    """A validated scene, ready to render: every patch is in world space."""

    path: str | None  # the scene file, as given (None for dicts)
    width: int
    height: int
    background: Vec3
    camera: Camera
    lights: tuple[Light, ...]
    materials: tuple[Material, ...]
    patches: np.ndarray  # (P, 4, 4, 3) float64, world space; C[i][j]: i along u, j along v
    patch_material: np.ndarray  # (P,) int32 index into materials
    objects: tuple[ObjectInfo, ...]
    warnings: tuple[str, ...]  # every warning message emitted while loading
    samples: int = 1  # image.samples: per axis, n x n a pixel
    sampler: str = "stratified"  # image.sampler (options.SAMPLERS)
    filter: str = "box"  # image.filter (filters.FILTERS)
    filter_width: float | None = None  # image.filter_width in pixels (None: the filter's default)
    patch_st: np.ndarray | None = None  # (P, 4, 2) float64 (s, t) at corners (u, v) = 00, 10, 01, 11; None: (u, v)
    exposure: tuple = (1.0, 1.0)  # image.exposure (gain, gamma): colour out = (gain colour)^(1 / gamma)
    patch_weights: np.ndarray | None = None  # (P, 4, 4) float64 > 0: rational patches' Bezier weights
    #                                         (P(u, v) = sum B B w C / sum B B w); None: every patch polynomial
    patch_cull: np.ndarray | None = None  # (P,) int8 (objects' sides 1): +1 keeps the side the normal
    #                                      dP/du x dP/dv faces, -1 the other, 0 both; None: every patch 0


LIGHT_KINDS = ("ambient", "distant", "point", "spot")
DEFAULT_MATERIAL = Material(name="default")

_TOP_KEYS = ("image", "camera", "lights", "materials", "objects", "animation")  # animation: host/batch.py
DEFAULT_UP = (0.0, 0.0, 1.0)   # camera.up where a scene gives none
_IMAGE_KEYS = ("width", "height", "background", "samples", "sampler", "filter", "filter_width", "exposure")
_CAMERA_KEYS = ("eye", "look_at", "up", "fov_y", "near")
_LIGHT_KEYS = {
    "ambient": ("type", "color", "intensity"),
    "distant": ("type", "color", "intensity", "to_light"),
    "point": ("type", "color", "intensity", "position"),
    "spot": ("type", "color", "intensity", "position", "look_at", "cone_angle", "cone_delta", "beam_distribution",
             "shadow"),
}
_LIGHT_REQUIRED = {"ambient": (), "distant": ("to_light",), "point": ("position",), "spot": ("position", "look_at")}
_SHADOW_KEYS = ("resolution", "bias", "blur", "samples", "map", "map_from_scene")
MAX_SHADOW_RESOLUTION = 8192
_MATERIAL_KEYS = ("color", "ka", "kd", "ks", "specular_color", "exponent", "texture", "texture_wrap",
                  "texture_filter")
_OBJECT_KEYS = ("name", "bpt", "patches", "mesh", "basis", "type", "periodic", "weights", "material", "transform", "st",
                "sides", "orientation")
ORIENTATIONS = ("normal", "reverse")
_TRANSFORM_KEYS = ("matrix", "scale", "rotate", "translate")

_DEFAULT_AMBIENT_INTENSITY = 0.1
# Below this sine of the angle between `up` and the view direction, the camera has no defined roll.
_PARALLEL_TOLERANCE = 1e-9
FLOAT32_MAX = float(np.finfo(np.float32).max)   # values the device takes in float32 stay below it


# --------------------------------------------------------------------------------------------
# Validation helpers. Each raises _Invalid(where, reason); the caller adds the file name.


class _Invalid(Exception):
    """A validation failure at key path `where`; becomes a SceneError once the file is known."""

    def __init__(self, where: str, reason: str) -> None:
        super().__init__(where, reason)
        self.where = where
        self.reason = reason


def _message(file_label: str, where: str, reason: str) -> str:
    return f"{file_label}: {where}: {reason}" if where else f"{file_label}: {reason}"


def _key(where: str, key: Any) -> str:
    """The key path of `key` inside the object at `where`: `camera.eye`, `materials["a b"]`."""
    if isinstance(key, str) and key.isidentifier():
        return f"{where}.{key}" if where else key
    try:
        shown = json.dumps(key)
    except (TypeError, ValueError):
        shown = repr(key)
    return f"{where}[{shown}]"


def _index(where: str, i: int) -> str:
    return f"{where}[{i}]"


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _is_list(value: Any) -> bool:
    # Tuples and arrays are accepted so that scenes built in Python need not convert them.
    if isinstance(value, np.ndarray):
        return value.ndim >= 1
    return isinstance(value, (list, tuple))


def _format_number(value: Any) -> str:
    if isinstance(value, (int, np.integer)):
        text = str(value)
        return text if len(text) <= 20 else f"an integer of {len(text)} digits"
    x = _to_float(value)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    return repr(x)


def _describe(value: Any) -> str:
    """A short JSON-like rendering of `value` for the 'got ...' part of messages."""
    if isinstance(value, str):
        return json.dumps(value if len(value) <= 40 else value[:37] + "...")
    if _is_number(value):
        return _format_number(value)
    try:
        text = json.dumps(value)
    except (TypeError, ValueError, RecursionError):
        return f"a {type(value).__name__}"
    if len(text) <= 40:
        return text
    if _is_list(value):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return f"an object with {len(value)} keys"
    return f"a {type(value).__name__}"


def _to_float(value: Any) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer too large for a float
        return math.inf if value > 0 else -math.inf


def _number(
    value: Any,
    where: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    finite: bool = True,
) -> float:
    """A number, optionally within bounds; `finite=False` lets NaN and infinities through."""
    if lo is not None and hi is not None:
        expected = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    elif lo is not None:
        expected = f"a number {'>' if lo_open else '>='} {lo:g}"
    else:
        expected = "a finite number" if finite else "a number"
    if not _is_number(value):
        raise _Invalid(where, f"expected {expected}, got {_describe(value)}")
    x = _to_float(value)
    if finite and not math.isfinite(x):
        raise _Invalid(where, f"expected {expected}, got {_describe(value)}")
    too_low = lo is not None and (x <= lo if lo_open else x < lo)
    too_high = hi is not None and (x >= hi if hi_open else x > hi)
    if too_low or too_high:
        raise _Invalid(where, f"expected {expected}, got {_describe(value)}")
    return x


def _integer(value: Any, where: str, *, lo: int) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value < lo:
        raise _Invalid(where, f"expected an integer >= {lo}, got {_describe(value)}")
    return int(value)


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise _Invalid(where, f"expected a string, got {_describe(value)}")
    return value


def _list(value: Any, where: str, what: str) -> Sequence[Any]:
    if not _is_list(value):
        raise _Invalid(where, f"expected {what}, got {_describe(value)}")
    return value


def _object(value: Any, where: str, what: str = "an object") -> dict:
    if not isinstance(value, dict):
        raise _Invalid(where, f"expected {what}, got {_describe(value)}")
    return value


def _numbers(
    value: Any, where: str, count: int, *, what: str | None = None, **bounds: Any
) -> tuple[float, ...]:
    """Exactly `count` numbers; `bounds` are passed to `_number` for each element."""
    what = what or f"{count} numbers"
    if not _is_list(value):
        raise _Invalid(where, f"expected a list of {what}, got {_describe(value)}")
    if len(value) != count:
        raise _Invalid(where, f"expected {what}, got {len(value)}")
    return tuple(_number(x, _index(where, k), **bounds) for k, x in enumerate(value))


def _vec3(value: Any, where: str) -> Vec3:
    return _numbers(value, where, 3)  # type: ignore[return-value]


def _color(value: Any, where: str) -> Vec3:
    rgb = _numbers(value, where, 3, lo=0.0)
    for k, x in enumerate(rgb):
        _float32(x, _index(where, k))
    return rgb  # type: ignore[return-value]


def _float32(x: float, where: str) -> float:
    """`x`, which the device takes in float32, or an error past float32's range."""
    if abs(x) > FLOAT32_MAX:
        raise _Invalid(where, f"{x:g} is beyond float32 range ({FLOAT32_MAX:g}), which the device computes in")
    return x


def _choice(value: Any, where: str, allowed: Sequence[str], what: str) -> str:
    listing = ", ".join(allowed)
    if not isinstance(value, str):
        raise _Invalid(where, f"expected one of {listing}, got {_describe(value)}")
    if value not in allowed:
        raise _Invalid(where, f"unknown {what} {_describe(value)} (allowed: {listing})")
    return value


def _st_corners(value: Any, where: str, count: int) -> np.ndarray:
    """An object's `st`: the (s, t) of its patches' corners (u, v) = 00, 10, 01, 11, either four
    [s, t] pairs for every patch or a list of such per patch; (count, 4, 2) float64."""
    what = f"4 [s, t] pairs (the corners (u, v) = 00, 10, 01, 11), or a list of {count} such, one per patch"
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _Invalid(where, f"expected {what}") from None
    if a.shape == (4, 2):
        a = np.broadcast_to(a, (count, 4, 2))
    if a.shape != (count, 4, 2):
        raise _Invalid(where, f"expected {what}, got shape {list(np.shape(value))}")
    if not np.isfinite(a).all() or np.abs(a).max(initial=0.0) > 2.0**24:
        raise _Invalid(where, "each s and t must be a finite number of magnitude at most 2^24")
    return np.array(a)


def _unit(v: Sequence[float]) -> np.ndarray | None:
    """`v` normalised, or None for the zero vector; safe for huge components."""
    a = np.asarray(v, dtype=np.float64)
    biggest = float(np.max(np.abs(a)))
    if biggest == 0.0:
        return None
    a = a / biggest
    return a / np.linalg.norm(a)


# --------------------------------------------------------------------------------------------
# Geometry: transforms and inline patches.


def _cos_sin_degrees(angle: float) -> tuple[float, float]:
    """cos and sin of an angle in degrees, exact for multiples of 90 degrees."""
    quarter, rest = divmod(angle, 90.0)
    if rest == 0.0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(quarter) % 4]
    radians = math.radians(angle)
    return math.cos(radians), math.sin(radians)


def _rotation(angle: float, axis: np.ndarray) -> np.ndarray:
    """Right-handed rotation by `angle` degrees about the unit vector `axis` (Rodrigues)."""
    c, s = _cos_sin_degrees(angle)
    x, y, z = axis
    cross = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return c * np.eye(3) + s * cross + (1.0 - c) * np.outer(axis, axis)


def _affine_matrix(value: Any, where: str) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.shape == (4, 4) and np.isfinite(value).all():
        m = np.array(value, dtype=np.float64, order="C")
    else:
        rows = _list(value, where, "4 rows of 4 numbers")
        if len(rows) != 4:
            raise _Invalid(where, f"expected 4 rows of 4 numbers, got {len(rows)} rows")
        m = np.array([_numbers(row, _index(where, i), 4) for i, row in enumerate(rows)])
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise _Invalid(
            where, "only affine transforms are supported (the last row must be [0, 0, 0, 1])"
        )
    linear = m[:3, :3]
    size = float(np.max(np.abs(linear)))
    if size == 0.0 or abs(np.linalg.det(linear / size)) < 1e-12:
        raise _Invalid(where, "the matrix is singular (it would flatten the object)")
    return m


def _scale_factors(value: Any, where: str) -> tuple[float, ...]:
    if _is_number(value):
        factors = (_number(value, where),) * 3
    elif _is_list(value):
        factors = _numbers(value, where, 3)
    else:
        raise _Invalid(where, f"expected a number or 3 numbers, got {_describe(value)}")
    if 0.0 in factors:
        raise _Invalid(where, f"scale factors must be non-zero, got {_describe(value)}")
    return factors


def _apply_transform(matrix: np.ndarray, patches: np.ndarray) -> np.ndarray:
    return patches @ matrix[:3, :3].T + matrix[:3, 3]


def _inline_patches(value: Any, where: str, order: int = 4) -> np.ndarray:
    """Inline patches, each `order` rows of `order` control points (4: bicubic, 2: bilinear); a
    float array of that shape (n, order, order, 3) is taken as it is (the RIB reader's)."""
    if isinstance(value, np.ndarray) and value.ndim == 4 and value.shape[1:] == (order, order, 3):
        out = np.array(value, dtype=np.float64, order="C")   # C order: the same rounding as a list's array
        bad = ~np.isfinite(out).all(axis=-1)
        if bad.any():
            k, i, j = (int(x) for x in np.argwhere(bad)[0])
            raise _Invalid(_index(where, k), f"control point [{i}][{j}] is not finite")
        return out
    items = _list(value, where, "a list of patches")
    out = np.empty((len(items), order, order, 3), dtype=np.float64)
    what = f"{order} rows of {order} control points"
    for k, patch in enumerate(items):
        patch_where = _index(where, k)
        rows = _list(patch, patch_where, what)
        if len(rows) != order:
            raise _Invalid(patch_where, f"expected {what}, got {len(rows)} rows")
        for i, row in enumerate(rows):
            row_where = _index(patch_where, i)
            points = _list(row, row_where, f"{order} control points")
            if len(points) != order:
                raise _Invalid(row_where, f"expected {order} control points, got {len(points)}")
            for j, point in enumerate(points):
                out[k, i, j] = _numbers(point, _index(row_where, j), 3, finite=False)
        bad = ~np.isfinite(out[k]).all(axis=2)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise _Invalid(patch_where, f"control point [{i}][{j}] is not finite")
    return out


def _weights(value: Any, where: str, shape: tuple) -> np.ndarray:
    """An object's `weights`: one number > 0 per control point, shaped as its patches' or mesh's."""
    try:
        w = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        w = None
    if w is None or w.shape != tuple(shape):
        raise _Invalid(where, f"expected one weight per control point, shape {list(shape)}, got "
                              f"{list(np.shape(value)) if w is not None else _describe(value)}")
    if not (np.isfinite(w).all() and (w > 0).all()):
        raise _Invalid(where, "every weight must be a finite number > 0")
    return w


def _mesh_points(value: Any, where: str) -> np.ndarray:
    """A mesh's control points, mesh[i][j] = [x, y, z] with i along u: (nu, nv, 3) float64 (a float
    array of that shape as it is)."""
    if isinstance(value, np.ndarray) and value.ndim == 3 and value.shape[2] == 3 and value.size:
        if not np.isfinite(value).all():
            i, j = (int(x) for x in np.argwhere(~np.isfinite(value).all(-1))[0])
            raise _Invalid(_index(_index(where, i), j), "control point is not finite")
        return np.array(value, dtype=np.float64, order="C")
    rows = _list(value, where, "a list of rows of control points (mesh[i][j], i along u)")
    if not rows:
        raise _Invalid(where, "expected at least one row of control points")
    nv = len(_list(rows[0], _index(where, 0), "a row of control points"))
    out = np.empty((len(rows), nv, 3), dtype=np.float64)
    for i, row in enumerate(rows):
        row_where = _index(where, i)
        points = _list(row, row_where, "a row of control points")
        if len(points) != nv:
            raise _Invalid(row_where, f"expected {nv} control points (as row 0), got {len(points)}")
        for j, point in enumerate(points):
            out[i, j] = _numbers(point, _index(row_where, j), 3)
    return out


# --------------------------------------------------------------------------------------------
# The scene reader: walks the JSON tree, collecting warnings.


class _SceneReader:
    def __init__(self, file_label: str, base_dir: str) -> None:
        self.file_label = file_label
        self.base_dir = base_dir
        self.warnings: list[str] = []

    def warn(self, where: str, reason: str) -> None:
        message = _message(self.file_label, where, reason)
        self.warnings.append(message)
        warnings.warn(message, SceneWarning, stacklevel=2)

    def check_keys(
        self, obj: dict, where: str, allowed: Sequence[str], required: Sequence[str] = ()
    ) -> dict:
        """Warn about keys outside `allowed`; fail on a missing `required` key."""
        for key in obj:
            if key not in allowed:
                self.warn(_key(where, key), "unknown key (ignored)")
        for key in required:
            if key not in obj:
                raise _Invalid(_key(where, key), "required key is missing")
        return obj

    def fields(
        self, value: Any, where: str, allowed: Sequence[str], required: Sequence[str] = ()
    ) -> dict:
        return self.check_keys(_object(value, where), where, allowed, required)

    def read(self, data: Any, path: str | None) -> Scene:
        if not isinstance(data, dict):
            raise _Invalid("", f"expected a JSON object at the top level, got {_describe(data)}")
        root = self.check_keys(data, "", _TOP_KEYS, required=("camera",))
        width, height, background, samples, sampler, filt, filter_width, exposure = self.image(root.get("image", {}))
        camera = self.camera(root["camera"])
        materials = self.materials(root.get("materials", {}))
        lights = self.lights(root["lights"], camera) if "lights" in root else _default_lights(camera)
        if "objects" not in root:
            raise _Invalid("objects", "required key is missing (use [] for an empty scene)")
        patches, patch_material, objects, uses_builtin, patch_st, patch_cull, patch_weights = self.objects(
            root["objects"], materials)
        material_list = list(materials.values())
        if uses_builtin:
            material_list.append(DEFAULT_MATERIAL)
        return Scene(
            path=path,
            width=width,
            height=height,
            background=background,
            camera=camera,
            lights=lights,
            materials=tuple(material_list),
            patches=patches,
            patch_material=patch_material,
            objects=objects,
            warnings=tuple(self.warnings),
            samples=samples,
            sampler=sampler,
            filter=filt,
            filter_width=filter_width,
            patch_st=patch_st,
            patch_cull=patch_cull,
            patch_weights=patch_weights,
            exposure=exposure,
        )

    def image(self, value: Any) -> tuple:
        f = self.fields(value, "image", _IMAGE_KEYS)
        width = _integer(f.get("width", 512), "image.width", lo=1)
        height = _integer(f.get("height", 512), "image.height", lo=1)
        background = _color(f.get("background", (0.0, 0.0, 0.0)), "image.background")
        samples = _integer(f.get("samples", 1), "image.samples", lo=1)
        if samples > MAX_SAMPLES:
            raise _Invalid("image.samples", f"expected at most {MAX_SAMPLES} (per axis), got {samples}")
        sampler = _choice(f.get("sampler", "stratified"), "image.sampler", SAMPLERS, "sampler")
        filt = _choice(f.get("filter", "box"), "image.filter", FILTERS, "filter")
        filter_width = None
        if "filter_width" in f:
            filter_width = _number(f["filter_width"], "image.filter_width", lo=0.0, hi=MAX_FILTER_WIDTH, lo_open=True)
        exposure = (1.0, 1.0)
        if "exposure" in f:
            exposure = _numbers(f["exposure"], "image.exposure", 2, what="2 numbers [gain, gamma]", lo=0.0, lo_open=True)
        return width, height, background, samples, sampler, filt, filter_width, exposure

    def camera(self, value: Any) -> Camera:
        f = self.fields(value, "camera", _CAMERA_KEYS, required=("eye", "look_at"))
        eye = _vec3(f["eye"], "camera.eye")
        look_at = _vec3(f["look_at"], "camera.look_at")
        up = _vec3(f.get("up", DEFAULT_UP), "camera.up")
        fov_y = _number(f.get("fov_y", 40.0), "camera.fov_y", lo=0, hi=180, lo_open=True, hi_open=True)
        near = _float32(_number(f.get("near", 0.01), "camera.near", lo=0, lo_open=True), "camera.near")
        with np.errstate(over="ignore"):
            offset = np.subtract(look_at, eye)
        if not np.isfinite(offset).all():
            # Each is finite, their difference is not: the view direction cannot be computed.
            raise _Invalid("camera.look_at", f"look_at - eye is beyond float64 range (eye {_describe(eye)}, "
                                             f"look_at {_describe(look_at)})")
        view = _unit(offset)
        if view is None:
            raise _Invalid("camera.look_at", f"must differ from camera.eye, both are {_describe(eye)}")
        up_unit = _unit(up)
        if up_unit is None:
            raise _Invalid("camera.up", "must be a non-zero vector")
        if np.linalg.norm(np.cross(view, up_unit)) < _PARALLEL_TOLERANCE:
            raise _Invalid("camera.up", "must not be parallel to the view direction (look_at - eye)")
        return Camera(eye=eye, look_at=look_at, up=up, fov_y=fov_y, near=near)

    def lights(self, value: Any, camera: Camera) -> tuple[Light, ...]:
        items = _list(value, "lights", "a list of lights")
        return tuple(self.light(item, _index("lights", i)) for i, item in enumerate(items))

    def light(self, value: Any, where: str) -> Light:
        obj = _object(value, where)
        if "type" not in obj:
            kinds = ", ".join(LIGHT_KINDS)
            raise _Invalid(_key(where, "type"), f"required key is missing (one of {kinds})")
        kind = _choice(obj["type"], _key(where, "type"), LIGHT_KINDS, "light type")
        f = self.check_keys(obj, where, _LIGHT_KEYS[kind], required=_LIGHT_REQUIRED[kind])
        color = _color(f.get("color", (1.0, 1.0, 1.0)), _key(where, "color"))
        intensity = _number(f.get("intensity", 1.0), _key(where, "intensity"), lo=0)
        if not max(color) * intensity <= FLOAT32_MAX:   # the device takes colour * intensity in float32
            raise _Invalid(_key(where, "intensity"), f"colour * intensity, {max(color) * intensity:g}, is beyond "
                                                     f"float32 range ({FLOAT32_MAX:g})")
        to_light = position = None
        if kind == "distant":
            direction = _unit(_vec3(f["to_light"], _key(where, "to_light")))
            if direction is None:
                raise _Invalid(_key(where, "to_light"), "must be a non-zero vector")
            to_light = tuple(float(c) for c in direction)
        elif kind in ("point", "spot"):
            position = _vec3(f["position"], _key(where, "position"))
            for k, x in enumerate(position):   # the device takes it (less the eye) in float32
                _float32(x, _index(_key(where, "position"), k))
        if kind != "spot":
            return Light(kind=kind, color=color, intensity=intensity, to_light=to_light, position=position)
        direction = _unit(np.subtract(_vec3(f["look_at"], _key(where, "look_at")), position))
        if direction is None:
            raise _Invalid(_key(where, "look_at"), "must differ from position (the spot's axis)")
        cone = _number(f.get("cone_angle", 30.0), _key(where, "cone_angle"), lo=0, lo_open=True, hi=89.0)
        delta = _number(f.get("cone_delta", 5.0), _key(where, "cone_delta"), lo=0, hi=cone)
        beam = _number(f.get("beam_distribution", 2.0), _key(where, "beam_distribution"), lo=0, hi=1e4)
        shadow = self.shadow(f["shadow"], _key(where, "shadow")) if "shadow" in f else None
        return Light(kind=kind, color=color, intensity=intensity, position=position,
                     direction=tuple(float(c) for c in direction), cone_angle=cone, cone_delta=delta,
                     beam_distribution=beam, shadow=shadow)

    def shadow(self, value: Any, where: str) -> Shadow:
        f = self.fields(value, where, _SHADOW_KEYS)
        d = Shadow()
        resolution = _integer(f.get("resolution", d.resolution), _key(where, "resolution"), lo=1)
        if resolution > MAX_SHADOW_RESOLUTION:
            raise _Invalid(_key(where, "resolution"), f"at most {MAX_SHADOW_RESOLUTION}, got {resolution}")
        samples = _integer(f.get("samples", d.samples), _key(where, "samples"), lo=1)
        if samples > 16:
            raise _Invalid(_key(where, "samples"), f"at most 16 per axis, got {samples}")
        path = None
        if "map" in f:
            name = _string(f["map"], _key(where, "map"))
            path = os.path.join(self.base_dir, name)
            if not os.path.isfile(path):
                raise _Invalid(_key(where, "map"), f"no such file: {path}")
        m = None
        if "map_from_scene" in f:
            m = _affine_matrix(f["map_from_scene"], _key(where, "map_from_scene"))
            m = tuple(tuple(float(x) for x in row) for row in m)
        return Shadow(resolution=resolution, bias=_number(f.get("bias", d.bias), _key(where, "bias"), lo=0),
                      blur=_number(f.get("blur", d.blur), _key(where, "blur"), lo=0, hi=1), samples=samples, map=path,
                      map_from_scene=m)

    def materials(self, value: Any) -> dict[str, Material]:
        obj = _object(value, "materials", "an object mapping names to materials")
        result: dict[str, Material] = {}
        for name, spec in obj.items():
            if not isinstance(name, str):
                raise _Invalid("materials", f"material names must be strings, got {_describe(name)}")
            result[name] = self.material(name, spec, _key("materials", name))
        return result

    def material(self, name: str, value: Any, where: str) -> Material:
        f = self.fields(value, where, _MATERIAL_KEYS)
        d = DEFAULT_MATERIAL
        return Material(
            name=name,
            color=_color(f.get("color", d.color), _key(where, "color")),
            ka=_float32(_number(f.get("ka", d.ka), _key(where, "ka"), lo=0), _key(where, "ka")),
            kd=_float32(_number(f.get("kd", d.kd), _key(where, "kd"), lo=0), _key(where, "kd")),
            ks=_float32(_number(f.get("ks", d.ks), _key(where, "ks"), lo=0), _key(where, "ks")),
            specular_color=_color(f.get("specular_color", d.specular_color), _key(where, "specular_color")),
            exponent=_float32(_number(f.get("exponent", d.exponent), _key(where, "exponent"), lo=0, lo_open=True),
                              _key(where, "exponent")),
            texture=self.texture(f["texture"], _key(where, "texture")) if "texture" in f else None,
            texture_wrap=_choice(f.get("texture_wrap", d.texture_wrap), _key(where, "texture_wrap"), WRAP_MODES,
                                 "wrap mode"),
            texture_filter=(_choice(f["texture_filter"], _key(where, "texture_filter"), TEXTURE_FILTERS,
                                    "texture filter")
                            if "texture_filter" in f else None),
        )

    def texture(self, value: Any, where: str) -> str:
        """The texture image's path (relative to the scene file's folder), its header checked."""
        name = _string(value, where)
        if not name:
            raise _Invalid(where, "expected an image file name, got an empty string")
        path = os.path.join(self.base_dir, name)
        try:
            check_header(path, where)
        except TextureError as e:
            raise SceneError(_message(self.file_label, "", str(e))) from None
        return path

    def objects(
        self, value: Any, materials: dict[str, Material]
    ) -> tuple[np.ndarray, np.ndarray, tuple[ObjectInfo, ...], bool, np.ndarray | None, np.ndarray | None,
               np.ndarray | None]:
        """All objects' patches, their material indices, the ObjectInfos, whether the built-in
        default material is used (it then takes the index after the defined ones), the patches'
        (s, t) corners (None where no object gives `st`) and their cull signs (None where every
        object is two-sided)."""
        items = _list(value, "objects", "a list of objects")
        index_of = {name: i for i, name in enumerate(materials)}
        builtin_index = len(materials)
        chunks: list[np.ndarray] = []
        infos: list[ObjectInfo] = []
        uses_builtin = False
        first = 0
        st_chunks: list[np.ndarray] = []
        culls: list[int] = []
        weight_chunks: list[np.ndarray | None] = []
        for i, item in enumerate(items):
            where = _index("objects", i)
            name, material_name, patches, st, cull, weights = self.object(item, where, materials)
            st_chunks.append(st)
            culls.append(cull)
            weight_chunks.append(weights)
            material = index_of.get(material_name, builtin_index)
            uses_builtin = uses_builtin or material == builtin_index
            chunks.append(patches)
            infos.append(ObjectInfo(name=name, first_patch=first, count=len(patches), material=material))
            first += len(patches)
        all_patches = np.concatenate(chunks) if chunks else np.zeros((0, 4, 4, 3))
        patch_material = np.repeat(
            np.array([info.material for info in infos], dtype=np.int32),
            [info.count for info in infos],
        ).astype(np.int32)
        all_patches = np.ascontiguousarray(all_patches, dtype=np.float64)
        patch_st = None
        if any(st is not None for st in st_chunks):
            patch_st = np.concatenate([np.broadcast_to(DEFAULT_ST if st is None else st, (info.count, 4, 2))
                                       for st, info in zip(st_chunks, infos)]) if infos else None
        patch_weights = None
        if any(w is not None for w in weight_chunks):
            patch_weights = np.concatenate([np.ones((info.count, 4, 4)) if w is None else w
                                            for w, info in zip(weight_chunks, infos)])
        patch_cull = None
        if any(culls):
            patch_cull = np.repeat(np.array(culls, dtype=np.int8), [info.count for info in infos])
        return all_patches, patch_material, tuple(infos), uses_builtin, patch_st, patch_cull, patch_weights

    def object(
        self, value: Any, where: str, materials: dict[str, Material]
    ) -> tuple[str, str, np.ndarray, np.ndarray | None, int, np.ndarray | None]:
        """The object's name, material name, world-space patches, their (s, t) corners (None
        where it gives no `st`) and its cull sign (Scene.patch_cull)."""
        f = self.fields(value, where, _OBJECT_KEYS)
        name = _string(f["name"], _key(where, "name")) if "name" in f else where
        material_value = f.get("material", DEFAULT_MATERIAL.name)
        material = self.material_ref(material_value, _key(where, "material"), materials)
        matrix = None
        if "transform" in f:
            matrix = self.transform(f["transform"], _key(where, "transform"))
        given = [key for key in ("bpt", "patches", "mesh") if key in f]
        if len(given) > 1:
            raise _Invalid(where, f'has {" and ".join(map(repr, given))}; give exactly one of "bpt", "patches" and "mesh"')
        if not given:
            raise _Invalid(where, 'needs one of "bpt" (a .bpt file), "patches" (inline control points) or "mesh" '
                                  '(a control mesh)')
        for key, needs in (("basis", ("patches", "mesh")), ("type", ("patches", "mesh")), ("periodic", ("mesh",)),
                           ("weights", ("patches", "mesh"))):
            if key in f and given[0] not in needs:
                raise _Invalid(_key(where, key), f'applies to {" and ".join(map(repr, needs))}, not to '
                                                 f'{given[0]!r}' + (" (a .bpt file is Bezier)" if given[0] == "bpt" else ""))
        patch_type = _choice(f.get("type", "bicubic"), _key(where, "type"), PATCH_TYPES, "patch type")
        bases = self.basis(f.get("basis", "bezier"), _key(where, "basis"))
        mesh_st = None
        if given[0] == "bpt":
            patches = self.bpt_patches(f["bpt"], _key(where, "bpt"))
        weights = None
        if given[0] == "patches":
            order = 2 if patch_type == "bilinear" else 4
            patches = _inline_patches(f["patches"], _key(where, "patches"), order)
            if "weights" in f:
                w = _weights(f["weights"], _key(where, "weights"), patches.shape[:3])
                patches = np.concatenate([patches * w[..., None], w[..., None]], -1)   # homogeneous
            patches = bilinear_to_bezier(patches) if order == 2 else to_bezier(patches, bases[0][0], bases[1][0])
        elif given[0] == "mesh":
            mesh_where = _key(where, "mesh")
            points = _mesh_points(f["mesh"], mesh_where)
            if "weights" in f:
                w = _weights(f["weights"], _key(where, "weights"), points.shape[:2])
                points = np.concatenate([points * w[..., None], w[..., None]], -1)
            periodic = self.periodic(f.get("periodic", False), _key(where, "periodic"))
            try:
                patches, mesh_st = mesh_patches(points, bases[0], bases[1], periodic, patch_type)
            except BasisError as e:
                raise _Invalid(mesh_where, f"{points.shape[0]} x {points.shape[1]} points: {e}") from None
        if patches.shape[-1] == 4:   # rational: the Bezier weights, and the points they weigh
            weights = patches[..., 3]
            if not (weights > 0).all():
                raise _Invalid(_key(where, "weights"), "the weights in Bezier form must all be > 0 (this basis "
                                                         "takes these weights below 0)")
            patches = patches[..., :3] / weights[..., None]
        if not np.isfinite(patches).all():
            raise _Invalid(where, "the patches in Bezier form overflow float64")
        if matrix is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                patches = _apply_transform(matrix, patches)
            bad = ~np.isfinite(patches).all(axis=-1)
            if bad.any():
                k, i, j = (int(n) for n in np.argwhere(bad)[0])
                raise _Invalid(_key(where, "transform"), f"moves control point [{i}][{j}] of patch {k} beyond "
                                                         f"float64 range ({int(bad.any(axis=(1, 2)).sum())} such "
                                                         f"patches)")
        st = _st_corners(f["st"], _key(where, "st"), len(patches)) if "st" in f else mesh_st
        sides = f.get("sides", 2)
        if sides not in (1, 2) or isinstance(sides, bool):
            raise _Invalid(_key(where, "sides"), f"expected 1 (the back culled) or 2, got {_describe(sides)}")
        orientation = _choice(f.get("orientation", "normal"), _key(where, "orientation"), ORIENTATIONS, "orientation")
        cull = 0 if sides == 2 else (1 if orientation == "normal" else -1)
        return name, material, patches, st, cull, weights

    @staticmethod
    def basis(value: Any, where: str) -> tuple:
        """An object's `basis`: a name or a {"matrix", "step"} object, or a list of two such (u, v);
        ((Mu, step_u), (Mv, step_v))."""
        pair = value if _is_list(value) and len(value) == 2 and not _is_list(value[0]) else [value, value]
        out = []
        for k, item in enumerate(pair):
            item_where = _index(where, k) if pair is value else where
            try:
                if isinstance(item, dict):
                    extra = sorted(set(item) - {"matrix", "step"})
                    if extra or "matrix" not in item:
                        raise BasisError('a basis object has exactly "matrix" (4 x 4 numbers, T = [t^3, t^2, t, 1] '
                                         'times it) and "step"')
                    out.append(basis_matrix(item["matrix"], item.get("step")))
                elif isinstance(item, str):
                    out.append(basis_matrix(item))
                else:
                    raise BasisError(f"expected a basis name ({', '.join(BASES)}), a {{\"matrix\", \"step\"}} "
                                     f"object or a list of two such (u, v), got {_describe(item)}")
            except (BasisError, TypeError, ValueError) as e:
                raise _Invalid(item_where, str(e)) from None
        return tuple(out)

    @staticmethod
    def periodic(value: Any, where: str) -> tuple[bool, bool]:
        """A mesh's `periodic`: true/false for both directions, or [u, v]."""
        pair = value if _is_list(value) else [value, value]
        if len(pair) != 2 or not all(isinstance(x, bool) for x in pair):
            raise _Invalid(where, f"expected true, false or [u, v] of those, got {_describe(value)}")
        return bool(pair[0]), bool(pair[1])

    @staticmethod
    def material_ref(value: Any, where: str, materials: dict[str, Material]) -> str:
        name = _string(value, where)
        if name not in materials and name != DEFAULT_MATERIAL.name:
            known = ", ".join(materials) or "none"
            raise _Invalid(where, f"unknown material {name!r} (known: {known})")
        return name

    def transform(self, value: Any, where: str) -> np.ndarray:
        f = self.fields(value, where, _TRANSFORM_KEYS)
        if "matrix" in f:
            others = [key for key in ("scale", "rotate", "translate") if key in f]
            if others:
                raise _Invalid(where, f'"matrix" cannot be combined with {", ".join(others)}')
            return _affine_matrix(f["matrix"], _key(where, "matrix"))
        scale = np.diag([*_scale_factors(f.get("scale", 1.0), _key(where, "scale")), 1.0])
        rotate = np.eye(4)
        if "rotate" in f:
            rotate_where = _key(where, "rotate")
            what = "4 numbers [angle_degrees, ax, ay, az]"
            angle, *axis = _numbers(f["rotate"], rotate_where, 4, what=what)
            unit_axis = _unit(axis)
            if unit_axis is None:
                raise _Invalid(rotate_where, "the rotation axis must be non-zero")
            rotate[:3, :3] = _rotation(angle, unit_axis)
        translate = np.eye(4)
        translate[:3, 3] = _vec3(f.get("translate", (0.0, 0.0, 0.0)), _key(where, "translate"))
        return translate @ rotate @ scale

    def bpt_patches(self, value: Any, where: str) -> np.ndarray:
        name = _string(value, where)
        if not name:
            raise _Invalid(where, "expected a file name, got an empty string")
        bpt_path = os.path.join(self.base_dir, name)
        try:
            st = os.stat(bpt_path)
            key = (os.path.abspath(bpt_path), st.st_mtime_ns, st.st_size)
            if key not in _BPT_CACHE:   # a sequence's frames read the file once
                patches = _parse_bpt(_read_text(bpt_path), bpt_path)  # its SceneErrors name the .bpt file
                if len(_BPT_CACHE) >= 16:
                    _BPT_CACHE.pop(next(iter(_BPT_CACHE)))
                _BPT_CACHE[key] = patches
        except OSError as e:
            raise _Invalid(where, f"cannot read {bpt_path}: {_os_reason(e)}") from None
        return _BPT_CACHE[key].copy()


_BPT_CACHE: dict = {}   # (path, mtime, size) -> its patches, the last 16 files read


def _default_lights(camera: Camera) -> tuple[Light, ...]:
    headlight = _unit(np.subtract(camera.eye, camera.look_at))
    assert headlight is not None  # the camera check guarantees eye != look_at
    return (
        Light(kind="ambient", intensity=_DEFAULT_AMBIENT_INTENSITY),
        Light(kind="distant", to_light=tuple(float(c) for c in headlight)),
    )


# --------------------------------------------------------------------------------------------
# Files.


def _os_reason(error: OSError) -> str:
    # Like str(error) but without the file name, which the message already starts with.
    if error.errno is not None and error.strerror:
        return f"[Errno {error.errno}] {error.strerror}"
    return str(error)


def _read_text(path: str) -> str:
    # Undecodable bytes become U+FFFD, so a binary file fails as "expected a number" with a line.
    # Only regular files: a device or a pipe (/dev/zero) could be read forever.
    if Path(path).exists() and not Path(path).is_file():
        raise OSError("not a regular file")
    return Path(path).read_bytes().decode("utf-8", errors="replace")


def exposed(color: np.ndarray, exposure: tuple) -> np.ndarray:
    """RenderMan's Exposure (gain, gamma) on linear colour, in its own precision: sign(c) |gain c|^(1/gamma)
    (the sign kept for filter lobes); the colour itself where the exposure is (1, 1)."""
    gain, gamma = exposure
    if (gain, gamma) == (1.0, 1.0):
        return color
    t = color.dtype.type
    return np.sign(color) * np.abs(t(gain) * color) ** t(1.0 / gamma)


def read_document(path: str | os.PathLike) -> dict:
    """A JSON scene file's document; SceneError naming the file (and line) where it cannot be read."""
    label = os.fsdecode(path)
    try:
        if Path(label).exists() and not Path(label).is_file():
            raise OSError("not a regular file")
        text = Path(label).read_text(encoding="utf-8-sig")
    except OSError as e:
        raise SceneError(f"{label}: cannot read: {_os_reason(e)}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{label}: cannot read: not UTF-8 text (bad byte at offset {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(f"{label}:{e.lineno}:{e.colno}: invalid JSON: {e.msg}") from None
    except RecursionError:
        raise SceneError(f"{label}: invalid JSON: nested too deeply") from None
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise SceneError(f"{label}: invalid JSON: {e}") from None


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a JSON scene file (or a RIB file's first frame: host/rib.py); relative file
    names inside resolve against its folder."""
    label = os.fsdecode(path)
    if label.lower().endswith(".rib"):
        from .rib import read_rib
        frames = read_rib(label)
        if len(frames) > 1:
            warnings.warn(SceneWarning(f"{label}: {len(frames)} frames: frame {frames[0].number} rendered "
                                       f"(patchcl.rib.read_rib gives every frame)"), stacklevel=2)
        return frames[0].scene
    return scene_from_dict(read_document(label), path=label, base_dir=os.path.dirname(label))


def scene_from_dict(d: dict, path: str | None = None, base_dir: str | None = None) -> Scene:
    """Validate a scene given as parsed JSON.

    `path` only names the scene in messages (``"<scene>"`` when None). Relative ``bpt`` names
    resolve against `base_dir`, which defaults to the folder of `path`, else the working directory.
    """
    label = os.fsdecode(path) if path is not None else DICT_LABEL
    if base_dir is None:
        base_dir = os.path.dirname(label) if path is not None else ""
    reader = _SceneReader(label, os.fsdecode(base_dir))
    try:
        return reader.read(d, label if path is not None else None)
    except _Invalid as e:
        raise SceneError(_message(label, e.where, e.reason)) from None


def load_bpt(path: str | os.PathLike) -> np.ndarray:
    """Read a Newell .bpt file as a (P, 4, 4, 3) float64 array of control points."""
    label = os.fsdecode(path)
    try:
        text = _read_text(label)
    except OSError as e:
        raise SceneError(f"{label}: cannot read: {_os_reason(e)}") from None
    return _parse_bpt(text, label)


def _bpt_int(token: str) -> int | None:
    return int(token) if _INTEGER_TOKEN.fullmatch(token) else None


_INTEGER_TOKEN = re.compile(r"[+-]?[0-9]+")


def _bpt_float(token: str) -> float | None:
    if "_" in token:  # float() accepts "1_000"; the format does not
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _parse_bpt(text: str, label: str) -> np.ndarray:
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), 1)]
    lines = [(number, tokens) for number, tokens in lines if tokens]

    def error(line_number: int, reason: str) -> SceneError:
        return SceneError(f"{label}:{line_number}: {reason}")

    def shown(tokens: list[str]) -> str:
        return _describe(" ".join(tokens))

    if not lines:
        raise SceneError(f"{label}: empty file: expected the patch count")
    number, tokens = lines[0]
    count = _bpt_int(tokens[0]) if len(tokens) == 1 else None
    if count is None or count < 0:
        raise error(number, f"expected the patch count (one integer >= 0), got {shown(tokens)}")

    if count > len(lines):  # a patch takes 17 lines: refuse absurd counts before allocating
        raise SceneError(f"{label}: the patch count is {count}, but the file has only {len(lines)} lines")
    out = np.empty((count, 4, 4, 3), dtype=np.float64)
    position = 1  # index into `lines` of the next line to read
    for patch in range(count):
        if position == len(lines):
            raise SceneError(f"{label}: the patch count is {count}, but the file holds {patch} patches")
        number, tokens = lines[position]
        position += 1
        degrees = [_bpt_int(t) for t in tokens]
        if len(degrees) != 2 or None in degrees:
            raise error(number, f'expected the degree line "3 3" of patch {patch}, got {shown(tokens)}')
        if degrees != [3, 3]:
            raise error(number, f"only bicubic patches (3 3) are supported, got {degrees[0]} {degrees[1]}")
        for k in range(16):
            if position == len(lines):
                raise SceneError(f"{label}: unexpected end of file: patch {patch} needs 16 points, got {k}")
            number, tokens = lines[position]
            position += 1
            if len(tokens) != 3:
                raise error(number, f"expected 3 numbers, got {len(tokens)}")
            xyz = [_bpt_float(t) for t in tokens]
            for token, value in zip(tokens, xyz):
                if value is None:
                    raise error(number, f"expected a number, got {_describe(token)}")
            if not all(math.isfinite(v) for v in xyz):  # type: ignore[arg-type]
                raise SceneError(f"{label}: patch {patch}: control point {k} is not finite")
            out[patch, k // 4, k % 4] = xyz
    if position < len(lines):
        number, tokens = lines[position]
        if len(tokens) == 2 and None not in (_bpt_int(t) for t in tokens):
            raise error(number, f"the patch count is {count}, but more patches follow")
        raise error(number, f"unexpected content after the last patch: {shown(tokens)}")
    return out
