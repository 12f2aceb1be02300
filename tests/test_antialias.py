"""Many samples per pixel (thesis chapter 7): the resolve stage against analytic coverage, against
its NumPy twin (host/filters.py: resolve) and against the same samples rendered as pixels; the
outputs' conventions (depth, normal and (u, v) from the pixel's nearest own sample, exactly).

- A straight edge of a flat patch at several angles: alpha (box filter) equals the exact area of
  each pixel square the patch covers within 1/n for n x n grid samples (each of the n sample
  columns a straight edge crosses miscounts its strip by less than one sample).
- A constant image stays constant under every filter, at every pixel up to the image's edges
  (weights normalised per pixel), on the grid and stratified; every filter weighs the pixel's own
  samples; the resolve kernel against its NumPy twin on random planes, and the jitter against its
  twin.
- Stratified frames are the same run to run and on both leaf-writing paths.
- n x n samples of a W x H frame with leaves of t pixels are the samples of the 1-sample frame of
  nW x nH with leaves of n t samples: the resolved
  colour and alpha are filters.resolve of those within float32 rounding (Mitchell's negative lobes
  included), depth the least of each pixel's own n x n, normal and (u, v) that sample's, bit for
  bit, on both leaf-writing paths.
- One sample with the box filter runs no resolve: the frame before it, bit for bit.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

import patchcl
from patchcl import filters
from conftest import TEAPOT, flat_patch, make_scene


def _raster_quad(corners, depth=5.0, size=64):
    """A flat patch at `depth` whose image is the quadrilateral of raster corners c00, c30, c03, c33
    (camera at the origin looking down -Z, fov_y 90: f = size / 2)."""
    f = size / 2.0
    world = [((x - size / 2.0) * depth / f, (size / 2.0 - y) * depth / f, -depth) for x, y in corners]
    return flat_patch(world)


def _clip_area(poly, x0, y0):
    """Area of a convex polygon [(x, y)] inside the unit square at (x0, y0) (Sutherland-Hodgman)."""
    def clip(pts, inside, cut):
        out = []
        for k in range(len(pts)):
            a, b = pts[k - 1], pts[k]
            if inside(b):
                if not inside(a):
                    out.append(cut(a, b))
                out.append(b)
            elif inside(a):
                out.append(cut(a, b))
        return out

    def at_x(x):
        return lambda a, b: (x, a[1] + (b[1] - a[1]) * (x - a[0]) / (b[0] - a[0]))

    def at_y(y):
        return lambda a, b: (a[0] + (b[0] - a[0]) * (y - a[1]) / (b[1] - a[1]), y)
    pts = list(poly)
    for inside, cut in ((lambda p: p[0] >= x0, at_x(x0)), (lambda p: p[0] <= x0 + 1, at_x(x0 + 1)),
                        (lambda p: p[1] >= y0, at_y(y0)), (lambda p: p[1] <= y0 + 1, at_y(y0 + 1))):
        pts = clip(pts, inside, cut)
        if not pts:
            return 0.0
    return 0.5 * abs(sum(pts[k - 1][0] * pts[k][1] - pts[k][0] * pts[k - 1][1] for k in range(len(pts))))


@pytest.mark.parametrize("angle", [3.0, 17.0, 45.0, 71.0])
@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("sampler", ["grid", "stratified"])
def test_straight_edge_alpha_is_the_exact_area_within_the_sampling_bound(angle, n, sampler):
    """Grid: within 1/n. Stratified: within 2/n (a line crosses at most two cells of a column of the
    pixel's n x n, in the direction along which it runs at most 45 degrees from the column)."""
    size = 32
    t = np.tan(np.radians(angle))
    # the patch: everything left of a line through (16.3, 16.1) at `angle` from the vertical
    top, bottom = (16.3 - 16.1 * t, 0.0), (16.3 + (size - 16.1) * t, float(size))
    c00, c03 = (-40.0, -1.0), (-40.0, size + 1.0)
    ext = lambda p, q: (p[0] + (q[0] - p[0]) * (-1 - p[1]) / (q[1] - p[1]), -1.0)   # the line at y = -1
    ext2 = lambda p, q: (p[0] + (q[0] - p[0]) * (size + 1 - p[1]) / (q[1] - p[1]), size + 1.0)
    c30, c33 = ext(top, bottom), ext2(top, bottom)
    quad = [c00, c30, c03, c33]
    scene = make_scene([_raster_quad(quad, size=size)], width=size, height=size)
    r = patchcl.render(scene, patchcl.RenderOptions(samples=n, sampler=sampler))
    assert r.stats.sampler == sampler
    poly = [c00, c30, c33, c03]
    area = np.array([[_clip_area(poly, i, j) for i in range(size)] for j in range(size)])
    edge = (area > 0) & (area < 1)
    assert edge.sum() >= size - 2
    bound = (1.0 if sampler == "grid" else 2.0) / n
    assert np.abs(r.alpha - area).max() <= bound + 1e-6, np.abs(r.alpha - area).max()
    assert (r.alpha[area == 1] == 1).all() and (r.alpha[area == 0] == 0).all()


@pytest.mark.parametrize("name", filters.FILTERS)
def test_a_constant_image_stays_constant_under_every_filter(name):
    """A patch wider than the view, lit by ambient light only: every sample has one colour; every
    pixel, up to the image's corners, keeps it (and alpha 1), at 2 and 3 samples per axis."""
    big = _raster_quad([(-50, -50), (90, -50), (-50, 90), (90, 90)], size=40)
    scene = make_scene([big], width=40, height=24, lights=[{"type": "ambient", "intensity": 0.5}])
    want = np.float32(0.5) * np.array([0.5, 0.6, 0.7], np.float32)
    for n, sampler in ((2, "grid"), (3, "stratified")):
        r = patchcl.render(scene, patchcl.RenderOptions(samples=n, filter=name, sampler=sampler))
        np.testing.assert_allclose(r.color, np.broadcast_to(want, r.color.shape), rtol=2e-6)
        np.testing.assert_allclose(r.alpha, 1.0, rtol=2e-6)
    empty = patchcl.scene_from_dict({"image": {"width": 20, "height": 12, "background": [0.2, 0.4, 0.8]},
                                     "camera": {"eye": [0, -5, 0], "look_at": [0, 0, 0]}, "objects": []})
    r = patchcl.render(empty, patchcl.RenderOptions(samples=2, filter=name))
    np.testing.assert_allclose(r.color, np.broadcast_to(np.float32([0.2, 0.4, 0.8]), r.color.shape), rtol=2e-6)
    assert (r.alpha == 0).all() and np.isinf(r.z).all()


@pytest.mark.parametrize("name", filters.FILTERS)
def test_filter_weights_reach_the_own_samples(name):
    """The weights of each filter at its default radius: those of a pixel's own samples (k in 0..n-1)
    are positive, and the table is symmetric about the pixel's centre."""
    for n in (1, 2, 4):
        k0, w = filters.weights(name, filters.DEFAULT_RADIUS[name], n)
        own = w[-k0:-k0 + n]
        assert (own > 0).all()
        np.testing.assert_allclose(w, w[::-1], atol=1e-12)
        assert k0 + len(w) - 1 == -k0 + n - 1


_JITTER_HARNESS = """
__kernel void jitter_stage(uint w, __global float* out)
{
    uint i = get_global_id(0), j = get_global_id(1);
    out[2 * (j * w + i)] = sample_jitter(i, j, 0u);
    out[2 * (j * w + i) + 1] = sample_jitter(i, j, 1u);
}
"""


def test_resolve_kernel_and_jitter_match_their_numpy_twins():
    """frame.cl's resolve on random sample planes (colour in [-1, 2], alpha in [0, 1], depth with
    misses) against filters.resolve, every filter, odd sizes: colour and alpha within 2e-6 (float32
    weights), depth and the nearest sample's normal and (piece, u, v) exactly; and shading.h's
    sample_jitter against filters.sample_jitter, bit for bit."""
    import pyopencl as cl
    from patchcl import device as devmod
    from patchcl.device import KernelArgs
    rng = np.random.default_rng(5)
    n, w, h = 3, 7, 5
    sh, sw = n * h, n * w
    planes = {"color": rng.uniform(-1, 2, (sh, sw, 3)), "alpha": rng.uniform(0, 1, (sh, sw)),
              "depth": np.where(rng.random((sh, sw)) < 0.3, np.inf, rng.uniform(1, 9, (sh, sw))),
              "normal": rng.normal(size=(sh, sw, 3)), "patch_uv": rng.uniform(0, 5, (sh, sw, 3))}
    planes = {k: np.ascontiguousarray(v, np.float32) for k, v in planes.items()}
    dev = devmod.select_device(None)
    ctx = devmod.shared_context(dev)
    queue = cl.CommandQueue(ctx)
    scene = patchcl.scene_from_dict({"camera": {"eye": [0, -5, 0], "look_at": [0, 0, 0]}, "objects": []})
    defines = devmod.kernel_defines(scene, patchcl.RenderOptions(aovs=("normal", "uv")), True,
                                    **devmod.device_traits(dev), samples=n, jitter=True)
    prog = cl.Program(ctx, devmod.program_source("shade") + _JITTER_HARNESS).build(
        options=devmod.build_options("shade", defines))
    mf = cl.mem_flags
    s_bufs = {"s_" + k: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=v) for k, v in planes.items()}
    for name in filters.FILTERS:
        radius = filters.DEFAULT_RADIUS[name]
        out = {k: np.empty((h, w) + v.shape[2:], np.float32) for k, v in planes.items()}
        o_bufs = {k: cl.Buffer(ctx, mf.WRITE_ONLY, v.nbytes) for k, v in out.items()}
        k0, wts = filters.weights(name, radius, n)
        wbuf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=wts.astype(np.float32))
        args = KernelArgs(cl.Kernel(prog, "resolve"), weights=wbuf, k0=np.int32(k0), taps=np.int32(len(wts)),
                          n=np.uint32(n), width=np.uint32(w), height=np.uint32(h), **s_bufs, **o_bufs)
        cl.enqueue_nd_range_kernel(queue, args.kernel, (16, 8), None)
        for k in out:
            cl.enqueue_copy(queue, out[k], o_bufs[k])
        for k in ("color", "alpha"):
            np.testing.assert_allclose(out[k], filters.resolve(planes[k], n, k0, wts), atol=2e-6,
                                       err_msg=f"{name} {k}")
        blocks = planes["depth"].reshape(h, n, w, n).transpose(0, 2, 1, 3).reshape(h, w, n * n)
        assert np.array_equal(out["depth"], blocks.min(-1))
        first = np.argmin(blocks, -1)
        rows = n * np.arange(h)[:, None] + first // n
        cols = n * np.arange(w)[None, :] + first % n
        hit = np.isfinite(out["depth"])
        assert np.array_equal(out["normal"][hit], planes["normal"][rows, cols][hit])
        assert np.array_equal(out["patch_uv"][hit], planes["patch_uv"][rows, cols][hit])
        assert (out["patch_uv"][~hit] == [-1, 0, 0]).all()
    gw, gh = 300, 7
    jit = np.empty((gh, gw, 2), np.float32)
    jbuf = cl.Buffer(ctx, mf.WRITE_ONLY, jit.nbytes)
    cl.Kernel(prog, "jitter_stage")(queue, (gw, gh), None, np.uint32(gw), jbuf)
    cl.enqueue_copy(queue, jit, jbuf)
    J, I = np.mgrid[0:gh, 0:gw]
    assert np.array_equal(jit[..., 0], filters.sample_jitter(I, J, 0).astype(np.float32))
    assert np.array_equal(jit[..., 1], filters.sample_jitter(I, J, 1).astype(np.float32))
    assert 0.4 < jit.mean() < 0.6 and jit.min() >= 0 and jit.max() < 1


def test_stratified_frames_repeat_and_agree_on_both_paths(teapot):
    frames = [patchcl.render(teapot, patchcl.RenderOptions(width=48, height=40, samples=3, aovs=("normal", "uv"),
                                                           leaf_writes=lw)) for lw in ("owned", "owned", "atomic")]
    assert frames[0].stats.sampler == "stratified" and frames[0].stats.defines["JITTER"] is True
    for f in frames[1:]:
        for name in ("color", "alpha", "z", "normal", "patch", "uv"):
            assert getattr(frames[0], name).tobytes() == getattr(f, name).tobytes(), name
    grid = patchcl.render(teapot, patchcl.RenderOptions(width=48, height=40, samples=3, sampler="grid"))
    assert not np.array_equal(grid.color, frames[0].color)       # the samples did move
    assert abs(grid.alpha.sum() - frames[0].alpha.sum()) < 0.01 * grid.alpha.sum()


@pytest.mark.parametrize("leaf_writes", ["owned", "atomic"])
def test_samples_resolve_as_the_numpy_twin_of_the_same_samples_as_pixels(teapot, leaf_writes):
    w = h = 48
    for n, name, leaf in ((2, "mitchell", 8.0), (3, "gaussian", 4.0), (2, "box", 8.0)):
        # the leaf test's bound is leaf_size pixels, n leaf_size samples: the same as the big frame's
        aa = patchcl.render(teapot, patchcl.RenderOptions(width=w, height=h, samples=n, filter=name, leaf_size=leaf,
                                                          sampler="grid",
                                                          aovs=("normal", "uv"), leaf_writes=leaf_writes))
        big = patchcl.render(teapot, patchcl.RenderOptions(width=n * w, height=n * h, aovs=("normal", "uv"),
                                                           leaf_size=n * leaf, leaf_writes=leaf_writes))
        assert aa.stats.defines["LEAF_SIZE"] == big.stats.defines["LEAF_SIZE"]
        k0, wts = filters.weights(name, filters.DEFAULT_RADIUS[name], n)
        np.testing.assert_allclose(aa.color, filters.resolve(big.color, n, k0, wts), atol=2e-6)
        np.testing.assert_allclose(aa.alpha, filters.resolve(big.alpha, n, k0, wts), atol=2e-6)
        if name == "mitchell":
            assert aa.color.min() < 0 or aa.alpha.max() > 1 or aa.alpha.min() < 0   # the negative lobes stay
        blocks = big.z.reshape(h, n, w, n).transpose(0, 2, 1, 3).reshape(h, w, n * n)
        assert np.array_equal(aa.z, blocks.min(-1))
        first = np.argmin(blocks, -1)            # the first in row order at equal depth
        jj, ii = np.divmod(first, n)
        rows = n * np.arange(h)[:, None] + jj
        cols = n * np.arange(w)[None, :] + ii
        hit = np.isfinite(aa.z)
        assert np.array_equal(aa.normal[hit], big.normal[rows, cols][hit])
        assert np.array_equal(aa.patch[hit], big.patch[rows, cols][hit])
        assert np.array_equal(aa.uv[hit], big.uv[rows, cols][hit])
        assert (aa.patch[~hit] == -1).all() and (aa.normal[~hit] == 0).all()
        assert aa.stats.launches.get("resolve") == 1 and aa.stats.samples == n


def test_one_sample_box_runs_no_resolve_and_keeps_the_frame(teapot):
    plain = patchcl.render(teapot, patchcl.RenderOptions(width=64, height=64, aovs=("normal", "uv")))
    one = patchcl.render(teapot, patchcl.RenderOptions(width=64, height=64, aovs=("normal", "uv"), samples=1,
                                                       filter="box", filter_width=1.0))
    assert "resolve" not in one.stats.launches
    for name in ("color", "alpha", "z", "normal", "patch", "uv"):
        assert getattr(plain, name).tobytes() == getattr(one, name).tobytes(), name
    wide = patchcl.render(teapot, patchcl.RenderOptions(width=64, height=64, filter="gaussian"))
    assert wide.stats.launches.get("resolve") == 1   # one sample, a wider filter: resolved


def test_scene_keys_and_cli_flags(tmp_path):
    data = json.loads(TEAPOT.read_text())
    data["image"].update({"width": 40, "height": 30, "samples": 2, "filter": "triangle", "filter_width": 3})
    path = tmp_path / "aa.json"
    path.write_text(json.dumps(data).replace('"teapot.bpt"', json.dumps(str(TEAPOT.parent / "teapot.bpt"))))
    scene = patchcl.load_scene(path)
    r = patchcl.render(scene)
    assert (r.stats.samples, r.stats.filter, r.stats.filter_radius) == (2, "triangle", 1.5)
    assert patchcl.render(scene, patchcl.RenderOptions(samples=1, filter="box", filter_width=1)).stats.samples == 1
    out = tmp_path / "aa.exr"
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(path), "-o", str(out), "--samples", "3",
                        "--filter", "lanczos", "--stats", "-q"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "3x3 stratified samples a pixel, lanczos filter 8 px wide" in p.stdout
    for flags, message in ((["--samples", "0"], "samples: expected an integer in 1..16"),
                           (["--filter-width", "-1"], "filter_width: expected a number of pixels"),
                           (["--filter", "sinc"], "invalid choice")):
        p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(path), "-o", str(out), *flags],
                           capture_output=True, text=True)
        assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr, (flags, p.stderr)


def test_verify_with_samples_casts_the_truth_at_the_same_positions(teapot, tmp_path):
    """The truth cast at the render's own sample positions (stratified: the same jitter) and resolved
    alike: the frames agree to float32 rounding but for samples within Newton's tolerance of a
    silhouette (here none or one: alpha within 1/4 of a pixel's coverage at most); the CLI prints it."""
    from patchcl import metrics, truth
    n, name = 2, "mitchell"
    r = patchcl.render(teapot, patchcl.RenderOptions(width=32, height=32, samples=n, filter=name,
                                                     aovs=("normal", "uv")))
    assert r.stats.sampler == "stratified"
    t = truth.cast(teapot, 32, 32, n, jitter=True)
    k0, wts = filters.weights(name, filters.DEFAULT_RADIUS[name], n)
    m = metrics.compare_resolved(r, t, n, k0, wts)
    assert m["alpha"]["rms"] < 2e-3 and m["color"]["rms"] < 2e-3, m
    assert m["depth_rel"]["p99"] < 1e-5 and m["normal_deg"]["p99"] < 0.01 and m["patch_mismatch"] <= 1
    p = subprocess.run([sys.executable, "-m", "patchcl", "render", str(TEAPOT), "-o", str(tmp_path / "v.png"),
                        "--width", "24", "--height", "24", "--samples", "2", "--verify", "-q"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "against the truth at the same sample positions" in p.stdout and "alpha        rms" in p.stdout


def test_a_sample_grid_beyond_the_device_is_refused_naming_samples(teapot):
    """Frame buffers of 2048x2048 at 16x16 samples a pixel (1 G samples) exceed the device's share:
    refused before anything is allocated, the message naming the samples and the sizes."""
    with pytest.raises(patchcl.RenderError, match=r"samples: a 2048x2048 image of 16x16 samples a pixel needs "
                                                  r"[0-9.]+ GiB of frame buffers"):
        patchcl.render(teapot, patchcl.RenderOptions(width=2048, height=2048, samples=16))
