"""Bicubic bases and patch meshes, converted on the host in float64 to Bezier patches (thesis
Appendix A: P(u, v) = U M G M^T V^T), so that the kernels keep one code path.

A basis is RenderMan's (`Basis`): a 4 x 4 matrix M that multiplies T = [t^3, t^2, t, 1] from the
right of the geometry (one curve: P(t) = T M G) and a step, how many control points the next patch
of a mesh moves on. A patch's geometry G[i][j] has i along u and j along v (the project's
convention), so P(u, v) = U Mu G Mv^T V^T, and its Bezier control points are
C = Mb^-1 Mu G Mv^T Mb^-T (Mb: the Bezier basis); (u, v) of the converted patch is the original's.

A mesh is an nu x nv grid of control points (mesh[i][j], i along u), periodic or not in each
direction, cut into patches by RenderMan's counting: (n - 4) / step + 1 patches nonperiodic, n / step
periodic (bilinear: n - 1 and n); patch (a, b) takes the points a * step + 0..3 along u (modulo nu
where periodic) and b * step + 0..3 along v. Patches are numbered a fastest, then b (u varies
fastest, as RenderMan lists points). The mesh's (u, v) spans it whole: patch (a, b) has (s, t)
corners ((a + du) / nup, (b + dv) / nvp), du, dv in {0, 1}, for texturing.
"""
import numpy as np

BEZIER = np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 3, 0, 0], [1, 0, 0, 0]], dtype=np.float64)
BASES = {  # name -> (M, step), RenderMan's Ri*Basis and RI_*STEP
    "bezier": (BEZIER, 3),
    "b-spline": (np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]], dtype=np.float64) / 6.0, 1),
    "catmull-rom": (np.array([[-1, 3, -3, 1], [2, -5, 4, -1], [-1, 0, 1, 0], [0, 2, 0, 0]], dtype=np.float64) / 2.0, 1),
    "hermite": (np.array([[2, 1, -2, 1], [-3, -2, 3, -1], [0, 1, 0, 0], [1, 0, 0, 0]], dtype=np.float64), 2),
    "power": (np.eye(4), 4),
}
# Mb^-1, exactly: row k holds the weights of the Bezier point k on the power coefficients.
BEZIER_INVERSE = np.array([[0, 0, 0, 1], [0, 0, 1 / 3, 1], [0, 1 / 3, 2 / 3, 1], [1, 1, 1, 1]], dtype=np.float64)
PATCH_TYPES = ("bicubic", "bilinear")


class BasisError(ValueError):
    """A basis or mesh that cannot be used; the message says why (the scene adds where)."""


def basis_matrix(name_or_matrix, step=None):
    """(M, step) of a basis name (BASES) or of a 4 x 4 matrix with its step (1..4)."""
    if isinstance(name_or_matrix, str):
        if name_or_matrix not in BASES:
            raise BasisError(f"unknown basis {name_or_matrix!r} (known: {', '.join(BASES)})")
        return BASES[name_or_matrix]
    m = np.asarray(name_or_matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise BasisError("a basis matrix must be 4 x 4 finite numbers")
    if step is None or int(step) != step or not 1 <= step <= 4:
        raise BasisError(f"a basis matrix needs a step of 1 to 4, got {step!r}")
    return m, int(step)


def to_bezier(G, Mu, Mv):
    """Bezier control points (..., 4, 4, 3) of patches with geometry G (..., 4, 4, 3) in bases Mu
    (along u, the first index) and Mv (along v), in float64."""
    G = np.asarray(G, dtype=np.float64)
    if np.array_equal(Mu, BEZIER) and np.array_equal(Mv, BEZIER):   # the points as given, bit for bit
        return G.copy()
    Au = BEZIER_INVERSE @ Mu  # 4 x 4: Bezier rows from geometry rows
    Av = BEZIER_INVERSE @ Mv
    return np.einsum("ai,...ijc,bj->...abc", Au, G, Av)


def bilinear_to_bezier(corners):
    """Bicubic Bezier control points (..., 4, 4, 3) of bilinear patches given by their corners
    (..., 2, 2, 3), corner [i][j] at (u, v) = (i, j): the bilinear map at (i / 3, j / 3)."""
    c = np.asarray(corners, dtype=np.float64)
    w = np.array([[1.0, 0.0], [2 / 3, 1 / 3], [1 / 3, 2 / 3], [0.0, 1.0]])  # rows: i / 3
    return np.einsum("ai,...ijc,bj->...abc", w, c, w)


def patch_count(n, step, periodic, bilinear=False):
    """Patches along one direction of a mesh of n points (RenderMan's rules); BasisError if n does
    not fit them."""
    order, step = (2, 1) if bilinear else (4, step)
    kind = "bilinear" if bilinear else f"step {step}"
    if periodic:
        if n < order or n % step:
            raise BasisError(f"a periodic mesh ({kind}) needs a multiple of {step} points, at least {order}, got {n}")
        return n // step
    if n < order or (n - order) % step:
        raise BasisError(f"a nonperiodic mesh ({kind}) needs {order} + k * {step} points, got {n}")
    return (n - order) // step + 1


def mesh_patches(points, basis_u="bezier", basis_v="bezier", periodic=(False, False), patch_type="bicubic"):
    """A mesh's Bezier patches (P, 4, 4, 3) and their (s, t) corners (P, 4, 2), (u, v) = 00, 10,
    01, 11, spanning the mesh. points: (nu, nv, 3), or (nu, nv, 4) homogeneous (the patches then
    homogeneous too); basis_u, basis_v: (M, step) pairs (basis_matrix) or names."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] not in (3, 4):   # 4: homogeneous (w x, w y, w z, w), rational
        raise BasisError(f"a mesh is nu x nv points of 3 numbers (4: homogeneous), got shape {list(pts.shape)}")
    nu, nv = pts.shape[:2]
    bilinear = patch_type == "bilinear"
    (Mu, su), (Mv, sv) = (basis_matrix(b) if isinstance(b, str) else b for b in (basis_u, basis_v))
    if bilinear:
        su = sv = 1
    try:
        nup = patch_count(nu, su, periodic[0], bilinear)
    except BasisError as e:
        raise BasisError(f"along u, {e}") from None
    try:
        nvp = patch_count(nv, sv, periodic[1], bilinear)
    except BasisError as e:
        raise BasisError(f"along v, {e}") from None
    order = 2 if bilinear else 4
    a, b = np.meshgrid(np.arange(nup), np.arange(nvp), indexing="xy")  # b rows, a columns: a fastest
    a, b = a.ravel(), b.ravel()
    iu = (a[:, None] * su + np.arange(order)) % nu   # (P, order): within range where nonperiodic
    iv = (b[:, None] * sv + np.arange(order)) % nv
    G = pts[iu[:, :, None], iv[:, None, :]]          # (P, order, order, 3 or 4)
    patches = bilinear_to_bezier(G) if bilinear else to_bezier(G, Mu, Mv)
    s0, s1, t0, t1 = a / nup, (a + 1) / nup, b / nvp, (b + 1) / nvp
    st = np.stack([np.stack([s0, t0], -1), np.stack([s1, t0], -1), np.stack([s0, t1], -1), np.stack([s1, t1], -1)], 1)
    return np.ascontiguousarray(patches), st
