#!/usr/bin/env python3
"""Generate scenes/extreme/: one scene per case of the catalogue of stiff and extreme inputs (issue
"Numerical stability on stiff and extreme cases"), tested by tests/test_extreme.py.

    python tools/make_extreme.py             # (re)write scenes/extreme/*.json
    python tools/make_extreme.py --check     # exit 1 if a file differs from what would be written
                                             # (numbers compared to a relative 1e-12: float64 rounding)

Everything is computed here, in float64, from constants named below (tests/test_extreme.py reads
them for its analytic answers), so the files are reproducible byte for byte. Scenes that need the
teapot refer to ../teapot.bpt. Cases too large for git (10^5 and 10^6 patches) are made at test time
by `split_patches`, which cuts every patch into n x n sub-patches with the restriction matrices of
host/reference.py (exact in float64 up to rounding).
"""
import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "scenes" / "extreme"

LIGHTS = [{"type": "ambient", "intensity": 0.25}, {"type": "distant", "to_light": [0.3, 0.4, 1.0]}]
TEAPOT_LIGHTS = [{"type": "ambient", "color": [1, 1, 1], "intensity": 0.12},
                 {"type": "distant", "to_light": [-0.4, -0.6, 1.0], "color": [1, 1, 1], "intensity": 1.0}]
TEAPOT_CAMERA = {"eye": [3.6, -10.2, 5.7], "look_at": [0.2, 0.0, 1.4], "up": [0, 0, 1], "fov_y": 35, "near": 1}
MATERIAL = {"m": {"color": [0.5, 0.6, 0.7], "ka": 1, "kd": 1, "ks": 0}}

# Case 2: a point patch exactly on the sample (32, 32) of a 64x64 frame, fov 90, depth 5.
POINT_ON_SAMPLE = (0.078125, -0.078125, -5.0)
POINT_OFF_SAMPLE = (0.1, 0.2, -5.0)
# Case 3: the sheet x = SHEET_K z^2 through the eye, |y| <= SHEET_Y, z in SHEET_Z; near SHEET_NEAR.
SHEET_K, SHEET_Y, SHEET_Z, SHEET_NEAR = 0.4711, 1.0123, (-10.0, 2.0), 0.05
# Case 3: a floor y = -FLOOR_H under the eye, x in +-FLOOR_X, z in FLOOR_Z, cut by the near plane.
FLOOR_H, FLOOR_X, FLOOR_Z, FLOOR_NEAR = 0.2, 2.9871, (5.0, -50.0), 0.5
# Case 4 and 5.
FAR_OFFSETS = (1e6, 1e7)
SCALES = (1e-6, 1e6, 1e-12, 1e12)
# Case 5: near 1e-5, a square at depth 1e-3, the teapot, a backdrop at depth 1e7 (128x128 frame).
NEAR_TINY, FRONT_DEPTH, BACK_DEPTH = 1e-5, 1e-3, 1e7
FRONT_BOX = (4.25, 40.75, 4.25, 30.75)    # raster x0, x1, y0, y1 of the square at depth 1e-3
# Case 6: a plane through the eye (y = 0), and one tilted GRAZE_DEG from it about the x axis.
GRAZE_DEG, GRAZE_D, GRAZE_A, GRAZE_B = 0.1, 10.0, (-3.0, 3.0), (-9.0, 20.0)
# Case 7: a flat square whose control point [1][1] is pulled PULL units along the view axis.
PULL = 1e4
# Case 8: zooms on the teapot at ZOOM_PATCH (u, v) = ZOOM_UV.
ZOOM_PATCH, ZOOM_UV, ZOOM_FOVS = 14, (0.3, 0.6), (1e-3, 1e-4, 1e-5, 1e-7)
# Case 9: one flat patch filling a 10000x10000 frame (10^8 samples).
BIG_SIZE = 10000


# --------------------------------------------------------------------------------------------
# Geometry (float64).

def bernstein(t):
    t = np.asarray(t, dtype=np.float64)
    s = 1.0 - t
    return np.stack([s**3, 3 * t * s * s, 3 * t * t * s, t**3], -1)


def evaluate(patch, u, v):
    """P(u, v) of one (4, 4, 3) patch; u, v arrays of the same shape."""
    return np.einsum("...i,...j,ijc->...c", bernstein(u), bernstein(v), np.asarray(patch, dtype=np.float64))


def bilinear(c00, c30, c03, c33):
    """A bilinear bicubic patch from its corners (u along the first index), control points on the
    uniform grid: exactly the bilinear map, linear in u and v (conftest.flat_patch)."""
    c00, c30, c03, c33 = (np.asarray(c, dtype=np.float64) for c in (c00, c30, c03, c33))
    s = np.linspace(0.0, 1.0, 4)
    u, v = s[:, None, None], s[None, :, None]
    return (1 - u) * (1 - v) * c00 + u * (1 - v) * c30 + (1 - u) * v * c03 + u * v * c33


def raster_to_camera(rx, ry, depth, size_y, size_x=None, fov_y=90.0):
    """Camera-space point at `depth` behind raster (rx, ry) (camera at the origin looking down -Z)."""
    size_x = size_y if size_x is None else size_x
    f = (size_y / 2.0) / math.tan(math.radians(fov_y) / 2.0)
    return np.array([(rx - size_x / 2.0) * depth / f, (size_y / 2.0 - ry) * depth / f, -depth])


def facing_square(x0, x1, y0, y1, depth, size=64, fov_y=90.0):
    """A flat patch at `depth` whose image is the raster box [x0, x1] x [y0, y1]."""
    p = lambda rx, ry: raster_to_camera(rx, ry, depth, size, fov_y=fov_y)
    return bilinear(p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1))


def cubic_to_quadratic_elevated(q0, q1, q2):
    """Cubic Bezier control points of the quadratic with control points q0, q1, q2."""
    q0, q1, q2 = (np.asarray(q, dtype=np.float64) for q in (q0, q1, q2))
    return np.array([q0, (q0 + 2 * q1) / 3, (2 * q1 + q2) / 3, q2])


def dome_patches():
    """Four patches of a dome over the unit disc, apex (0, 0, 1): row u = 0 of each is collapsed
    to the apex, row 1 lies in the plane z = 1, so the pole's limit normal is exactly +-z."""
    k = 0.5522847498307936
    profile = [(0.0, 1.0), (k, 1.0), (1.0, k), (1.0, 0.0)]          # (radius, height) along u
    arc = np.array([(1.0, 0.0), (1.0, k), (k, 1.0), (0.0, 1.0)])    # quarter circle along v
    out = []
    quarter_turn = np.array([[0.0, -1.0], [1.0, 0.0]])
    for quarter in range(4):
        ring = arc @ np.linalg.matrix_power(quarter_turn, quarter).T     # exact quarter turns
        p = np.empty((4, 4, 3))
        for i, (r, z) in enumerate(profile):
            for j in range(4):
                p[i, j] = (r * ring[j, 0], r * ring[j, 1], z)
        out.append(p)
    return out


def line_patch(a, b, seed):
    """16 control points on the segment a-b at scrambled positions (all points on one line)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    s = np.random.default_rng(seed).permutation(np.linspace(0.0, 1.0, 16)).reshape(4, 4)
    return a + s[..., None] * (b - a)


def curve_patch(points, along_u=True):
    """A zero-area patch: every row (along_u) or column is the cubic curve `points`."""
    q = np.asarray(points, dtype=np.float64)
    return np.repeat(q[:, None], 4, 1) if along_u else np.repeat(q[None, :], 4, 0)


def sheet_through_eye():
    """The parabolic cylinder x = K z^2, z in SHEET_Z along u, y in [-Y, Y] along v: it passes
    through the eye at the origin, where it is tangent to the view axis."""
    z0, z1 = SHEET_Z
    zm = 0.5 * (z0 + z1)
    # The quadratic z -> (K z^2, z) over [z0, z1] has Bezier points (K z0^2, z0), (K z0 z1, zm), (K z1^2, z1).
    q = cubic_to_quadratic_elevated((SHEET_K * z0 * z0, 0.0, z0), (SHEET_K * z0 * z1, 0.0, zm),
                                    (SHEET_K * z1 * z1, 0.0, z1))
    p = np.empty((4, 4, 3))
    for j, y in enumerate(np.linspace(-SHEET_Y, SHEET_Y, 4)):
        p[:, j] = q + [0.0, y, 0.0]
    return p


def grazing_patch(theta_deg):
    """The plane through (0, 0, -D) holding the x axis direction and (0, sin t, -cos t): seen from
    the origin at 90 - t degrees from its normal. a along u (x), b along v (towards -z)."""
    t = math.radians(theta_deg)
    e = np.array([0.0, math.sin(t), -math.cos(t)])
    q = np.array([0.0, 0.0, -GRAZE_D])
    (a0, a1), (b0, b1) = GRAZE_A, GRAZE_B
    at = lambda a, b: q + a * np.array([1.0, 0.0, 0.0]) + b * e
    return bilinear(at(a0, b0), at(a1, b0), at(a0, b1), at(a1, b1))


def pulled_square(toward):
    p = facing_square(6.25, 57.75, 6.25, 57.75, 5.0)
    p[1, 1, 2] += PULL if toward else -PULL
    return p


def sheet_from_profile(profile_xz, y=(-2.0, 2.0)):
    """A sheet whose rows along u are the cubic profile (x, z) and which runs straight along v in y."""
    p = np.empty((4, 4, 3))
    for j, yy in enumerate(np.linspace(y[0], y[1], 4)):
        for i, (x, z) in enumerate(profile_xz):
            p[i, j] = (x, yy, z)
    return p


def cusp_patch():
    """Profile (0,0) (1,1) (0,1) (1,0): x' = (1-2t)^2 and z' ~ (1-2t) vanish together at t = 1/2,
    a cusp; the sheet folds back on itself along the line u = 1/2."""
    net = [(0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.0)]
    return sheet_from_profile([(-2.0 + 4.0 * x, -4.0 - 3.0 * z) for x, z in net])


def loop_patch():
    """Profile (0,0) (1.6,1) (-0.6,1) (1,0): a loop, so the sheet passes through itself."""
    net = [(0.0, 0.0), (1.6, 1.0), (-0.6, 1.0), (1.0, 0.0)]
    return sheet_from_profile([(-2.0 + 4.0 * x, -4.0 - 3.0 * z) for x, z in net])


def wave_patch():
    """A stiff corrugated net over the whole frame: control heights alternate by 3 units."""
    p = facing_square(-4.3, 67.9, -3.7, 68.2, 6.0)
    p[:, :, 2] += np.array([[0.0, 3.0, -3.0, 0.0], [3.0, -3.0, 3.0, -3.0],
                            [-3.0, 3.0, -3.0, 3.0], [0.0, -3.0, 3.0, 0.0]])
    return p


def teapot_patches():
    from patchcl.scene import load_bpt
    return load_bpt(ROOT / "scenes" / "teapot.bpt")


def split_patches(patches, n):
    """Cut each (4, 4, 3) patch into n x n sub-patches (uniform in u and v), float64; sub-patch
    (a, b) of patch k is out[k * n * n + a * n + b]."""
    from patchcl.reference import restriction_matrices
    t = np.arange(n + 1, dtype=np.float64) / n
    S = restriction_matrices(t[:-1], t[1:])                               # (n, 4, 4)
    along_u = np.einsum("api,kijc->kapjc", S, np.asarray(patches, dtype=np.float64), optimize=True)
    out = np.einsum("kapjc,bqj->kabpqc", along_u, S, optimize=True)
    return np.ascontiguousarray(out.reshape(-1, 4, 4, 3))


def camera_basis(camera):
    """World-from-camera rotation (columns right, up, back) of a camera dict (host/camera.py)."""
    eye, look = np.asarray(camera["eye"], float), np.asarray(camera["look_at"], float)
    f = (look - eye) / np.linalg.norm(look - eye)
    r = np.cross(f, np.asarray(camera["up"], float))
    r /= np.linalg.norm(r)
    return np.stack([r, np.cross(r, f), -f], 1)


# --------------------------------------------------------------------------------------------
# The scenes.

def _scene(width, height, camera, objects, lights=None, materials=None):
    return {"image": {"width": width, "height": height},
            "camera": camera,
            "lights": LIGHTS if lights is None else lights,
            "materials": MATERIAL if materials is None else materials,
            "objects": objects}


def _inline(name, patches, material="m"):
    return {"name": name, "material": material, "patches": [np.asarray(p, dtype=np.float64).tolist() for p in patches]}


def _teapot(transform=None):
    obj = {"name": "teapot", "bpt": "../teapot.bpt", "material": "glaze"}
    if transform:
        obj["transform"] = transform
    return obj


GLAZE = {"glaze": {"color": [0.85, 0.55, 0.3], "ka": 1.0, "kd": 0.8, "ks": 0.45,
                   "specular_color": [1, 1, 1], "exponent": 40}}
FRONT = lambda near=0.1, fov=90.0: {"eye": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov_y": fov,
                                    "near": near}


def tag(x):
    """1e6 -> '1e6', 1e-12 -> '1e-12' (file names)."""
    mantissa, exponent = f"{x:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def zoom_look_at():
    p = teapot_patches()[ZOOM_PATCH]
    return evaluate(p, np.float64(ZOOM_UV[0]), np.float64(ZOOM_UV[1])).tolist()


def scenes():
    """{file name: scene dict} of every scene in scenes/extreme/."""
    s = {}
    # 1. Collapsed edges and poles.
    s["pole_lid.json"] = _scene(96, 96, {"eye": [0.4, -0.7, 6.5], "look_at": [0.0, 0.0, 3.15], "up": [0, 1, 0],
                                         "fov_y": 20, "near": 0.1}, [_teapot()], TEAPOT_LIGHTS, GLAZE)
    s["pole_bottom.json"] = _scene(96, 96, {"eye": [0.3, -0.5, -4.0], "look_at": [0.0, 0.0, 0.0], "up": [0, 1, 0],
                                            "fov_y": 30, "near": 0.1}, [_teapot()], TEAPOT_LIGHTS, GLAZE)
    s["pole_dome.json"] = _scene(65, 65, {"eye": [0, 0, 4], "look_at": [0, 0, 1], "up": [0, 1, 0], "fov_y": 40,
                                          "near": 0.1}, [_inline("dome", dome_patches())])
    # 2. Fully degenerate patches.
    s["degenerate_point.json"] = _scene(64, 64, FRONT(), [
        _inline("on_sample", [np.broadcast_to(POINT_ON_SAMPLE, (4, 4, 3))]),
        _inline("off_sample", [np.broadcast_to(POINT_OFF_SAMPLE, (4, 4, 3))])])
    r = lambda rx, ry, d: raster_to_camera(rx, ry, d, 64)
    s["degenerate_line.json"] = _scene(64, 64, FRONT(), [
        _inline("diagonal", [line_patch(r(5.3, 40.2, 4.0), r(58.7, 10.9, 8.0), 1)]),
        _inline("on_row_20", [line_patch(r(10.5, 20.5, 6.0), r(50.5, 20.5, 6.0), 2)]),
        _inline("along_a_ray", [line_patch(r(45.5, 45.5, 3.0), r(45.5, 45.5, 9.0), 3)])])
    curve = [r(6.3, 50.1, 5.0), r(20.0, -10.0, 6.0), r(40.0, 70.0, 4.0), r(57.9, 12.2, 5.5)]
    s["degenerate_curve.json"] = _scene(64, 64, FRONT(), [
        _inline("rows", [curve_patch(curve, along_u=True)]),
        _inline("columns", [curve_patch(np.array(curve) + [0.0, 0.0, -1.0], along_u=False)])])
    # 3. The camera inside, on and around the surface.
    s["camera_inside_teapot.json"] = _scene(96, 96, {"eye": [0.2, 0.3, 1.2], "look_at": [0.5, 1.0, 3.0],
                                                     "up": [0, 0, 1], "fov_y": 100, "near": 0.001},
                                            [_teapot()], TEAPOT_LIGHTS, GLAZE)
    s["patch_through_eye.json"] = _scene(64, 64, FRONT(SHEET_NEAR), [_inline("sheet", [sheet_through_eye()])])
    (z0, z1), x = FLOOR_Z, FLOOR_X
    s["near_plane_straddle.json"] = _scene(64, 64, FRONT(FLOOR_NEAR), [
        _inline("floor", [bilinear((-x, -FLOOR_H, z0), (x, -FLOOR_H, z0), (-x, -FLOOR_H, z1), (x, -FLOOR_H, z1))])])
    behind = facing_square(10.25, 50.75, 8.25, 40.75, 5.0) * [1, 1, -1]       # z = +5: projects on screen if divided
    between = facing_square(10.25, 50.75, 8.25, 40.75, 0.05)                  # depth 0.05 < near 0.1
    bowl = behind.copy()
    bowl[1:3, 1:3, 2] += 3.0
    s["behind_camera.json"] = _scene(64, 64, FRONT(), [_inline("behind", [behind]), _inline("before_near", [between]),
                                                        _inline("curved_behind", [bowl])])
    # 4. Far from the origin: teapot and camera translated together.
    for t in FAR_OFFSETS:
        off = np.full(3, t)
        cam = dict(TEAPOT_CAMERA, eye=(np.array(TEAPOT_CAMERA["eye"]) + off).tolist(),
                   look_at=(np.array(TEAPOT_CAMERA["look_at"]) + off).tolist())
        s[f"far_{tag(t)}.json"] = _scene(128, 128, cam, [_teapot({"translate": off.tolist()})],
                                                          TEAPOT_LIGHTS, GLAZE)
    # 5. Scale: teapot and camera scaled together; a near/far ratio of 1e-5 : 1e7.
    for k in SCALES:
        cam = dict(TEAPOT_CAMERA, eye=(np.array(TEAPOT_CAMERA["eye"]) * k).tolist(),
                   look_at=(np.array(TEAPOT_CAMERA["look_at"]) * k).tolist(), near=TEAPOT_CAMERA["near"] * k)
        s[f"scale_{tag(k)}.json"] = _scene(
            128, 128, cam, [_teapot({"scale": k})], TEAPOT_LIGHTS, GLAZE)
    cam = dict(TEAPOT_CAMERA, near=NEAR_TINY)
    basis, eye = camera_basis(cam), np.array(cam["eye"], dtype=np.float64)
    world = lambda p: (np.asarray(p).reshape(-1, 3) @ basis.T + eye).reshape(np.shape(p))
    front = world(facing_square(*FRONT_BOX, FRONT_DEPTH, size=128, fov_y=35))
    back = world(facing_square(-20.0, 148.0, -20.0, 148.0, BACK_DEPTH, size=128, fov_y=35))
    s["near_far_ratio.json"] = _scene(128, 128, cam, [_inline("front", [front]), _teapot(), _inline("backdrop", [back])],
                                      TEAPOT_LIGHTS, dict(GLAZE, **MATERIAL))
    # 6. Grazing views.
    s["grazing_edge_on.json"] = _scene(65, 65, FRONT(), [_inline("edge_on", [grazing_patch(0.0)])])
    s["grazing_89_9.json"] = _scene(256, 128, FRONT(0.1, 20.0), [_inline("sliver", [grazing_patch(GRAZE_DEG)])])
    # 7. Stiff control nets.
    s["stiff_pulled_away.json"] = _scene(64, 64, FRONT(), [_inline("pulled", [pulled_square(False)])])
    s["stiff_pulled_toward.json"] = _scene(64, 64, FRONT(), [_inline("pulled", [pulled_square(True)])])
    s["stiff_cusp.json"] = _scene(64, 64, FRONT(), [_inline("cusp", [cusp_patch()])])
    s["stiff_loop.json"] = _scene(64, 64, FRONT(), [_inline("loop", [loop_patch()])])
    s["stiff_depth_limit.json"] = _scene(64, 64, FRONT(), [_inline("wave", [wave_patch()])])
    # 8. Zooms below float32's parameter resolution (the 8192x8192 case renders scenes/teapot.json).
    for fov in ZOOM_FOVS:
        cam = dict(TEAPOT_CAMERA, look_at=zoom_look_at(), fov_y=fov)
        s[f"zoom_fov_{tag(fov)}.json"] = _scene(32, 32, cam, [_teapot()], TEAPOT_LIGHTS, GLAZE)
    # 9. Counts (10^5 and 10^6 patches are split from the teapot at test time).
    s["empty.json"] = _scene(16, 8, FRONT(), [])
    s["one_patch_1e8.json"] = _scene(BIG_SIZE, BIG_SIZE, FRONT(),
                                     [_inline("wall", [facing_square(-8.0, 72.0, -8.0, 72.0, 5.0)])])
    # 10. Invalid requests that pass the scene validator's per-value checks.
    s["absurd_image.json"] = dict(_scene(10**6, 10**6, TEAPOT_CAMERA, [_teapot()], TEAPOT_LIGHTS, GLAZE))
    s["overflow_transform.json"] = _scene(64, 64, TEAPOT_CAMERA, [_teapot({"scale": 1e308})], TEAPOT_LIGHTS, GLAZE)
    s["overflow_camera.json"] = _scene(64, 64, {"eye": [-1e308, 0, 0], "look_at": [1e308, 0, 0], "up": [0, 0, 1]},
                                       [_teapot()], TEAPOT_LIGHTS, GLAZE)
    return s


# --------------------------------------------------------------------------------------------
# Writing: one JSON value per line down to lists of numbers, which stay on one line.

def _flat(v):
    return isinstance(v, list) and all(isinstance(x, (int, float)) for x in v)


def dumps(value, indent=0):
    pad = " " * indent
    if isinstance(value, dict):
        items = [f'{pad}  {json.dumps(k)}: {dumps(v, indent + 2).lstrip()}' for k, v in value.items()]
        return pad + "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list) and value and not _flat(value) and not all(_flat(x) for x in value):
        return pad + "[\n" + ",\n".join(dumps(v, indent + 2) for v in value) + "\n" + pad + "]"
    return pad + json.dumps(value, allow_nan=False)


def _same(a, b, rtol=1e-12):
    """Equal structure, keys and strings, numbers equal to float64 rounding (numpy builds differ in
    the last bits of matrix products)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y, rtol) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool):
        return a == b or abs(a - b) <= rtol * max(abs(a), abs(b))
    return a == b


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the files instead of writing them")
    ap.add_argument("--out", type=Path, default=OUT, help="folder to write (default: scenes/extreme)")
    args = ap.parse_args(argv)
    differ = []
    args.out.mkdir(parents=True, exist_ok=True)
    for name, scene in scenes().items():
        text = dumps(scene) + "\n"
        path = args.out / name
        if args.check:
            if not path.exists() or not _same(json.loads(path.read_text(encoding="utf-8")), scene):
                differ.append(name)
        else:
            path.write_text(text, encoding="utf-8")
    if args.check:
        for name in differ:
            print(f"make_extreme: {args.out / name} is out of date", file=sys.stderr)
        return 1 if differ else 0
    print(f"wrote {len(scenes())} scenes to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
