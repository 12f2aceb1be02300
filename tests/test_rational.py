"""Rational patches (`weights`, RIB `Pw`): the host keeps the surface exact (a circle stays a
circle), the device's depth is W / H, and renders match the float64 ray cast of the same rational
patches; RIB Pw gives the JSON scene's frame bit for bit."""
import warnings

import numpy as np
import pytest

import patchcl
import patchcl.truth as truth
from patchcl.bases import BASES, to_bezier
from patchcl.bezier import bernstein
from patchcl.rib import read_rib
from conftest import boundary, scene_dict

RNG = np.random.default_rng(11)


def quarter_cylinder():
    """A quarter of the unit cylinder about the line y = -0.5, z = -3 (along x), exactly: the arc a
    rational quadratic (weights 1, 1/sqrt 2, 1) raised to cubic along u, straight along v."""
    w2 = np.array([1.0, np.sqrt(0.5), 1.0])
    q2 = np.c_[np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) * w2[:, None], w2]
    q3 = np.array([q2[0], (q2[0] + 2 * q2[1]) / 3, (2 * q2[1] + q2[2]) / 3, q2[2]])
    w3, p3 = q3[:, 2], q3[:, :2] / q3[:, 2:]
    G = np.array([[[-0.8 + j / 3 * 1.6, p3[i, 1] - 0.5, p3[i, 0] - 3.0] for j in range(4)] for i in range(4)])
    return G, np.repeat(w3[:, None], 4, 1)


def cylinder_scene(weights=True, width=48):
    G, W = quarter_cylinder()
    d = scene_dict([G], width=width, height=width, eye=(0.0, 1.2, 0.0), look_at=(0.0, 0.0, -2.5))
    if weights:
        d["objects"][0]["weights"] = [W.tolist()]
    return patchcl.scene_from_dict(d)


def rational_points(C, w, u, v):
    bu, bv = bernstein(u), bernstein(v)
    q = np.einsum("ni,ijc,nj->nc", bu, C * w[..., None], bv)
    return q / np.einsum("ni,ij,nj->n", bu, w, bv)[:, None]


def test_the_rational_cylinder_is_exact_on_the_host():
    s = cylinder_scene()
    u, v = RNG.random(200), RNG.random(200)
    p = rational_points(s.patches[0], s.patch_weights[0], u, v)
    np.testing.assert_allclose(np.hypot(p[:, 1] + 0.5, p[:, 2] + 3.0), 1.0, rtol=0, atol=1e-13)


@pytest.mark.parametrize("leaf_writes", ["owned", pytest.param("atomic", marks=pytest.mark.slow)])
def test_rational_render_matches_the_rational_truth(leaf_writes):
    """Coverage differs only on the true silhouette's boundary; where both hit inside it, depth to
    1e-6 relative (W / H in float32) and the normal (Q_u H - Q H_u) x (Q_v H - Q H_v) to 0.05 degree."""
    s = cylinder_scene()
    r = patchcl.render(s, patchcl.RenderOptions(aovs=("normal",), leaf_writes=leaf_writes))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = truth.cast(s)
    hit = r.alpha == 1
    assert t.hit.sum() > 100
    assert boundary(t.hit)[hit ^ t.hit].all()
    inner = hit & t.hit & ~boundary(t.hit)
    assert (np.abs(r.z[inner] - t.z[inner]) / t.z[inner]).max() <= 1e-6
    cos = np.abs((r.normal[inner] * t.normal[inner]).sum(-1))
    assert np.degrees(np.arccos(np.minimum(cos, 1.0))).max() <= 0.05


@pytest.mark.slow
def test_the_same_weight_everywhere_is_the_polynomial_patch():
    """Weights all 2 give the surface of the unweighted control points: the same coverage, depth to
    float32 rounding (W is twice as large and divided by H = 2)."""
    G, _ = quarter_cylinder()
    d = scene_dict([G], width=40, height=40, eye=(0.0, 1.2, 0.0), look_at=(0.0, 0.0, -2.5))
    plain = patchcl.render(patchcl.scene_from_dict(d), patchcl.RenderOptions())
    d["objects"][0]["weights"] = [np.full((4, 4), 2.0).tolist()]
    twice = patchcl.render(patchcl.scene_from_dict(d), patchcl.RenderOptions())
    np.testing.assert_array_equal(twice.alpha, plain.alpha)
    hit = plain.alpha == 1
    np.testing.assert_allclose(twice.z[hit], plain.z[hit], rtol=1e-6)
    np.testing.assert_allclose(twice.color, plain.color, rtol=0, atol=1e-5)


def test_rational_b_spline_conversion_preserves_the_surface():
    """A rational (uniform NURBS) B-spline patch: the Bezier form is the homogeneous net's, to
    1e-12 relative of the direct U M (w G) M^T V^T / U M w M^T V^T."""
    G, W = RNG.normal(size=(4, 4, 3)), RNG.uniform(0.5, 2.0, size=(4, 4))
    d = scene_dict([G], width=8, height=8)
    d["objects"][0].update(weights=[W.tolist()], basis="b-spline")
    s = patchcl.scene_from_dict(d)
    M = BASES["b-spline"][0]
    u, v = RNG.random(50), RNG.random(50)
    T = lambda t: np.stack([t ** 3, t ** 2, t, np.ones_like(t)], -1)
    q = np.einsum("ni,ij,jkc,lk,nl->nc", T(u), M, np.concatenate([G * W[..., None], W[..., None]], -1), M, T(v))
    want = q[:, :3] / q[:, 3:]
    got = rational_points(s.patches[0], s.patch_weights[0], u, v)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_rib_pw_gives_the_json_weights_frame(tmp_path):
    """RIB Pw (homogeneous x w, y w, z w, w) is the JSON `weights` with the points divided out: the
    same patches to rounding, the same coverage, depth to float32 rounding."""
    G, W = quarter_cylinder()
    pw = " ".join(f"{float(x * w)!r} {float(y * w)!r} {float(z * w)!r} {float(w)!r}"
                  for j in range(4) for (x, y, z), w in zip(G[:, j], W[:, j]))
    (tmp_path / "r.rib").write_text(f'Format 32 32 1\nProjection "perspective" "fov" 60\nWorldBegin\n'
                                    f'Scale 1 1 -1\nPatch "bicubic" "Pw" [{pw}]\nWorldEnd\n')
    (frame,) = read_rib(tmp_path / "r.rib")
    doc = {"image": {"width": 32, "height": 32},
           "camera": {"eye": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov_y": 60},
           "lights": [], "materials": {"m": {"color": [1, 1, 1], "ka": 1.0, "kd": 1.0, "ks": 0.0}},
           "objects": [{"patches": [G.tolist()], "weights": [W.tolist()], "material": "m",
                        "transform": {"matrix": np.diag([1.0, 1.0, 1.0, 1.0]).tolist()}}]}
    want = patchcl.scene_from_dict(doc)
    np.testing.assert_allclose(frame.scene.patches, want.patches, rtol=0, atol=1e-15)
    np.testing.assert_allclose(frame.scene.patch_weights, want.patch_weights, rtol=0, atol=1e-15)
    a, b = (patchcl.render(x, patchcl.RenderOptions()) for x in (frame.scene, want))
    assert a.alpha.sum() > 20
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_allclose(a.z[a.alpha == 1], b.z[a.alpha == 1], rtol=1e-6)


@pytest.mark.parametrize("opts", [dict(refine=False), dict(aa="area")])
def test_rational_needs_refinement_and_samples(opts):
    with pytest.raises(patchcl.RenderError, match="rational patches"):
        patchcl.render(cylinder_scene(), patchcl.RenderOptions(**opts))


def test_weights_are_checked():
    G, W = quarter_cylinder()
    d = scene_dict([G])
    d["objects"][0]["weights"] = [(-W).tolist()]
    with pytest.raises(patchcl.SceneError, match=r"objects\[0\].weights: every weight must be a finite number > 0"):
        patchcl.scene_from_dict(d)
    d["objects"][0]["weights"] = [W[:3].tolist()]
    with pytest.raises(patchcl.SceneError, match=r"objects\[0\].weights: expected one weight per control point"):
        patchcl.scene_from_dict(d)
