"""The NumPy reference of every kernel stage, in float64, for tests (small images only).

Same algorithm as the kernels, same decisions (leaf test, split direction, culls, caps, z-buffer key
order by depth then payload hash), but float64 throughout and level by level without a memory
budget. Tests compare the device with it: where the two differ, the kernel is wrong, or float32
rounding moved a decision that sat within rounding of a sample point (a boundary tie).
"""
from dataclasses import dataclass
import math

import numpy as np

from .camera import make_view
from .bezier import (EDGE_TOL, FOLD_FLAT, FOLD_STARTS, PINCH, REFINE_ITERATIONS, REFINE_TOL, STALL_LEVEL,
                     bernstein, bernstein2, bernstein_d)
from .patches import clip_xyw, front_bound, make_pieces
from .records import STAT_NAMES, item_hash, root_items, root_level


def restriction_matrices(a, b):
    """(N, 4, 4) matrices mapping cubic control points on [0, 1] to those on [a, b] (bezier.h)."""
    sa, sb = 1.0 - a, 1.0 - b
    S = np.empty(a.shape + (4, 4))
    S[..., 0, :] = np.stack([sa**3, 3 * a * sa**2, 3 * a * a * sa, a**3], -1)
    S[..., 1, :] = np.stack([sa * sa * sb, sa * sa * b + 2 * a * sa * sb, a * a * sb + 2 * a * sa * b, a * a * b], -1)
    S[..., 2, :] = np.stack([sa * sb * sb, a * sb * sb + 2 * sa * sb * b, sa * b * b + 2 * a * sb * b, a * b * b], -1)
    S[..., 3, :] = np.stack([sb**3, 3 * b * sb**2, 3 * b * b * sb, b**3], -1)
    return S


def clip_points(patches, view):
    """(P, 4, 4, 3) world -> (P, 4, 4, 3) raster-homogeneous (X, Y, W), float64 (patches.to_clip)."""
    return clip_xyw(patches, view).reshape(-1, 4, 4, 3)


def _restrict(ctrl, u0, lu, v0, lv):
    """(N, 16, 3) control points of the subpatches [u0, u0+1] 2^-lu x [v0, v0+1] 2^-lv of ctrl (N, 4, 4, 3)."""
    Su = restriction_matrices(u0 * 2.0**-lu, (u0 + 1) * 2.0**-lu)
    Sv = restriction_matrices(v0 * 2.0**-lv, (v0 + 1) * 2.0**-lv)
    return np.einsum("npi,nijc,nqj->npqc", Su, ctrl, Sv).reshape(-1, 16, 3)


def _box_size(ctrl, u0, lu, v0, lv, near):
    """Larger side of each subpatch's projected box; inf where it reaches behind the near plane
    (bound_split.cl: box_size)."""
    sub = _restrict(ctrl, u0, lu, v0, lv)
    W = sub[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = sub[..., 0] / W, sub[..., 1] / W
    size = np.maximum(np.ptp(x, axis=1), np.ptp(y, axis=1))
    return np.where((W > near).all(1), size, np.inf)


@dataclass
class ReferenceFrame:
    depth: np.ndarray     # (H, W) float64, +inf where empty
    patch: np.ndarray     # (H, W) int64, -1 where empty
    piece: np.ndarray     # (H, W) int64 index into pieces (patches.make_pieces), -1 where empty
    rect: np.ndarray      # (N, 4) each piece's rectangle (u0, v0, du, dv) on its patch
    u0: np.ndarray        # (H, W) the winning leaf's integer rectangle on its piece
    v0: np.ndarray
    levels: np.ndarray    # packed (lu, lv, eye splits) as in records.h
    s: np.ndarray         # (H, W) the hit's parameter in the leaf's rectangle: 0.5 = its centre
    t: np.ndarray
    counts: dict          # STAT_NAMES -> count
    items_per_level: list
    samples_written: int = 0
    samples_rejected: int = 0

    @property
    def covered(self):
        return np.isfinite(self.depth)

    def uv(self):
        """(H, W, 2) the hits' (u, v) on their patches: (u0 + s) 2^-lu on the piece, mapped by its
        rectangle."""
        lu, lv = self.levels & 0xFF, (self.levels >> 8) & 0xFF
        r = self.rect[np.maximum(self.piece, 0)] if len(self.rect) else np.zeros(self.piece.shape + (4,))
        return np.stack([r[..., 0] + r[..., 2] * (self.u0 + self.s) * 2.0**-lu,
                         r[..., 1] + r[..., 3] * (self.v0 + self.t) * 2.0**-lv], -1)


def _bicubic(c, s, t):
    """Values and partials (f, f_s, f_t) of bicubic components c (N, 16) at (s, t) (N,)."""
    Bs, Bt = bernstein(s), bernstein(t)
    Ds, Dt = bernstein_d(s), bernstein_d(t)
    c = c.reshape(-1, 4, 4)
    return (np.einsum("ni,nj,nij->n", Bs, Bt, c), np.einsum("ni,nj,nij->n", Ds, Bt, c),
            np.einsum("ni,nj,nij->n", Bs, Dt, c))


def net_folds(X, Y, W):
    """Whether each projected control net (N, 16) has triangles of both orientations
    (bound_split.cl: net_folds)."""
    P = np.stack([X, Y, W], -1).reshape(-1, 4, 4, 3)
    p, q, r, o = P[:, :3, :3], P[:, 1:, :3], P[:, :3, 1:], P[:, 1:, 1:]
    n = lambda a: np.linalg.norm(a, axis=-1)
    d1 = (p * np.cross(q - p, r - p)).sum(-1)
    d2 = (o * np.cross(r - o, q - o)).sum(-1)
    e1 = FOLD_FLAT * n(p) * n(q - p) * n(r - p)
    e2 = FOLD_FLAT * n(o) * n(r - o) * n(q - o)
    d = np.concatenate([d1.reshape(len(P), -1), d2.reshape(len(P), -1)], 1)
    e = np.concatenate([e1.reshape(len(P), -1), e2.reshape(len(P), -1)], 1)
    return (d > e).any(1) & (d < -e).any(1)


def net_pinched(x, y, size):
    """Whether one of each projected net's (N, 16) boundary curves spans at most PINCH of the
    bound's size (bound_split.cl: net_pinched)."""
    P = np.stack([x, y], -1).reshape(-1, 4, 4, 2)
    edges = np.stack([P[:, 0], P[:, 3], P[:, :, 0], P[:, :, 3]], 1)          # (N, 4 curves, 4, 2)
    extent = np.abs(edges[:, :, 1:] - edges[:, :, :1]).sum(-1).max(-1)     # (N, 4)
    return (extent <= PINCH * size[:, None]).any(1)


REFINE_STOP = REFINE_TOL / 64  # refine.h: a residual this small (samples) needs no more steps


def refine_samples(X, Y, W, sx, sy, near, folds=None, iterations=REFINE_ITERATIONS):
    """Newton on the leaf nets (X, Y, W: (N, 16)) for the (s, t) projecting onto samples (sx, sy)
    (refine.h: linear_start, refine8): from the net linearised at the centre, stopping on a
    residual below REFINE_STOP, after a step below 1e-4, or from the fourth point on outside the
    rectangle by 3/4 of it. Where folds (N,) is set, 8 starts and the nearest hit (write_leaf).
    Returns (hit, s, t, depth, residual in samples); s, t clamped onto the leaf."""
    F, G = X - sx[:, None] * W, Y - sy[:, None] * W
    half = np.full(len(X), 0.5)
    f, fs, ft = _bicubic(F, half, half)
    g, gs, gt = _bicubic(G, half, half)
    det = fs * gt - ft * gs
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.abs(det) > 0
        a0 = np.where(ok, np.clip(0.5 - (f * gt - g * ft) / det, -1.0, 2.0), 0.5)
        b0 = np.where(ok, np.clip(0.5 - (g * fs - f * gs) / det, -1.0, 2.0), 0.5)
    folds = np.zeros(len(X), dtype=bool) if folds is None else folds
    best = None
    starts = np.asarray(FOLD_STARTS)
    for start in range(starts.shape[1] if folds.any() else 1):
        a = a0 if start == 0 else np.where(folds, starts[0, start], a0)
        b = b0 if start == 0 else np.where(folds, starts[1, start], b0)
        live, last = np.ones(len(X), dtype=bool), np.zeros(len(X), dtype=bool)
        for n in range(iterations + 1):
            f, fs, ft = _bicubic(F, a, b)
            g, gs, gt = _bicubic(G, a, b)
            w = _bicubic(W, a, b)[0]
            with np.errstate(divide="ignore", invalid="ignore"):
                e2 = f * f + g * g
            live &= ~last & (e2 > REFINE_STOP**2 * w * w)
            if n >= 3:
                live &= np.maximum(np.abs(a - 0.5), np.abs(b - 0.5)) < 1.25
            if n == iterations or not live.any():
                break
            det = fs * gt - ft * gs
            live &= np.abs(det) > 0
            with np.errstate(divide="ignore", invalid="ignore"):
                da = np.where(live, (f * gt - g * ft) / det, 0.0)
                db = np.where(live, (g * fs - f * gs) / det, 0.0)
            a, b = np.where(live, np.clip(a - da, -1.0, 2.0), a), np.where(live, np.clip(b - db, -1.0, 2.0), b)
            last = live & (np.abs(da) + np.abs(db) < 1e-4)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.sqrt(e2) / w
        hit = ((w > near) & (err <= REFINE_TOL) & (a >= -EDGE_TOL) & (a <= 1 + EDGE_TOL)
               & (b >= -EDGE_TOL) & (b <= 1 + EDGE_TOL))
        cur = (hit, np.clip(a, 0, 1), np.clip(b, 0, 1), w, err)
        if best is None:
            best = cur
        else:
            take = cur[0] & (~best[0] | (cur[3] < best[3]))
            best = tuple(np.where(take, c, o) for c, o in zip(cur, best))
    return best


def subdivide(scene, width, height, max_level=30, max_eye_splits=48, leaf_size=None, refine=None):
    """Catmull subdivision of the scene into a z-buffer (kernels/bound_split.cl, leaf_sort.cl, write_leaves.cl, commit.cl);
    leaf_size and refine default to RenderOptions' defaults."""
    from .options import RenderOptions
    leaf_size = float(np.float32(RenderOptions.leaf_size if leaf_size is None else leaf_size))  # as the kernels see it
    refine = RenderOptions.refine if refine is None else refine
    view = make_view(scene.camera, width, height)
    pieces = make_pieces(scene.patches, view)
    clip = clip_points(pieces.ctrl, view)
    near = view.near
    counts = dict.fromkeys(STAT_NAMES, 0)
    roots = root_items(len(clip), root_level(len(clip), max_level, width * height))
    patch = roots["patch"].astype(np.int64)
    u0, v0 = roots["u0"].astype(np.int64), roots["v0"].astype(np.int64)
    lu, lv = roots["levels"].astype(np.int64) & 0xFF, (roots["levels"].astype(np.int64) >> 8) & 0xFF
    eye = np.zeros_like(patch)
    leaves = []
    items_per_level = []
    rejected = 0
    while len(patch):
        items_per_level.append(len(patch))
        sub = _restrict(clip[patch], u0, lu, v0, lv)
        X, Y, W = sub[..., 0], sub[..., 1], sub[..., 2]
        cls = np.full(len(patch), -1)
        along_u = np.ones(len(patch), dtype=bool)

        behind = ~(W.max(1) > near)
        straddle = ~behind & ~(W.min(1) > near)
        cls[behind] = 3
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = X / W, Y / W
        xmin, xmax, ymin, ymax = x.min(1), x.max(1), y.min(1), y.max(1)
        if straddle.any():
            k = np.flatnonzero(straddle)
            xmin[k], xmax[k], ymin[k], ymax[k] = front_bound(X[k], Y[k], W[k], near)
        todo = cls == -1
        off = todo & ((xmax < 0) | (ymax < 0) | (xmin > width) | (ymin > height))
        cls[off] = 2
        todo &= ~off
        i0 = np.maximum(np.ceil(np.maximum(xmin - 0.5, -1.0)), 0)
        i1 = np.minimum(np.floor(np.minimum(xmax - 0.5, width)), width - 1)
        j0 = np.maximum(np.ceil(np.maximum(ymin - 0.5, -1.0)), 0)
        j1 = np.minimum(np.floor(np.minimum(ymax - 0.5, height)), height - 1)
        ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
        cls[todo & ((ni == 0) | (nj == 0))] = 1
        todo &= cls == -1
        size = np.maximum(xmax - xmin, ymax - ymin)
        small = size <= leaf_size
        one = (ni == 1) & (nj == 1) & (xmin > -0.5) & (xmax < width + 0.5) & (ymin > -0.5) & (ymax < height + 0.5)
        folds = np.zeros(len(X), dtype=bool)
        if refine:
            with np.errstate(invalid="ignore"):
                folds = net_folds(X, Y, W) | (~straddle & net_pinched(x, y, size))
        leaf = todo & (small | ((leaf_size >= 1) & one)) & ((size <= 1) | ~folds)
        cls[leaf] = 0
        todo &= ~leaf
        eye_cases = todo & straddle
        eye_u = np.where(lu <= lv, lu < max_level, lv >= max_level)
        discard = (eye >= max_eye_splits) | ((lu >= max_level) & (lv >= max_level))
        cls[eye_cases & discard] = 6
        cls[eye_cases & ~discard] = 5
        along_u[eye_cases] = eye_u[eye_cases]
        split = todo & ~straddle
        deep = np.flatnonzero(split & (lu + lv >= STALL_LEVEL))
        if len(deep):
            du = np.where(lv[deep] == 0, 2, np.minimum(lu[deep], 1))
            dv = 2 - du
            up = _box_size(clip[patch[deep]], u0[deep] >> du, lu[deep] - du, v0[deep] >> dv, lv[deep] - dv, near)
            stalled = deep[~(size[deep] <= 0.9 * up)]
            cls[stalled] = 8
            split[stalled] = False

        xr, yr = x.reshape(-1, 4, 4), y.reshape(-1, 4, 4)
        eu = (np.abs(np.diff(xr, axis=1)) + np.abs(np.diff(yr, axis=1))).sum(1).max(1)
        ev = (np.abs(np.diff(xr, axis=2)) + np.abs(np.diff(yr, axis=2))).sum(2).max(1)
        u = eu >= ev
        u = np.where(np.where(u, lu >= max_level, lv >= max_level), ~u, u)
        limit = np.where(u, lu >= max_level, lv >= max_level)
        cls[split & limit] = 7
        split &= ~limit
        along_u[split] = u[split]
        cls[split] = 4

        for k, name in enumerate(STAT_NAMES[:9]):
            counts[name] += int((cls == k).sum())
        if leaf.any():
            # Each leaf writes every sample its bound holds (usually one).
            k = np.flatnonzero(leaf)
            n_i, n_j = ni[k].astype(np.int64), nj[k].astype(np.int64)
            rep = np.repeat(np.arange(len(k)), n_i * n_j)
            pos = np.arange(len(rep)) - np.repeat(np.cumsum(n_i * n_j) - n_i * n_j, n_i * n_j)
            col = i0[k][rep].astype(np.int64) + pos % n_i[rep]
            row = j0[k][rep].astype(np.int64) + pos // n_i[rep]
            kk = k[rep]
            if refine:
                hit, s_, t_, depth, _ = refine_samples(X[kk], Y[kk], W[kk], col + 0.5, row + 0.5, near,
                                                       folds=folds[kk])
                rejected += int((~hit).sum())
                kk, col, row, s_, t_, depth = kk[hit], col[hit], row[hit], s_[hit], t_[hit], depth[hit]
            else:
                b = np.array([1, 3, 3, 1]) / 8.0
                depth = np.maximum(np.einsum("p,q,npq->n", b, b, W[kk].reshape(-1, 4, 4)),
                                   np.nextafter(np.float32(near), np.float32(np.inf)))
                s_ = t_ = np.full(len(kk), 0.5)
            levels = lu | (lv << 8) | (eye << 16)
            leaves.append(dict(sample=row * width + col, depth=depth,
                               hash=item_hash(patch[kk], u0[kk], v0[kk], levels[kk]).astype(np.int64),
                               patch=patch[kk], u0=u0[kk], v0=v0[kk], levels=levels[kk], s=s_, t=t_))

        go = (cls == 4) | (cls == 5)
        gu = go & along_u
        gv = go & ~along_u
        step = np.where(cls == 5, 1, 0)
        nxt = []
        for k in (0, 1):
            nxt.append((patch[gu], 2 * u0[gu] + k, v0[gu], lu[gu] + 1, lv[gu], eye[gu] + step[gu]))
            nxt.append((patch[gv], u0[gv], 2 * v0[gv] + k, lu[gv], lv[gv] + 1, eye[gv] + step[gv]))
        patch, u0, v0, lu, lv, eye = (np.concatenate(parts) for parts in zip(*nxt))

    n = width * height
    frame = ReferenceFrame(depth=np.full(n, np.inf), patch=np.full(n, -1), piece=np.full(n, -1),
                           rect=pieces.rect, u0=np.zeros(n, np.int64),
                           v0=np.zeros(n, np.int64), levels=np.zeros(n, np.int64), s=np.zeros(n),
                           t=np.zeros(n), counts=counts, items_per_level=items_per_level,
                           samples_rejected=rejected)
    if leaves:
        L = {k: np.concatenate([d[k] for d in leaves]) for k in leaves[0]}
        frame.samples_written = len(L["sample"])
        order = np.lexsort((L["hash"], L["depth"], L["sample"]))
        s = L["sample"][order]
        first = np.ones(len(s), dtype=bool)
        first[1:] = s[1:] != s[:-1]
        win = order[first]
        for name in ("depth", "patch", "u0", "v0", "levels", "s", "t"):
            getattr(frame, name)[L["sample"][win]] = L[name][win]
        frame.piece = frame.patch.copy()
        frame.patch = np.where(frame.piece >= 0, pieces.patch[np.maximum(frame.piece, 0)], -1)
    for name in ("depth", "patch", "piece", "u0", "v0", "levels", "s", "t"):
        setattr(frame, name, getattr(frame, name).reshape(height, width))
    return frame


def evaluate_jet(ctrl, u, v):
    """Position and derivatives of patches ctrl (N, 4, 4, 3) at (u, v) (N,): dict of (N, 3),
    derivatives from the difference nets (bezier.h: evaluate_jet)."""
    Bu, Bv, Du, Dv = bernstein(u), bernstein(v), bernstein2(u), bernstein2(v)
    Eu, Ev = np.stack([1 - u, u], -1), np.stack([1 - v, v], -1)
    d_u = np.diff(ctrl, axis=1)
    d_v = np.diff(ctrl, axis=2)
    return dict(p=np.einsum("ni,nj,nijc->nc", Bu, Bv, ctrl),
                pu=3 * np.einsum("ni,nj,nijc->nc", Du, Bv, d_u),
                pv=3 * np.einsum("ni,nj,nijc->nc", Bu, Dv, d_v),
                puu=6 * np.einsum("ni,nj,nijc->nc", Eu, Bv, np.diff(ctrl, 2, axis=1)),
                pvv=6 * np.einsum("ni,nj,nijc->nc", Bu, Ev, np.diff(ctrl, 2, axis=2)),
                puv=9 * np.einsum("ni,nj,nijc->nc", Du, Dv, np.diff(d_u, axis=2)))


def uv_footprint(ctrl, u, v):
    """A sample's footprint in (u, v) (kernels/shading.h: hit_footprint): (N, 4) of (du/dx, dv/dx,
    du/dy, dv/dy), the inverse Jacobian of the projection x = X / W, y = Y / W of raster-homogeneous
    nets ctrl (N, 4, 4, 3) at (u, v) (N,)."""
    Bu, Bv, Du, Dv = bernstein(u), bernstein(v), bernstein_d(u), bernstein_d(v)
    p = np.einsum("ni,nj,nijc->nc", Bu, Bv, ctrl)
    pu = np.einsum("ni,nj,nijc->nc", Du, Bv, ctrl)
    pv = np.einsum("ni,nj,nijc->nc", Bu, Dv, ctrl)
    w = p[:, 2:]
    xy = p[:, :2] / w
    ju, jv = (pu[:, :2] - xy * pu[:, 2:]) / w, (pv[:, :2] - xy * pv[:, 2:]) / w   # d(x, y)/du, d(x, y)/dv
    inv = np.linalg.inv(np.stack([ju, jv], -1))   # rows (du, dv), columns (x, y)
    return np.stack([inv[:, 0, 0], inv[:, 1, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)


def surface_normal(ctrl, u, v):
    """normalize(dP/du x dP/dv) with the collapsed-edge limit of bezier.h: surface_normal."""
    j = evaluate_jet(ctrl, u, v)
    n = np.cross(j["pu"], j["pv"])
    scale = (j["pu"] ** 2).sum(-1) * (j["pv"] ** 2).sum(-1)
    bad = ~((n * n).sum(-1) > 1e-12 * scale) | (scale == 0)
    su = np.where(u < 0.5, 1.0, -1.0)[:, None]
    sv = np.where(v < 0.5, 1.0, -1.0)[:, None]
    limit = (su * (np.cross(j["puu"], j["pv"]) + np.cross(j["pu"], j["puv"]))
             + sv * (np.cross(j["puv"], j["pv"]) + np.cross(j["pu"], j["pvv"])))
    n = np.where(bad[:, None], limit, n)
    c = ctrl.reshape(-1, 16, 3)
    flat = ~((n * n).sum(-1) > 0)
    n = np.where(flat[:, None], np.cross(c[:, 15] - c[:, 0], c[:, 12] - c[:, 3]), n)
    flat = ~((n * n).sum(-1) > 0)
    n = np.where(flat[:, None], np.array([0.0, 0.0, 1.0]), n)
    return n / np.linalg.norm(n, axis=-1, keepdims=True), j["p"]


def rational_normal(ctrl, w, u, v):
    """(unit normal, point) of rational patches: points ctrl (N, 4, 4, 3) with weights w (N, 4, 4),
    P = Q / H, Q = sum B B w C, H = sum B B w, tangents Q_u H - Q H_u and Q_v H - Q H_v
    (write_leaves.cl: rational_normal8); the polynomial collapsed-edge limit where they vanish."""
    jq = evaluate_jet(ctrl * w[..., None], u, v)
    jh = evaluate_jet(np.repeat(w[..., None], 3, -1), u, v)
    h, hu, hv = jh["p"][:, :1], jh["pu"][:, :1], jh["pv"][:, :1]
    n = np.cross(jq["pu"] * h - jq["p"] * hu, jq["pv"] * h - jq["p"] * hv)
    bad = ~((n * n).sum(-1) > 0)
    if bad.any():
        n[bad] = surface_normal(ctrl[bad], u[bad], v[bad])[0]
    return n / np.linalg.norm(n, axis=-1, keepdims=True), jq["p"] / h


def texture_factor(scene, patch, u, v):
    """(N, 3) float64: each hit's texture factor (kernels/texture.h), the truth's form: the image
    bilinear between its texels' centres at the hit's exact (s, t) (the patch's `st` corners, else
    its (u, v)), by the material's wrap mode; 1 where the material has no texture."""
    from .texture import DEFAULT_ST, read_texels, st_at
    out = np.ones((len(patch), 3))
    st = np.broadcast_to(DEFAULT_ST, (len(patch), 4, 2)) if scene.patch_st is None else scene.patch_st[patch]
    s, t = st_at(st, u, v).T
    mat = np.asarray(scene.patch_material)[patch]
    for m in set(mat.tolist()):
        material = scene.materials[m]
        if material.texture is None:
            continue
        img = read_texels(material.texture).astype(np.float64)
        h, w, _ = img.shape
        k = mat == m
        x, y = s[k] * w - 0.5, t[k] * h - 0.5
        i, j = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = (x - i)[:, None], (y - j)[:, None]

        def at(ii, jj):
            if material.texture_wrap == "periodic":
                return img[jj % h, ii % w]
            if material.texture_wrap == "clamp":
                return img[np.clip(jj, 0, h - 1), np.clip(ii, 0, w - 1)]
            inside = ((ii >= 0) & (ii < w) & (jj >= 0) & (jj < h))[:, None]
            return np.where(inside, img[np.clip(jj, 0, h - 1), np.clip(ii, 0, w - 1)], 0.0)
        out[k] = ((1 - fy) * ((1 - fx) * at(i, j) + fx * at(i + 1, j))
                  + fy * ((1 - fx) * at(i, j + 1) + fx * at(i + 1, j + 1)))
    return out


def spot_falloff(light, c):
    """RenderMan's spotlight at cos(angle from the axis) c (kernels/shading.h: spot_falloff)."""
    outer, inner = math.cos(math.radians(light.cone_angle)), math.cos(math.radians(light.cone_angle - light.cone_delta))
    inside = c > outer
    cc = np.where(inside, c, 1.0)
    t = np.clip((cc - outer) / (inner - outer), 0.0, 1.0) if inner > outer else np.ones_like(cc)
    return np.where(inside, cc ** light.beam_distribution * t * t * (3.0 - 2.0 * t), 0.0)


def shade(scene, patch, u, v, two_sided=True, occlusion=None):
    """Colour (N, 3) and unflipped normal (N, 3) at the hits (patch, u, v) (kernels/shade.cl),
    with the eye at the origin of world axes; a textured material's colour times its texture
    (texture_factor). occlusion(k, points): the fraction of light k reaching world points (N, 3),
    for the shadowed spot lights (None: unshadowed)."""
    eye = np.asarray(scene.camera.eye, dtype=np.float64)
    ctrl = scene.patches[patch] - eye
    if scene.patch_weights is None:
        n, p = surface_normal(ctrl, u, v)
    else:
        n, p = rational_normal(ctrl, scene.patch_weights[patch], u, v)
    V = -p / np.linalg.norm(p, axis=-1, keepdims=True)
    ns = np.where(((n * V).sum(-1) < 0)[:, None] & two_sided, -n, n)
    mats = [scene.materials[m] for m in scene.patch_material[patch]]
    base = np.array([m.color for m in mats]).reshape(-1, 3)
    if any(m.texture is not None for m in mats):
        base = base * texture_factor(scene, patch, u, v)
    ka, kd, ks, ex = (np.array([getattr(m, f) for m in mats]) for f in ("ka", "kd", "ks", "exponent"))
    spec = np.array([m.specular_color for m in mats]).reshape(-1, 3)
    col = np.zeros_like(p)
    for k, light in enumerate(scene.lights):
        rad = np.asarray(light.color) * light.intensity
        if light.kind == "ambient":
            col += ka[:, None] * base * rad
            continue
        if light.kind == "distant":
            L = np.broadcast_to(np.asarray(light.to_light, dtype=np.float64), p.shape)
        else:
            d = np.asarray(light.position) - eye - p
            d2 = (d * d).sum(-1, keepdims=True)
            L, rad = d / np.sqrt(d2), rad / d2
            if light.kind == "spot":
                rad = rad * spot_falloff(light, -(L * np.asarray(light.direction)).sum(-1))[:, None]
                if light.shadow is not None and occlusion is not None:
                    rad = rad * occlusion(k, p + eye)[:, None]
        nl = (ns * L).sum(-1)
        lit = nl > 0
        R = 2 * nl[:, None] * ns - L
        rv = (R * V).sum(-1)
        specular = np.where(lit & (rv > 0), ks * np.maximum(rv, 0) ** ex, 0.0)
        col += (np.where(lit, kd * nl, 0.0)[:, None] * base + specular[:, None] * spec) * rad
    return col, n
