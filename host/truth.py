"""Ground truth by exact primary-ray casting, in float64, independent of Catmull subdivision.

Method. The camera is a pinhole, so the ray through raster point (sx, sy) meets patch P at P(u, v)
exactly where

    f(u, v) = X(u, v) - sx W(u, v) = 0   and   g(u, v) = Y(u, v) - sy W(u, v) = 0,

(X, Y, W) = view.raster_from_world @ (P, 1) being raster-homogeneous: f and g are bicubic Bezier
functions with control points X_k - sx W_k and Y_k - sy W_k. Nothing is divided by W, so a patch
reaching behind the eye needs no special case; a root counts only if its depth Z = W(u, v) > near
(the roots on the ray's backward half have W <= 0).

1. Bucketing (independent of the rays): every patch is halved by de Casteljau until the screen box
   of its part in front of the near plane (front control points and the crossings of W = near by
   the hull's edges) spans at most BOX_PX pixels; each sample point in such a box makes a
   (ray, region) pair. Regions are taken nearest first, so that depth culling bites early.
2. Isolation, level by level for all pairs at once: a region lives while its (f, g) control
   points do not lie all on one side of the origin along any of four axes (x, y and the normals
   of the net's mean u and v chords, which near a silhouette are the directions in which the hull
   is thin), to within ORIGIN_TOL_PX times W; while some W control point is > near; and while its
   smallest W is not beyond the ray's nearest hit so far. A region is *certified* to hold at most
   one root when the interval of det(grad f(s), grad g(t)) over the boxes of its derivative nets
   excludes 0 (Elber and Kim's single-solution test: by the mean value theorem on the segment
   joining two roots there would be s, t with grad f(s) parallel to grad g(t)).
3. Newton on (f, g) = 0 in the patch's own (u, v), from the region centre, for certified regions
   and for any region of area <= 2^-2 NEWTON_LEVEL (~1e-3 squared); converged when
   max(|f|, |g|) / W <= RESIDUAL_PX (it then goes on to rounding level, ~1e-13 px), accepted when
   the root lies in the region (to within UV_TOL in parameter, then clamped). A certified region
   whose root is found is finished, whatever that root's depth (<= near: no hit in it); every
   other living region is halved across the longer side of its (f, g) control net and goes on. So
   no root is given up where det J = 0 (a silhouette, a collapsed edge): such regions keep being
   halved until they certify, lose the origin, or reach width 2^-DEEP_LEVEL (~1e-9) in both
   directions, where the centre of a region whose hull still holds the origin is taken as a hit
   (such a hull spans a few 1e-8 px at most for patches up to ~30 px per unit parameter).
   Halving across the longer side matters at a collapsed edge: halving along it would only
   multiply the wedges that touch the pole. Past the Newton area at most DEEP_CAP regions (the
   nearest by smallest W) are kept per ray, a bound on the work that only bites where the ray
   meets a patch along a whole curve (a flat patch seen exactly edge-on: a hit is still found, but
   not necessarily its nearest point).
4. Per ray, the nearest accepted root over all patches (ties go to the lower patch index; a root
   found twice, from adjacent regions, is the same minimum); normal and colour are
   reference.surface_normal / reference.shade at that (patch, u, v).
"""
import dataclasses
from dataclasses import dataclass
import sys
import time

import numpy as np

from .bezier import bernstein, bernstein_d
from .camera import make_view
from .filters import sample_jitter
from .reference import shade
from .scene import exposed

BOX_PX = 4.0            # bucketing: largest screen box side of a region
BUCKET_LEVEL = 12       # bucketing: most halvings per parameter direction
NEWTON_LEVEL = 10       # Newton on uncertified regions from parameter area 2^-20 (~1e-3 squared)
DEEP_LEVEL = 30         # give up halving at parameter width 2^-30 (~1e-9)
DEEP_CAP = 32           # regions kept per ray past the Newton area (the nearest)
NEWTON_STEPS = 12
RESIDUAL_PX = 1e-10     # Newton convergence: max(|f|, |g|) / W
ORIGIN_TOL_PX = 1e-10   # slack of the origin-in-hull test, in pixels (times W)
UV_TOL = 1e-12          # slack of the root-in-region test, in parameter
CHUNK_PAIRS = 1 << 15   # (ray, region) pairs isolated together

# estimate_seconds: wall time ~ SECONDS_PER_PAIR * (candidate pairs) + bucketing, measured on the
# shared 2-core development machine with the teapot at 128, 256, 512 px: 1.7 .. 2.6e-5 s per pair
# (14k, 57k, 227k pairs; 0.35, 1.0, 6.0 s), rounded up.
SECONDS_PER_PAIR = 3e-5


@dataclass
class Truth:
    hit: np.ndarray      # (H, W) bool
    z: np.ndarray        # (H, W) float64 depth, +inf where no hit
    patch: np.ndarray    # (H, W) int64, -1 where no hit
    uv: np.ndarray       # (H, W, 2) float64, 0 where no hit
    normal: np.ndarray   # (H, W, 3) float64 unflipped world normal, 0 where no hit
    color: np.ndarray    # (H, W, 3) float64 shaded (reference.shade), scene.background where no hit
    seconds: float       # wall time of the cast


def raster_control_points(patches, view):
    """(P, 4, 4, 3) world control points -> raster-homogeneous (X, Y, W), float64, eye-relative
    (the same map as view.raster_from_world, whose translation is -M[:, :3] @ eye)."""
    m = view.raster_from_world[:, :3]
    return (np.asarray(patches, dtype=np.float64) - view.eye) @ m.T


def _bernstein(t):
    """Cubic Bernstein values and derivatives at t (N,): two (N, 4) arrays."""
    return bernstein(t), bernstein_d(t)


def _jet(ctrl, u, v):
    """Value, d/du and d/dv (each (N, 3)) of patches ctrl (N, 4, 4, 3) at (u, v)."""
    bu, du = _bernstein(u)
    bv, dv = _bernstein(v)
    cu = np.einsum("ni,nijc->njc", bu, ctrl)
    return (np.einsum("njc,nj->nc", cu, bv), np.einsum("ni,nijc,nj->nc", du, ctrl, bv),
            np.einsum("njc,nj->nc", cu, dv))


def _halve(c, along_u):
    """De Casteljau halves (first, second) of nets c (N, 4, 4, C) along u (axis 1) or v (axis 2)."""
    ax = 1 if along_u else 2
    p = np.moveaxis(c, ax, 0)
    a, b, d = (p[0] + p[1]) / 2, (p[1] + p[2]) / 2, (p[2] + p[3]) / 2
    ab, bd = (a + b) / 2, (b + d) / 2
    m = (ab + bd) / 2
    return np.stack([p[0], a, ab, m], ax), np.stack([m, bd, d, p[3]], ax)


def _take(s, sel):
    return {k: a[sel] for k, a in s.items()}


def _split(s, along_u):
    """Both halves of every region of s (a dict of arrays: net 'c', rectangle 'u0', 'v0', 'lu',
    'lv' = [u0, u0 + 1] 2^-lu x [v0, v0 + 1] 2^-lv, and payloads)."""
    out = []
    for flag in (True, False):
        t = _take(s, along_u == flag)
        if not len(t["lu"]):
            continue
        for k, half in enumerate(_halve(t["c"], flag)):
            ch = dict(t, c=half)
            if flag:
                ch["u0"], ch["lu"] = 2 * t["u0"] + k, t["lu"] + 1
            else:
                ch["v0"], ch["lv"] = 2 * t["v0"] + k, t["lv"] + 1
            out.append(ch)
    return {k: np.concatenate([o[k] for o in out]) for k in s} if out else _take(s, along_u & False)


def _along_u(xy, lu, lv, limit):
    """Split direction: across the longer side of the nets xy (N, 4, 4, 2) (the longest row of
    control polygon, in L1), as long as that side's level is below limit. (Halving a region at a
    collapsed edge along the edge would only multiply the regions that touch the pole.)"""
    eu = np.abs(np.diff(xy, axis=1)).sum((1, 3)).max(1)
    ev = np.abs(np.diff(xy, axis=2)).sum((2, 3)).max(1)
    return np.where(lu >= limit, False, np.where(lv >= limit, True, eu >= ev))


def _bounds(s):
    """Parameter rectangles (u_lo, u_hi, v_lo, v_hi) of the regions of s."""
    su, sv = 2.0 ** -s["lu"], 2.0 ** -s["lv"]
    return s["u0"] * su, (s["u0"] + 1) * su, s["v0"] * sv, (s["v0"] + 1) * sv


def _front_box(c, near):
    """Screen box (x0, x1, y0, y1) of the part of each hull c (N, 4, 4, 3) where W > near: the
    front control points and the crossings of W = near by the segments to the others."""
    X, Y, W = np.moveaxis(c.reshape(len(c), 16, 3), -1, 0)
    front = W > near
    with np.errstate(all="ignore"):
        x, y = X / W, Y / W
    lo = lambda a, m: np.where(m, a, np.inf).min(1)
    hi = lambda a, m: np.where(m, a, -np.inf).max(1)
    box = [lo(x, front), hi(x, front), lo(y, front), hi(y, front)]
    part = np.flatnonzero(front.any(1) & ~front.all(1))
    if len(part):
        Xp, Yp, Wp, fp = X[part, :, None], Y[part, :, None], W[part, :, None], front[part]
        pair = (fp[:, :, None] & ~fp[:, None, :]).reshape(len(part), -1)
        with np.errstate(all="ignore"):
            t = (Wp - near) / (Wp - W[part, None, :])
            xc = ((Xp + t * (X[part, None, :] - Xp)) / near).reshape(len(part), -1)
            yc = ((Yp + t * (Y[part, None, :] - Yp)) / near).reshape(len(part), -1)
        for k, (f, a) in enumerate([(lo, xc), (hi, xc), (lo, yc), (hi, yc)]):
            box[k][part] = (np.minimum if k % 2 == 0 else np.maximum)(box[k][part], f(a, pair))
    return box


def _bucket(clip, near, extent):
    """Step 1: regions (dict with 'c', 'patch', rectangle, 'box' (N, 4), 'wmin') whose screen box
    spans <= BOX_PX pixels (or that reached BUCKET_LEVEL), inside extent = (x0, x1, y0, y1)."""
    n = len(clip)
    z = np.zeros(n, dtype=np.int64)
    s = dict(c=clip, patch=np.arange(n, dtype=np.int64), u0=z, v0=z, lu=z, lv=z)
    done = []
    while len(s["lu"]):
        W = s["c"][..., 2].reshape(len(s["lu"]), 16)
        x0, x1, y0, y1 = _front_box(s["c"], near)
        with np.errstate(invalid="ignore"):      # regions with nothing in front: +-inf, dropped
            pad = 1e-9 + 1e-12 * np.maximum(np.abs([x0, x1, y0, y1]).max(0), 1.0)
            x0, x1, y0, y1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
        live = (W.max(1) > near) & (x1 >= extent[0]) & (x0 <= extent[1]) & (y1 >= extent[2]) & (y0 <= extent[3])
        deep = (s["lu"] >= BUCKET_LEVEL) & (s["lv"] >= BUCKET_LEVEL)
        stop = live & (((x1 - x0 <= BOX_PX) & (y1 - y0 <= BOX_PX)) | deep)
        if stop.any():
            r = _take(s, stop)
            r["box"] = np.stack([x0, x1, y0, y1], -1)[stop]
            r["wmin"] = W[stop].min(1)
            done.append(r)
        go = live & ~stop
        s = _take(s, go)
        # across the longer screen extent of the net (front regions), else the longer parameter side
        c = s["c"]
        front = (c[..., 2] > near).all((1, 2))
        with np.errstate(all="ignore"):
            xy = np.where(front[:, None, None, None], c[..., :2] / c[..., 2:], 0.0)
        along_u = np.where(front, _along_u(xy, s["lu"], s["lv"], BUCKET_LEVEL), s["lu"] <= s["lv"])
        along_u = np.where(s["lu"] >= BUCKET_LEVEL, False, np.where(s["lv"] >= BUCKET_LEVEL, True, along_u))
        s = _split(s, along_u)
    if not done:
        return None
    r = {k: np.concatenate([d[k] for d in done]) for k in done[0]}
    return _take(r, np.argsort(r["wmin"], kind="stable"))


class _Cells:
    """Sample points binned into unit cells, with a summed-area table of their counts."""

    def __init__(self, sx, sy):
        self.ox, self.oy = np.floor(sx.min()), np.floor(sy.min())
        cx, cy = (sx - self.ox).astype(np.int64), (sy - self.oy).astype(np.int64)
        self.nx, self.ny = cx.max() + 1, cy.max() + 1
        cell = cy * self.nx + cx
        self.order = np.argsort(cell, kind="stable")
        self.count = np.bincount(cell, minlength=self.nx * self.ny)
        self.start = np.cumsum(self.count) - self.count
        self.sat = np.zeros((self.ny + 1, self.nx + 1), dtype=np.int64)
        self.sat[1:, 1:] = self.count.reshape(self.ny, self.nx).cumsum(0).cumsum(1)

    def ranges(self, box):
        """Cell ranges (ix0, ix1, iy0, iy1), inclusive, of boxes (N, 4), and the points they hold."""
        ix0 = np.clip(np.floor(box[:, 0] - self.ox), 0, self.nx - 1).astype(np.int64)
        ix1 = np.clip(np.floor(box[:, 1] - self.ox), 0, self.nx - 1).astype(np.int64)
        iy0 = np.clip(np.floor(box[:, 2] - self.oy), 0, self.ny - 1).astype(np.int64)
        iy1 = np.clip(np.floor(box[:, 3] - self.oy), 0, self.ny - 1).astype(np.int64)
        a = self.sat
        held = a[iy1 + 1, ix1 + 1] - a[iy0, ix1 + 1] - a[iy1 + 1, ix0] + a[iy0, ix0]
        return (ix0, ix1, iy0, iy1), held

    def pairs(self, rng):
        """(region, point) index pairs of every point in the cells of each range."""
        ix0, ix1, iy0, iy1 = rng
        ncx = ix1 - ix0 + 1
        ncell = ncx * (iy1 - iy0 + 1)
        r = np.repeat(np.arange(len(ix0)), ncell)
        k = np.arange(len(r)) - np.repeat(np.cumsum(ncell) - ncell, ncell)
        cell = (iy0[r] + k // ncx[r]) * self.nx + ix0[r] + k % ncx[r]
        cnt = self.count[cell]
        r2 = np.repeat(r, cnt)
        k2 = np.arange(len(r2)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        return r2, self.order[np.repeat(self.start[cell], cnt) + k2]


def _axes(c):
    """Separating axes (a, b) (each (N,)) for the origin test of nets c (N, 4, 4, 3) of (f, g, W):
    the two coordinate axes and the normals of the mean u and v chords of the (f, g) net. Near a
    silhouette both chords run along the image of the contour, which is where the hull is thin, so
    the last two cut off regions that a box would keep (their number grows as 1 / sqrt(distance
    to the silhouette) with boxes alone)."""
    one, zero = np.ones(len(c)), np.zeros(len(c))
    cu = (c[:, 3, :, :2] - c[:, 0, :, :2]).sum(1)
    cv = (c[:, :, 3, :2] - c[:, :, 0, :2]).sum(1)
    return (one, zero), (zero, one), (-cu[:, 1], cu[:, 0]), (-cv[:, 1], cv[:, 0])


def _single_root(c):
    """Regions (nets c (N, 4, 4, 3) of f, g, W) certified to hold at most one root of (f, g)."""
    du, dv = np.diff(c[..., :2], axis=1), np.diff(c[..., :2], axis=2)
    rng = lambda a: (a.min((1, 2)), a.max((1, 2)))
    fu, fv, gu, gv = rng(du[..., 0]), rng(dv[..., 0]), rng(du[..., 1]), rng(dv[..., 1])
    prod = lambda a, b: np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    p, q = prod(fu, gv), prod(fv, gu)        # det = fu gv - fv gu, the factors taken apart
    lo, hi = p.min(0) - q.max(0), p.max(0) - q.min(0)
    margin = 1e-9 * (np.abs(p).max(0) + np.abs(q).max(0))
    return (lo > margin) | (hi < -margin)


def _newton(ctrl, sx, sy, u, v):
    """Newton on (f, g) = 0 from (u, v) for patches ctrl (N, 4, 4, 3) of (X, Y, W): (u, v, Z,
    residual in pixels, det d(f, g)/d(u, v) at the last point), NaN where it failed."""
    with np.errstate(all="ignore"):
        for step in range(NEWTON_STEPS + 1):
            p, pu, pv = _jet(ctrl, u, v)
            f, g = p[:, 0] - sx * p[:, 2], p[:, 1] - sy * p[:, 2]
            fu, fv = pu[:, 0] - sx * pu[:, 2], pv[:, 0] - sx * pv[:, 2]
            gu, gv = pu[:, 1] - sy * pu[:, 2], pv[:, 1] - sy * pv[:, 2]
            if step == NEWTON_STEPS:
                break
            det = fu * gv - fv * gu
            u = np.clip(u - (f * gv - g * fv) / det, -1.0, 2.0)
            v = np.clip(v - (fu * g - gu * f) / det, -1.0, 2.0)
        return u, v, p[:, 2], np.maximum(np.abs(f), np.abs(g)) / np.abs(p[:, 2]), fu * gv - fv * gu


def _weight_at(w, u, v):
    """H = sum B_i(u) B_j(v) w_ij of weight nets w (N, 4, 4) at (u, v)."""
    return np.einsum("ni,nij,nj->n", bernstein(np.clip(u, 0, 1)), w, bernstein(np.clip(v, 0, 1)))


def _kept(cull, patch, det):
    """The hits on the side their patch keeps (Scene.patch_cull; cull None: every side): the
    surface faces the viewer, its normal dP/du x dP/dv towards the eye, where det d(f, g)/d(u, v)
    < 0 (the raster's y runs down), as in kernels/write_leaves.cl."""
    if cull is None:
        return np.ones(len(patch), dtype=bool)
    c = cull[patch]
    return (c == 0) | (c * det < 0)

def _isolate(s, clip, sx, sy, near, best, hits, stats, cull=None, weights=None):
    """Steps 2-3 for the pairs s (dict: nets 'c' of (f, g, W), 'ray', 'patch', rectangle); a hit
    on a side its patch culls (cull: Scene.patch_cull) is no hit. weights (Scene.patch_weights):
    rational patches, whose depth is W / H (the regions bounded by the least and largest weight)."""
    w_lo, w_hi = (1.0, 1.0) if weights is None else (float(weights.min()), float(weights.max()))
    while len(s["lu"]):
        n = len(s["lu"])
        c = s["c"].reshape(n, 16, 3)
        F, G, W = c[..., 0], c[..., 1], c[..., 2]
        tol = ORIGIN_TOL_PX * np.abs(W).max(1)
        wmin = W.min(1)
        live = (W.max(1) > near * w_lo) & (wmin <= best[s["ray"]] * w_hi)
        for a, b in _axes(s["c"]):
            proj = a[:, None] * F + b[:, None] * G
            t = tol * np.hypot(a, b)
            live &= (proj.min(1) <= t) & (proj.max(1) >= -t)
        s, wmin = _take(s, live), wmin[live]
        if not len(s["lu"]):
            break
        stats["regions"] += len(wmin)
        lu, lv, ray = s["lu"], s["lv"], s["ray"]
        cert = _single_root(s["c"])
        small = lu + lv >= 2 * NEWTON_LEVEL
        deep = (lu >= DEEP_LEVEL) & (lv >= DEEP_LEVEL)
        done = deep.copy()
        ulo, uhi, vlo, vhi = _bounds(s)
        k = np.flatnonzero((cert | small) & ~deep)
        if len(k):
            stats["newton"] += len(k)
            u, v, z, res, det = _newton(clip[s["patch"][k]], sx[ray[k]], sy[ray[k]],
                                        (ulo[k] + uhi[k]) / 2, (vlo[k] + vhi[k]) / 2)
            ok = ((res <= RESIDUAL_PX) & (u >= ulo[k] - UV_TOL) & (u <= uhi[k] + UV_TOL)
                  & (v >= vlo[k] - UV_TOL) & (v <= vhi[k] + UV_TOL))
            if weights is not None:
                z = z / _weight_at(weights[s["patch"][k]], u, v)
            hit = ok & (z > near) & _kept(cull, s["patch"][k], det)
            if hit.any():
                stats["max_residual_px"] = max(stats["max_residual_px"], res[hit].max())
                hits.append((ray[k][hit], s["patch"][k][hit], np.clip(u[hit], 0, 1), np.clip(v[hit], 0, 1), z[hit]))
                np.minimum.at(best, ray[k][hit], z[hit])
            done[k] |= ok & cert[k]
        if deep.any():
            d = np.flatnonzero(deep)
            u, v = (ulo[d] + uhi[d]) / 2, (vlo[d] + vhi[d]) / 2
            p, pu, pv = _jet(clip[s["patch"][d]], u, v)
            z = p[:, 2] if weights is None else p[:, 2] / _weight_at(weights[s["patch"][d]], u, v)
            rx, ry = sx[ray[d]], sy[ray[d]]
            det = (pu[:, 0] - rx * pu[:, 2]) * (pv[:, 1] - ry * pv[:, 2]) - (pv[:, 0] - rx * pv[:, 2]) * (pu[:, 1] - ry * pu[:, 2])
            stats["deep"] += len(d)
            hit = (z > near) & _kept(cull, s["patch"][d], det)
            hits.append((ray[d][hit], s["patch"][d][hit], u[hit], v[hit], z[hit]))
            np.minimum.at(best, ray[d][hit], z[hit])
        keep = ~done
        crowd = np.flatnonzero(keep & small)
        if len(crowd) > DEEP_CAP:       # the nearest DEEP_CAP narrow regions per ray
            o = crowd[np.lexsort((wmin[crowd], ray[crowd]))]
            r = ray[o]
            first = np.r_[0, np.flatnonzero(r[1:] != r[:-1]) + 1]
            rank = np.arange(len(o)) - np.repeat(first, np.diff(np.r_[first, len(o)]))
            keep[o[rank >= DEEP_CAP]] = False
        s = _take(s, keep)
        s = _split(s, _along_u(s["c"][..., :2], s["lu"], s["lv"], DEEP_LEVEL))


def _setup(scene, width, height, sx, sy):
    """The view, the patches' raster-homogeneous nets (weighted where rational: W = depth * H) and
    the bucketed regions; the regions' near plane is near * the least weight (it holds every point
    in front of the real one)."""
    view = make_view(scene.camera, width, height)
    clip = raster_control_points(scene.patches, view)
    lo = 1.0
    if scene.patch_weights is not None:
        clip = clip * scene.patch_weights[..., None]
        lo = float(scene.patch_weights.min()) if len(clip) else 1.0
    pad = 1.0
    extent = (sx.min() - pad, sx.max() + pad, sy.min() - pad, sy.max() + pad)
    regions = _bucket(clip, view.near * lo, extent) if len(clip) and len(sx) else None
    return view, clip, regions


def cast_points(scene, width, height, sx, sy, progress=False):
    """Cast the rays through raster points (sx, sy) (any shape) of the width x height view of
    scene.camera: dict of arrays 'hit', 'z', 'patch', 'uv', 'normal', 'color' shaped like sx, and
    'stats' (counts of pairs, regions, Newton solves, deep acceptances, largest Newton residual)."""
    shape = np.shape(sx)
    sx, sy = (np.asarray(a, dtype=np.float64).ravel() for a in (sx, sy))
    n = len(sx)
    view, clip, regions = _setup(scene, width, height, sx, sy)
    near = view.near
    best = np.full(n, np.inf)
    hits = []
    stats = dict(pairs=0, regions=0, newton=0, deep=0, max_residual_px=0.0)
    if regions is not None:
        cells = _Cells(sx, sy)
        rng, held = cells.ranges(regions["box"])
        ends = np.cumsum(held)
        total, t_last = ends[-1], 0.0
        lo = 0
        while lo < len(held):
            hi = max(lo + 1, int(np.searchsorted(ends, ends[lo] - held[lo] + CHUNK_PAIRS, "right")))
            r, pt = cells.pairs(tuple(a[lo:hi] for a in rng))
            r += lo
            box = regions["box"][r]
            inside = (sx[pt] >= box[:, 0]) & (sx[pt] <= box[:, 1]) & (sy[pt] >= box[:, 2]) & (sy[pt] <= box[:, 3])
            r, pt = r[inside], pt[inside]
            stats["pairs"] += len(r)
            c = regions["c"][r]
            fgw = np.stack([c[..., 0] - sx[pt, None, None] * c[..., 2],
                            c[..., 1] - sy[pt, None, None] * c[..., 2], c[..., 2]], -1)
            s = dict(c=fgw, ray=pt, **{k: regions[k][r] for k in ("patch", "u0", "v0", "lu", "lv")})
            _isolate(s, clip, sx, sy, near, best, hits, stats, scene.patch_cull, scene.patch_weights)
            lo = hi
            if progress and (time.monotonic() - t_last > 1.0 or lo == len(held)):
                t_last = time.monotonic()
                print(f"patchcl: truth {width}x{height}: {100.0 * ends[lo - 1] / max(total, 1):5.1f}%",
                      file=sys.stderr, flush=True)
    out = dict(hit=np.zeros(n, dtype=bool), z=np.full(n, np.inf), patch=np.full(n, -1, dtype=np.int64),
               uv=np.zeros((n, 2)), normal=np.zeros((n, 3)),
               color=np.broadcast_to(np.asarray(scene.background, dtype=np.float64), (n, 3)).copy())
    if hits:
        ray, patch, u, v, z = (np.concatenate(a) for a in zip(*hits))
        order = np.lexsort((patch, z, ray))
        first = order[np.r_[True, ray[order][1:] != ray[order][:-1]]]
        ray, patch, u, v, z = ray[first], patch[first], u[first], v[first], z[first]
        out["hit"][ray], out["z"][ray], out["patch"][ray] = True, z, patch
        out["uv"][ray] = np.stack([u, v], -1)
        color, normal = shade(scene, patch, u, v, two_sided=True,
                              occlusion=lambda k, pts: occlusion(scene, scene.lights[k], pts))
        color = exposed(color, scene.exposure)   # as the render (RenderMan's Exposure)
        out["normal"][ray], out["color"][ray] = normal, color
    out = {k: a.reshape(shape + a.shape[1:]) for k, a in out.items()}
    out["stats"] = stats
    return out


SHADOW_RAY_RASTER = 256   # the raster the shadow rays are cast in (any: the rays go through the points; it sizes the buckets)


def occlusion(scene, light, points):
    """The fraction (0 or 1) of a spot light reaching world points (N, 3), by a shadow ray each: a
    ray cast from the light through the point (this module's exact cast, the camera at the light)
    reaches it unless it meets a surface nearer along the light's axis (by more than 1e-7 of the
    depth: the point's own surface meets it there)."""
    from .shadow import light_camera
    pts = np.asarray(points, dtype=np.float64)
    cam = light_camera(light)
    n = SHADOW_RAY_RASTER
    view = make_view(cam, n, n)
    X, Y, W = view.raster_from_world @ np.concatenate([pts, np.ones((len(pts), 1))], 1).T
    ahead = W > cam.near
    lit = np.ones(len(pts))
    if ahead.any():
        with np.errstate(all="ignore"):
            sx, sy = X[ahead] / W[ahead], Y[ahead] / W[ahead]
        from_light = dataclasses.replace(scene, camera=cam, lights=())
        r = cast_points(from_light, n, n, sx, sy)
        lit[ahead] = np.where(r["hit"] & (r["z"] < W[ahead] * (1.0 - 1e-7)), 0.0, 1.0)
    return lit


def _grid(width, height):
    i, j = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return i, j


def cast(scene, width=None, height=None, samples_per_axis=1, progress=False, jitter=False):
    """Exact primary-ray cast of scene at width x height pixels (default the scene's), n x n
    samples per pixel (n = samples_per_axis): the arrays are (H n, W n), sample (a, b) of pixel
    (i, j) at [j n + b, i n + a], which is a cast of the n-times-larger image with the same camera;
    jitter: at the stratified samples' positions (filters.sample_jitter), as the render's."""
    t0 = time.perf_counter()
    n = int(samples_per_axis)
    w, h = (width or scene.width) * n, (height or scene.height) * n
    sx, sy = _grid(w, h)
    if jitter:
        J, I = np.mgrid[0:h, 0:w]
        sx, sy = I + sample_jitter(I, J, 0), J + sample_jitter(I, J, 1)
    r = cast_points(scene, w, h, sx, sy, progress=progress)
    return Truth(hit=r["hit"], z=r["z"], patch=r["patch"], uv=r["uv"], normal=r["normal"],
                 color=r["color"], seconds=time.perf_counter() - t0)


def estimate_seconds(scene, width, height):
    """Upfront estimate of cast()'s wall time: the bucketing (step 1, a small fraction of the
    cast) is run and its (ray, region) candidate pairs counted; the time is SECONDS_PER_PAIR, a
    constant measured on the 2-core development machine, per pair."""
    t0 = time.perf_counter()
    sx, sy = _grid(width, height)
    _, _, regions = _setup(scene, width, height, sx.ravel(), sy.ravel())
    if regions is None:
        return time.perf_counter() - t0
    b = regions["box"]
    nx = np.maximum(np.floor(np.minimum(b[:, 1], width) - 0.5) - np.ceil(np.maximum(b[:, 0], 0) - 0.5) + 1, 0)
    ny = np.maximum(np.floor(np.minimum(b[:, 3], height) - 0.5) - np.ceil(np.maximum(b[:, 2], 0) - 0.5) + 1, 0)
    return 2 * (time.perf_counter() - t0) + SECONDS_PER_PAIR * float((nx * ny).sum())
