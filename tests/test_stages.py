"""Kernel stages on their own against their float64 NumPy twins (host/reference.py), on small
inputs: the functions of a kernel file (kernels/write_leaves.cl with refine.h, bound_split.cl) are
built with a render's own defines and called from a test kernel, one stage at a time.

- refine (linear_start, refine8: Newton for the (s, t) that projects onto a sample) against
  reference.refine_samples on leaf nets cut from the teapot: the same hit decisions except where
  the float64 residual or (s, t) lies within float32's reach of the acceptance bounds, and where
  both hit, (s, t) within 2e-5 of the leaf and depth within 1e-5 relative.
- classify (the bound, the culls, the leaf test, the split direction) against the float64 box of
  the same subpatch and the reference's classes: the box within float32 rounding, and the same
  class except where the float64 box lies within rounding of a decision.
- the hit's (u, v) footprint (shading.h: hit_footprint, the inverse Jacobian of the projection)
  against reference.uv_footprint, and against its meaning: a step of (du/dx, dv/dx) on the float64
  surface moves the projection one sample right, (du/dy, dv/dy) one sample down; both leaf-writing
  paths and shade.cl build with it on (HIT_FOOTPRINT).
(The leaf sort, bucket_*, is tested against numpy in tests/test_render.py.)
"""
import numpy as np
import pyopencl as cl
import pytest

import patchcl
from patchcl import device as devmod
from patchcl import reference
from patchcl.camera import make_view
from patchcl.bezier import REFINE_TOL

_REFINE_HARNESS = """
__kernel void refine_stage(__global const float* nets, __global const float* samples, float near,
                           __global float* out)
{
    int i = get_global_id(0);
    float X[16], Y[16], W[16], Xp[16], Yp[16], Wp[16];
    for (int k = 0; k < 16; ++k) {
        X[k] = nets[48 * i + k]; Y[k] = nets[48 * i + 16 + k]; W[k] = nets[48 * i + 32 + k];
    }
    float3 Xc = centre_partials(X), Yc = centre_partials(Y), Wc = centre_partials(W);
    power_net(X, Xp); power_net(Y, Yp); power_net(W, Wp);
    lanes sx = vload8(2 * i, samples), sy = vload8(2 * i + 1, samples), a, b, s, t, depth, err;
    linear_start(Xc, Yc, Wc, sx, sy, &a, &b);
    lanes jac;
    lane_mask hit = refine8(Xp, Yp, Wp, a, b, sx, sy, near, &s, &t, &depth, &err, &jac);
    vstore8(select((lanes)0.0f, (lanes)1.0f, hit), 5 * i, out);
    vstore8(s, 5 * i + 1, out); vstore8(t, 5 * i + 2, out);
    vstore8(depth, 5 * i + 3, out); vstore8(err, 5 * i + 4, out);
}

"""

_CLASSIFY_HARNESS = """
__kernel void classify_stage(__global const clip_patch* patches, __global const work_item* items,
                             uint ws, uint hs, float near, __global int* cls, __global float* box_out)
{
    int i = get_global_id(0);
    float X[16], Y[16], W[16];
    sample_box box;
    int along_u = 0;
    work_item it = items[i];
    cls[2 * i] = classify(patches + it.patch, it, ws, hs, 0u, hs, near, X, Y, W, &box, &along_u);
    cls[2 * i + 1] = along_u;
    float xmin = INFINITY, xmax = -INFINITY, ymin = INFINITY, ymax = -INFINITY;
    for (int k = 0; k < 16; ++k) {
        xmin = fmin(xmin, X[k] / W[k]); xmax = fmax(xmax, X[k] / W[k]);
        ymin = fmin(ymin, Y[k] / W[k]); ymax = fmax(ymax, Y[k] / W[k]);
    }
    vstore4((float4)(xmin, xmax, ymin, ymax), i, box_out);
}
"""

_FOOTPRINT_HARNESS = """
__kernel void footprint_stage(__global const clip_patch* patches, __global const float* uv, __global float* out)
{
    int i = get_global_id(0);
    uv_footprint f = hit_footprint(patches + i, vload8(2 * i, uv), vload8(2 * i + 1, uv));
    vstore8(f.dudx, 4 * i, out); vstore8(f.dvdx, 4 * i + 1, out);
    vstore8(f.dudy, 4 * i + 2, out); vstore8(f.dvdy, 4 * i + 3, out);
}
"""


def _classes():
    """CLS_* of kernels/records.h: {name: value}."""
    import re
    text = (devmod.kernel_dir() / "records.h").read_text()
    return {m[1]: int(m[2]) for m in re.finditer(r"#define CLS_(\w+)\s+(\d+)", text)}


@pytest.fixture(scope="module")
def stage(teapot):
    """The stage kernels, built like a default render's bound_split on this device."""
    dev = devmod.select_device(None)
    ctx = devmod.shared_context(dev)
    queue = cl.CommandQueue(ctx)
    defines = devmod.kernel_defines(teapot, patchcl.RenderOptions(), devmod.has_atomic64(dev),
                                    **devmod.device_traits(dev))
    prog = cl.Program(ctx, devmod.program_source("subdivide") + _REFINE_HARNESS + _CLASSIFY_HARNESS
                      + _FOOTPRINT_HARNESS).build(options=devmod.build_options("subdivide", defines))
    return ctx, queue, {"refine": prog, "classify": prog, "footprint": prog, "defines": defines}


def _leaf_nets(teapot, size, level, rng, count):
    """`count` leaves of the teapot at size x size: raster-homogeneous nets (N, 16, 3) of random
    subpatches 2^-level of a patch on a side, wholly in front of the eye."""
    view = make_view(teapot.camera, size, size)
    ctrl = reference.clip_points(teapot.patches, view)
    p = rng.integers(0, len(ctrl), 4 * count)
    u0, v0 = rng.integers(0, 2**level, (2, 4 * count))
    nets = reference._restrict(ctrl[p], u0, level, v0, level)
    return nets[(nets[..., 2] > view.near).all(1)][:count], view.near


def test_refine_matches_the_float64_newton(teapot, stage):
    ctx, queue, prog = stage
    rng = np.random.default_rng(7)
    nets, near = _leaf_nets(teapot, 256, 4, rng, 96)
    n = len(nets)
    X, Y, W = nets[..., 0], nets[..., 1], nets[..., 2]
    x, y = X / W, Y / W
    # as write_leaf does: screen coordinates from the box's first sample, samples at integer offsets
    x0, y0 = np.floor(x.min(1) - 0.5) + 0.5, np.floor(y.min(1) - 0.5) + 0.5
    Xs, Ys = X - x0[:, None] * W, Y - y0[:, None] * W
    nx, ny = np.ceil(x.max(1) - x0), np.ceil(y.max(1) - y0)
    sx = np.floor(rng.random((n, 8)) * nx[:, None]).astype(np.float32)
    sy = np.floor(rng.random((n, 8)) * ny[:, None]).astype(np.float32)
    nets32 = np.concatenate([Xs, Ys, W], 1).astype(np.float32)            # (n, 48)
    samples = np.stack([sx, sy], 1).astype(np.float32)                     # (n, 2, 8)
    mf = cl.mem_flags
    nets_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=nets32)
    samples_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=samples)
    out = np.empty((n, 5, 8), np.float32)
    out_g = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    prog["refine"].refine_stage(queue, (n,), None, nets_g, samples_g, np.float32(near), out_g)
    cl.enqueue_copy(queue, out, out_g)
    hit, s, t, depth, err = (out[:, k].ravel() for k in range(5))
    hit = hit > 0
    f64 = nets32.astype(np.float64)
    rep = lambda a: np.repeat(a, 8, axis=0)
    r_hit, r_s, r_t, r_depth, r_err = reference.refine_samples(
        rep(f64[:, :16]), rep(f64[:, 16:32]), rep(f64[:, 32:]), sx.ravel().astype(np.float64),
        sy.ravel().astype(np.float64), near)
    assert r_hit.sum() >= 60 and (~r_hit).sum() >= 60      # both outcomes are exercised
    # a decision may differ only where float32 can move it: the residual near the tolerance, or
    # (s, t) at the edge of the leaf
    tie = ((np.abs(r_err - REFINE_TOL) < 0.25 * REFINE_TOL)
           | (np.minimum(np.minimum(r_s, 1 - r_s), np.minimum(r_t, 1 - r_t)) < 1e-4))
    assert not (hit != r_hit)[~tie].any(), np.flatnonzero((hit != r_hit) & ~tie)[:5]
    assert (hit != r_hit).sum() <= 2
    both = hit & r_hit
    np.testing.assert_allclose(np.clip(s[both], 0, 1), r_s[both], rtol=0, atol=2e-5)
    np.testing.assert_allclose(np.clip(t[both], 0, 1), r_t[both], rtol=0, atol=2e-5)
    np.testing.assert_allclose(depth[both], r_depth[both], rtol=1e-5)
    assert (err[both] <= REFINE_TOL).all()


def test_classify_bounds_and_classes_match_float64(teapot, stage):
    """Random subpatches of every level from 0 to 10 of the teapot at 128x96, the camera zoomed to
    fov_y 12 so that much of it lies off screen: classify's bound against the float64 box of the
    same subpatch, and its class against the decisions that box gives."""
    from patchcl.records import WORK_ITEM
    from patchcl.patches import to_clip
    ctx, queue, prog = stage
    rng = np.random.default_rng(3)
    import dataclasses
    w, h = 128, 96
    view = make_view(dataclasses.replace(teapot.camera, fov_y=12.0), w, h)
    n = 2048
    levels = rng.integers(0, 11, n)
    items = np.zeros(n, WORK_ITEM)
    items["patch"] = rng.integers(0, len(teapot.patches), n)
    items["u0"] = (rng.random(n) * 2.0**levels).astype(np.uint32)
    items["v0"] = (rng.random(n) * 2.0**levels).astype(np.uint32)
    items["levels"] = levels | (levels << 8)
    clip = to_clip(teapot.patches, view)
    mf = cl.mem_flags
    clip_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=clip)
    items_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=items)
    cls = np.empty((n, 2), np.int32)
    box = np.empty((n, 4), np.float32)
    cls_g, box_g = cl.Buffer(ctx, mf.WRITE_ONLY, cls.nbytes), cl.Buffer(ctx, mf.WRITE_ONLY, box.nbytes)
    prog["classify"].classify_stage(queue, (n,), None, clip_g, items_g, np.uint32(w), np.uint32(h), np.float32(view.near),
                        cls_g, box_g)
    cl.enqueue_copy(queue, cls, cls_g)
    cl.enqueue_copy(queue, box, box_g)
    ctrl = clip["x"].astype(np.float64), clip["y"].astype(np.float64), clip["w"].astype(np.float64)
    ctrl = np.stack(ctrl, -1).reshape(-1, 4, 4, 3)
    sub = reference._restrict(ctrl[items["patch"]], items["u0"].astype(np.float64), levels,
                              items["v0"].astype(np.float64), levels)
    front = (sub[..., 2] > view.near).all(1)
    x, y = sub[..., 0] / sub[..., 2], sub[..., 1] / sub[..., 2]
    want = np.stack([x.min(1), x.max(1), y.min(1), y.max(1)], -1)
    scale = np.maximum(np.abs(want).max(1), 1.0)[:, None]
    assert front.mean() > 0.9
    # the bound within float32 rounding of the float64 box (a few units in the last place of the
    # raster coordinates)
    assert (np.abs(box[front] - want[front]) <= 2e-5 * scale[front] + 1e-5).all()
    # off screen in float64 clear of the frame's edges: culled; a box inside the frame and wider
    # than a leaf: split
    cls_of = _classes()
    off = front & ((want[:, 1] < -0.01) | (want[:, 3] < -0.01) | (want[:, 0] > w + 0.01) | (want[:, 2] > h + 0.01))
    assert off.sum() > 50 and (cls[off, 0] == cls_of["OFFSCREEN"]).all()
    big = front & ~off & (np.maximum(want[:, 1] - want[:, 0], want[:, 3] - want[:, 2]) > 16 * 1.01) \
        & (want[:, 0] > 0) & (want[:, 2] > 0) & (want[:, 1] < w) & (want[:, 3] < h)
    assert big.sum() > 50 and (cls[big, 0] == cls_of["SPLIT"]).all()
    behind = (sub[..., 2] <= view.near).all(1)
    assert (cls[behind, 0] == cls_of["BEHIND"]).all()
    # a split runs along the parameter direction whose net is longer on screen (split_along_u)
    for k in np.flatnonzero(big)[:200]:
        P = np.stack([x[k], y[k]], -1).reshape(4, 4, 2)
        eu = np.abs(np.diff(P, axis=0)).sum(-1).sum(0).max()
        ev = np.abs(np.diff(P, axis=1)).sum(-1).sum(1).max()
        if abs(eu - ev) > 1e-3 * max(eu, ev):
            assert cls[k, 1] == (eu >= ev), k


def test_footprint_matches_float64_and_its_meaning(teapot, stage):
    """hit_footprint at random (u, v) of the teapot's patches at 256x256 against the float64 inverse
    Jacobian (relative 1e-3 of the footprint's size: float32 partials, divided), and the float64
    projection moved by each footprint column: one sample along x, then along y, to 1e-3 sample
    (central differences)."""
    from patchcl.patches import to_clip
    ctx, queue, prog = stage
    rng = np.random.default_rng(11)
    view = make_view(teapot.camera, 256, 256)
    clip = to_clip(teapot.patches, view)
    n = len(clip)
    uv = rng.uniform(0.05, 0.95, (n, 2, 8)).astype(np.float32)
    mf = cl.mem_flags
    clip_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=clip)
    uv_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=uv)
    out = np.empty((n, 4, 8), np.float32)
    out_g = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    prog["footprint"].footprint_stage(queue, (n,), None, clip_g, uv_g, out_g)
    cl.enqueue_copy(queue, out, out_g)
    got = out.transpose(0, 2, 1).reshape(-1, 4).astype(np.float64)
    ctrl = np.stack([clip["x"], clip["y"], clip["w"]], -1).astype(np.float64).reshape(-1, 4, 4, 3)
    ctrl = np.repeat(ctrl, 8, axis=0)
    u, v = uv[:, 0].ravel().astype(np.float64), uv[:, 1].ravel().astype(np.float64)
    want = reference.uv_footprint(ctrl, u, v)
    size = np.abs(want).max(1)
    ok = np.isfinite(size) & (size < 1.0)   # seen edge on, the inverse is ill-conditioned in float32
    assert ok.mean() > 0.9
    np.testing.assert_array_less(np.abs(got - want)[ok].max(1), 1e-3 * size[ok])

    def project(uu, vv):
        p = np.einsum("ni,nj,nijc->nc", bernstein(uu), bernstein(vv), ctrl)
        return p[:, :2] / p[:, 2:]

    from patchcl.bezier import bernstein
    h = 1e-4   # of a sample, in central differences: far below the tolerance
    for k, unit in ((0, (1.0, 0.0)), (2, (0.0, 1.0))):
        du, dv = h * want[:, k], h * want[:, k + 1]
        step = (project(u + du, v + dv) - project(u - du, v - dv)) / (2 * h)
        np.testing.assert_allclose(step[ok], np.broadcast_to(unit, step.shape)[ok], atol=1e-3)


def test_footprint_builds_into_both_shading_paths(teapot, stage):
    """With HIT_FOOTPRINT on, write_tiles, write_leaves and shade.cl build (the hit's footprint is
    wired into both paths' shading_hit, ready for a texture)."""
    ctx = stage[0]
    for owned in (True, False):
        defines = {**stage[2]["defines"], "HIT_FOOTPRINT": True, "OWNED_TILES": owned}
        names = ("write_tiles",) if owned else ("write_leaves",)
        prog = cl.Program(ctx, devmod.program_source("subdivide")).build(
            options=devmod.build_options("subdivide", defines))
        assert set(names) <= {k.function_name for k in prog.all_kernels()}
        prog = cl.Program(ctx, devmod.program_source("shade")).build(options=devmod.build_options("shade", defines))
        assert "shade" in {k.function_name for k in prog.all_kernels()}
