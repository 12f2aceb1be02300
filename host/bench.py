"""patchcl bench: time a scene on one or more OpenCL devices, stage by stage, and against a peer.

    patchcl bench                                         # teapot, 512x512 and 1024x1024, PoCL
    patchcl bench --sizes 1920x1080,3840x2160 --device NVIDIA --json
    patchcl bench --device all --specialise-compare --peers

For each device and size: `--warmup` untimed renders, then `--runs` timed ones. 'total' is the wall
time of patchcl.render (RenderStats.total_ms: upload to readback, program builds excluded); stage
times and launch counts come from OpenCL profiling events (RenderStats.stage_ms, .launches);
host+other is total minus every stage. First-render latency is measured apart, in fresh processes:
cold (empty pyopencl, PoCL and CUDA caches in a temporary folder) and then cached (the same caches,
now filled). `--specialise-compare` renders with RenderOptions(specialise=False) (every kernel
feature compiled in) interleaved with the specialised renders. `--peers` runs the OpenGL
tessellation peer of ../shared/peers at tessellation levels 16, 32 and 64 at the same sizes, right
after, and compares each peer frame with this renderer's (coverage and depth), so that speed is
compared at a stated error. Ratios come from runs side by side in this one invocation; absolute
times hold for the named device only.
"""
import argparse
import dataclasses
import importlib.resources
import json
import math
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import memory
from .options import RenderOptions, add_flags, command_fields, from_args
from .output import check_folder, write_atomic

ROOT = Path(__file__).resolve().parents[1]
# Newell's teapot, installed with the package (patchcl.scenes: the project's scenes/).
DEFAULT_SCENE = Path(str(importlib.resources.files("patchcl.scenes") / "teapot.json"))
TRANSFER_STAGES = ("upload", "readback")
PEER_SCRIPT = Path("gl_tess") / "gl_tess_render.py"


# ---------------------------------------------------------------------------------------------
# command line


def parse_sizes(text):
    """'512,1024' or '1920x1080,3840x2160' (mixed is fine) -> [(width, height), ...]."""
    out = []
    for part in text.split(","):
        part = part.strip().lower()
        if not part:
            continue
        w, _, h = part.partition("x")
        try:
            size = (int(w), int(h or w))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r} is not N or WxH") from None
        if min(size) < 1:
            raise argparse.ArgumentTypeError(f"{part!r}: sizes must be >= 1")
        out.append(size)
    if not out:
        raise argparse.ArgumentTypeError("no size given")
    return out


def _levels(text):
    try:
        levels = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of integers") from None
    if not levels or min(levels) < 1 or max(levels) > 64:
        raise argparse.ArgumentTypeError("levels must be in 1..64")
    return levels


def add_arguments(parser):
    """The flags of `patchcl bench` (also those of tools/bench.py)."""
    parser.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene file (default: Newell's teapot, scenes/teapot.json, installed with patchcl)")
    parser.add_argument("--sizes", type=parse_sizes, default=parse_sizes("512,1024"),
                        help="image sizes, comma-separated, each N (square) or WxH (default: 512,1024)")
    parser.add_argument("--runs", type=int, default=5, help="timed renders per size (default: 5)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed renders per size first (default: 1)")
    parser.add_argument("--device", default=None,
                        help="OpenCL device as for render --device, or 'all' for every device present "
                             "(one row each; a device that fails is reported and skipped); "
                             "default: PYOPENCL_CTX, else PoCL")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of Markdown")
    parser.add_argument("--json-out", metavar="FILE", help="also write the JSON object to FILE")
    parser.add_argument("--latency", action=argparse.BooleanOptionalAction, default=True,
                        help="measure first-render latency in fresh processes, cold and cached (default: on)")
    parser.add_argument("--samples", type=_levels, default=None, metavar="LIST",
                        help="samples per pixel along each axis, comma-separated (1,2,4: 1, 4 and 16 a pixel); "
                             "the renders of each size are interleaved and the report gives each one's ratio to "
                             "the first (default: the scene's)")
    parser.add_argument("--specialise-compare", action="store_true",
                        help="also render with specialise off (every kernel feature compiled in), "
                             "interleaved, and report the ratio of median times")
    parser.add_argument("--reference-size", type=int, default=0, metavar="N",
                        help="also time the float64 NumPy reference (host/reference.py) at NxN against "
                             "the device at the same size (default: 0, off)")
    parser.add_argument("--peers", action="store_true",
                        help="run the OpenGL tessellation peer (../shared/peers) at the same sizes and "
                             "compare speed, coverage and depth")
    parser.add_argument("--peer-levels", type=_levels, default=[16, 32, 64],
                        help="tessellation levels of the peer (default: 16,32,64)")
    parser.add_argument("--peer-python", default=None, metavar="PATH",
                        help="Python with moderngl, numpy and pillow for the peer (default: "
                             "PATCHCL_PEER_PYTHON, else this Python)")
    parser.add_argument("--peer-dir", default=None, metavar="DIR",
                        help="the peers folder (default: PATCHCL_PEER_DIR, else ../shared/peers next to "
                             "the project)")
    parser.add_argument("--rib-parse", type=int, default=0, metavar="PATCHES",
                        help="also write a RIB file of about PATCHES bicubic patches (copies of the scene's, each "
                             "a Patch request in its own AttributeBegin with a Translate), time reading it "
                             "(patchcl.rib.read_rib) against rendering it at the first size, and report the ratio "
                             "(default: 0, off; the issue's check is 10000)")
    parser.add_argument("--sequence", type=int, default=0, metavar="FRAMES",
                        help="also render a FRAMES-frame turntable of the scene at the first size through the "
                             "batch loop (patchcl render --frames: one Renderer, PNG files written while the next "
                             "frame renders) and report frames per second and the time per frame against the "
                             "single-frame median of this run (default: 0, off)")
    parser.add_argument("--workers", type=int, default=0, metavar="N",
                        help="with --sequence: render the sequence again on an N-worker Dask LocalCluster "
                             "(patchcl render --workers N; the workers write the PNGs) and report its frames per "
                             "second, from the first frame sent (the cluster's start not counted, each worker's "
                             "first build counted) (default: 0, off)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    add_flags(parser, "bench", prefix="render option: ")
    return parser


def run(args):
    """The `patchcl bench` command; returns the exit status."""
    import patchcl
    if args.runs < 1 or args.warmup < 0 or args.reference_size < 0:
        raise ValueError("bench: --runs must be >= 1, --warmup >= 0 and --reference-size >= 0")
    if args.workers < 0 or (args.workers and not args.sequence):
        raise ValueError("bench: --workers N (N >= 1) goes with --sequence FRAMES")
    scene = patchcl.load_scene(args.scene)
    base = from_args(args, "bench")
    if args.json_out:
        check_folder(args.json_out)   # before the benchmark, not after it
    report = bench(scene, args, base)
    text = json.dumps(report, indent=1) if args.json else markdown(report)
    if args.json_out:
        write_atomic(args.json_out, data=(json.dumps(report, indent=1) + "\n").encode("utf-8"))
    print(text)
    return 0 if any(d.get("sizes") for d in report["devices"]) else 1


def _say(args, message):
    if not args.quiet:
        print(f"bench: {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# measuring


def _median(xs):
    return float(statistics.median(xs)) if xs else 0.0


def _iqr(xs):
    if len(xs) < 2:
        return 0.0
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return float(q[2] - q[0])


def frame_buffer_bytes(width, height, defines):
    """Device frame buffers of one render, as render() checks them (patchcl.memory.frame_bytes)."""
    n_aovs = bool(defines.get("AOV_NORMAL")) + bool(defines.get("AOV_UV"))
    return memory.frame_bytes(width, height, n_aovs, bool(defines.get("OWNED_TILES")), defines["SORT_TILE"])[0]


def summarise(stats_list):
    """Per-size summary of several renders' RenderStats (medians over the runs)."""
    s0 = stats_list[-1]
    totals = [s.total_ms for s in stats_list]
    med = _median(totals)
    stage_names = list(dict.fromkeys(k for s in stats_list for k in s.stage_ms))
    stages = {}
    for k in stage_names:
        ms = _median([s.stage_ms.get(k, 0.0) for s in stats_list])
        stages[k] = {"kind": "transfer" if k in TRANSFER_STAGES else "kernel",
                     "launches": int(_median([s.launches.get(k, 0) for s in stats_list])),
                     "ms_median": ms, "pct_of_frame": 100.0 * ms / med if med else 0.0}
    host = [s.total_ms - sum(s.stage_ms.values()) for s in stats_list]
    kern = [sum(v for k, v in s.stage_ms.items() if k not in TRANSFER_STAGES) for s in stats_list]
    xfer = [sum(v for k, v in s.stage_ms.items() if k in TRANSFER_STAGES) for s in stats_list]
    n = s0.width * s0.height
    return {
        "width": s0.width, "height": s0.height, "runs": len(stats_list),
        "total_ms": {"median": med, "min": min(totals), "max": max(totals),
                     "spread": (max(totals) - min(totals)) / med if med else 0.0,
                     "iqr": _iqr(totals), "all": [round(t, 3) for t in totals]},
        "stages": stages,
        "kernel_ms_median": _median(kern), "transfer_ms_median": _median(xfer),
        "host_ms_median": _median(host),
        "host_pct_of_frame": 100.0 * _median(host) / med if med else 0.0,
        "items_per_level": list(s0.items_per_level), "leaves": int(s0.leaves),
        "leaves_per_s": s0.leaves / (med * 1e-3) if med else 0.0,
        "samples_per_s": n / (med * 1e-3) if med else 0.0,
        "covered_pixels": int(s0.covered_pixels), "chunks": int(s0.chunks),
        "peak_worklist_bytes": int(s0.peak_worklist_bytes), "budget_bytes": int(s0.budget_bytes),
        "frame_buffer_bytes": frame_buffer_bytes(s0.width, s0.height, s0.defines),
        "zbuffer": s0.zbuffer, "defines": {k: v for k, v in s0.defines.items()},
    }


def _device_specs(spec):
    from . import device as devmod
    if spec is not None and spec.strip().lower() == "all":
        found = devmod.list_devices()
        if not found:
            raise devmod.DeviceError("--device all: no OpenCL platform found")
        return [f"{p}:{d}" for p, d, _, _ in found]
    return [spec]


def bench_device(scene, spec, args, base):
    """Timed renders of every size on one device; returns (row, {size: last RenderResult})."""
    import patchcl
    from . import device as devmod
    dev = devmod.select_device(spec)
    row = {"spec": spec, "device": devmod.describe(dev), "sizes": []}
    results = {}
    for (w, h) in args.sizes:
        samples = args.samples or [None]
        primary = dataclasses.replace(base, width=w, height=h, device=spec, samples=samples[0])
        variants = [("primary", primary)] + [(f"samples {n}", dataclasses.replace(primary, samples=n))
                                             for n in samples[1:]]
        if args.specialise_compare:
            primary.specialise = True
            variants.append(("generic", dataclasses.replace(primary, specialise=False)))
        _say(args, f"{row['device'].split(' (')[0]}: {w}x{h}, {args.warmup} warm-up + {args.runs} runs"
                   + (" x 2 builds" if args.specialise_compare else ""))
        for _, opts in variants:
            for _ in range(args.warmup):
                patchcl.render(scene, opts)
        stats = {name: [] for name, _ in variants}
        for i in range(args.runs):                          # interleaved, in alternating order: side by side
            for name, opts in (variants if i % 2 == 0 else variants[::-1]):
                r = patchcl.render(scene, opts)
                stats[name].append(r.stats)
                if name == "primary":
                    results[(w, h)] = r
        entry = summarise(stats["primary"])
        entry["specialise"] = primary.specialise
        entry["samples"] = stats["primary"][-1].samples
        medians = {n: summarise(stats[f"samples {n}"])["total_ms"]["median"] for n in samples[1:]}
        entry["samples_compare"] = [{"samples": n, "total_ms_median": m, "ratio_median": m / entry["total_ms"]["median"]}
                                    for n, m in medians.items()]
        if args.specialise_compare:
            g = summarise(stats["generic"])
            entry["generic"] = {"total_ms": g["total_ms"], "stages": g["stages"],
                                "host_ms_median": g["host_ms_median"], "defines": g["defines"],
                                "ratio_median": (g["total_ms"]["median"] / entry["total_ms"]["median"]
                                                 if entry["total_ms"]["median"] else None)}
        row["sizes"].append(entry)
    if args.reference_size:
        row["reference"] = bench_reference(scene, spec, args, base)
    return row, results


def bench_reference(scene, spec, args, base):
    """The float64 NumPy reference (subdivision and shading) against the device, at one small size."""
    import patchcl
    from . import reference
    n = args.reference_size
    times = []
    for _ in range(max(1, min(args.runs, 3))):
        t = time.perf_counter()
        frame = reference.subdivide(scene, n, n, max_level=base.max_level, max_eye_splits=base.max_eye_splits,
                                    leaf_size=base.leaf_size, refine=base.refine)
        hit = frame.covered
        uv = frame.uv()
        reference.shade(scene, frame.patch[hit], uv[hit][:, 0], uv[hit][:, 1])
        times.append(1e3 * (time.perf_counter() - t))
    opts = dataclasses.replace(base, width=n, height=n, device=spec)
    for _ in range(args.warmup):
        patchcl.render(scene, opts)
    ours = _median([patchcl.render(scene, opts).stats.total_ms for _ in range(args.runs)])
    ref = _median(times)
    return {"size": n, "reference_ms_median": ref, "device_ms_median": ours, "speedup": ref / ours if ours else None}


_LATENCY_CODE = r"""
import json, sys, time
t0 = time.perf_counter()
import patchcl
t1 = time.perf_counter()
scene = patchcl.load_scene(sys.argv[1])
options = patchcl.RenderOptions(**json.loads(sys.argv[2]))
t2 = time.perf_counter()
r1 = patchcl.render(scene, options)
t3 = time.perf_counter()
r2 = patchcl.render(scene, options)
t4 = time.perf_counter()
print(json.dumps({"import_ms": 1e3 * (t1 - t0), "first_render_ms": 1e3 * (t3 - t2),
                  "first_build_ms": r1.stats.build_ms, "first_total_ms": r1.stats.total_ms,
                  "second_render_ms": 1e3 * (t4 - t3), "second_total_ms": r2.stats.total_ms}))
"""

# Where each runtime keeps compiled programs between processes (all redirected for the cold run).
CACHE_ENV = {"XDG_CACHE_HOME": "xdg",        # pyopencl's binary cache (platformdirs) and PoCL's default
             "POCL_CACHE_DIR": "pocl",       # PoCL's kernel cache
             "CUDA_CACHE_PATH": "nv"}        # NVIDIA's compute cache (~/.nv/ComputeCache)


def first_render_latency(scene_path, options, timeout=300):
    """Wall time of the first patchcl.render in a fresh process: cold (every program cache empty:
    XDG_CACHE_HOME, POCL_CACHE_DIR and CUDA_CACHE_PATH in a new temporary folder) and cached (a
    second fresh process with those caches, now filled)."""
    tmp = tempfile.mkdtemp(prefix="patchcl-latency-")
    env = dict(os.environ)
    for var in ("PYOPENCL_NO_CACHE", "POCL_KERNEL_CACHE", "CUDA_CACHE_DISABLE"):
        env.pop(var, None)                 # caches on, but empty to start with
    for var, sub in CACHE_ENV.items():
        env[var] = os.path.join(tmp, sub)
    opts = {f.name: getattr(options, f.name) for f in dataclasses.fields(RenderOptions)}
    opts["aovs"] = list(opts["aovs"])
    out = {"width": options.width, "height": options.height,
           "caches": "cold: " + ", ".join(f"{v}=<new temporary folder>" for v in CACHE_ENV)
                     + "; cached: the same folders, filled by the cold run"}
    try:
        for phase in ("cold", "cached"):
            t = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", _LATENCY_CODE, str(scene_path), json.dumps(opts)],
                               capture_output=True, text=True, env=env, timeout=timeout)
            wall = 1e3 * (time.perf_counter() - t)
            if p.returncode != 0:
                lines = [x for x in p.stderr.strip().splitlines() if x.strip()]
                out[phase] = {"error": lines[-1] if lines else f"exit status {p.returncode}"}
                break
            res = json.loads(p.stdout.strip().splitlines()[-1])
            res["process_ms"] = wall
            out[phase] = res
        out["pocl_cache_bytes"] = sum(f.stat().st_size for f in Path(tmp, "pocl").rglob("*") if f.is_file())
    except (OSError, subprocess.TimeoutExpired, ValueError) as e:
        out["error"] = f"{type(e).__name__}: {e}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


# ---------------------------------------------------------------------------------------------
# the peer


def peer_metrics(ours, peer_rgb, peer_depth):
    """Differences of a RenderResult against a peer frame: 8-bit linear RGB (floats in [0, 1]) and
    eye depth (+inf background), both (H, W). Our colour is quantised as the peer's is."""
    import numpy as np
    mine = np.round(np.clip(ours.color, 0, 1) * 255)
    cov_a, cov_b = np.isfinite(ours.z), np.isfinite(peer_depth)
    both = cov_a & cov_b
    diff = np.abs(mine - np.round(np.asarray(peer_rgb)[..., :3] * 255))[both].max(-1)
    rel = (np.abs(ours.z[both].astype(np.float64) - peer_depth[both]) / peer_depth[both])
    pct = lambda a, q: float(np.percentile(a, q)) if a.size else 0.0
    return {"coverage_ours": float(cov_a.mean()), "coverage_peer": float(cov_b.mean()),
            "coverage_xor_px": int((cov_a ^ cov_b).sum()), "coverage_ours_only_px": int((cov_a & ~cov_b).sum()),
            "coverage_peer_only_px": int((cov_b & ~cov_a).sum()), "covered_both_px": int(both.sum()),
            "rgb_absdiff_mean_255": float(diff.mean()) if diff.size else 0.0,
            "rgb_frac_px_gt8": float((diff > 8).mean()) if diff.size else 0.0,
            "depth_rel_mean": float(rel.mean()) if rel.size else 0.0, "depth_rel_p99": pct(rel, 99),
            "depth_rel_max": float(rel.max()) if rel.size else 0.0}


def write_bpt(path, patches):
    """World-space patches (P, 4, 4, 3) as a Newell .bpt file (control point 4 i + j, i along u)."""
    lines = [str(len(patches))]
    for p in patches:
        lines.append("3 3")
        lines.extend(f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in p.reshape(16, 3))
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")


def scene_mismatches(scene, options, meta):
    """How the scene differs from the peer's (its _meta.json 'scene'): [] when they match."""
    import numpy as np
    bad = []
    close = lambda a, b: np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-6, atol=1e-9)
    cam = scene.camera
    for ours, key, what in ((cam.eye, "eye", "camera.eye"), (cam.look_at, "target", "camera.look_at"),
                            (cam.up, "up", "camera.up"), (cam.fov_y, "fovy_deg", "camera.fov_y"),
                            (cam.near, "near", "camera.near")):
        if not close(ours, meta[key]):
            bad.append(f"{what} {np.asarray(ours).tolist()} != peer {meta[key]}")
    distant = [l for l in scene.lights if l.kind == "distant"]
    points = [l for l in scene.lights if l.kind == "point"]
    ambient = sum((np.asarray(l.color) * l.intensity for l in scene.lights if l.kind == "ambient"),
                  np.zeros(3))
    if points or len(distant) != 1:
        bad.append(f"lights: {len(distant)} distant and {len(points)} point; the peer has one distant light")
    else:
        l = distant[0]
        if not close(l.to_light, meta["light_dir_to_light"]):
            bad.append(f"light to_light {list(l.to_light)} != peer {meta['light_dir_to_light']}")
        if not close(np.asarray(l.color) * l.intensity, [1, 1, 1]):
            bad.append("distant light radiance is not (1, 1, 1) as in the peer")
    used = sorted(set(int(m) for m in np.unique(scene.patch_material)))
    if len(used) != 1:
        bad.append(f"{len(used)} materials used; the peer has one")
    else:
        m = scene.materials[used[0]]
        if not close(m.color, meta["base_color"]):
            bad.append(f"material color {list(m.color)} != peer {meta['base_color']}")
        if not close(m.ka * ambient, [meta["ambient"]] * 3):
            bad.append(f"ka x ambient light {(m.ka * ambient).tolist()} != peer ambient {meta['ambient']}")
        for ours, key in ((m.kd, "kd"), (m.ks, "ks"), (m.exponent, "shininess")):
            if not close(ours, meta[key]):
                bad.append(f"material {key} {ours} != peer {meta[key]}")
        if m.ks and not close(m.specular_color, [1, 1, 1]):
            bad.append("specular_color is not white as in the peer")
    if not close(scene.background, [0, 0, 0]):
        bad.append("background is not black as in the peer")
    if not options.two_sided:
        bad.append("two-sided shading is off; the peer is two-sided")
    return bad


def peer_dir(args):
    if args.peer_dir:
        return Path(args.peer_dir)
    if os.environ.get("PATCHCL_PEER_DIR"):
        return Path(os.environ["PATCHCL_PEER_DIR"])
    for cand in (ROOT.parent / "shared" / "peers", Path.cwd().parent / "shared" / "peers"):
        if (cand / PEER_SCRIPT).is_file():
            return cand
    return ROOT.parent / "shared" / "peers"


def run_peer(python, script, bpt, level, w, h, reps, warmup, prefix, timeout=300):
    """One peer run; returns (result dict, None) or (None, one-line reason)."""
    cmd = [python, str(script), "--bpt", str(bpt), "--tess", str(level), "--width", str(w),
           "--height", str(h), "--reps", str(reps), "--warmup", str(warmup), "--out", str(prefix), "--json"]
    env = dict(os.environ, XDG_RUNTIME_DIR="")      # as in the peer's README (EGL without a display)
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except FileNotFoundError:
        return None, f"{python}: no such program"
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, f"{type(e).__name__}: {e}"
    if p.returncode != 0:
        lines = [x.strip() for x in (p.stderr + p.stdout).splitlines() if x.strip()]
        return None, f"{Path(python).name} exited with status {p.returncode}: {lines[-1] if lines else 'no output'}"
    try:
        return json.loads(p.stdout.strip().splitlines()[-1]), None
    except (ValueError, IndexError):
        return None, f"unreadable peer output: {p.stdout.strip()[-200:]!r}"


def bench_sequence(args, base, report):
    """A turntable of args.sequence frames of the scene at the first size through the batch loop
    (host/batch.py: render_frames, PNGs into a temporary folder): frames per second, and the time
    per frame against this run's single-frame median (setup amortised, writing overlapped)."""
    from .batch import Animation, render_frames
    from .output import write_output
    w, h = args.sizes[0]
    doc = json.loads(Path(args.scene).read_text(encoding="utf-8-sig"))
    doc["animation"] = {"turntable": {"frames": args.sequence}}
    anim = Animation(doc, str(args.scene))
    opts = dataclasses.replace(base, width=w, height=h)
    single = next((s["total_ms"]["median"] for d in report["devices"] for s in d.get("sizes", ())
                   if (s["width"], s["height"]) == (w, h)), None)
    with tempfile.TemporaryDirectory() as d:
        jobs = [(f, (lambda f=f: anim.scene(f)), [(str(Path(d) / f"f.{f:04d}.png"), (None, None))])
                for f in range(1, args.sequence + 1)]
        bare = render_frames(jobs, opts, quiet=True, write=lambda p, r, how: None)   # the loop alone, no files
        s = render_frames(jobs, opts, quiet=True, write=lambda p, r, how: write_output(p, r, *how))
        dask = None
        if args.workers:
            from .dist import Cluster, render_frames_dask
            with Cluster(args.workers) as cluster:
                q = render_frames_dask(jobs, opts, cluster, overwrite=True, quiet=True)
            dask = {"workers": args.workers, "frames": q["rendered"], "failed": len(q["failed"]),
                    "seconds": q["seconds"], "fps": q["rendered"] / q["seconds"]}
            _say(args, f"sequence on {args.workers} Dask workers: {dask['fps']:.1f} frames/s")
    per = 1e3 * s["seconds"] / max(1, s["rendered"])
    bare_per = 1e3 * bare["seconds"] / max(1, bare["rendered"])
    _say(args, f"sequence of {s['rendered']} frames at {w}x{h}: {s['rendered'] / s['seconds']:.1f} frames/s")
    return {"frames": s["rendered"], "failed": len(s["failed"]), "size": f"{w}x{h}", "seconds": s["seconds"],
            "fps": s["rendered"] / s["seconds"], "ms_per_frame": per, "single_frame_ms_median": single,
            "ratio": per / single if single else None, "dask": dask,
            "no_files": {"fps": bare["rendered"] / bare["seconds"], "ms_per_frame": bare_per,
                         "ratio": bare_per / single if single else None}}


def bench_rib_parse(scene, args, base):
    """Read a RIB file of about args.rib_parse patches (the scene's in a grid of copies) and render
    what it read at the first size: the times (minimum of args.runs) and their ratio."""
    import patchcl
    from .rib import read_rib
    copies = max(1, -(-args.rib_parse // max(1, len(scene.patches))))
    side = math.ceil(math.sqrt(copies))
    size = np.ptp(scene.patches.reshape(-1, 3), axis=0) if len(scene.patches) else np.ones(3)
    lines = ['Format 64 64 1', 'Projection "perspective" "fov" 40',
             f'Translate 0 0 {3.0 * side * float(size.max()):.6g}', 'WorldBegin',
             'LightSource "distantlight" 1 "from" [0 0 -1] "to" [0 0 0]', 'Surface "plastic"']
    for k in range(copies):
        x, y = (k % side - side / 2) * 1.2 * float(size[0]), (k // side - side / 2) * 1.2 * float(size[1])
        lines += ["AttributeBegin", f"Translate {x:.6g} {y:.6g} 0"]
        for p in scene.patches:
            pts = " ".join(f"{c:.9g}" for c in p.transpose(1, 0, 2).ravel())   # u fastest
            lines.append(f'Patch "bicubic" "P" [{pts}]')
        lines.append("AttributeEnd")
    lines.append("WorldEnd")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "many.rib"
        path.write_text("\n".join(lines) + "\n")
        parse = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            (frame,) = read_rib(path)
            parse.append(1e3 * (time.perf_counter() - t0))
        w, h = args.sizes[0]
        opts = dataclasses.replace(base, width=w, height=h)
        patchcl.render(frame.scene, opts)
        renders = [patchcl.render(frame.scene, opts).stats.total_ms for _ in range(args.runs)]
        _say(args, f"RIB of {len(frame.scene.patches)} patches: read {min(parse):.0f} ms, rendered {min(renders):.0f} ms")
        return {"patches": int(len(frame.scene.patches)), "bytes": path.stat().st_size, "size": f"{w}x{h}",
                "parse_ms_min": min(parse), "render_ms_min": min(renders), "ratio": min(parse) / min(renders)}


def _ours_block(scene, row, base, w, h, args):
    """Totals (ms) of args.runs renders of one size on one bench row's device, with the options of
    its timed renders (bench_device: specialised under --specialise-compare)."""
    import patchcl
    opts = dataclasses.replace(base, width=w, height=h, device=row["spec"])
    if args.specialise_compare:
        opts.specialise = True
    return [patchcl.render(scene, opts).stats.total_ms for _ in range(args.runs)]


def bench_peers(scene, args, base, rows, results):
    """The peer at every size and level, compared with each device's last render of that size. Our
    renders are timed again in blocks of args.runs right before the first level and after each one;
    a level's ratio takes the median of the blocks on either side of it, so that both renderers
    are measured in the same minutes (the machines are shared: their speed drifts)."""
    import numpy as np
    out = {"python": args.peer_python or os.environ.get("PATCHCL_PEER_PYTHON") or sys.executable,
           "runs": []}
    folder = peer_dir(args)
    script = folder / PEER_SCRIPT
    out["script"] = str(script)
    if not script.is_file():
        out["error"] = f"no peer renderer at {script} (set --peer-dir or PATCHCL_PEER_DIR)"
        return out
    tmp = tempfile.mkdtemp(prefix="patchcl-peer-")
    try:
        bpt = Path(tmp, "scene.bpt")
        write_bpt(bpt, scene.patches)            # the scene's own world-space patches
        for (w, h) in args.sizes:
            block = {row["spec"]: _ours_block(scene, row, base, w, h, args) for row in rows
                     if (row["spec"], (w, h)) in results}
            for level in args.peer_levels:
                _say(args, f"peer: {w}x{h}, tessellation level {level}")
                prefix = Path(tmp, f"gl{level}_{w}x{h}")
                res, err = run_peer(out["python"], script, bpt, level, w, h, args.runs, max(1, args.warmup),
                                     prefix)
                if err:
                    out["error"] = f"the peer renderer cannot start ({err})" if not out["runs"] else err
                    return out
                if "scene_mismatches" not in out:
                    meta = json.loads(Path(str(prefix) + "_meta.json").read_text())["scene"]
                    out["scene_mismatches"] = scene_mismatches(scene, base, meta)
                    out["renderer"] = f"{res.get('renderer')}, OpenGL {res.get('gl_version')}"
                depth = np.load(str(prefix) + "_depth.npy")
                rgb = _read_png(str(prefix) + ".png")
                entry = {"width": w, "height": h, "level": level,
                         "frame_ms_median": res["frame_ms_median"], "frame_ms_min": res["frame_ms_min"],
                         "readback_ms_median": res["readback_ms_median"], "draw_calls": res.get("draw_calls"),
                         "triangles": res.get("triangles"), "warning": res.get("warning"), "ours": []}
                for row in rows:
                    r = results.get((row["spec"], (w, h)))
                    if r is None:
                        continue
                    before = block[row["spec"]]
                    block[row["spec"]] = _ours_block(scene, row, base, w, h, args)
                    ours_ms = _median(before + block[row["spec"]])
                    peer_total = res["frame_ms_median"] + res["readback_ms_median"]
                    entry["ours"].append({"device": row["device"], "spec": row["spec"], "ours_ms_median": ours_ms,
                                          "ratio_frame": ours_ms / res["frame_ms_median"],
                                          "ratio_frame_readback": ours_ms / peer_total,
                                          **peer_metrics(r, rgb, depth)})
                out["runs"].append(entry)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _read_png(path):
    import OpenImageIO as oiio
    buf = oiio.ImageBuf(path)
    px = buf.get_pixels(oiio.FLOAT)
    if px is None or buf.has_error:
        raise OSError(f"cannot read {path}: {buf.geterror()}")
    return px[..., :3]


def bench(scene, args, base):
    """Every measurement of one `patchcl bench` invocation, as a JSON-ready dict."""
    from . import device as devmod
    argv0 = sys.argv[0]
    if Path(argv0).name in ("patchcl", "__main__.py"):
        argv0 = "patchcl"
    bench_options = {f.name for f in command_fields("bench")}
    report = {"command": shlex.join([argv0, *sys.argv[1:]]),
              "scene": str(args.scene), "patches": int(len(scene.patches)),
              "sizes": [f"{w}x{h}" for w, h in args.sizes], "runs": args.runs, "warmup": args.warmup,
              "options": {k: (list(v) if isinstance(v, tuple) else v)
                          for k, v in dataclasses.asdict(base).items() if k in bench_options},
              "devices": []}
    results = {}
    for spec in _device_specs(args.device):
        try:
            row, res = bench_device(scene, spec, args, base)
        except Exception as e:  # noqa: BLE001 - any failure of one device: reported, and the next one runs
            name = spec
            try:
                name = devmod.describe(devmod.select_device(spec))
            except Exception:  # noqa: BLE001 - only for the label
                pass
            msg = " ".join(str(e).split())[:300]
            report["devices"].append({"spec": spec, "device": name, "error": f"{type(e).__name__}: {msg}"})
            _say(args, f"{name}: failed, skipped: {type(e).__name__}: {msg}")
            continue
        report["devices"].append(row)
        results.update({(spec, size): r for size, r in res.items()})
    if args.peers:      # right after our runs, so that the ratios come from runs close in time
        report["peers"] = bench_peers(scene, args, base, [d for d in report["devices"] if "sizes" in d], results)
    if args.rib_parse:
        report["rib_parse"] = bench_rib_parse(scene, args, base)
    if args.sequence:
        report["sequence"] = bench_sequence(args, base, report)
    for row in report["devices"]:
        if args.latency and "sizes" in row:
            _say(args, f"{row['device'].split(' (')[0]}: first-render latency in fresh processes (cold, cached)")
            row["latency"] = first_render_latency(args.scene, dataclasses.replace(
                base, width=args.sizes[0][0], height=args.sizes[0][1], device=row["spec"]))
    return report


# ---------------------------------------------------------------------------------------------
# the Markdown report


def _mib(n):
    return f"{n / 2**20:.2f}"


def _rate(x):
    return f"{x / 1e9:.2f} G" if x >= 1e9 else f"{x / 1e6:.2f} M"


def markdown(report):
    L = [f"# patchcl bench: {Path(report['scene']).name} ({report['patches']} patches)", "",
         f"command: `{report['command']}`  ",
         f"{report['runs']} timed runs per size after {report['warmup']} warm-up; total = wall time of "
         "patchcl.render (builds excluded); stages from OpenCL profiling events; absolute times hold for "
         "the named device only, ratios come from runs side by side in this invocation.", ""]
    for d in report["devices"]:
        L.append(f"device {d['spec'] or '(default)'}: {d['device']}")
    for d in report["devices"]:
        L += ["", f"## {d['device']}", ""]
        if "error" in d:
            L.append(f"failed, skipped: {d['error']}")
            continue
        L += ["| size | total ms median | min | max | spread (max-min)/med | IQR ms | host+other ms | "
              "samples/s | leaves | leaves/s | worklist peak MiB | frame buffers MiB | chunks |",
              "|---" * 13 + "|"]
        for s in d["sizes"]:
            t = s["total_ms"]
            L.append(f"| {s['width']}x{s['height']} | {t['median']:.1f} | {t['min']:.1f} | {t['max']:.1f} | "
                     f"{100 * t['spread']:.0f}% | {t['iqr']:.1f} | {s['host_ms_median']:.1f} | "
                     f"{_rate(s['samples_per_s'])} | {s['leaves']} | {_rate(s['leaves_per_s'])} | "
                     f"{_mib(s['peak_worklist_bytes'])} | {_mib(s['frame_buffer_bytes'])} | {s['chunks']} |")
        stages = list(dict.fromkeys(k for s in d["sizes"] for k in s["stages"]))
        L += ["", "| stage | " + " | ".join(f"{s['width']}x{s['height']} launches | ms | % of frame"
                                             for s in d["sizes"]) + " |",
              "|---" * (1 + 3 * len(d["sizes"])) + "|"]
        for k in stages:
            cells = []
            for s in d["sizes"]:
                st = s["stages"].get(k)
                cells += [str(st["launches"]), f"{st['ms_median']:.2f}", f"{st['pct_of_frame']:.1f}"] if st \
                    else ["-", "-", "-"]
            kind = " (transfer)" if k in TRANSFER_STAGES else ""
            L.append(f"| {k}{kind} | " + " | ".join(cells) + " |")
        L.append("| host+other | " + " | ".join(f" | {s['host_ms_median']:.2f} | {s['host_pct_of_frame']:.1f}"
                                              for s in d["sizes"]) + " |")
        L.append("")
        for s in d["sizes"]:
            L.append(f"subpatches per level at {s['width']}x{s['height']}: "
                     + " ".join(str(n) for n in s["items_per_level"]))
        if any(s.get("samples_compare") for s in d["sizes"]):
            L += ["", "samples per pixel, interleaved with the first:", "",
                  "| size | samples a pixel | ms median | x the first |", "|---" * 4 + "|"]
            for s in d["sizes"]:
                L.append(f"| {s['width']}x{s['height']} | {s['samples'] ** 2} | {s['total_ms']['median']:.1f} | 1.00 |")
                for c in s["samples_compare"]:
                    L.append(f"| | {c['samples'] ** 2} | {c['total_ms_median']:.1f} | {c['ratio_median']:.2f} |")
        if any("generic" in s for s in d["sizes"]):
            L += ["", "specialised kernels against every feature compiled in (specialise off), interleaved:", "",
                  "| size | specialised ms median | generic ms median | generic / specialised | "
                  "shading stage ms specialised | shading stage ms generic |", "|---" * 6 + "|"]
            for s in d["sizes"]:
                g = s["generic"]
                # the stage that shades: shade (deferred), or write_tiles, which shades as it writes
                stage = lambda x: "shade" if "shade" in x["stages"] else "write_tiles"
                sh = lambda x: f"{stage(x)} {x['stages'][stage(x)]['ms_median']:.2f}" if stage(x) in x["stages"] else "-"
                L.append(f"| {s['width']}x{s['height']} | {s['total_ms']['median']:.1f} | "
                         f"{g['total_ms']['median']:.1f} | {g['ratio_median']:.2f} | {sh(s)} | {sh(g)} |")
        if "reference" in d:
            r = d["reference"]
            L += ["", f"reference (float64 NumPy) at {r['size']}x{r['size']}: {r['reference_ms_median']:.1f} ms, "
                      f"device {r['device_ms_median']:.1f} ms: device is {r['speedup']:.1f}x faster"]
        if "latency" in d:
            lat = d["latency"]
            L += ["", f"first-render latency at {lat['width']}x{lat['height']}, each in a fresh process ({lat['caches']}):"]
            if "error" in lat:
                L.append(f"  failed: {lat['error']}")
            L += ["", "| caches | first render ms (wall) | of which builds ms | first render total_ms | "
                      "second render ms | process ms (incl. start, import) |", "|---" * 6 + "|"]
            for phase in ("cold", "cached"):
                p = lat.get(phase)
                if p is None:
                    continue
                if "error" in p:
                    L.append(f"| {phase} | failed: {p['error']} | | | | |")
                    continue
                L.append(f"| {phase} | {p['first_render_ms']:.0f} | {p['first_build_ms']:.0f} | "
                         f"{p['first_total_ms']:.0f} | {p['second_render_ms']:.0f} | {p['process_ms']:.0f} |")
    peers = report.get("peers")
    if peers is not None:
        L += ["", "## peer: OpenGL 4.5 tessellation shaders (../shared/peers/gl_tess)", ""]
        if peers.get("renderer"):
            L.append(f"peer: {peers['renderer']}, run by {peers['python']}  ")
        if "scene_mismatches" in peers:
            L.append("scene check against the peer's camera, light and material: "
                     + ("match" if not peers["scene_mismatches"] else "DIFFERS: " + "; ".join(peers["scene_mismatches"])))
        if peers["runs"]:
            L += ["", "ours = our median total (upload to readback) over the blocks of runs timed right before "
                      "and right after that peer level; peer frame = clear + draw + glFinish (median), readback "
                      "timed apart. Coverage and depth are against our render on that device.", "",
                  "| size | level | peer frame ms | peer readback ms | device | ours ms | ours/peer frame | "
                  "ours/peer frame+readback | ours-only px | peer-only px | depth rel mean | depth rel p99 | "
                  "colour >8/255 |", "|---" * 13 + "|"]
            for e in peers["runs"]:
                for o in e["ours"]:
                    L.append(f"| {e['width']}x{e['height']} | {e['level']} | {e['frame_ms_median']:.1f} | "
                             f"{e['readback_ms_median']:.1f} | {o['device'].split(' (')[0]} | {o['ours_ms_median']:.1f} | "
                             f"{o['ratio_frame']:.2f} | {o['ratio_frame_readback']:.2f} | "
                             f"{o['coverage_ours_only_px']} | {o['coverage_peer_only_px']} | "
                             f"{o['depth_rel_mean']:.2e} | {o['depth_rel_p99']:.2e} | "
                             f"{100 * o['rgb_frac_px_gt8']:.1f}% |")
                if e.get("warning"):
                    L.append(f"| | {e['level']} | peer warning: {e['warning']} |")
        if "error" in peers:
            L += ["", f"peer: {peers['error']}; skipped" + (" the rest" if peers["runs"] else "")]
    if "sequence" in report:
        q = report["sequence"]
        L += ["", f"sequence: a {q['frames']}-frame turntable at {q['size']} through the batch loop (PNG files "
                  f"written while the next frame renders): {q['fps']:.2f} frames/s, {q['ms_per_frame']:.1f} ms a frame"
              + (f", {q['ratio']:.2f}x the single-frame median of this run" if q["ratio"] else "")
              + (f"; on {q['dask']['workers']} Dask workers (they write the PNGs): {q['dask']['fps']:.2f} frames/s"
                 if q.get("dask") else "")
              + (f"; the loop without files: {q['no_files']['fps']:.2f} frames/s, {q['no_files']['ms_per_frame']:.1f} ms "
                 f"a frame" + (f", {q['no_files']['ratio']:.2f}x" if q['no_files']['ratio'] else "")
                 if q.get("no_files") else "")]
    if "rib_parse" in report:
        r = report["rib_parse"]
        L += ["", f"RIB input: a file of {r['patches']} patches ({r['bytes'] / 2**20:.1f} MiB) read in "
                  f"{r['parse_ms_min']:.0f} ms, rendered at {r['size']} in {r['render_ms_min']:.0f} ms: reading is "
                  f"{r['ratio']:.2f}x the render (minimum of the runs)"]
    return "\n".join(L)
