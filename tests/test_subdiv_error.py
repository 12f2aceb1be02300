"""tools/subdiv_error.py: Catmull's corner-state subdivision against de Casteljau and the kernels'
restriction matrices, and the float32 error bound of each on a smooth teapot patch.

Bound, and why: on teapot patch 4, 200 random paths of 24 halvings (seeds 0-2), the largest float32
corner error is 2.3-3.3 u of the patch size for every form (u = 2^-24; tools/subdiv_error.py
table), so 32 u (about 10x the measured value) is the bound.
"""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from patchcl import reference

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("subdiv_error", ROOT / "tools" / "subdiv_error.py")
se = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(se)

F32_BOUND_24 = 32 * se.U32   # relative to the patch size, after 24 levels


def _random_net(seed=3):
    return np.random.default_rng(seed).normal(size=(4, 4, 3)) * np.array([1.0, 2.0, 0.5])


def test_state_is_corner_values_and_second_derivatives_and_round_trips():
    net = _random_net()
    s = se.bezier_to_catmull(net)
    jet = reference.evaluate_jet(np.broadcast_to(net, (4, 4, 4, 3)), np.array([0.0, 1.0, 0.0, 1.0]),
                                 np.array([0.0, 0.0, 1.0, 1.0]))
    for k, (a, b) in enumerate([(0, 0), (1, 0), (0, 1), (1, 1)]):
        np.testing.assert_allclose(s[a, b], jet["p"][k], atol=1e-12)
        np.testing.assert_allclose(s[2 + a, b], jet["puu"][k], atol=1e-12)
        np.testing.assert_allclose(s[a, 2 + b], jet["pvv"][k], atol=1e-12)
    # P_uuvv(0, 0) = 36 x the second difference in u and in v of C[0..2][0..2]
    w = np.array([1.0, -2.0, 1.0])
    np.testing.assert_allclose(s[2, 2], 36 * np.einsum("i,j,ijc->c", w, w, net[:3, :3]), atol=1e-11)
    np.testing.assert_allclose(s[3, 3], 36 * np.einsum("i,j,ijc->c", w, w, net[1:, 1:]), atol=1e-11)
    np.testing.assert_allclose(se.catmull_to_bezier(s), net, atol=1e-13)


@pytest.mark.parametrize("along_u", [True, False])
def test_catmull_split_is_de_casteljau_in_float64(along_u):
    net = _random_net()
    size = se.patch_size(net)
    for a, b in zip(se.split_casteljau(net, along_u),
                    (se.catmull_to_bezier(h) for h in se.split_catmull(se.bezier_to_catmull(net), along_u))):
        assert np.abs(a - b).max() <= 1e-12 * size
    # the midpoint rule itself: P(1/2) = (P0 + P1)/2 - (P''(0) + P''(1))/16 on a cubic
    b = np.array([0.3, -1.7, 2.9, 0.4])
    p2 = lambda t: 6 * ((1 - t) * (b[0] - 2 * b[1] + b[2]) + t * (b[1] - 2 * b[2] + b[3]))
    half = np.array([1, 3, 3, 1]) @ b / 8
    assert (b[0] + b[3]) / 2 - (p2(0) + p2(1)) / 16 == pytest.approx(half, abs=1e-15)


def test_all_forms_agree_in_float64_along_24_levels():
    net = se.nets()["smooth"][1].astype(np.float32).astype(np.float64)
    size = se.patch_size(net)
    paths = se.make_paths(20, 24, np.random.default_rng(1))
    for along_u, second in paths.values():
        c = {f: se.corner_history(f, net, along_u, second, np.float64) for f in se.FORMS}
        assert np.abs(c["catmull"] - c["casteljau"]).max() <= 1e-12 * size
        assert np.abs(c["restriction"] - c["casteljau"]).max() <= 1e-12 * size


_ROWS_KERNEL = """
#include "bezier.h"
__kernel void rows(__global const float* a, __global const float* b, __global float* out)
{
    int i = get_global_id(0);
    mat4 S = restriction_rows(a[i], b[i]);
    vstore4(S.r0, 4 * i, out); vstore4(S.r1, 4 * i + 1, out);
    vstore4(S.r2, 4 * i + 2, out); vstore4(S.r3, 4 * i + 3, out);
}
"""


def test_restriction_matrix_is_the_kernels():
    """bezier.h's restriction_rows, run on the device, against the float64 blossoms of
    host/reference.py (to float32 rounding: a few units in the last place of 1), and the float32
    twin that tools/subdiv_error.py measures against the same reference."""
    import pyopencl as cl
    from patchcl import device as devmod
    a = np.array([0.0, 0.25, 3 / 8, 0.5, 0.1, 0.7], dtype=np.float32)
    b = np.array([1.0, 0.5, 7 / 16, 0.5 + 2.0**-20, 0.3, 0.71], dtype=np.float32)
    ctx = devmod.shared_context(devmod.select_device(None))
    queue = cl.CommandQueue(ctx)
    prog = cl.Program(ctx, _ROWS_KERNEL).build(options=["-I", str(devmod.kernel_dir())])
    mf = cl.mem_flags
    a_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)
    b_g = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=b)
    out = np.empty((len(a), 4, 4), np.float32)
    out_g = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    prog.rows(queue, (len(a),), None, a_g, b_g, out_g)
    cl.enqueue_copy(queue, out, out_g)
    want = reference.restriction_matrices(a.astype(np.float64), b.astype(np.float64))
    np.testing.assert_allclose(out, want, rtol=0, atol=4 * 2.0**-24)
    np.testing.assert_allclose(np.linalg.norm(want.sum(-1) - 1.0), 0.0, atol=1e-12)   # rows of blossoms sum to 1
    np.testing.assert_allclose(se.restriction_matrix(a.astype(np.float64), b.astype(np.float64), np.float64),
                               want, rtol=0, atol=1e-15)
    assert se.restriction_matrix(a, b, np.float32).dtype == np.float32


def test_float32_error_after_24_levels_on_a_smooth_patch_is_bounded():
    r = se.measure(se.nets()["smooth"][1], paths=100, levels=24, seed=0)
    assert r["float64_disagreement"] <= 1e-12
    for family in se.FAMILIES:
        for form in se.FORMS:
            err = r["errors"][family][form]
            assert len(err) == 25 and err[0] == 0.0
            assert 0 < err[24] < F32_BOUND_24, (family, form, err[24] / se.U32)


def test_cli_prints_markdown_and_json():
    cmd = [sys.executable, str(ROOT / "tools" / "subdiv_error.py"), "--paths", "4", "--levels", "6"]
    md = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    assert "| level |" in md and "### smooth" in md and "### collapsed" in md
    res = json.loads(subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=120, check=True).stdout)
    assert set(res["nets"]) == {"smooth", "stiff", "cusped", "collapsed"}
    assert len(res["nets"]["stiff"]["errors"]["random"]["catmull"]) == 7
