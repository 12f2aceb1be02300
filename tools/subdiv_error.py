#!/usr/bin/env python3
"""Float32 error of three ways of subdividing a bicubic patch, against float64 (issue "numerical
stability").

    python tools/subdiv_error.py                      # Markdown tables, 200 random paths, 24 levels
    python tools/subdiv_error.py --json --paths 50

The three forms, each run in float32 and in float64 from the same float32-rounded control points:

* **de Casteljau**: carry the 4x4 Bezier net; a split along u halves each of the 4 u-rows (columns
  j) with the midpoint rule m01 = (b0 + b1) / 2, ..., m = (m012 + m123) / 2.
* **Catmull** (thesis chapters 3-4, "adds and shifts"): carry, at each of the 4 corners, P, P_uu,
  P_vv and P_uuvv (16 vectors). For a cubic P on [0, 1] with end values P0, P1 and end second
  derivatives D0, D1, Taylor at both ends gives P(1/2) = (P0 + P1)/2 + (P'(0) - P'(1))/4
  + (D0 + D1)/16, and P'(1) - P'(0) = (D0 + D1)/2 (P'' is linear), so

      P(1/2) = (P0 + P1)/2 - (D0 + D1)/16,      P''(1/2) = (D0 + D1)/2;

  each half, reparametrised to [0, 1], has second derivatives a quarter of the parent's:
  left = (P0, M, D0/4, (D0 + D1)/8), right = (M, P1, (D0 + D1)/8, D1/4). For the patch, a split along
  u applies this rule to the pairs (P, P_uu) and (P_vv, P_uuvv) along both u-edges (P_vv is a cubic
  in u whose second u-derivative is P_uuvv); P_vv is not rescaled by a split along u. Every
  multiplication is by a power of two (exact), so the only roundings are the three additions per
  midpoint. The state is stored as an array S[a][b] (a along u, b along v, index 0/1 = the value
  at parameter 0/1, index 2/3 = the second derivative there): S[0][0] = P(0,0), S[2][0] = P_uu(0,0),
  S[0][2] = P_vv(0,0), S[2][2] = P_uuvv(0,0), and S = T C T^T with the 1-D map T of
  `bezier_to_catmull`. The initial state is computed in float64 from the (float32-rounded) net
  and rounded once to the working dtype, as a host would upload it.
* **restriction**: what kernels/bezier.h does (restriction_rows, restrict_component;
  host/reference.py restriction_matrices): nothing is carried; each subpatch
  [u0, u0+1] 2^-lu x [v0, v0+1] 2^-lv is re-derived from the original net by two 4x4 matrices of
  blossoms, computed in the working dtype in the kernel's operation order (no fused multiply-add;
  the device compiler may contract some, which changes rounding by at most about one unit).

Measure: after each level 0..L (one halving per level), the error of the subpatch's 4 corner
points in float32 against the same form in float64, as the largest Euclidean distance over the 4
corners divided by the patch size (the diagonal of the bounding box of its float32-rounded control
net), maximised over the paths. Paths: "alternating" splits along u, v, u, ... taking a random half
each time; "random" picks the direction and the half at random; each family has --paths paths from
--seed. The JSON also holds the mean over the paths ("mean_errors") and the absolute errors
("abs_errors", world units). The float32 unit roundoff is u = 2^-24 = 5.96e-8.

Nets: "smooth" = a teapot body patch (scenes/teapot.bpt, --teapot-patch); "stiff" = that patch with
control point C[1][1] pulled 1e4 units along the patch normal at (1/3, 1/3); "cusped" = cusps in both
directions meeting at (1/2, 1/2) (u-rows follow the cuspidal cubic (0,0), (1,1), (0,1), (1,0) in
(x, z), the v-columns the same curve in (y, z), scaled by 0.7 and moved by (0.3, 0.2, 0.1) so that
float32 rounds from the first level), so P_u = P_v = 0 there; "collapsed" = teapot lid
patch 20, whose row C[0][*] is a single point (the pole).
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
U32 = 2.0**-24          # float32 unit roundoff
FORMS = ("casteljau", "catmull", "restriction")
FAMILIES = ("alternating", "random")

# The 1-D map from cubic Bezier points (b0, b1, b2, b3) to (P(0), P(1), P''(0), P''(1)).
T = np.array([[1.0, 0.0, 0.0, 0.0],
              [0.0, 0.0, 0.0, 1.0],
              [6.0, -12.0, 6.0, 0.0],
              [0.0, 6.0, -12.0, 6.0]])
# Its inverse: b1 = (2 P0 + P1)/3 - (2 D0 + D1)/18, b2 = (P0 + 2 P1)/3 - (D0 + 2 D1)/18.
T_INV = np.array([[1.0, 0.0, 0.0, 0.0],
                  [2 / 3, 1 / 3, -2 / 18, -1 / 18],
                  [1 / 3, 2 / 3, -1 / 18, -2 / 18],
                  [0.0, 1.0, 0.0, 0.0]])


def bezier_to_catmull(net, dtype=None):
    """Catmull's corner state S (..., 4, 4, 3) of Bezier nets (..., 4, 4, 3): computed in float64,
    rounded once to dtype (default: the net's)."""
    net = np.asarray(net)
    s = np.einsum("ai,...ijc,bj->...abc", T, net.astype(np.float64), T)
    return s.astype(dtype or net.dtype)


def catmull_to_bezier(state, dtype=None):
    """The Bezier nets of Catmull states (the inverse of bezier_to_catmull), via float64."""
    state = np.asarray(state)
    c = np.einsum("ia,...abc,jb->...ijc", T_INV, state.astype(np.float64), T_INV)
    return c.astype(dtype or state.dtype)


def _split(arr, along_u, rule):
    ax = -3 if along_u else -2
    first, second = rule(*(np.take(arr, k, axis=ax) for k in range(4)))
    return np.stack(first, axis=ax), np.stack(second, axis=ax)


def _casteljau_rule(b0, b1, b2, b3):
    h = b0.dtype.type(0.5)
    m01, m12, m23 = (b0 + b1) * h, (b1 + b2) * h, (b2 + b3) * h
    m012, m123 = (m01 + m12) * h, (m12 + m23) * h
    m = (m012 + m123) * h
    return (b0, m01, m012, m), (m, m123, m23, b3)


def _catmull_rule(p0, p1, d0, d1):
    t = p0.dtype.type
    s = d0 + d1
    m = (p0 + p1) * t(0.5) - s * t(0.0625)
    dm = s * t(0.125)
    return (p0, m, d0 * t(0.25), dm), (m, p1, dm, d1 * t(0.25))


def split_casteljau(net, along_u):
    """Halve Bezier nets (..., 4, 4, 3) along u (first index) or v: (first half, second half),
    in the nets' dtype."""
    return _split(np.asarray(net), along_u, _casteljau_rule)


def split_catmull(state, along_u):
    """Halve Catmull states (..., 4, 4, 3) along u or v with the midpoint rule (module docstring)."""
    return _split(np.asarray(state), along_u, _catmull_rule)


def restriction_matrix(a, b, dtype):
    """(N, 4, 4) restriction matrices for [a, b] in dtype, in kernels/bezier.h's operation order."""
    a = np.asarray(a, dtype=dtype)
    b = np.asarray(b, dtype=dtype)
    sa, sb = 1 - a, 1 - b
    rows = [[sa * sa * sa, 3 * a * sa * sa, 3 * a * a * sa, a * a * a],
            [sa * sa * sb, sa * sa * b + 2 * a * sa * sb, a * a * sb + 2 * a * sa * b, a * a * b],
            [sa * sb * sb, a * sb * sb + 2 * sa * sb * b, sa * b * b + 2 * a * sb * b, a * b * b],
            [sb * sb * sb, 3 * b * sb * sb, 3 * b * b * sb, b * b * b]]
    return np.stack([np.stack(r, -1) for r in rows], -2).astype(dtype)


def restrict(net, u0, lu, v0, lv):
    """Nets (N, 4, 4, 3) of the subpatches [u0, u0+1] 2^-lu x [v0, v0+1] 2^-lv of net (4, 4, 3),
    in net's dtype, as bezier.h restrict_component (t = Su C, then out = t Sv^T, sums left to right)."""
    dt = net.dtype
    su = restriction_matrix(u0 * 2.0**-lu, (u0 + 1) * 2.0**-lu, dt)
    sv = restriction_matrix(v0 * 2.0**-lv, (v0 + 1) * 2.0**-lv, dt)
    c = net[None]
    t = [[su[:, p, 0, None] * c[:, 0, j] + su[:, p, 1, None] * c[:, 1, j] + su[:, p, 2, None] * c[:, 2, j]
          + su[:, p, 3, None] * c[:, 3, j] for j in range(4)] for p in range(4)]
    out = [[t[p][0] * sv[:, q, 0, None] + t[p][1] * sv[:, q, 1, None] + t[p][2] * sv[:, q, 2, None]
            + t[p][3] * sv[:, q, 3, None] for q in range(4)] for p in range(4)]
    return np.stack([np.stack(r, 1) for r in out], 1)


def _corners(form, x):
    """(N, 4, 3) the 4 corner points of nets or states x (N, 4, 4, 3)."""
    k = (0, 1) if form == "catmull" else (0, 3)
    return np.stack([x[:, k[0], k[0]], x[:, k[1], k[0]], x[:, k[0], k[1]], x[:, k[1], k[1]]], 1)


def make_paths(n, levels, rng):
    """{family: (along_u (n, levels) bool, second_half (n, levels) bool)}."""
    alt = np.broadcast_to(np.arange(levels) % 2 == 0, (n, levels))
    return {"alternating": (alt.copy(), rng.random((n, levels)) < 0.5),
            "random": (rng.random((n, levels)) < 0.5, rng.random((n, levels)) < 0.5)}


def corner_history(form, net, along_u, second, dtype):
    """(levels + 1, N, 4, 3) float64 corner points of the subpatches along N paths, computed by
    `form` in dtype from net (4, 4, 3) (already rounded as wanted)."""
    n, levels = along_u.shape
    net = np.asarray(net).astype(dtype)
    out = []
    if form == "restriction":
        u0 = np.zeros(n, np.int64); v0 = np.zeros(n, np.int64)
        lu = np.zeros(n, np.int64); lv = np.zeros(n, np.int64)
        for level in range(levels + 1):
            out.append(_corners(form, restrict(net, u0, lu, v0, lv)))
            if level == levels:
                break
            du, s = along_u[:, level], second[:, level].astype(np.int64)
            u0 = np.where(du, 2 * u0 + s, u0); lu = lu + du
            v0 = np.where(du, v0, 2 * v0 + s); lv = lv + ~du
        return np.stack(out).astype(np.float64)
    split = split_catmull if form == "catmull" else split_casteljau
    x = np.broadcast_to(bezier_to_catmull(net, dtype) if form == "catmull" else net, (n, 4, 4, 3))
    for level in range(levels + 1):
        out.append(_corners(form, x))
        if level == levels:
            break
        (ua, ub), (va, vb) = split(x, True), split(x, False)
        du, s = along_u[:, level, None, None, None], second[:, level, None, None, None]
        x = np.where(du, np.where(s, ub, ua), np.where(s, vb, va))
    return np.stack(out).astype(np.float64)


def patch_size(net):
    c = np.asarray(net, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(c.max(0) - c.min(0)))


def nets(teapot_patch=4):
    """{name: (description, (4, 4, 3) float64 net)} of the measured patches."""
    from patchcl.scene import load_bpt
    tp = load_bpt(ROOT / "scenes" / "teapot.bpt")
    smooth = tp[teapot_patch]
    b3 = lambda t: np.array([(1 - t)**3, 3 * t * (1 - t)**2, 3 * t * t * (1 - t), t**3])
    bu, bv = b3(1 / 3), b3(1 / 3)
    d = lambda t: 3 * np.array([-(1 - t)**2, (1 - t)**2 - 2 * t * (1 - t), 2 * t * (1 - t) - t * t, t * t])
    pu = np.einsum("i,j,ijc->c", d(1 / 3), bv, smooth)
    pv = np.einsum("i,j,ijc->c", bu, d(1 / 3), smooth)
    normal = np.cross(pu, pv) / np.linalg.norm(np.cross(pu, pv))
    stiff = smooth.copy()
    stiff[1, 1] += 1e4 * normal
    cx, cz = np.array([0.0, 1.0, 0.0, 1.0]), np.array([0.0, 1.0, 1.0, 0.0])
    cusped = np.stack([np.broadcast_to(cx[:, None], (4, 4)), np.broadcast_to(cx[None, :], (4, 4)),
                       cz[:, None] + cz[None, :]], -1) * 0.7 + np.array([0.3, 0.2, 0.1])
    return {"smooth": (f"teapot patch {teapot_patch}", smooth),
            "stiff": (f"teapot patch {teapot_patch}, C[1][1] pulled 1e4 along its normal", stiff),
            "cusped": ("cusps in u and v meeting at (1/2, 1/2)", cusped),
            "collapsed": ("teapot lid patch 20 (row C[0][*] one point)", tp[20])}


def derivation_check(net):
    """Largest relative difference, in float64, between one Catmull split converted back to Bezier
    nets and the de Casteljau split, over both directions and halves."""
    net = np.asarray(net, dtype=np.float64)
    worst = 0.0
    for along_u in (True, False):
        for a, b in zip(split_casteljau(net, along_u),
                        (catmull_to_bezier(s) for s in split_catmull(bezier_to_catmull(net), along_u))):
            worst = max(worst, float(np.abs(a - b).max()) / patch_size(net))
    return worst


def measure(net, paths, levels, seed):
    """Errors of each form on one net: dict with size, errors[family][form] (levels + 1 floats,
    max over paths of the float32 corner error / size) and float64 agreement of the forms."""
    net32 = np.asarray(net, dtype=np.float32)
    size = patch_size(net32)
    rng = np.random.default_rng(seed)
    res = {"size": size, "errors": {}, "mean_errors": {}, "abs_errors": {}, "float64_disagreement": 0.0,
           "derivation_check": derivation_check(net32.astype(np.float64))}
    for family, (along_u, second) in make_paths(paths, levels, rng).items():
        res["errors"][family], res["mean_errors"][family], res["abs_errors"][family] = {}, {}, {}
        ref = {}
        for form in FORMS:
            c64 = corner_history(form, net32, along_u, second, np.float64)
            c32 = corner_history(form, net32, along_u, second, np.float32)
            ref[form] = c64
            per_path = np.linalg.norm(c32 - c64, axis=-1).max(-1)       # (levels + 1, paths)
            err = per_path.max(-1)
            res["abs_errors"][family][form] = err.tolist()
            res["mean_errors"][family][form] = (per_path.mean(-1) / size).tolist()
            res["errors"][family][form] = (err / size).tolist()
        for form in FORMS[1:]:
            dis = float(np.linalg.norm(ref[form] - ref["casteljau"], axis=-1).max()) / size
            res["float64_disagreement"] = max(res["float64_disagreement"], dis)
    return res


def run(paths=200, levels=24, seed=0, teapot_patch=4):
    out = {"unit_roundoff_f32": U32, "paths": paths, "levels": levels, "seed": seed, "nets": {}}
    for name, (desc, net) in nets(teapot_patch).items():
        out["nets"][name] = {"description": desc, **measure(net, paths, levels, seed)}
    return out


def markdown(res, rows=None):
    levels = res["levels"]
    rows = range(levels + 1) if rows is None else [r for r in rows if r <= levels]
    head = ["level"] + [f"{f} {fam[:3]}" for fam in FAMILIES for f in FORMS]
    lines = [f"Max over {res['paths']} paths of the float32 corner error / patch size "
             f"(alt = alternating u, v; ran = random directions; u = 2^-24 = {U32:.3g}).", ""]
    for name, r in res["nets"].items():
        lines += [f"### {name}: {r['description']}, size {r['size']:.4g}", "",
                  "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for lv in rows:
            vals = [r["errors"][fam][f][lv] for fam in FAMILIES for f in FORMS]
            lines.append(f"| {lv} | " + " | ".join(f"{v:.2e}" for v in vals) + " |")
        lines += ["", f"float64: forms agree to {r['float64_disagreement']:.1e} of the size; one Catmull split "
                      f"back to Bezier = de Casteljau to {r['derivation_check']:.1e}", ""]
    lines += [f"### level {levels}: error / size in units of u, max (and mean) over the paths of both families; "
              "absolute max", "",
              "| net | " + " | ".join(FORMS) + " | " + " | ".join(f"{f} abs" for f in FORMS) + " |",
              "|---|" + "---|" * (2 * len(FORMS))]
    for name, r in res["nets"].items():
        mx = [max(r["errors"][fam][f][levels] for fam in FAMILIES) / U32 for f in FORMS]
        mn = [max(r["mean_errors"][fam][f][levels] for fam in FAMILIES) / U32 for f in FORMS]
        ab = [max(r["abs_errors"][fam][f][levels] for fam in FAMILIES) for f in FORMS]
        lines.append(f"| {name} | " + " | ".join(f"{a:.3g} ({b:.2g})" for a, b in zip(mx, mn)) + " | "
                     + " | ".join(f"{v:.2e}" for v in ab) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=200, help="random paths per family (default 200)")
    ap.add_argument("--levels", type=int, default=24, help="levels of halving (default 24)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the paths (default 0)")
    ap.add_argument("--teapot-patch", type=int, default=4, help="the smooth teapot patch (default 4)")
    ap.add_argument("--all-levels", action="store_true", help="a table row for every level")
    ap.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    a = ap.parse_args(argv)
    if a.paths < 1 or not 1 <= a.levels <= 30:
        ap.error("--paths must be >= 1 and --levels in 1..30")
    res = run(a.paths, a.levels, a.seed, a.teapot_patch)
    if a.json:
        print(json.dumps(res))
    else:
        print(markdown(res, None if a.all_levels else (0, 1, 2, 3, 4, 6, 8, 12, 16, 20, 24, 30)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
