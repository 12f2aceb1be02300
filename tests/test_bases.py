"""Bicubic bases and patch meshes (host/bases.py), against direct float64 evaluation of the
general form P(u, v) = U M G M^T V^T (thesis Appendix A), with RenderMan's counting rules; and a
periodic B-spline torus rendered against the float64 ray cast (no crack at its seams)."""
import re
import warnings

import numpy as np
import pytest

import patchcl
from patchcl import truth
from patchcl.bases import BASES, BasisError, bilinear_to_bezier, mesh_patches, patch_count, to_bezier
from conftest import ROOT, boundary, scene_dict

RNG = np.random.default_rng(20)


def powers(t):
    t = np.asarray(t, dtype=np.float64)
    return np.stack([t ** 3, t ** 2, t, np.ones_like(t)], -1)


def direct(G, Mu, Mv, u, v):
    """U Mu G Mv^T V^T at each (u, v), per coordinate."""
    return np.einsum("ni,ij,jkc,lk,nl->nc", powers(u), Mu, G, Mv, powers(v))


def bezier_eval(C, u, v):
    """The Bezier patch C (4, 4, 3) at each (u, v): sum B_i(u) B_j(v) C[i][j]."""
    def bern(t):
        s = 1.0 - t
        return np.stack([s ** 3, 3 * t * s * s, 3 * t * t * s, t ** 3], -1)
    return np.einsum("ni,ijc,nj->nc", bern(np.asarray(u)), C, bern(np.asarray(v)))


CUSTOM = (RNG.normal(size=(4, 4)), 2)


@pytest.mark.parametrize("bu", list(BASES) + ["custom"])
@pytest.mark.parametrize("bv", ["bezier", "b-spline", "custom"])
def test_conversion_preserves_the_surface(bu, bv):
    """Each basis (and a random matrix), in u and v alike or mixed: the Bezier patch equals U M G
    M^T V^T at random (u, v) to 1e-12 relative to the geometry's size."""
    Mu = CUSTOM[0] if bu == "custom" else BASES[bu][0]
    Mv = CUSTOM[0] if bv == "custom" else BASES[bv][0]
    G = RNG.normal(scale=10.0, size=(4, 4, 3)) + np.array([100.0, -50.0, 3.0])
    u, v = RNG.random(64), RNG.random(64)
    want = direct(G, Mu, Mv, u, v)
    got = bezier_eval(to_bezier(G, Mu, Mv), u, v)
    scale = np.abs(want).max() * max(1.0, np.abs(Mu).sum(1).max() * np.abs(Mv).sum(1).max())
    assert np.abs(got - want).max() <= 1e-12 * scale


def test_catmull_rom_interpolates_its_inner_control_points():
    G = RNG.normal(size=(4, 4, 3))
    C = to_bezier(G, BASES["catmull-rom"][0], BASES["catmull-rom"][0])
    for (u, v), (i, j) in {(0, 0): (1, 1), (1, 0): (2, 1), (0, 1): (1, 2), (1, 1): (2, 2)}.items():
        np.testing.assert_allclose(bezier_eval(C, [u], [v])[0], G[i, j], rtol=0, atol=1e-13)


def test_bezier_basis_is_the_identity_conversion():
    """Bezier patches keep their points bit for bit (the frames of Bezier scenes are as before)."""
    G = RNG.normal(size=(4, 4, 3))
    np.testing.assert_array_equal(to_bezier(G, BASES["bezier"][0], BASES["bezier"][0]), G)


@pytest.mark.parametrize("n, step, periodic, bilinear, want", [
    (4, 3, False, False, 1), (13, 3, False, False, 4), (10, 3, False, False, 3), (7, 1, False, False, 4),
    (12, 1, True, False, 12), (8, 2, True, False, 4), (6, 2, False, False, 2), (4, 4, True, False, 1),
    (2, 1, False, True, 1), (5, 1, False, True, 4), (4, 1, True, True, 4)])
def test_renderman_patch_counts(n, step, periodic, bilinear, want):
    assert patch_count(n, step, periodic, bilinear) == want


@pytest.mark.parametrize("n, step, periodic", [(3, 1, False), (5, 3, False), (9, 2, True), (2, 1, True)])
def test_meshes_that_do_not_fit_the_counting_are_refused(n, step, periodic):
    with pytest.raises(BasisError, match="needs"):
        patch_count(n, step, periodic)


def torus_points(nu=12, nv=8, R=2.0, r=0.7):
    a = 2 * np.pi * np.arange(nu)[:, None] / nu
    b = 2 * np.pi * np.arange(nv)[None, :] / nv
    return np.stack([(R + r * np.cos(b)) * np.cos(a), (R + r * np.cos(b)) * np.sin(a), r * np.sin(b) + 0 * a], -1)


def _derivatives(C, u, v):
    """Position and every partial derivative up to order 2 of Bezier patch C at (u, v), by
    differences of the power form (exact polynomials): (6, 3)."""
    Mb = BASES["bezier"][0]
    P = np.einsum("ia,abc,jb->ijc", Mb, C, Mb)  # power coefficients: P(u, v) = U P V^T
    def d(t, k):  # k-th derivative of [t^3, t^2, t, 1]
        rows = [[t ** 3, t ** 2, t, 1], [3 * t ** 2, 2 * t, 1, 0], [6 * t, 2, 0, 0]]
        return np.array(rows[k], dtype=np.float64)
    return np.array([d(u, i) @ np.einsum("ijc,j->ic", P, d(v, j)) for i, j in
                     [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]])


def test_periodic_bspline_mesh_is_closed_and_c2():
    """Across every shared edge of the torus's 12 x 8 patches, seams included, position and all
    derivatives to order 2 agree (C2) to 1e-11 of the torus's size."""
    nu, nv = 12, 8
    patches, st = mesh_patches(torus_points(nu, nv), "b-spline", "b-spline", (True, True))
    assert patches.shape == (nu * nv, 4, 4, 3)
    grid = patches.reshape(nv, nu, 4, 4, 3)  # [b][a]: a (along u) fastest
    worst = 0.0
    for b in range(nv):
        for a in range(nu):
            for t in (0.0, 0.3, 1.0):
                here, right = grid[b, a], grid[b, (a + 1) % nu]
                worst = max(worst, np.abs(_derivatives(here, 1.0, t) - _derivatives(right, 0.0, t)).max())
                up = grid[(b + 1) % nv, a]
                worst = max(worst, np.abs(_derivatives(here, t, 1.0) - _derivatives(up, t, 0.0)).max())
    assert worst <= 1e-11 * 2.7
    # the mesh's (s, t) spans [0, 1] across the patches, patch (a, b) at (a / nu, b / nv)
    np.testing.assert_allclose(st.reshape(nv, nu, 4, 2)[2, 5, 0], [5 / nu, 2 / nv])
    np.testing.assert_allclose(st.reshape(nv, nu, 4, 2)[2, 5, 3], [6 / nu, 3 / nv])


def test_bilinear_patches_and_meshes_are_the_bilinear_map():
    corners = RNG.normal(size=(2, 2, 3))
    C = bilinear_to_bezier(corners)
    u, v = RNG.random(32), RNG.random(32)
    want = ((1 - u) * (1 - v))[:, None] * corners[0, 0] + (u * (1 - v))[:, None] * corners[1, 0] \
        + ((1 - u) * v)[:, None] * corners[0, 1] + (u * v)[:, None] * corners[1, 1]
    np.testing.assert_allclose(bezier_eval(C, u, v), want, rtol=0, atol=1e-14)
    mesh = RNG.normal(size=(4, 3, 3))
    patches, _ = mesh_patches(mesh, patch_type="bilinear", periodic=(True, False))
    assert len(patches) == 4 * 2
    np.testing.assert_allclose(patches[3][3, 0], mesh[0, 0], atol=1e-14)  # patch (3, 0) wraps to row 0


def test_mesh_hermite_steps_by_two_and_joins_continuously():
    mesh = RNG.normal(size=(6, 4, 3))   # P0 R0 P1 R1 P2 R2 along u: two patches
    patches, _ = mesh_patches(mesh, "hermite", "bezier")
    assert len(patches) == 2
    np.testing.assert_allclose(patches[0][3], patches[1][0], atol=1e-13)       # the shared edge
    np.testing.assert_allclose(patches[0][3] - patches[0][2], patches[1][1] - patches[1][0], atol=1e-13)  # C1


def _base():
    d = scene_dict([], width=32, height=32)
    d["objects"] = []
    return d


@pytest.mark.parametrize("obj, message", [
    ({"mesh": torus_points(3, 8).tolist(), "basis": "bezier"}, "objects[0].mesh: 3 x 8 points: along u, a nonperiodic"),
    ({"mesh": torus_points().tolist(), "basis": "b-splin"}, "objects[0].basis: unknown basis 'b-splin'"),
    ({"mesh": torus_points().tolist(), "basis": ["bezier", {"matrix": np.eye(4).tolist()}]},
     "objects[0].basis[1]: a basis matrix needs a step"),
    ({"mesh": torus_points().tolist(), "periodic": [True]}, "objects[0].periodic: expected true, false or"),
    ({"bpt": "teapot.bpt", "basis": "b-spline"}, "objects[0].basis: applies to 'patches' and 'mesh'"),
    ({"patches": [np.zeros((4, 4, 3)).tolist()], "periodic": True}, "objects[0].periodic: applies to 'mesh'"),
    ({"patches": [np.zeros((4, 4, 3)).tolist()], "type": "bilinear"}, "objects[0].patches[0]: expected 2 rows"),
    ({"mesh": [[[0, 0, 0]] * 4, [[0, 0, 0]] * 3]}, "objects[0].mesh[1]: expected 4 control points"),
    ({"mesh": [], "patches": []}, "give exactly one of"),
])
def test_scene_errors_name_the_key(obj, message):
    d = _base()
    d["objects"] = [obj]
    with pytest.raises(patchcl.SceneError, match=re.escape(message)):
        patchcl.scene_from_dict(d, base_dir=str(ROOT / "scenes"))


def test_scene_basis_mesh_and_type_reach_the_patches():
    """The JSON keys give the patches bases.py makes; a mesh's (s, t) spans it unless `st` is given."""
    d = _base()
    G = RNG.normal(size=(4, 4, 3))
    d["objects"] = [{"patches": [G.tolist()], "basis": ["catmull-rom", "hermite"]},
                    {"mesh": torus_points().tolist(), "basis": "b-spline", "periodic": True},
                    {"patches": [RNG.normal(size=(2, 2, 3)).tolist()], "type": "bilinear"}]
    s = patchcl.scene_from_dict(d)
    np.testing.assert_allclose(s.patches[0], to_bezier(G, BASES["catmull-rom"][0], BASES["hermite"][0]))
    want, st = mesh_patches(torus_points(), "b-spline", "b-spline", (True, True))
    np.testing.assert_allclose(s.patches[1:97], want)
    np.testing.assert_allclose(s.patch_st[1:97], st)
    assert len(s.patches) == 98


def test_torus_scene_has_no_crack_at_its_seams():
    """The periodic B-spline torus of scenes/torus.json rendered against the float64 ray cast of
    the same patches: coverage differs only on the boundary of the true set, so no pixel inside the
    surface (seams included: the mesh's wrap at a = 0 and b = 0 crosses the view) is left empty."""
    scene = patchcl.load_scene(ROOT / "scenes" / "torus.json")
    opts = patchcl.RenderOptions(width=96, height=72, samples=1)
    r = patchcl.render(scene, opts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = truth.cast(scene, 96, 72)
    assert t.hit.sum() > 1000
    mismatch = (r.alpha == 1) ^ t.hit
    assert boundary(t.hit)[mismatch].all(), np.argwhere(mismatch & ~boundary(t.hit))[:5].tolist()
