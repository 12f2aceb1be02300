"""Tiny renders for tools/oclgrind_check.sh: each named case renders once on the device chosen by
PYOPENCL_CTX (run under `oclgrind ... python3 tools/oclgrind_scenes.py CASE...`, with
PYOPENCL_CTX=Oclgrind). Prints one line per case with its wall time and a few statistics.

Cases (8x8 to 24x24 pixels; the worklist budget is 1 MiB unless said, see BUDGET_MIB):
  layout             only the context creation (kernel layout_check)
  teapot             scenes/teapot.json, 16x16, aovs normal+uv, zbuffer auto
  teapot-256         the same with the default 256 MiB budget (slow under Oclgrind: not in the default set)
  two-pass           the teapot, zbuffer two-pass, aov uv
  atomic64           the teapot, zbuffer atomic64 (fails where the device lacks 64-bit atomics)
  chunked            the teapot, 24x24, budget_mib 0.7 (tens of chunks); chunked-2p: two-pass
  teapot-gpu, chunked-gpu, refine-gpu: those cases as on GPUs (OWNED_TILES 0: write_leaves, commit)
  tiles              refine-leaf with tiles of 4 samples (SORT_TILE): 16 write_tiles work-items
  lights             the teapot with a point light added (specular as in the file), one-sided
  generic            the teapot, specialise off (every feature compiled in), work-group size 32
  leaf               the teapot, leaf_size 2.5 (leaves writing up to 9 samples)
  refine             the teapot, Newton refinement at each leaf; refine-leaf: with leaf_size 2.5
                     (the net fold test), two-pass
  casteljau, catmull the teapot, 12x12, those subdivision forms
  near               a patch straddling the near plane and one through the eye, 16x16;
                     near-refine: refine, two-pass
  degenerate         a patch whose 16 control points are equal, beside a flat one, 8x8;
                     degenerate-refine: refine, leaf_size 2
  collapsed          a cone-like patch with its u = 0 edge collapsed to the apex, 16x16
  empty              a scene with no patches, 8x8
  sides              the teapot with "sides": 1 (CULL), refine; sides-gpu: atomic leaf writes
  spot               a card over a floor under a spot with a 16x16 shadow map; spot-gpu: atomic
  rational           a rational patch (a quarter cylinder); rational-gpu: atomic leaf writes
  selftest           not a render: a kernel with an out-of-bounds write and one with a data race
Exit status 1 if any case raised (its line says FAILED and why).
"""
import json
import os
from pathlib import Path
import sys
import time
import warnings

import numpy as np

import patchcl

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = ROOT / "scenes" / "teapot.json"


def flat_patch(corners):
    """As tests/conftest.py: control points on the uniform grid of the bilinear patch of 4 corners."""
    c00, c30, c03, c33 = (np.asarray(c, dtype=np.float64) for c in corners)
    s = np.linspace(0.0, 1.0, 4)
    u, v = s[:, None, None], s[None, :, None]
    return (1 - u) * (1 - v) * c00 + u * (1 - v) * c30 + (1 - u) * v * c03 + u * v * c33


def make_scene(patches, width=16, height=16, eye=(0, 0, 0), look_at=(0, 0, -1), near=0.1, fov_y=90.0):
    return patchcl.scene_from_dict({
        "image": {"width": width, "height": height},
        "camera": {"eye": list(eye), "look_at": list(look_at), "up": [0, 1, 0], "fov_y": fov_y, "near": near},
        "lights": [{"type": "ambient", "intensity": 0.25}, {"type": "distant", "to_light": [0, 0, 1]}],
        "materials": {"m": {"color": [0.5, 0.6, 0.7], "ka": 1, "kd": 1, "ks": 0}},
        "objects": [{"patches": [np.asarray(p).tolist()], "material": "m"} for p in patches],
    })


def cone():
    apex = np.array([0.0, 0.0, -2.0])
    p = np.empty((4, 4, 3))
    for j in range(4):
        t = j * 0.5
        rim = np.array([np.cos(t), np.sin(t), -3.0])
        for i in range(4):
            p[i, j] = apex + (rim - apex) * i / 3.0
    return p


# Oclgrind's checks cost time in proportion to the buffers a kernel is given, and the default
# 256 MiB budget makes a 128 MiB pool there (its allocation limit): 40 s for the 16x16 teapot
# instead of 2 s. The cases use 1 MiB (still one chunk per level at these sizes) unless they say.
BUDGET_MIB = 1.0


def cases():
    """name -> (scene maker, RenderOptions keywords)."""
    teapot = lambda: patchcl.load_scene(TEAPOT)
    return {
        "teapot": (teapot, dict(width=16, height=16, aovs=("normal", "uv"))),
        "teapot-256": (teapot, dict(width=16, height=16, aovs=("normal", "uv"), budget_mib=256.0)),
        "two-pass": (teapot, dict(width=16, height=16, aovs=("uv",), zbuffer="two-pass")),
        "atomic64": (teapot, dict(width=16, height=16, zbuffer="atomic64")),
        "chunked": (teapot, dict(width=24, height=24, aovs=("uv",), budget_mib=0.7)),
        "chunked-2p": (teapot, dict(width=24, height=24, aovs=("uv",), budget_mib=0.7, zbuffer="two-pass")),
        "lights": (lights_scene, dict(width=16, height=16, two_sided=False)),
        "generic": (teapot, dict(width=16, height=16, specialise=False, work_group_size=32)),
        "leaf": (teapot, dict(width=16, height=16, aovs=("uv",), leaf_size=2.5)),
        "refine": (teapot, dict(width=16, height=16, aovs=("normal", "uv"), refine=True)),
        "refine-leaf": (teapot, dict(width=16, height=16, aovs=("uv",), refine=True, leaf_size=2.5,
                                     zbuffer="two-pass")),
        "casteljau": (teapot, dict(width=12, height=12, subdivision="casteljau")),
        "catmull": (teapot, dict(width=12, height=12, subdivision="catmull")),
        "near": (lambda: make_scene([
            flat_patch([(-1, -1, 1), (1, -1, 1), (-1, 1, -3), (1, 1, -3)]),      # straddles the near plane
            flat_patch([(-2, 0, 2), (2, 0, 2), (-2, 0, -2), (2, 0, -2)]),        # the plane y = 0 through the eye
        ], near=0.5), dict(width=16, height=16, aovs=("normal", "uv"))),
        "near-refine": (lambda: make_scene([
            flat_patch([(-1, -1, 1), (1, -1, 1), (-1, 1, -3), (1, 1, -3)]),
            flat_patch([(-2, 0, 2), (2, 0, 2), (-2, 0, -2), (2, 0, -2)]),
        ], near=0.5), dict(width=16, height=16, refine=True, zbuffer="two-pass")),
        "degenerate": (lambda: make_scene([
            np.full((4, 4, 3), [0.1, 0.2, -2.0]),                                   # all 16 points equal
            flat_patch([(-1, -1, -3), (1, -1, -3), (-1, 1, -3), (1, 1, -3)]),
        ], width=8, height=8), dict(aovs=("normal", "uv"))),
        "degenerate-refine": (lambda: make_scene([
            np.full((4, 4, 3), [0.1, 0.2, -2.0]),
            flat_patch([(-1, -1, -3), (1, -1, -3), (-1, 1, -3), (1, 1, -3)]),
        ], width=8, height=8), dict(aovs=("normal", "uv"), refine=True, leaf_size=2.0)),
        "collapsed": (lambda: make_scene([cone()]), dict(aovs=("normal", "uv"))),
        "empty": (lambda: make_scene([], width=8, height=8), dict()),
        "texture": (lambda: patchcl.load_scene(TEAPOT.parent / "teapot_photo.json"),
                    dict(width=16, height=16, aovs=("uv",))),
        "sides": (one_sided_teapot, dict(width=16, height=16, refine=True)),
        "spot": (spot_scene, dict(width=16, height=16)),
        "rational": (rational_scene, dict(width=16, height=16)),
    }


DEFAULT_CASES = ["layout", "teapot", "two-pass", "chunked", "chunked-2p", "lights", "generic", "leaf",
                 "refine", "refine-leaf", "casteljau", "catmull", "near", "near-refine", "degenerate",
                 "degenerate-refine", "collapsed", "empty", "teapot-gpu", "chunked-gpu", "refine-gpu", "tiles", "aa", "aa-gpu",
                 "bands", "bands-gpu", "area", "area-tiles", "texture", "texture-gpu", "texture-nearest",
                 "texture-ewa", "sides", "sides-gpu", "spot", "spot-gpu", "rational", "rational-gpu"]


def rational_scene():
    """A rational patch (RATIONAL, piece_w): near a quarter of a cylinder (its inner points at 0.5523,
    not the exact cubic's)."""
    w = np.repeat(np.array([1.0, (1 + 2 * 0.5 ** 0.5) / 3, (1 + 2 * 0.5 ** 0.5) / 3, 1.0])[:, None], 4, 1)
    arc = [(1.0, 0.0), (1.0, 0.5523), (0.5523, 1.0), (0.0, 1.0)]
    G = [[[-0.8 + j / 3 * 1.6, arc[i][1] - 0.5, arc[i][0] - 3.0] for j in range(4)] for i in range(4)]
    return patchcl.scene_from_dict({
        "camera": {"eye": [0, 1.2, 0], "look_at": [0, 0, -2.5], "up": [0, 1, 0], "fov_y": 90},
        "objects": [{"patches": [G], "weights": [w.tolist()]}]})


def spot_scene():
    """A card over a floor under a spot light with a 16 x 16 shadow map (N_SPOT, SHADOWS)."""
    floor = flat_patch([(-4, -4, 0), (4, -4, 0), (-4, 4, 0), (4, 4, 0)])
    card = flat_patch([(-0.7, -0.7, 1.2), (0.7, -0.7, 1.2), (-0.7, 0.7, 1.2), (0.7, 0.7, 1.2)])
    return patchcl.scene_from_dict({
        "camera": {"eye": [0, -7, 6], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov_y": 45},
        "lights": [{"type": "spot", "position": [0.5, 0.3, 4], "look_at": [0, 0, 0], "intensity": 16,
                    "shadow": {"resolution": 16, "bias": 0.01, "samples": 2, "blur": 0.05}}],
        "objects": [{"patches": [floor.tolist(), card.tolist()]}]})


def one_sided_teapot():
    """The teapot with "sides": 1, its outside shown (CULL)."""
    d = json.loads(TEAPOT.read_text())
    d["objects"][0].update(sides=1, orientation="reverse")
    return patchcl.scene_from_dict(d, path=str(TEAPOT))


def lights_scene():
    """The teapot under a point light as well as its distant one."""
    d = json.loads(TEAPOT.read_text())
    d["lights"].append({"type": "point", "position": [4.0, -6.0, 6.0], "intensity": 40.0})
    return patchcl.scene_from_dict(d, path=str(TEAPOT))


# Cases run otherwise than Oclgrind's device (it counts as a CPU) gets them: name -> (case, options,
# SORT_TILE). The -gpu ones as GPUs get them: atomic leaf writes with commit (leaf_writes 'atomic');
# tiles: write_tiles with tiles of 4 samples (leaf boxes of at most 3), 16 of them at 16x16, so that
# the race check sees work-items of one launch side by side. aa: 2 x 2 stratified samples a pixel,
# resolved with a filter wider than a pixel, on both leaf-writing paths; bands: the same in bands
# of pixel rows (frame_budget_mib); area: Catmull's area averaging (a leaf in each tile it reaches),
# also with tiles of 4; texture: the photographed teapot (the area filter; nearest at 2 x 2; ewa).
VARIANT_CASES = {"teapot-gpu": ("teapot", {"leaf_writes": "atomic"}, None),
                 "chunked-gpu": ("chunked", {"leaf_writes": "atomic"}, None),
                 "refine-gpu": ("refine-leaf", {"leaf_writes": "atomic"}, None),
                 "tiles": ("refine-leaf", {}, 4),
                 "aa": ("refine", {"samples": 2, "filter": "mitchell"}, None),
                 "aa-gpu": ("refine", {"samples": 2, "filter": "gaussian", "leaf_writes": "atomic"}, None),
                 "bands": ("refine", {"samples": 2, "filter": "mitchell", "frame_budget_mib": 0.05}, None),
                 "bands-gpu": ("refine", {"samples": 2, "filter": "mitchell", "frame_budget_mib": 0.18,
                                          "leaf_writes": "atomic"}, None),
                 "area": ("refine", {"aa": "area", "frame_budget_mib": 0.01}, None),
                 "area-tiles": ("refine", {"aa": "area"}, 4),
                 "texture-gpu": ("texture", {"leaf_writes": "atomic"}, None),
                 "texture-nearest": ("texture", {"texture_filter": "nearest", "samples": 2}, None),
                 "texture-ewa": ("texture", {"texture_filter": "ewa"}, None),
                 "sides-gpu": ("sides", {"leaf_writes": "atomic"}, None),
                 "spot-gpu": ("spot", {"leaf_writes": "atomic"}, None),
                 "rational-gpu": ("rational", {"leaf_writes": "atomic"}, None)}


def render_case(name, device=None):
    from patchcl import device as devmod
    base, extra, tile = VARIANT_CASES.get(name, (name, {}, None))
    make, kw = cases()[base]
    kw = {"budget_mib": BUDGET_MIB, **kw, **extra}
    plain = devmod.SORT_TILE
    devmod.SORT_TILE = tile or plain
    try:
        return patchcl.render(make(), patchcl.RenderOptions(device=device, **kw))
    finally:
        devmod.SORT_TILE = plain


def quiet_pyopencl_probe():
    """pyopencl asks every device for CL_DEVICE_COMPUTE_CAPABILITY_MAJOR_NV when it makes a kernel's
    argument setter (invoker.py: _check_arg_size -> characterize.nv_compute_capability), and takes
    the CL_INVALID_VALUE of a non-NVIDIA device as 'not NVIDIA'. Oclgrind's --check-api reports each
    such query as an API error; answer 'not NVIDIA' without asking, so that every API error that
    remains is one of patchcl's."""
    import pyopencl.characterize
    pyopencl.characterize.nv_compute_capability = lambda dev: None


SELFTEST_SRC = """
__kernel void oclgrind_selftest_oob(__global uint* a) { a[get_global_id(0) + 1u] = 1u; }
__kernel void oclgrind_selftest_race(__global uint* a) { a[0] = get_global_id(0); }
"""


def selftest():
    """Kernels with a known out-of-bounds write and a known data race, for oclgrind_check.sh to
    see that Oclgrind reports them (so that a clean run means something)."""
    import pyopencl as cl
    from patchcl import device
    ctx = device.shared_context(device.select_device())
    queue = cl.CommandQueue(ctx)
    prg = cl.Program(ctx, SELFTEST_SRC).build()
    buf = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 16)
    cl.Kernel(prg, "oclgrind_selftest_oob")(queue, (4,), (4,), buf)
    cl.Kernel(prg, "oclgrind_selftest_race")(queue, (4,), (4,), buf)
    queue.finish()
    return "ran a kernel with an out-of-bounds write and one with a data race"


def main(names):
    if os.environ.get("OCLGRIND_CHECK_API"):
        quiet_pyopencl_probe()
    table = {**cases(), **dict.fromkeys(VARIANT_CASES)}
    unknown = [n for n in names if n not in table and n not in ("layout", "selftest")]
    if unknown:
        sys.exit(f"oclgrind_scenes.py: unknown case(s) {', '.join(unknown)} (known: layout {' '.join(table)})")
    failed = 0
    for name in names:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if name == "layout":
                    from patchcl import device
                    dev = device.select_device()
                    device.shared_context(dev)
                    info = f"layout_check passed on {device.describe(dev)}"
                elif name == "selftest":
                    info = selftest()
                else:
                    r = render_case(name)
                    c = r.stats.counts
                    assert np.isfinite(r.color).all(), "non-finite colour"
                    if r.normal is not None:
                        assert np.isfinite(r.normal).all(), "non-finite normal"
                    info = (f"{r.stats.device.split(' (')[0]}: {r.stats.width}x{r.stats.height} {r.stats.zbuffer} chunks {r.stats.chunks} "
                            f"leaves {c['leaves']} covered {r.stats.covered_pixels} eye_splits {c['eye_splits']} "
                            f"behind {c['behind_eye']} discards {c['depth_limit'] + c['precision_limit'] + c['eye_discards']}")
            for w in caught:
                info += f" [warning: {str(w.message)[:80]}...]"
            status = "ok"
        except Exception as e:  # report and go on: the wrapper decides from Oclgrind's messages too
            status, info, failed = "FAILED", f"{type(e).__name__}: {e}", failed + 1
        print(f"oclgrind_scenes: {name:<17} {status:<6} {time.perf_counter() - t0:7.1f} s  {info}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or DEFAULT_CASES))
