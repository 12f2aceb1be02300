"""The catalogue of stiff and extreme cases (issue "Numerical stability on stiff and extreme cases").

One scene per case in scenes/extreme/, written by tools/make_extreme.py (deterministic; the test
`test_scene_files_are_up_to_date` checks that the files are what it writes); 10^5 and 10^6 patches
are cut from the teapot at test time. Each render test runs in two modes (the `mode` fixture):
"default" (RenderOptions' defaults; when written: 8-sample leaves with Newton refinement at each
sample) and "catmull" (leaf_size 1, no refinement: Catmull's own test, the leaf's centre written).
Every render is checked by `_check_frame`: it finishes before a deadline, colour and normal are
finite everywhere, depth is finite where a surface was hit and +inf elsewhere (patch -1, uv 0,
normal 0 there), the worklist peak stays inside the budget, and the measured sample-to-surface
error stays inside the bound the settings guarantee.

Accuracy, where a reference is defined:
- against host/reference.py (the same algorithm in float64), `_check_reference`: coverage identical
  except boundary ties (a sample within float32 rounding of a decision; at most 0.2% of the covered
  pixels plus 2, each next to a silhouette); depth p99 relative 1e-6 for Catmull's leaves (float32
  rounding of the leaf's centre), 2e-5 with refinement (float32 Newton on the leaf's float32 net:
  the sample's position in the leaf is found to ~1e-5 pixel, and at grazing angles the depth
  changes by up to 1 relative per pixel);
- against analytic answers (flat patches, planes, the parabolic sheet, Newton inversion in float64)
  and the exact ray cast `patchcl.truth.cast` (`test_against_truth`): coverage mismatches only on the boundary of the true set; depth
  within `_slack` of the true depth: 2 pixels' change of it for Catmull's leaves (a leaf's bound
  holds one sample, so inside the frame it is under 2 pixels wide, and its centre's depth is
  written), 0.01 pixel's change with refinement; plus the relative float32 term above. The frame's
  outermost pixels are exempt from depth checks (a leaf there may reach far outside the frame).

Sizes are small (64..128 pixels) so that the default (not slow) catalogue runs in under a minute on
a 2-core machine; `-m slow` adds the 8192x8192 render, 10^6 patches, a 10^8-sample patch, and the
ray-cast comparisons that take more than a few seconds.
"""
import contextlib
import dataclasses
import importlib.util
import json
import math
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import patchcl
from patchcl import truth
from patchcl import reference
from conftest import ROOT, TEAPOT, boundary as _boundary

EXTREME = ROOT / "scenes" / "extreme"
DEADLINE_S = 60.0          # a render that runs longer than this has hung (the slowest case here takes 2 s)
TIE_FRACTION = 0.002       # coverage ties allowed against the float64 reference, of the covered pixels
DEPTH_P99 = 1e-6           # relative depth against the reference: float32 rounding


def _tool():
    spec = importlib.util.spec_from_file_location("make_extreme", ROOT / "tools" / "make_extreme.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


mx = _tool()


def _load(name):
    return patchcl.load_scene(EXTREME / name)


MODES = {"default": {}, "catmull": {"leaf_size": 1.0, "refine": False}}


@pytest.fixture(params=list(MODES))
def mode(request):
    return request.param


def _refined(r):
    return bool(r.stats.defines.get("REFINE", False))


def _slack(r):
    """(pixels' change of the true depth, relative) allowed against analytic and exact depths."""
    return (0.01, 2e-5) if _refined(r) else (2.0, 1e-6)


class _Deadline(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds):
    """Raise _Deadline in this thread after `seconds` (the subdivision returns to Python per chunk,
    so a runaway render is caught there)."""
    def fire(signum, frame):
        raise _Deadline(f"render still running after {seconds} s")
    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _render(scene, mode="default", deadline=DEADLINE_S, **kw):
    """(result, render warnings) of a render in `mode` with normal and uv AOVs, checked by _check_frame."""
    kw = {**MODES[mode], **kw}
    kw.setdefault("aovs", ("normal", "uv"))
    with warnings.catch_warnings(record=True) as caught, _deadline(deadline):
        warnings.simplefilter("always")
        r = patchcl.render(scene, patchcl.RenderOptions(**kw))
    _check_frame(r)
    return r, [w for w in caught if issubclass(w.category, patchcl.RenderWarning)]


def _check_frame(r):
    """The checks every render of the catalogue passes (see the module docstring)."""
    hit = r.alpha == 1
    assert np.all((r.alpha == 0) | hit)
    assert np.isfinite(r.color).all(), "non-finite colour"
    assert np.isfinite(r.z[hit]).all() and np.all(r.z[hit] > 0), "non-finite or non-positive depth on a hit"
    assert np.all(r.z[~hit] == np.inf), "background depth is not +inf"
    if r.normal is not None:
        assert np.isfinite(r.normal).all(), "non-finite normal"
        assert np.allclose(np.linalg.norm(r.normal[hit], axis=-1), 1.0, atol=1e-5)
        assert np.all(r.normal[~hit] == 0)
    if r.uv is not None:
        assert np.isfinite(r.uv).all()
        assert np.all(r.patch[~hit] == -1) and np.all(r.patch[hit] >= 0)
        assert np.all((r.uv[hit] >= 0) & (r.uv[hit] <= 1))
    assert r.stats.peak_worklist_bytes <= r.stats.budget_bytes
    assert r.stats.counts["overflow"] == 0
    if _refined(r):   # Catmull's leaves: test_catmull_error_bound
        assert r.stats.max_error_px <= r.stats.error_bound_px


def _neighbour_spread(a, valid):
    """Largest |a(neighbour) - a| over the 3x3 neighbours where `valid` (0 where none)."""
    h, w = a.shape[:2]
    pa = np.pad(np.where(valid[(...,) + (None,) * (a.ndim - 2)], a, np.nan), [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2),
                constant_values=np.nan)
    spread = np.zeros((h, w))
    with np.errstate(invalid="ignore"):
        for dj in range(3):
            for di in range(3):
                d = np.abs(pa[dj:dj + h, di:di + w] - a)
                if d.ndim > 2:
                    d = d.max(-1)
                spread = np.fmax(spread, np.where(np.isnan(d), 0.0, d))
    return spread


def _angle_spread(n, valid):
    """Largest angle (rad) between a unit normal and its 3x3 neighbours' where `valid`."""
    h, w = valid.shape
    pn = np.pad(np.where(valid[..., None], n, np.nan), [(1, 1), (1, 1), (0, 0)], constant_values=np.nan)
    spread = np.zeros((h, w))
    with np.errstate(invalid="ignore"):
        for dj in range(3):
            for di in range(3):
                c = np.abs((pn[dj:dj + h, di:di + w] * n).sum(-1))
                a = np.arccos(np.minimum(c, 1.0))
                spread = np.fmax(spread, np.where(np.isnan(a), 0.0, a))
    return spread


def _check_reference(scene, r, max_level=30, ties=TIE_FRACTION):
    """Coverage and depth against the float64 reference of the same algorithm and options; returns
    (reference frame, figures)."""
    ref = reference.subdivide(scene, r.stats.width, r.stats.height, max_level=max_level,
                              leaf_size=float(r.stats.defines["LEAF_SIZE"]), refine=_refined(r))
    dev = r.alpha == 1
    mismatch = dev ^ ref.covered
    assert mismatch.sum() <= ties * ref.covered.sum() + 2, f"{mismatch.sum()} coverage mismatches"
    assert _boundary(ref.covered)[mismatch].all(), "a coverage mismatch inside the surface"
    both = dev & ref.covered
    rel = np.abs(r.z[both] - ref.depth[both]) / ref.depth[both] if both.any() else np.zeros(1)
    assert np.percentile(rel, 99) <= (2e-5 if _refined(r) else DEPTH_P99), f"depth p99 {np.percentile(rel, 99):.2e}"
    return ref, dict(mismatch=int(mismatch.sum()), depth_p99=float(np.percentile(rel, 99)), depth_max=float(rel.max()))


def _check_analytic(r, want, z_true=None):
    """Coverage mismatches only on the boundary of the analytic set `want`; depth within `_slack`
    of the analytic depth (the frame's outermost pixels exempt). Returns (mismatches, largest
    relative depth error)."""
    dev = r.alpha == 1
    mismatch = dev ^ want
    assert _boundary(want)[mismatch].all(), \
        f"coverage differs inside the analytic set at {np.argwhere(mismatch & ~_boundary(want))[:5].tolist()}"
    if z_true is None:
        return int(mismatch.sum()), 0.0
    both = dev & want
    both[[0, -1], :] = False
    both[:, [0, -1]] = False
    px, rel = _slack(r)
    tol = px * _neighbour_spread(z_true, want)[both] + rel * z_true[both]
    err = np.abs(r.z[both] - z_true[both])
    assert np.all(err <= tol), f"depth off by {float((err - tol).max()):.3g} beyond the tolerance"
    return int(mismatch.sum()), float((err / z_true[both]).max()) if both.any() else 0.0


def _cameras_rays(r):
    """(H, W, 3) world ray directions (unnormalised, camera -Z component 1) of the pixel centres."""
    v = r.view
    h, w = r.alpha.shape
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(i - w / 2.0) / v.focal_px, (h / 2.0 - j) / v.focal_px, -np.ones_like(i)], -1)
    return cam @ v.camera_from_world[:3, :3]   # rows: world = R^T cam


def test_scene_files_are_up_to_date(tmp_path):
    """scenes/extreme/ holds what tools/make_extreme.py writes (numbers to float64 rounding: numpy
    builds differ in the last bits of matrix products), and the check sees a changed number."""
    assert mx.main(["--check"]) == 0
    assert mx.main(["--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in EXTREME.glob("*.json"))
    scene = json.loads((tmp_path / "near_far_ratio.json").read_text())
    scene["camera"]["fov_y"] *= 1 + 1e-9
    (tmp_path / "near_far_ratio.json").write_text(json.dumps(scene))
    assert mx.main(["--check", "--out", str(tmp_path)]) == 1


# --------------------------------------------------------------------------------------------
# 1. Collapsed edges and poles.

@pytest.mark.parametrize("name", ["pole_lid.json", "pole_bottom.json", "pole_dome.json"])
def test_pole_normals_are_finite_and_the_analytic_limit(mode, name):
    """Patches with a whole row of equal control points (the teapot's lid and bottom, a dome), the
    pole at the centre of the frame: finite, unit normals everywhere, each within 1e-3 rad of the
    float64 normal at the hit's (u, v); at the pixels within 1.5 pixels of the pole the normal is
    the analytic limit normalize(P_u(0, v) x P_uv(0, v)) (+-z here: row 1 lies in the apex's
    plane) to within the angle the float64 normal makes with it at that (u, v), plus 1e-3 rad."""
    scene = _load(name)
    r, caught = _render(scene, mode)
    assert not caught
    if not (name == "pole_dome.json" and _refined(r)):    # see test_reference_covers_samples_on_seams
        _check_reference(scene, r)
    hit = r.alpha == 1
    patch, u, v = r.patch[hit], r.uv[hit][:, 0].astype(np.float64), r.uv[hit][:, 1].astype(np.float64)
    n64, _ = reference.surface_normal(scene.patches[patch], u, v)
    cos = (r.normal[hit] * n64).sum(-1)
    assert cos.min() >= math.cos(1e-3), f"normal off by {math.acos(min(1.0, cos.min())):.2e} rad"

    collapsed = np.flatnonzero(np.ptp(scene.patches[:, 0], axis=1).max(-1) == 0)
    assert len(collapsed) >= 4
    vs = np.linspace(0.0, 1.0, 9)
    jet = reference.evaluate_jet(np.repeat(scene.patches[collapsed], len(vs), 0), np.zeros(len(collapsed) * len(vs)),
                                 np.tile(vs, len(collapsed)))
    limit = np.cross(jet["pu"], jet["puv"])
    limit /= np.linalg.norm(limit, axis=-1, keepdims=True)
    assert np.abs(limit[:, 2]).min() >= 1 - 1e-12     # the analytic limit is +-z at every v
    poles = _raster(r, scene.patches[collapsed, 0, 0])
    pole = poles[np.argmin(np.linalg.norm(poles - [r.stats.width / 2, r.stats.height / 2], axis=-1))]
    assert np.all(np.abs(pole - [r.stats.width / 2, r.stats.height / 2]) < 1)   # the pole in view
    near_pole = (np.linalg.norm(_samples(r) - pole, axis=-1) <= 1.5)[hit] & np.isin(patch, collapsed)
    assert near_pole.sum() >= 1, "no hit next to the pole"
    dev_angle = np.arccos(np.minimum(1.0, np.abs(r.normal[hit][near_pole][:, 2])))
    f64_angle = np.arccos(np.minimum(1.0, np.abs(n64[near_pole][:, 2])))
    assert np.all(dev_angle <= f64_angle + 1e-3)


@pytest.mark.parametrize("name", ["pole_lid.json", "pole_bottom.json"])
def test_pinched_leaves_split_as_in_the_reference(name):
    """Near a collapsed edge the map from a leaf's (s, t) to the screen is singular, and Newton from
    the centre's linearisation missed samples there (2 of a hidden sheet on pole_bottom at the
    default leaf size; with leaves of 24, the visible ones at the pole). A leaf whose boundary curve
    is pinched is split to one sample and given 8 starts, as a folding one: the device classifies
    every subpatch as the float64 reference does, which applies the same rule (without it the
    device had 54 and 50 fewer leaves on these scenes)."""
    scene = _load(name)
    ref = reference.subdivide(scene, 96, 96)
    r, _ = _render(scene, aovs=("uv",))
    for k in ("leaves", "splits", "empty"):
        assert r.stats.counts[k] == ref.counts[k], k


def test_reference_covers_samples_on_seams():
    """The dome (65x65) puts sample row and column 32 exactly on the seams between its four
    patches. With refinement, the device, the float64 reference and the exact ray cast all cover
    every sample of the dome, those on the seams included."""
    scene = _load("pole_dome.json")
    r, _ = _render(scene)
    if not _refined(r):
        pytest.skip("the default options do not refine")
    _check_reference(scene, r)


# --------------------------------------------------------------------------------------------
# 2. Fully degenerate patches.

def _segment_distance(p, a, b):
    """Distance of points p (..., 2) to the segment a-b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _raster(r, points):
    """Raster (x, y) of world points (..., 3)."""
    pts = np.reshape(points, (-1, 3))
    xyw = np.c_[pts, np.ones(len(pts))] @ r.view.raster_from_world.T
    return xyw[:, :2] / xyw[:, 2:]


def _samples(r):
    h, w = r.alpha.shape
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([i, j], -1)


def test_point_patches_cover_at_most_their_sample(mode):
    """All 16 control points equal: a point. It terminates at its roots (each bound holds one or no
    sample point); the one exactly on sample (32, 32) covers at most that pixel (at depth 5, normal
    the documented fallback +z), the other nothing."""
    scene = _load("degenerate_point.json")
    r, _ = _render(scene, mode)
    assert sum(r.stats.items_per_level) <= 2 * 4**r.stats.root_level
    hit = r.alpha == 1
    assert np.argwhere(hit).tolist() in ([], [[32, 32]])
    if hit.any():
        assert r.patch[32, 32] == 0
        np.testing.assert_allclose(r.z[32, 32], 5.0, rtol=1e-7)
        np.testing.assert_array_equal(r.normal[32, 32], [0.0, 0.0, 1.0])


def test_line_patches_cover_only_pixels_on_their_line(mode):
    """All control points on one line (scrambled along it): a segment. Finite, terminates; it
    covers only samples within sqrt(2) pixels of the segment's image (a leaf's bound holds one
    sample and is under 2 pixels wide; with refinement, only samples the segment passes through);
    the segment on sample row 20 covers only row 20; the segment along a ray at most its pixel."""
    scene = _load("degenerate_line.json")
    r, _ = _render(scene, mode)
    _check_reference(scene, r)
    s = _samples(r)
    for k in range(3):
        mine = r.patch == k
        pts = scene.patches[k].reshape(16, 3)
        far = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        a, b = _raster(r, pts[list(np.unravel_index(np.argmax(far), far.shape))])   # the segment's ends
        d = _segment_distance(s, a, b)
        assert np.all(d[mine] <= math.sqrt(2) + 1e-6), f"patch {k}: a pixel {d[mine].max():.2f} px from its line"
    assert set(np.argwhere(r.patch == 1)[:, 0]) <= {20}
    assert np.argwhere(r.patch == 2).tolist() in ([], [[45, 45]])
    assert sum(r.stats.items_per_level) <= 64 * 64


def test_zero_area_curve_patches_cover_only_pixels_on_their_curve(mode):
    """Every row (or every column) of the net is the same cubic: the patch is a curve, zero area.
    Finite (the normal falls back to +z), terminates, and covers only samples within sqrt(2) pixels
    of the curve's image (Catmull's leaves cover some; refinement, finding no sheet, none)."""
    scene = _load("degenerate_curve.json")
    r, _ = _render(scene, mode)
    _check_reference(scene, r)
    s = _samples(r)
    t = np.linspace(0.0, 1.0, 4001)
    for k, curve in enumerate((scene.patches[0][:, 0], scene.patches[1][0, :])):
        pts = _raster(r, np.einsum("ti,ic->tc", mx.bernstein(t), curve))
        mine = r.patch == k
        if mine.any():
            d = np.min(np.linalg.norm(s[mine][:, None] - pts[None], axis=-1), axis=1)
            assert d.max() <= math.sqrt(2) + 0.01, f"patch {k}: a pixel {d.max():.2f} px from its curve"
    assert np.all(r.normal[r.alpha == 1] == [0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------
# 3. The camera inside the surface, on it, and around the near plane.

def test_camera_inside_the_teapot(mode):
    """The eye inside the teapot's body, near plane 1e-3, fov 100: matches the float64 reference;
    the body, lid and bottom surround the eye, so nearly every pixel is covered."""
    scene = _load("camera_inside_teapot.json")
    r, caught = _render(scene, mode)
    assert not caught
    _check_reference(scene, r)
    assert (r.alpha == 1).mean() >= 0.99


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")   # the reference's X / W at W = 0
def test_patch_through_the_eye(mode):
    """The parabolic sheet x = K z^2 passes through the eye (and behind it), tangent to the view
    axis there: the ray (dx, dy, -1) meets it at depth dx / K. Coverage is the analytic set
    {dx > 0, depth > near, |depth dy| <= Y} up to its boundary; depth within _slack of dx / K."""
    scene = _load("patch_through_eye.json")
    r, caught = _render(scene, mode)
    assert not caught
    _check_reference(scene, r)
    d = _cameras_rays(r)               # camera = world axes here
    z = d[..., 0] / mx.SHEET_K
    want = (d[..., 0] > 0) & (z > mx.SHEET_NEAR) & (np.abs(z * d[..., 1]) <= mx.SHEET_Y) & (-z >= mx.SHEET_Z[0])
    _check_analytic(r, want, np.where(want, z, np.inf))


def test_patch_straddling_the_near_plane(mode):
    """A floor below the eye from behind it to 50 units ahead, cut by near = 0.5: the ray
    (dx, dy, -1) hits it at depth H / -dy; coverage is {dy < 0, near < depth <= 50, |depth dx| <= X}
    up to its boundary, depth within _slack; matches the reference."""
    scene = _load("near_plane_straddle.json")
    r, caught = _render(scene, mode)
    assert not caught
    _check_reference(scene, r)
    d = _cameras_rays(r)
    with np.errstate(divide="ignore"):
        z = np.where(d[..., 1] < 0, mx.FLOOR_H / -d[..., 1], np.inf)
    want = (z > mx.FLOOR_NEAR) & (z <= -mx.FLOOR_Z[1]) & (np.abs(z * d[..., 0]) <= mx.FLOOR_X)
    _check_analytic(r, want, np.where(want, z, np.inf))


def test_patches_wholly_behind_the_camera(mode):
    """A square behind the eye that would land on screen if divided by its negative w, one between
    the eye and the near plane, a curved one behind: each is culled whole (on the host, or by the
    kernel at level 0) and nothing is drawn."""
    scene = _load("behind_camera.json")
    r, _ = _render(scene, mode)
    culled_on_host = getattr(r.stats, "pieces_culled", 0)
    assert culled_on_host + r.stats.counts["behind_eye"] == 3
    assert sum(r.stats.items_per_level) == (3 - culled_on_host) * 4**r.stats.root_level
    assert not (r.alpha == 1).any()


# --------------------------------------------------------------------------------------------
# 4 and 5. Far from the origin, and at other scales: against the plain teapot render.

_BASE = {}


def _teapot_128(mode):
    if mode not in _BASE:
        _BASE[mode] = _render(patchcl.load_scene(TEAPOT), mode, width=128, height=128)[0]
    return _BASE[mode]


def _compare_renders(base, r, depth_scale=1.0):
    """Coverage identical up to boundary ties; where the same patch is hit, depth (divided by
    depth_scale) equal to float32 accuracy relative to the camera distance (4 ulps; with
    refinement, the float32 Newton term of _slack) and colour within 1e-4 (with refinement 1e-3)."""
    a, b = base.alpha == 1, r.alpha == 1
    mismatch = a ^ b
    assert mismatch.sum() <= TIE_FRACTION * a.sum() and _boundary(a)[mismatch].all()
    both = a & b
    same = both & (base.patch == r.patch)
    assert same.sum() >= 0.995 * both.sum()
    rel = np.abs(r.z[same] / depth_scale - base.z[same]) / base.z[same]
    limit = _slack(r)[1] if _refined(r) else 4 * np.finfo(np.float32).eps
    assert np.percentile(rel, 99) <= limit, f"depth relative error p99 {np.percentile(rel, 99):.2e}"
    color = np.abs(r.color - base.color)[same].max(-1)
    assert np.percentile(color, 99) <= (1e-3 if _refined(r) else 1e-4)
    return dict(mismatch=int(mismatch.sum()), depth_rel_p99=float(np.percentile(rel, 99)), depth_rel_max=float(rel.max()))


@pytest.mark.parametrize("name", ["far_1e6.json", "far_1e7.json"])
def test_far_from_the_origin_renders_like_at_the_origin(mode, name):
    """Teapot and camera translated by (t, t, t), t = 1e6 and 1e7: the host subtracts the eye in
    float64 before anything becomes float32, so the frame matches the untranslated one to float32
    accuracy relative to the camera distance (coverage up to ties, depth, colour)."""
    r, caught = _render(_load(name), mode)
    assert not caught
    _compare_renders(_teapot_128(mode), r)


@pytest.mark.parametrize("name, k", [("scale_1e-6.json", 1e-6), ("scale_1e6.json", 1e6),
                                     ("scale_1e-12.json", 1e-12), ("scale_1e12.json", 1e12)])
def test_scaled_scene_renders_like_the_unscaled_one(mode, name, k):
    """Teapot, camera and near plane scaled by k = 1e-6, 1e6 (the issue's cases) and 1e-12, 1e12
    (well inside float32's range, 1e-38 .. 3e38): the same frame, depth scaled by k to float32
    accuracy, colour equal (distant and ambient lights only)."""
    r, caught = _render(_load(name), mode)
    assert not caught
    _compare_renders(_teapot_128(mode), r, depth_scale=k)


def test_near_far_ratio_of_1e12(mode):
    """near = 1e-5, a square at depth 1e-3, the teapot at ~10, a backdrop at 1e7: the square covers
    its analytic pixels at depth 1e-3, the backdrop the rest of the frame outside the teapot at
    depth 1e7 (both to float32 rounding), and the frame matches the reference."""
    scene = _load("near_far_ratio.json")
    r, caught = _render(scene, mode)
    assert not caught
    _check_reference(scene, r)
    x0, x1, y0, y1 = mx.FRONT_BOX
    want = np.zeros((128, 128), dtype=bool)
    want[math.ceil(y0 - 0.5):math.floor(y1 - 0.5) + 1, math.ceil(x0 - 0.5):math.floor(x1 - 0.5) + 1] = True
    assert np.array_equal(r.patch == 0, want)
    np.testing.assert_allclose(r.z[want], mx.FRONT_DEPTH, rtol=1e-6)
    back = r.patch == len(scene.patches) - 1
    assert (r.alpha == 1).all() and back.sum() > 0.5 * 128 * 128
    np.testing.assert_allclose(r.z[back], mx.BACK_DEPTH, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# 6. Grazing views.

@pytest.mark.parametrize("size", [64, 65])
def test_plane_seen_exactly_edge_on(mode, size):
    """The plane y = 0 through the eye projects onto the horizon row: zero area. With 64 rows the
    horizon (y = 32) lies between sample rows and nothing is covered; with 65 it is sample row 32
    and at most that row is covered. Terminates with a bounded number of subpatches."""
    scene = _load("grazing_edge_on.json")
    r, _ = _render(scene, mode, width=size, height=size)
    rows = set(np.argwhere(r.alpha == 1)[:, 0])
    assert rows == set() if size == 64 else rows <= {32}
    assert sum(r.stats.items_per_level) <= 4 * size * size


def test_plane_at_89_9_degrees_is_a_thin_sliver(mode):
    """A planar patch seen 0.1 degrees off edge-on (256x128, fov 20): a wedge a few pixels tall.
    Coverage is the analytic projection of the parallelogram up to its boundary pixels; depth is the
    analytic ray-plane depth within _slack."""
    scene = _load("grazing_89_9.json")
    r, _ = _render(scene, mode)
    _check_reference(scene, r)
    t = math.radians(mx.GRAZE_DEG)
    n = np.array([0.0, math.cos(t), math.sin(t)])
    e = np.array([0.0, math.sin(t), -math.cos(t)])
    q = np.array([0.0, 0.0, -mx.GRAZE_D])
    d = _cameras_rays(r)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (q @ n) / (d @ n)
    p = s[..., None] * d
    a, b = p[..., 0], (p - q) @ e
    want = (s > scene.camera.near) & (a >= mx.GRAZE_A[0]) & (a <= mx.GRAZE_A[1]) & (b >= mx.GRAZE_B[0]) \
        & (b <= mx.GRAZE_B[1])
    assert 0 < want.sum() and np.ptp(np.argwhere(want)[:, 0]) < 12    # a sliver
    _check_analytic(r, want, np.where(want, s, np.inf))


# --------------------------------------------------------------------------------------------
# 7. Stiff control nets.

@pytest.mark.parametrize("name", ["stiff_pulled_away.json", "stiff_pulled_toward.json", "stiff_cusp.json",
                                  "stiff_loop.json"])
def test_stiff_nets_match_the_reference(mode, name):
    """A square with control point [1][1] pulled 1e4 units away from the eye, or towards it (past
    the eye: the patch then straddles the near plane and reaches behind the camera), a sheet folded
    into a cusp (P_u = 0 along u = 1/2), a sheet passing through itself (a loop): finite, terminate,
    match the float64 reference (and the exact ray cast: test_against_truth)."""
    scene = _load(name)
    r, caught = _render(scene, mode)
    assert not caught
    _check_reference(scene, r)
    assert r.stats.covered_pixels > 0


def test_depth_limit_is_counted_and_warned(mode):
    """A corrugated net over the whole frame rendered with max_level 2 (subpatches of ~18 pixels):
    subdivision stops at the depth limit with several samples left, each such subpatch is
    discarded, counted exactly as the reference counts it, and warned about (RenderWarning);
    coverage equals the reference's."""
    scene = _load("stiff_depth_limit.json")
    r, caught = _render(scene, mode, max_level=2)
    assert caught and "at the depth limit" in str(caught[0].message)
    ref, _ = _check_reference(scene, r, max_level=2, ties=0.0)
    assert r.stats.counts["depth_limit"] == ref.counts["depth_limit"] > 0
    assert np.array_equal(r.alpha == 1, ref.covered)


@pytest.mark.parametrize("name", [
    "camera_inside_teapot.json", "patch_through_eye.json", "near_plane_straddle.json", "grazing_89_9.json",
    "stiff_pulled_toward.json", "near_far_ratio.json", "pole_dome.json", "stiff_cusp.json"])
def test_catmull_error_bound(name):
    """With Catmull's leaves (leaf_size 1, no refinement), every written sample lies within the
    error bound the settings guarantee (RenderStats.error_bound_px, 2 sqrt 2 pixels) of the point
    of the surface whose depth it takes (RenderStats.max_error_px measures that distance), at the
    frame's edges too."""
    r, _ = _render(_load(name), "catmull")
    assert r.stats.max_error_px <= r.stats.error_bound_px


# --------------------------------------------------------------------------------------------
# 8. Depth: a very large frame, and zooms below float32's parameter resolution.

@pytest.mark.slow
def test_8192_teapot_finishes_inside_the_budget():
    """8192x8192 (6.7e7 samples, default options): finishes, the worklist peak within the default
    budget, no discards, coverage fraction as at 128x128 to 1%."""
    r, caught = _render(patchcl.load_scene(TEAPOT), deadline=900, width=8192, height=8192, aovs=())
    assert not caught
    assert r.stats.peak_worklist_bytes <= r.stats.budget_bytes == 256 * 2**20
    assert abs(r.alpha.mean() / _teapot_128("default").alpha.mean() - 1) < 0.01


def _newton_uv(scene, r, patch, uv0):
    """Float64 inversion of `patch` at every pixel's ray (eye-relative): (u, v) from Newton's
    method on P(u, v) - t d = 0 started at uv0."""
    ctrl = np.broadcast_to(scene.patches[patch] - np.asarray(scene.camera.eye), (r.alpha.size, 4, 4, 3))
    d = _cameras_rays(r).reshape(-1, 3)
    u = np.full(len(d), uv0[0])
    v = np.full(len(d), uv0[1])
    t = np.full(len(d), np.linalg.norm(mx.evaluate(scene.patches[patch], *uv0) - scene.camera.eye))
    for _ in range(20):
        jet = reference.evaluate_jet(ctrl, u, v)
        F = jet["p"] - t[:, None] * d
        J = np.stack([jet["pu"], jet["pv"], -d], -1)
        step = np.linalg.solve(J, F[..., None])[..., 0]
        u, v, t = u - step[:, 0], v - step[:, 1], t - step[:, 2]
    assert np.abs(F).max() <= 1e-12
    h, w = r.alpha.shape
    return u.reshape(h, w), v.reshape(h, w)


# Before the host split patches in float64 (patches.make_pieces), fov 1e-5 was the case the
# issue expected to fail: a pixel spans 7e-8 of u, under float32's resolution of the kernels'
# subpatch corners ((float)u0 2^-lu rounds past level 24), and raster X ~ f x with f ~ 3.6e8 px has
# an ulp of 32 px. It passes now; at 1e-7 a pixel spans 7e-10 of u, 1/40 of u's float32 ulp, and the
# written (u, v) must still be within float32 rounding of the true one.
@pytest.mark.parametrize("name", ["zoom_fov_1e-3.json", "zoom_fov_1e-4.json", "zoom_fov_1e-5.json",
                                  "zoom_fov_1e-7.json"])
def test_zoom_uv_is_correct_to_float32_precision(mode, name):
    """A 32x32 view with a tiny fov_y (1e-3 .. 1e-7 degrees) centred on P(0.3, 0.6) of teapot patch
    14: every pixel is covered by that patch, and its written (u, v) equals the float64 Newton
    inversion of the patch at the pixel's ray to within the leaf's extent (1.5 pixels' change of
    (u, v); with refinement 0.01 pixel's) plus 2 float32 ulps, without any RenderWarning."""
    scene = _load(name)
    r, caught = _render(scene, mode)
    u, v = _newton_uv(scene, r, mx.ZOOM_PATCH, mx.ZOOM_UV)
    px = 0.01 if _refined(r) else 1.5
    ulp = lambda x: np.spacing(np.abs(x).astype(np.float32)).astype(np.float64)
    assert (r.patch == mx.ZOOM_PATCH).all(), f"{(r.patch != mx.ZOOM_PATCH).sum()} pixels not on patch {mx.ZOOM_PATCH}"
    for got, want in ((r.uv[..., 0], u), (r.uv[..., 1], v)):
        footprint = _neighbour_spread(want, np.ones(want.shape, dtype=bool))
        err = np.abs(got - want)
        assert np.all(err <= px * footprint + 2 * ulp(want)), \
            f"off by {(err / footprint).max():.2f} pixels' footprint, {(err / ulp(want)).max():.1f} ulps"
    assert not caught, caught[0].message if caught else ""


# --------------------------------------------------------------------------------------------
# 9. Counts.

def test_empty_scene_with_aovs():
    """objects [] with both AOVs: background colour, alpha 0, Z +inf, patch -1, uv 0, normal 0, no
    subpatches, no worklist."""
    r, _ = _render(_load("empty.json"))
    assert not (r.alpha == 1).any() and r.stats.leaves == 0 and r.stats.items_per_level == []
    assert np.all(r.uv == 0)


def _split_teapot(n):
    teapot = patchcl.load_scene(TEAPOT)
    patches = mx.split_patches(teapot.patches, n)
    return dataclasses.replace(teapot, patches=patches, patch_material=np.zeros(len(patches), dtype=np.int32))


@pytest.mark.parametrize("n", [56, pytest.param(177, marks=pytest.mark.slow)])
def test_teapot_cut_into_many_small_patches_renders_the_same_surface(n):
    """The teapot cut on the host into 32 n^2 patches (n = 56: 100,352; n = 177: 1,002,528), default
    options: the same surface, so the same coverage as the uncut teapot up to silhouette pixels (at
    most 1%: smaller roots make smaller leaves at the silhouette, so less of Catmull's dilation),
    and where the same original patch is seen away from silhouettes and seams, depth within a
    pixel's change of it; inside the budget."""
    scene = _split_teapot(n)
    assert len(scene.patches) >= (10**5 if n == 56 else 10**6)
    base = _teapot_128("default")
    r, caught = _render(scene, deadline=900, width=128, height=128)
    assert not caught
    a, b = base.alpha == 1, r.alpha == 1
    mismatch = a ^ b
    assert mismatch.sum() <= 0.01 * a.sum() and _boundary(a)[mismatch].all()
    # Where the visible patch changes (the lid's rim over the body), leaves dilate too.
    original = np.where(b, r.patch // (n * n), -1)
    seam = _neighbour_spread(base.patch.astype(np.float64), a) > 0
    assert not (a & b & (original != base.patch) & ~seam & ~_boundary(a)).any()
    inner = a & b & ~_boundary(a) & ~seam & (original == base.patch)
    tol = _neighbour_spread(base.z.astype(np.float64), a) + 1e-6 * base.z
    assert np.all(np.abs(r.z[inner] - base.z[inner]) <= tol[inner])


@pytest.mark.slow
def test_one_patch_over_1e8_samples():
    """A flat square filling a 10000x10000 frame (10^8 samples): it renders (every pixel covered at
    depth 5) or, where the device cannot hold the frame, is refused with RenderError naming the size
    and the limit, before anything is allocated."""
    scene = _load("one_patch_1e8.json")
    try:
        r, caught = _render(scene, deadline=1200, aovs=())
    except patchcl.RenderError as e:
        assert "10000x10000" in str(e) and "allows" in str(e)
        return
    assert not caught and (r.alpha == 1).all()
    np.testing.assert_allclose(r.z, 5.0, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# 10. Invalid input. NaN/inf control points, wrong counts of control points, zero-size images,
# fov 0 and 180, near <= 0 and the CLI's handling of scene errors are in tests/test_scene.py
# (test_scene_error_messages, test_bpt_errors) and tests/test_cli_output.py; these are the rest.

def test_absurd_image_is_refused_before_allocation():
    """A 10^6 x 10^6 image (in the scene file or as options): RenderError naming the size, what it
    needs and what the device allows, at once (nothing is allocated); width 0 as an option: a
    ValueError naming the option."""
    scene = _load("absurd_image.json")
    for opts in ({}, {"width": 10**6, "height": 10**6}):
        t0 = time.perf_counter()
        with pytest.raises(patchcl.RenderError, match=r"a 1000000x1000000 image needs .* GiB .* allows"):
            patchcl.render(scene, patchcl.RenderOptions(**opts))
        assert time.perf_counter() - t0 < 5.0
    with pytest.raises(ValueError, match="width: expected a positive integer"):
        patchcl.render(scene, patchcl.RenderOptions(width=0))


@pytest.mark.parametrize("name, message", [
    ("overflow_transform.json", "objects[0].transform: moves control point [0][0] of patch 0 beyond float64 range"),
    ("overflow_camera.json", "camera.look_at: look_at - eye is beyond float64 range"),
])
def test_overflowing_scenes_are_refused_with_the_key(name, message):
    """Every number finite, but the transformed control points (scale 1e308) or look_at - eye
    (+-1e308) overflow float64: SceneError naming the file and the key, not a NaN render."""
    with pytest.raises(patchcl.SceneError) as e:
        _load(name)
    assert str(e.value).startswith(f"{EXTREME / name}: {message}")


@pytest.mark.parametrize("name, message", [("absurd_image.json", "a 1000000x1000000 image needs"),
                                           ("overflow_transform.json", "beyond float64 range")])
def test_cli_refuses_with_status_2_and_one_line(tmp_path, name, message):
    """`python -m patchcl render` on these scenes: exit status 2, `patchcl: error: ...` on stderr,
    no traceback, no output file."""
    out = tmp_path / "x.png"
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(EXTREME / name), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("patchcl: error: ") and message in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not out.exists()


# --------------------------------------------------------------------------------------------
# Against the exact ray cast (patchcl.truth).

# The ray cast takes 0.1-1.5 s on these (2 cores), 1-4 s on the slow ones. The degenerate patches
# (case 2) are left out: their true hits are the samples exactly on a line (measure zero), which
# refinement rightly leaves out and Catmull's leaves dilate, and the cast takes 40-50 s on them (det J
# is 0 everywhere, so no region certifies a single root); their tests bound the coverage directly.
TRUTH_CASES = ["pole_dome.json", "patch_through_eye.json", "near_plane_straddle.json", "grazing_edge_on.json",
               "grazing_89_9.json", "camera_inside_teapot.json", "stiff_cusp.json", "stiff_loop.json",
               "stiff_pulled_away.json"]
SLOW_TRUTH_CASES = ["pole_lid.json", "pole_bottom.json", "near_far_ratio.json", "stiff_pulled_toward.json"]
_TRUTH = {}


def _truth(name, scene, width, height):
    if name not in _TRUTH:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            _TRUTH[name] = truth.cast(scene, width, height)
    return _TRUTH[name]


@pytest.mark.parametrize("name", TRUTH_CASES + [pytest.param(n, marks=pytest.mark.slow) for n in SLOW_TRUTH_CASES])
def test_against_truth(mode, name):
    """Against the exact float64 ray cast: coverage differs only on the boundary of the true set
    (Catmull's silhouette dilation, ties); where both hit, away from silhouettes,
    from pixels where the nearest patch changes and from the frame's outermost pixels: depth within
    _slack of the true depth, the normal within 2 pixels' change of angle (refinement: 0.01) plus
    1e-3 rad."""
    scene = _load(name)
    r, _ = _render(scene, mode)
    t = _truth(name, scene, r.stats.width, r.stats.height)
    dev = r.alpha == 1
    assert t.hit.any()
    mismatch = dev ^ t.hit
    assert _boundary(t.hit)[mismatch].all(), \
        f"coverage differs inside the surface at {np.argwhere(mismatch & ~_boundary(t.hit))[:5].tolist()}"
    same_patch = _neighbour_spread(t.patch.astype(np.float64), t.hit) == 0
    inner = dev & t.hit & ~_boundary(t.hit) & same_patch
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    px, rel = _slack(r)
    tol = px * _neighbour_spread(t.z, t.hit)[inner] + rel * t.z[inner]
    err = np.abs(r.z[inner] - t.z[inner])
    assert np.all(err <= tol), f"depth off by {(err - tol).max():.3g} beyond the tolerance"
    # Unflipped normals; a sheet that passes through itself may be seen from either side.
    angle = np.arccos(np.minimum(np.abs((r.normal[inner] * t.normal[inner]).sum(-1)), 1.0))
    assert np.all(angle <= px * _angle_spread(t.normal, t.hit)[inner] + 1e-3)
