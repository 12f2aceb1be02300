"""host/metrics.py on hand-built buffers with known answers, and on one small real render."""
from types import SimpleNamespace

import numpy as np
import pytest

import patchcl
from patchcl import metrics
from patchcl.camera import make_view
from conftest import flat_patch, make_scene


def _truth(hit, z=5.0, normal=(0, 0, -1), color=0.5, uv=None, seconds=0.0):
    hit = np.asarray(hit, dtype=bool)
    h, w = hit.shape
    zz = np.where(hit, np.broadcast_to(np.asarray(z, dtype=np.float64), hit.shape), np.inf)
    n = np.broadcast_to(np.asarray(normal, dtype=np.float64), (h, w, 3)).copy()
    c = np.broadcast_to(np.asarray(color, dtype=np.float64), (h, w, 3)).copy()
    return SimpleNamespace(hit=hit, z=zz, patch=np.where(hit, 0, -1).astype(np.int64),
                           uv=np.zeros((h, w, 2)) if uv is None else uv, normal=n, color=c, seconds=seconds)


def _render(hit, z=5.0, normal=(0, 0, -1), color=0.5, uv=None, patch=None):
    hit = np.asarray(hit, dtype=bool)
    h, w = hit.shape
    zz = np.where(hit, np.broadcast_to(np.asarray(z, dtype=np.float64), hit.shape), np.inf)
    return SimpleNamespace(
        alpha=hit.astype(np.float32), z=zz.astype(np.float32),
        normal=None if normal is None else np.broadcast_to(np.asarray(normal, np.float32), (h, w, 3)).copy(),
        patch=patch, uv=uv, color=np.broadcast_to(np.asarray(color, np.float32), (h, w, 3)).copy())


_CAM = SimpleNamespace(eye=(0.0, 0.0, 0.0), look_at=(0.0, 0.0, -1.0), up=(0.0, 1.0, 0.0), fov_y=90.0, near=0.1)


def _square(size=12, lo=2, hi=10):
    hit = np.zeros((size, size), dtype=bool)
    hit[lo:hi, lo:hi] = True
    return hit


def test_silhouette_edges_of_a_square_and_of_an_occluding_contour():
    hit = _square()
    edge = metrics.silhouette_edges(hit, np.where(hit, 5.0, np.inf))
    ring_in = hit & ~np.pad(np.ones((6, 6), bool), 3)              # the square's border (28 px)
    ring_out = np.pad(np.ones((10, 10), bool), 1) & ~hit           # 4-neighbours outside it
    ring_out[1, 1] = ring_out[1, 10] = ring_out[10, 1] = ring_out[10, 10] = False  # corners: only diagonal
    assert np.array_equal(edge, ring_in | ring_out)
    # a depth step of 10% inside a fully covered image is an edge on both sides; 1% is not
    full = np.ones((4, 6), dtype=bool)
    z = np.full((4, 6), 10.0)
    z[:, 3:] = 11.0
    assert np.array_equal(metrics.silhouette_edges(full, z), np.broadcast_to(np.isin(np.arange(6), [2, 3]), (4, 6)))
    z[:, 3:] = 10.1
    assert not metrics.silhouette_edges(full, z).any()
    assert metrics.silhouette_edges(full, z, depth_jump=0.005).sum() == 8


def test_extra_ring_pixel_is_one_silhouette_mismatch_and_a_hole_one_interior():
    truth = _truth(_square())
    ours = _square()
    ours[1, 5] = True          # just outside the top edge
    ours[5, 5] = False         # three pixels inside every edge: interior
    m = metrics.compare(_render(ours), truth, np.zeros((1, 4, 4, 3)), make_view(_CAM, 12, 12))
    c = m["coverage"]
    assert (c["ours_only_silhouette"], c["ours_only_interior"], c["truth_only_silhouette"],
            c["truth_only_interior"]) == (1, 0, 0, 1)
    # edge pixels: the square's 28 border pixels and the 32 outside them (not the diagonal corners);
    # adjacent: all but the 4x4 core [4:8]^2 and the 4 image corners (2 pixels from the nearest edge)
    assert m["silhouette_edge_pixels"] == 60
    assert m["silhouette_adjacent_pixels"] == 144 - 16 - 4
    assert c["fraction"]["ours_only_silhouette"] == pytest.approx(1 / 124)
    assert c["fraction"]["truth_only_interior"] == pytest.approx(1 / 124)
    assert (m["samples"], m["hit_truth"], m["hit_ours"], m["hit_both"]) == (144, 64, 64, 63)
    # a missing pixel on the square's border is a silhouette mismatch
    ours[2, 7] = False
    m = metrics.compare(_render(ours), truth, np.zeros((1, 4, 4, 3)), make_view(_CAM, 12, 12))
    assert m["coverage"]["truth_only_silhouette"] == 1


def test_depth_relative_error_statistics():
    hit = _square(8, 0, 8)
    z_t = np.full((8, 8), 4.0)
    z_r = z_t.copy()
    z_r[0, :] = 4.0 * (1 + 1e-3)          # 8 samples 1e-3 too far
    z_r[1, 0] = 4.0 * (1 - 0.25)          # one 0.25 too near
    m = metrics.compare(_render(hit, z=z_r), _truth(hit, z=z_t), np.zeros((1, 4, 4, 3)), make_view(_CAM, 8, 8))
    d = m["depth_rel"]
    assert d["n"] == 64
    assert d["max"] == pytest.approx(0.25, rel=1e-6)
    assert d["mean"] == pytest.approx((8e-3 + 0.25) / 64, rel=1e-4)
    want_p99 = np.percentile(np.r_[np.zeros(55), np.full(8, 1e-3), 0.25], 99)
    assert d["p99"] == pytest.approx(want_p99, rel=1e-4)


@pytest.mark.parametrize("degrees", [0.01, 7.0, 90.0, 180.0])
def test_normal_angle_of_a_known_rotation_is_signed(degrees):
    hit = np.ones((3, 4), dtype=bool)
    a = np.radians(degrees)
    n_t = np.array([0.0, 0.0, 1.0])
    n_r = np.array([np.sin(a), 0.0, np.cos(a)]) * 3.0        # unnormalised on purpose
    m = metrics.compare(_render(hit, normal=n_r), _truth(hit, normal=n_t), np.zeros((1, 4, 4, 3)),
                        make_view(_CAM, 4, 3))
    s = m["normal_deg"]
    assert s["n"] == 12
    for k in ("max", "p99", "mean"):
        assert s[k] == pytest.approx(degrees, rel=1e-4, abs=2e-5)   # float32 render normals


def test_missing_aovs_give_none():
    hit = _square()
    m = metrics.compare(_render(hit, normal=None), _truth(hit), np.zeros((1, 4, 4, 3)), make_view(_CAM, 12, 12))
    assert m["normal_deg"] is None and m["geometric_px"] is None
    empty = np.zeros((4, 4), dtype=bool)
    m = metrics.compare(_render(empty), _truth(empty), np.zeros((1, 4, 4, 3)), make_view(_CAM, 4, 4))
    assert m["depth_rel"] is None and m["normal_deg"] is None
    assert m["silhouette_adjacent_pixels"] == 0 and m["coverage"]["fraction"]["ours_only_interior"] is None
    assert "n/a" in metrics.format_metrics(m)


def test_geometric_distance_of_uv_offset_on_a_flat_patch():
    # Camera at the origin looking down -Z, fov 90, 16x16: f = 8. The flat patch at depth 4 images
    # the raster box [-8, 24]^2 with u along x and v along y, so d(raster)/d(u, v) = 32 pixels.
    size, depth, f = 16, 4.0, 8.0
    wx = lambda rx: (rx - size / 2) * depth / f
    wy = lambda ry: (size / 2 - ry) * depth / f
    patch = flat_patch([(wx(-8), wy(-8), -depth), (wx(24), wy(-8), -depth),
                        (wx(-8), wy(24), -depth), (wx(24), wy(24), -depth)])
    view = make_view(_CAM, size, size)
    i, j = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    u, v = (i + 8) / 32, (j + 8) / 32
    hit = np.ones((size, size), dtype=bool)
    hit[0, 0] = False                                        # an empty sample is not measured
    pid = np.where(hit, 0, -1).astype(np.int32)
    exact = np.stack([u, v], -1)
    m = metrics.compare(_render(hit, z=depth, uv=exact, patch=pid), _truth(hit, z=depth), patch[None], view)
    assert m["geometric_px"]["n"] == size * size - 1
    assert m["geometric_px"]["max"] < 1e-9
    offset = exact + np.array([3.0, 4.0]) / 32                # (3, 4) pixels: 5 pixels away
    offset[5, 7] += np.array([6.0, 8.0]) / 32                 # one sample 15 pixels away
    g = metrics.compare(_render(hit, z=depth, uv=offset, patch=pid), _truth(hit, z=depth), patch[None],
                        view)["geometric_px"]
    assert g["max"] == pytest.approx(15.0, rel=1e-9)
    assert g["mean"] == pytest.approx((5.0 * 254 + 15.0) / 255, rel=1e-9)
    assert g["p99"] == pytest.approx(5.0, rel=1e-9)


def test_psnr_of_a_constant_offset():
    hit = _square()
    m = metrics.compare(_render(hit, color=0.5 + 0.01), _truth(hit, color=0.5), np.zeros((1, 4, 4, 3)),
                        make_view(_CAM, 12, 12))
    img = m["image"]
    assert img["peak"] == 1.0
    assert img["psnr_db"] == pytest.approx(40.0, abs=1e-4)     # 20 log10(1 / 0.01); float32 0.51
    assert img["max_abs"] == pytest.approx(0.01, rel=1e-5)
    assert img["rms"] == pytest.approx(0.01, rel=1e-5)
    colour = np.full((12, 12, 3), 0.25, np.float32)
    colour[3, 7, 2] = 1.25                                     # one channel of one pixel off by 1
    r = _render(hit)
    r.color = colour
    img = metrics.compare(r, _truth(hit, color=0.25), np.zeros((1, 4, 4, 3)), make_view(_CAM, 12, 12))["image"]
    assert img["max_abs"] == pytest.approx(1.0) and img["max_at"] == (7, 3, 2)
    assert img["psnr_db"] == pytest.approx(10 * np.log10(144 * 3), rel=1e-9)
    same = metrics.compare(_render(hit), _truth(hit), np.zeros((1, 4, 4, 3)), make_view(_CAM, 12, 12))["image"]
    assert same["psnr_db"] == np.inf and same["max_abs"] == 0


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match="4x3"):
        metrics.compare(_render(np.ones((3, 4), bool)), _truth(np.ones((4, 4), bool)), np.zeros((1, 4, 4, 3)),
                        make_view(_CAM, 4, 3))


def test_small_render_of_a_flat_patch_against_an_analytic_truth():
    size, depth = 32, 5.0
    f = size / 2.0
    x0, x1, y0, y1 = 5.25, 25.75, 4.25, 20.75
    wx = lambda rx: (rx - size / 2.0) * depth / f
    wy = lambda ry: (size / 2.0 - ry) * depth / f
    patch = flat_patch([(wx(x0), wy(y0), -depth), (wx(x1), wy(y0), -depth),
                        (wx(x0), wy(y1), -depth), (wx(x1), wy(y1), -depth)])
    scene = make_scene([patch], width=size, height=size)
    r = patchcl.render(scene, patchcl.RenderOptions(width=size, height=size, aovs=("normal", "uv")))
    i, j = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    hit = (i >= x0) & (i <= x1) & (j >= y0) & (j <= y1)
    uv = np.stack([(i - x0) / (x1 - x0), (j - y0) / (y1 - y0)], -1)
    colour = np.where(hit[..., None], 1.25 * np.array([0.5, 0.6, 0.7]), 0.0)  # ambient 0.25 + N.L 1
    truth = SimpleNamespace(hit=hit, z=np.where(hit, depth, np.inf), patch=np.where(hit, 0, -1),
                            uv=uv, normal=np.broadcast_to([0.0, 0.0, -1.0], (size, size, 3)), color=colour,
                            seconds=0.0)
    m = metrics.compare(r, truth, scene.patches, r.view)
    text = metrics.format_metrics(m)
    assert "depth rel" in text and "PSNR" in text
    assert m["hit_both"] == m["hit_truth"] == m["hit_ours"] == hit.sum()
    assert sum(v for k, v in m["coverage"].items() if k != "fraction") == 0
    assert m["silhouette_edge_pixels"] > 0
    assert m["depth_rel"]["max"] < 1e-6
    assert m["normal_deg"]["max"] < 1e-3
    assert m["geometric_px"]["max"] < 1.0      # the leaf's centre lies within its one-sample extent
    assert m["image"]["psnr_db"] > 100 and m["image"]["max_abs"] < 1e-5
