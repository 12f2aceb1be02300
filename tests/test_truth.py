"""patchcl.truth (exact float64 ray casting) against closed-form answers, independent of the renderer.

The rays are rebuilt here from the conventions (docs/architecture.md) (not from patchcl.camera): the ray through
raster (sx, sy) is eye + Z d with d = forward + (sx - W/2)/f right - (sy - H/2)/f up, so that the
parameter Z is the depth. Surfaces: planes (bilinear patches with coplanar corners) and the
paraboloid z = x^2 + y^2 over a bilinear (x, y) map, which a bicubic patch holds exactly (degree
(2, 2)); its control points come from interpolation, so they are exact to rounding (~1e-16).

Tolerances, and why:
- depth: relative 1e-10 (Newton residual ~1e-13 px; the closed forms' own rounding); rays within
  1e-9 .. 1e-6 px of a contour: relative 1e-6 (the root is ill-conditioned there: the two roots
  merge, the residual moves it ~1/sqrt(distance));
- (u, v): absolute 1e-9; normals: absolute 1e-9 (1e-7 on rays within 1e-6 px of a pole's image,
  where the normal turns fast with u); colour: absolute 1e-9;
- coverage on image grids: exactly equal on every ray whose closed-form answer (hit or miss, and
  which root) is the same at +-1e-6 px in x and y, and whose hit is not within 1e-9 (relative) of
  the near plane; on rays placed 1e-9 .. 0.3 px from a contour: exactly equal on both sides;
- teapot against reference.subdivide (a sanity check): the subdivision's conservative leaf bounds
  cover every truly covered pixel, so the truth has no pixel of its own, and each pixel only the
  reference covers lies on the truth's coverage boundary (at most 12% of the covered pixels at
  40 x 40, where most covered pixels are near a silhouette).
"""
import numpy as np
import pytest

import patchcl
from patchcl import reference, truth
from conftest import flat_patch, make_scene

BASE = np.array([0.5, 0.6, 0.7])   # conftest's material; lights: ambient 0.25 + distant (0, 0, 1)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rays(scene, width, height, sx, sy):
    c = scene.camera
    eye = np.asarray(c.eye, dtype=np.float64)
    fwd = _unit(np.asarray(c.look_at, dtype=np.float64) - eye)
    right = _unit(np.cross(fwd, _unit(np.asarray(c.up, dtype=np.float64))))
    up = np.cross(right, fwd)
    f = (height / 2) / np.tan(np.radians(c.fov_y) / 2)
    x, y = (np.asarray(sx) - width / 2) / f, (np.asarray(sy) - height / 2) / f
    d = fwd + x[..., None] * right - y[..., None] * up
    return eye, d


def _grid(width, height, n=1):
    """Sample positions of width x height pixels with n x n samples, in the raster of the n-times
    larger image: sample (a, b) of pixel (i, j) at n (i + (a + 0.5) / n, j + (b + 0.5) / n)."""
    i, a = np.arange(width)[:, None], np.arange(n)[None, :]
    x = (n * (i + (a + 0.5) / n)).ravel()
    j, b = np.arange(height)[:, None], np.arange(n)[None, :]
    y = (n * (j + (b + 0.5) / n)).ravel()
    return np.meshgrid(x, y)


def _colour(n, d):
    """Two-sided ambient 0.25 + distant light (0, 0, 1) on conftest's material."""
    ns = np.where(((n * -d).sum(-1) < 0)[..., None], -n, n)
    return BASE * (0.25 + np.maximum(ns[..., 2], 0.0))[..., None]


def _fit(func):
    """Bicubic control points (4, 4, 3) of the surface func(u, v) (a polynomial of degree <= 3 in
    each), by interpolation on the 4 x 4 grid of parameters 0, 1/3, 2/3, 1."""
    t = np.linspace(0.0, 1.0, 4)
    s = 1 - t
    M = np.stack([s**3, 3 * t * s * s, 3 * t * t * s, t**3], -1)   # M[a, k] = B_k(t_a)
    vals = func(t[:, None], t[None, :])                               # (4, 4, 3)
    Mi = np.linalg.inv(M)
    return np.einsum("ia,abc,jb->ijc", Mi, vals, Mi)


def _paraboloid(c00, c30, c03, c33):
    """Patch of z = x^2 + y^2 over the bilinear (x, y) map of the four 2D corners."""
    c00, c30, c03, c33 = (np.asarray(c, dtype=np.float64) for c in (c00, c30, c03, c33))

    def P(u, v):
        xy = ((1 - u) * (1 - v))[..., None] * c00 + (u * (1 - v))[..., None] * c30 \
            + ((1 - u) * v)[..., None] * c03 + (u * v)[..., None] * c33
        return np.concatenate([xy, (xy**2).sum(-1, keepdims=True)], -1)
    return _fit(P)


def _paraboloid_hits(eye, d, near, inside):
    """Nearest root Z > near of |eye + Z d|_xy^2 = (eye + Z d)_z whose (x, y) satisfies inside:
    (Z, root index 0/1/-1 (miss), point)."""
    A = d[..., 0]**2 + d[..., 1]**2
    B = 2 * (eye[0] * d[..., 0] + eye[1] * d[..., 1]) - d[..., 2]
    C = eye[0]**2 + eye[1]**2 - eye[2]
    disc = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(disc, 0))
    q = -0.5 * (B + np.copysign(sq, B))                 # stable roots q / A and C / q
    with np.errstate(all="ignore"):
        r = np.sort(np.stack([q / A, C / q], -1), -1)
    Z, which = np.full(A.shape, np.inf), np.full(A.shape, -1)
    for k in (1, 0):
        p = eye + r[..., k, None] * d
        ok = (disc >= 0) & (r[..., k] > near) & inside(p[..., 0], p[..., 1])
        Z, which = np.where(ok, r[..., k], Z), np.where(ok, k, which)
    return Z, which, eye + np.where(np.isfinite(Z), Z, 0)[..., None] * d


def _stable(answer, sx, sy, eps=1e-6):
    """Rays whose closed-form answer does not change within eps pixels."""
    base = answer(sx, sy)
    ok = np.ones(np.shape(sx), dtype=bool)
    for dx, dy in ((eps, 0), (-eps, 0), (0, eps), (0, -eps)):
        ok &= answer(sx + dx, sy + dy) == base
    return ok


# ------------------------------------------------------------------------------------ planes

def _plane_case():
    """A tilted plane quad (not a parallelogram) under a generic camera."""
    p0 = np.array([0.3, -0.2, -0.4])
    e1 = _unit(np.array([1.0, 0.2, 0.3]))
    n = _unit(np.cross(e1, np.array([0.1, 1.0, 0.5])))
    e2 = np.cross(n, e1)
    q = np.array([[-1.0, -1.1], [1.2, -0.8], [-0.9, 1.0], [1.3, 1.4]])   # c00, c30, c03, c33
    corners = [p0 + a * e1 + b * e2 for a, b in q]
    return flat_patch(corners), p0, e1, e2, q


def _invert_bilinear(q, w):
    """(u, v) with bilinear map of corners q (c00, c30, c03, c33) equal to w (..., 2)."""
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    A, B, C, D = q[0], q[1] - q[0], q[2] - q[0], q[3] - q[1] - q[2] + q[0]
    E = w - A
    a2, a1, a0 = -cross(C, D), cross(E, D) - cross(C, B), cross(E, B)
    disc = np.sqrt(np.maximum(a1 * a1 - 4 * a2 * a0, 0))
    qq = -0.5 * (a1 + np.copysign(disc, a1))
    sols = []
    for v in (qq / a2, a0 / qq):                 # the two roots; keep the one nearer [0, 1]^2
        den = B + D * v[..., None]
        u = ((E - C * v[..., None]) * den).sum(-1) / (den * den).sum(-1)
        sols.append((u, v, np.maximum(np.abs(u - 0.5), np.abs(v - 0.5))))
    (u0, v0, e0), (u1, v1, e1) = sols
    return np.where(e0 <= e1, u0, u1), np.where(e0 <= e1, v0, v1)


@pytest.mark.parametrize("n", [1, 2])
def test_flat_patch_depth_uv_coverage_normal_colour(n):
    patch, p0, e1, e2, q = _plane_case()
    size = 40 if n == 1 else 20
    scene = make_scene([patch], width=size, height=size, eye=(0.4, -1.3, 2.8), look_at=(0.2, 0, -0.3),
                       up=(0, 1, 0.3), fov_y=60.0)
    t = truth.cast(scene, size, size, samples_per_axis=n)
    W = H = size * n
    assert t.hit.shape == (H, W) and t.uv.shape == (H, W, 2) and t.normal.shape == (H, W, 3)
    sx, sy = _grid(size, size, n)
    eye, d = _rays(scene, W, H, sx, sy)
    pn = np.cross(e1, e2)

    def answer(sx, sy):
        eye, d = _rays(scene, W, H, sx, sy)
        Z = ((p0 - eye) @ pn) / (d @ pn)
        p = eye + Z[..., None] * d
        u, v = _invert_bilinear(q, np.stack([(p - p0) @ e1, (p - p0) @ e2], -1))
        inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1) & (Z > scene.camera.near)
        return inside, Z, u, v

    want, Z, u, v = answer(sx, sy)
    stable = _stable(lambda a, b: answer(a, b)[0], sx, sy)
    assert want.sum() > 200 and (~want).sum() > 200 and stable.mean() > 0.95
    assert np.array_equal(t.hit[stable], want[stable])
    np.testing.assert_allclose(t.z[want], Z[want], rtol=1e-10)
    assert np.all(np.isinf(t.z[~t.hit])) and np.all(t.patch[~t.hit] == -1) and np.all(t.patch[t.hit] == 0)
    np.testing.assert_allclose(t.uv[want], np.stack([u, v], -1)[want], atol=1e-9)
    # dP/du x dP/dv of the bilinear map in the plane: its 2D Jacobian's sign times the plane normal
    B, C, D = q[1] - q[0], q[2] - q[0], q[3] - q[1] - q[2] + q[0]
    pu, pv = B + D * v[..., None], C + D * u[..., None]
    sign = np.sign(pu[..., 0] * pv[..., 1] - pu[..., 1] * pv[..., 0])
    normal = sign[..., None] * pn
    np.testing.assert_allclose(t.normal[want], normal[want], atol=1e-9)
    np.testing.assert_allclose(t.color[want], _colour(normal, d)[want], atol=1e-9)
    assert np.all(t.normal[~t.hit] == 0) and np.all(t.uv[~t.hit] == 0) and np.all(t.color[~t.hit] == 0)


def test_plane_reaching_behind_the_camera_and_clipped_at_near():
    """A large floor passing under the eye: most control points are behind it, the near plane cuts
    the floor, and the horizon crosses the image."""
    s = 12.0
    floor = flat_patch([(-s, -s, 0), (s, -s, 0), (-s, s, 0), (s, s, 0)])
    scene = make_scene([floor], width=48, height=48, eye=(0.5, -0.3, 1.0), look_at=(3, 1, 0.6),
                       up=(0, 0, 1), fov_y=100.0, near=0.8)
    view = patchcl.camera.make_view(scene.camera, 48, 48)
    W = truth.raster_control_points(scene.patches, view)[..., 2]
    assert (W < 0).any() and (W > view.near).any()
    t = truth.cast(scene)

    def answer(sx, sy):
        eye, d = _rays(scene, 48, 48, sx, sy)
        with np.errstate(all="ignore"):
            Z = -eye[2] / d[..., 2]
        p = eye + Z[..., None] * d
        hit = (Z > scene.camera.near) & (np.abs(p[..., 0]) <= s) & (np.abs(p[..., 1]) <= s)
        return hit, np.where(hit, Z, np.inf)

    sx, sy = _grid(48, 48)
    want, Z = answer(sx, sy)
    stable = _stable(lambda a, b: answer(a, b)[0], sx, sy) & ~np.isclose(Z, scene.camera.near, rtol=1e-9)
    assert want.sum() > 300 and (~want).sum() > 300 and (Z[want] < 2).any()   # some hits near the near plane
    assert np.array_equal(t.hit[stable], want[stable])
    np.testing.assert_allclose(t.z[want & stable], Z[want & stable], rtol=1e-10)
    np.testing.assert_allclose(t.normal[want], np.broadcast_to([0, 0, 1.0], (want.sum(), 3)), atol=1e-9)


def test_patch_entirely_behind_the_camera_is_not_seen():
    back = flat_patch([(-1, -1, 2), (1, -1, 2), (-1, 1, 2), (1, 1, 2)])   # camera at 0 looks down -z
    t = truth.cast(make_scene([back], width=16, height=16))
    assert not t.hit.any() and np.all(np.isinf(t.z)) and np.all(t.patch == -1)


# ------------------------------------------------------------------------------------ paraboloid

SQUARE = [(-1, -1), (1, -1), (-1, 1), (1, 1)]
in_square = lambda x, y: (np.abs(x) <= 1) & (np.abs(y) <= 1)


def _paraboloid_scene(corners, size, **camera):
    return make_scene([_paraboloid(*corners)], width=size, height=size, **camera)


def _check_paraboloid(scene, size, inside, uv_of, rtol=1e-10):
    t = truth.cast(scene)
    sx, sy = _grid(size, size)
    near = scene.camera.near

    def answer(sx, sy):
        eye, d = _rays(scene, size, size, sx, sy)
        return _paraboloid_hits(eye, d, near, inside)

    Z, which, p = answer(sx, sy)
    want = which >= 0
    stable = _stable(lambda a, b: answer(a, b)[1], sx, sy) & ~np.isclose(Z, near, rtol=1e-9)
    assert np.array_equal(t.hit[stable], want[stable])
    both = t.hit & want & stable
    np.testing.assert_allclose(t.z[both], Z[both], rtol=rtol)
    np.testing.assert_allclose(t.uv[both], uv_of(p[both]), atol=1e-9)
    normal = _unit(np.stack([-2 * p[..., 0], -2 * p[..., 1], np.ones_like(Z)], -1))
    return t, want, stable, normal


def test_paraboloid_seen_at_an_angle():
    """A bowl seen from outside and above: its outline is partly a contour (a silhouette inside
    the patch, where the ray grazes the surface) and partly the patch's rim; the bowl's inside
    and outside are both visible."""
    scene = _paraboloid_scene(SQUARE, 64, eye=(2.6, -2.2, 2.0), look_at=(0, 0, 0.7), up=(0, 0, 1), fov_y=55.0)
    t, want, stable, normal = _check_paraboloid(scene, 64, in_square, lambda p: (p[:, :2] + 1) / 2)
    assert want.sum() > 500 and (~want).sum() > 500 and stable.mean() > 0.97
    # u along x, v along y: dP/du x dP/dv = 4 (-2x, -2y, 1) up to the positive factor
    both = t.hit & want & stable
    np.testing.assert_allclose(t.normal[both], normal[both], atol=1e-9)


def test_paraboloid_from_inside_the_bowl_with_control_points_behind_the_eye():
    scene = _paraboloid_scene(SQUARE, 48, eye=(0.2, -0.3, 1.4), look_at=(1.0, 0.6, 0.9), up=(0, 0, 1),
                              fov_y=100.0, near=0.05)
    view = patchcl.camera.make_view(scene.camera, 48, 48)
    W = truth.raster_control_points(scene.patches, view)[..., 2]
    assert (W < 0).any() and (W > view.near).any()
    lo, hi = scene.patches.reshape(-1, 3).min(0), scene.patches.reshape(-1, 3).max(0)
    assert np.all((lo < scene.camera.eye) & (scene.camera.eye < hi))      # eye inside the bounding box
    t, want, stable, normal = _check_paraboloid(scene, 48, in_square, lambda p: (p[:, :2] + 1) / 2)
    assert want.sum() > 500 and stable.mean() > 0.97


def _contour_rays(scene, size, rows, deltas):
    """Raster points at distances deltas (px, along x) from the analytic contour of the
    paraboloid on the given rows, on its hit side (+1) and miss side (-1): (sx, sy, side, group,
    delta), group numbering the (row, contour crossing) the point belongs to."""
    eye, d0 = _rays(scene, size, size, 0.0, rows)
    _, d1 = _rays(scene, size, size, 1.0, rows)
    a = d1 - d0                                      # d(sx) = d0 + sx a
    # disc(sx) = B^2 - 4 A C with A, B as in _paraboloid_hits: a quadratic in sx
    C = eye[0]**2 + eye[1]**2 - eye[2]
    A2, A1, A0 = a[:, 0]**2 + a[:, 1]**2, 2 * (d0[:, 0] * a[:, 0] + d0[:, 1] * a[:, 1]), d0[:, 0]**2 + d0[:, 1]**2
    B1, B0 = 2 * (eye[0] * a[:, 0] + eye[1] * a[:, 1]) - a[:, 2], 2 * (eye[0] * d0[:, 0] + eye[1] * d0[:, 1]) - d0[:, 2]
    k2, k1, k0 = B1 * B1 - 4 * A2 * C, 2 * B1 * B0 - 4 * A1 * C, B0 * B0 - 4 * A0 * C
    root = np.sqrt(np.maximum(k1 * k1 - 4 * k2 * k0, 0))
    out = []
    for branch, x in enumerate(((-k1 - root) / (2 * k2), (-k1 + root) / (2 * k2))):
        with np.errstate(all="ignore"):          # rows without a contour give NaN, dropped below
            for _ in range(3):                   # Newton on disc(sx): the contour to rounding level
                x = x - (k2 * x * x + k1 * x + k0) / (2 * k2 * x + k1)
        inward = np.sign(2 * k2 * x + k1)        # disc > 0 (two roots) towards +inward
        group = branch * len(rows) + np.arange(len(rows))
        for dl in deltas:
            for side in (1, -1):
                out.append((x + side * inward * dl, rows, np.full(len(rows), side), group, np.full(len(rows), dl)))
    return tuple(np.concatenate(v) for v in zip(*out))


def test_grazing_rays_at_the_contour_lose_no_hit():
    size = 64
    scene = _paraboloid_scene(SQUARE, size, eye=(2.6, -2.2, 2.0), look_at=(0, 0, 0.7), up=(0, 0, 1), fov_y=55.0)
    rows = np.linspace(20.3, 44.7, 9)
    sx, sy, side, group, delta = _contour_rays(scene, size, rows, [1e-9, 1e-8, 1e-6, 1e-4, 1e-2, 0.3])
    eye, d = _rays(scene, size, size, sx, sy)
    inner = lambda x, y: (np.abs(x) < 0.98) & (np.abs(y) < 0.98)
    Z, which, p = _paraboloid_hits(eye, d, scene.camera.near, inner)
    # keep the contours whose tangent points lie well inside the patch (not at its rim); the
    # miss side has no root at all (disc < 0)
    good = np.isfinite(sx) & (np.isfinite(Z) | (side < 0))
    keep = np.isin(group, [g for g in np.unique(group) if good[group == g].all()])
    assert keep.sum() >= 60
    r = truth.cast_points(scene, size, size, sx[keep], sy[keep])
    s = side[keep]
    Zk = _paraboloid_hits(eye, d[keep], scene.camera.near, in_square)[0]   # any root may be nearer
    assert np.all(r["hit"][s > 0]), "lost a grazing hit"
    assert not np.any(r["hit"][s < 0]), "a ray that misses the contour by >= 1e-9 px hit"
    np.testing.assert_allclose(r["z"][s > 0], Zk[s > 0], rtol=1e-6)
    far = (s > 0) & (delta[keep] >= 1e-4)
    np.testing.assert_allclose(r["z"][far], Zk[far], rtol=1e-10)


# ------------------------------------------------------------------------------------ degenerate

def test_collapsed_edge_pole_of_a_curved_fan():
    """The paraboloid over a triangle, as a patch whose u = 0 edge collapses to the apex (row 0 of
    the control net: 4 equal points); rays all around the pole's image and a whole image."""
    apex, b, c = np.array([0.1, -0.2]), np.array([1.0, -0.9]), np.array([0.6, 1.1])
    patch = _paraboloid(apex, b, apex, c)
    apex3 = np.array([*apex, apex @ apex])
    patch[0] = apex3
    assert np.all(patch[0] == patch[0, 0])
    scene = make_scene([patch], width=48, height=48, eye=(2.0, -1.8, 2.5), look_at=(0.5, 0, 0.4),
                       up=(0, 0, 1), fov_y=36.0)
    cross = lambda p, q: p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    B, C = b - apex, c - apex

    def inside(x, y):
        w = np.stack([x, y], -1) - apex
        return (cross(B, w) * cross(B, C) >= 0) & (cross(w, C) * cross(B, C) >= 0) \
            & (cross(C - B, w - B) * cross(C - B, -B) >= 0)

    def uv_of(p):
        w = p[:, :2] - apex
        v = cross(w, B) / (cross(w, B) - cross(w, C))
        e = (1 - v)[:, None] * B + v[:, None] * C
        return np.stack([(w * e).sum(-1) / (e * e).sum(-1), v], -1)

    t, want, stable, normal = _check_paraboloid(scene, 48, inside, uv_of)
    assert want.sum() > 150 and stable.mean() > 0.95
    both = t.hit & want & stable
    sign = np.sign(cross(B, C))       # dP/du x dP/dv = u cross(B, C) (-2x, -2y, 1) with u >= 0
    np.testing.assert_allclose(t.normal[both], sign * normal[both], atol=1e-9)
    # rays on circles of radius 1e-6 .. 1e-1 px around the apex's image
    view = patchcl.camera.make_view(scene.camera, 48, 48)
    X, Y, W = view.raster_from_world @ np.r_[apex3, 1.0]
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rad = np.array([1e-6, 1e-4, 1e-2, 1e-1])[:, None]
    sx, sy = (X / W + rad * np.cos(ang)).ravel(), (Y / W + rad * np.sin(ang)).ravel()
    eye, d = _rays(scene, 48, 48, sx, sy)
    Z, which, p = _paraboloid_hits(eye, d, scene.camera.near, inside)
    r = truth.cast_points(scene, 48, 48, sx, sy)
    want = which >= 0
    assert want.sum() > 10 and (~want).sum() > 10
    assert np.array_equal(r["hit"], want)
    np.testing.assert_allclose(r["z"][want], Z[want], rtol=1e-10)
    np.testing.assert_allclose(r["normal"][want], (sign * _unit(np.stack([-2 * p[:, 0], -2 * p[:, 1],
                                                                           np.ones(len(p))], -1)))[want], atol=1e-7)


def test_collapsed_edge_of_a_flat_triangle():
    apex, b, c = np.array([-0.8, -0.6, -2.0]), np.array([0.9, -0.4, -2.6]), np.array([0.1, 0.9, -1.7])
    patch = flat_patch([apex, b, apex, c])
    assert np.all(patch[0] == patch[0, 0])
    scene = make_scene([patch], width=40, height=40, fov_y=60.0)
    t = truth.cast(scene)
    n = _unit(np.cross(b - apex, c - apex))        # u (b - apex + v (c - b)) x (c - b) direction
    sx, sy = _grid(40, 40)

    def answer(sx, sy):
        eye, d = _rays(scene, 40, 40, sx, sy)
        Z = ((apex - eye) @ n) / (d @ n)
        p = eye + Z[..., None] * d
        # barycentric: p = apex + s (b - apex) + r (c - apex), inside when s, r >= 0, s + r <= 1
        M = np.stack([b - apex, c - apex, n], -1)
        s, r, _ = np.moveaxis(np.linalg.solve(M, (p - apex)[..., None])[..., 0], -1, 0)
        return (s >= 0) & (r >= 0) & (s + r <= 1) & (Z > 0.1), Z

    want, Z = answer(sx, sy)
    stable = _stable(lambda a, b_: answer(a, b_)[0], sx, sy)
    assert want.sum() > 100
    assert np.array_equal(t.hit[stable], want[stable])
    np.testing.assert_allclose(t.z[want], Z[want], rtol=1e-10)
    np.testing.assert_allclose(t.normal[want], np.broadcast_to(n, (want.sum(), 3)), atol=1e-9)


# ------------------------------------------------------------------------------------ teapot, API

def test_teapot_against_subdivision_reference(teapot):
    size = 40
    t = truth.cast(teapot, size, size)
    ref = reference.subdivide(teapot, size, size)
    covered = ref.covered
    assert not np.any(t.hit & ~covered)          # conservative leaf bounds miss no true hit
    only_ref = covered & ~t.hit
    pad = np.pad(t.hit, 1)
    nbr_hit = np.zeros_like(t.hit)
    for dj in (0, 1, 2):
        for di in (0, 1, 2):
            nbr_hit |= pad[dj:dj + size, di:di + size]
    assert np.all(nbr_hit[only_ref]), "a reference-only pixel away from the truth's silhouette"
    assert only_ref.sum() <= 0.12 * covered.sum()
    same = t.hit & (ref.patch == t.patch)
    assert same.sum() > 0.8 * t.hit.sum()
    # the reference's depth is a leaf's centre depth: within a leaf (about a pixel) of the truth
    assert np.median(np.abs(ref.depth[same] / t.z[same] - 1)) < 1e-2
    assert np.all(np.abs(np.linalg.norm(t.normal[t.hit], axis=-1) - 1) < 1e-12)
    assert t.seconds > 0


def test_progress_and_estimate(capsys):
    patch, *_ = _plane_case()
    scene = make_scene([patch], width=16, height=16, eye=(0.4, -1.3, 2.8), look_at=(0.2, 0, -0.3))
    t = truth.cast(scene, progress=True)
    err = capsys.readouterr().err
    assert "patchcl: truth" in err and "100.0%" in err
    assert t.hit.any()
    est = truth.estimate_seconds(scene, 16, 16)
    assert np.isfinite(est) and est > 0
