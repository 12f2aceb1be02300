"""A report that explains this CPU's speed for patchcl on PoCL, in Markdown (docs/performance.md
keeps one per CPU it has been run on):

    python3 tools/cpu_report.py [--size 1024] [--frames 21] [--peer-python PATH] [--json-out FILE]

- the CPU: model, flags, PoCL's device and LLVM CPU, the kernel library PoCL links (host/cpu.py)
  and the target the kernels are compiled for (TARGET_ARCH), the x86 memory paths;
- the machine itself: a pure-Python loop, a float32 matrix product and a 256 MiB memory copy in one
  process and in two at once (do two cores compute, and share the memory bandwidth, as two?);
- PoCL's thread scaling: the frame and each stage with POCL_MAX_PTHREAD_COUNT = 1 .. N (a fresh
  process each);
- each CPU-specific path and tuning knob switched, in one process, frame by frame in turn with the
  default (TARGET_ARCH, NONTEMPORAL_STORES, PREFETCH, the held queue, work-group size, bands of
  tiles, the tile size): median and fastest frame against the default, each stage, identical
  frames;
- the spread: the default's median frame against its fastest, and where the slow frames spend the
  difference (each stage's device time, the device idle inside the frame, host time outside it);
- the peer (the OpenGL tessellation renderer of ../shared/peers on llvmpipe) at levels 32 and 64,
  timed in blocks between blocks of ours, where a Python with moderngl is given.

Ratios below 1 are faster than the default. Only ratios from one run mean anything on a shared
machine; the report names the CPU they were measured on.
"""
import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENE = ROOT / "scenes" / "teapot.json"


def _median(xs):
    return statistics.median(xs) if xs else float("nan")


def cpu_facts():
    import patchcl
    from patchcl import cpu, device as devmod
    dev = devmod.select_device(None)
    info = cpu.cpuinfo()
    variant, lib_cpu = cpu.pocl_library(info["flags"])
    arch, why = devmod.target_arch(dev)
    traits = devmod.device_traits(dev)
    wanted = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512vl", "movbe", "erms", "invpcid", "clwb", "rdrand")
    return {"model": info["model"], "logical_cpus": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)),
            "flags": {f: f in info["flags"] for f in wanted}, "device": devmod.describe(dev),
            "compute_units": dev.max_compute_units, "device_cpu": cpu.device_cpu(dev.version),
            "library": f"{variant} ({lib_cpu})", "target_arch": arch, "target_why": why,
            "x86_paths": traits["x86"], "patchcl": patchcl.__file__}


# ---------------------------------------------------------------------------------------------
# the machine without OpenCL

_BUSY = "import time; t=time.perf_counter(); s=0\nfor i in range(6_000_000): s+=i\nprint(time.perf_counter()-t)"
_MATMUL = ("import os\nfor v in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'): os.environ[v] = '1'\n"
           "import numpy as np, time; a=np.random.rand(1024,1024).astype(np.float32); a@a; t=time.perf_counter()\n"
           "for _ in range(20): a@a\nprint(time.perf_counter()-t)")
_COPY = ("import numpy as np, time; a=np.ones(2**25); b=np.empty_like(a); np.copyto(b,a); t=time.perf_counter()\n"
         "for _ in range(10): np.copyto(b, a)\nprint(10*2*a.nbytes/(time.perf_counter()-t)/1e9)")


def _concurrent(code, n):
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(n)]
    return [float(p.communicate()[0]) for p in procs]


def machine_scaling():
    """Two processes at once against one: a Python loop (integer work) and a float32 matrix product
    on one BLAS thread (vector FMA work, as the kernels'), time ratios; a memory copy, GB/s of one and
    of each of two."""
    one = _median([_concurrent(_BUSY, 1)[0] for _ in range(3)])
    two = _median([max(_concurrent(_BUSY, 2)) for _ in range(3)])
    mm1 = _median([_concurrent(_MATMUL, 1)[0] for _ in range(3)])
    mm2 = _median([max(_concurrent(_MATMUL, 2)) for _ in range(3)])
    bw1 = _median([_concurrent(_COPY, 1)[0] for _ in range(3)])
    bw2 = _median([min(_concurrent(_COPY, 2)) for _ in range(3)])
    return {"busy_one_s": one, "busy_two_s": two, "busy_ratio": two / one, "matmul_one_s": mm1, "matmul_two_s": mm2,
            "matmul_ratio": mm2 / mm1, "copy_one_gbs": bw1, "copy_each_of_two_gbs": bw2}


# ---------------------------------------------------------------------------------------------
# frames

def _frames(renderer, scene, opts, n):
    """The stats of n frames (their images dropped, as a pipeline that writes each frame does)."""
    return [renderer.render(scene, opts).stats for _ in range(n)]


def _summary(s):
    stages = sorted({k for x in s for k in x.stage_ms if k not in ("upload", "readback")})
    return {"median_ms": _median([x.total_ms for x in s]), "fastest_ms": min(x.total_ms for x in s),
            "stages": {k: _median([x.stage_ms.get(k, 0.0) for x in s]) for k in stages}}


def child(args):
    """Frames in this process (POCL_MAX_PTHREAD_COUNT is set by the parent): one JSON line of each
    frame's total, stages and CPU time."""
    import patchcl
    scene = patchcl.load_scene(args.scene)
    renderer = patchcl.Renderer()
    opts = patchcl.RenderOptions(width=args.size, height=args.size)
    _frames(renderer, scene, opts, 2)
    out = []
    for _ in range(args.frames):
        c0 = time.process_time()
        st = renderer.render(scene, opts).stats
        out.append({"total_ms": st.total_ms, "stage_ms": st.stage_ms, "cpu_ms": 1e3 * (time.process_time() - c0)})
    print(json.dumps(out))


THREAD_ROUNDS = 3   # thread counts in turn, so that each is measured in the same minutes


def thread_scaling(args, units):
    """Per PoCL thread count 1 .. units (a fresh process each, THREAD_ROUNDS rounds in turn): the
    median frame, fastest, CPU time per frame and each stage's median."""
    per = {n: [] for n in range(1, units + 1)}
    errors = {}
    frames = max(3, -(-args.frames // THREAD_ROUNDS))
    for _ in range(THREAD_ROUNDS):
        for n in per:
            env = dict(os.environ, POCL_MAX_PTHREAD_COUNT=str(n))
            p = subprocess.run([sys.executable, __file__, "--child", "--size", str(args.size), "--frames", str(frames),
                                "--scene", str(args.scene)], capture_output=True, text=True, env=env, timeout=1200)
            if p.returncode:
                errors[n] = (p.stderr.strip().splitlines() or ["?"])[-1]
            else:
                per[n] += json.loads(p.stdout.strip().splitlines()[-1])
    rows = {}
    for n, fs in per.items():
        if n in errors or not fs:
            rows[n] = {"error": errors.get(n, "no frames")}
            continue
        stages = sorted({k for f in fs for k in f["stage_ms"] if k not in ("upload", "readback")})
        rows[n] = {"median_ms": _median([f["total_ms"] for f in fs]), "fastest_ms": min(f["total_ms"] for f in fs),
                   "cpu_ms": _median([f["cpu_ms"] for f in fs]),
                   "stages": {k: _median([f["stage_ms"].get(k, 0.0) for f in fs]) for k in stages}}
    return rows


@contextlib.contextmanager
def _variant(renderer, change):
    """The render setting of one variant: defines (overriding kernel_defines'), the held queue, a
    module constant (module, name, value)."""
    from patchcl import device as devmod
    original = devmod.kernel_defines
    saved = []
    try:
        if change.get("defines"):
            devmod.kernel_defines = lambda *a, **k: {**original(*a, **k), **change["defines"]}
        if "hold_queue" in change:
            renderer.hold_queue = change["hold_queue"]
        for module, name, value in change.get("constants", ()):
            saved.append((module, name, getattr(module, name)))
            setattr(module, name, value)
        yield
    finally:
        devmod.kernel_defines = original
        renderer.hold_queue = True
        for module, name, value in saved:
            setattr(module, name, value)


def variants():
    from patchcl import device as devmod, write_leaves
    return [
        ("default", {}),
        ("TARGET_ARCH off (the device's own CPU)", {"defines": {"TARGET_ARCH": None}}),
        ("NONTEMPORAL_STORES off", {"defines": {"NONTEMPORAL_STORES": False}}),
        ("PREFETCH off", {"defines": {"PREFETCH": False}}),
        ("every CPU-specific path off", {"defines": {"TARGET_ARCH": None, "NONTEMPORAL_STORES": False,
                                                     "PREFETCH": False}}),
        ("queue not held before the first launch", {"hold_queue": False}),
        ("work-group 32", {"options": {"work_group_size": 32}}),
        ("work-group 128", {"options": {"work_group_size": 128}}),
        ("bands: 1 work-item per compute unit", {"constants": [(write_leaves, "WRITE_TILES_PER_UNIT", 1)]}),
        ("bands: 16 work-items per compute unit", {"constants": [(write_leaves, "WRITE_TILES_PER_UNIT", 16)]}),
        ("tiles of 64 samples", {"constants": [(devmod, "SORT_TILE", 64)]}),
        ("every frame's images kept (new memory each frame)", {"keep": True}),
    ]


def toggles(args):
    """Every variant, frame by frame in turn, in this process."""
    import dataclasses
    import patchcl
    scene = patchcl.load_scene(args.scene)
    renderer = patchcl.Renderer()
    base = patchcl.RenderOptions(width=args.size, height=args.size)
    vs = variants()
    frames = {name: [] for name, _ in vs}
    first, kept = {}, []
    for rnd in range(args.frames + 2):
        for name, change in (vs if rnd % 2 == 0 else vs[::-1]):   # the order alternates
            opts = dataclasses.replace(base, **change.get("options", {}))
            with _variant(renderer, change):
                r = renderer.render(scene, opts)
            if rnd >= 2:
                frames[name].append(r.stats)
            first.setdefault(name, r)
            if change.get("keep"):
                kept.append(r)
            del r
    ref = first["default"]
    out = {}
    for name, _ in vs:
        s = _summary(frames[name])
        r0 = first[name]
        s["identical"] = r0.color.tobytes() == ref.color.tobytes() and r0.z.tobytes() == ref.z.tobytes()
        out[name] = s
    return out, frames["default"]


def spread(frames):
    """The default's frames: median against fastest, and the slow half against the fast half."""
    s = sorted(frames, key=lambda x: x.total_ms)
    half = len(s) // 2
    fast, slow = s[:half], s[-half:]

    def parts(group):
        stages = sorted({k for x in group for k in x.stage_ms})
        d = {k: statistics.mean(x.stage_ms.get(k, 0.0) for x in group) for k in stages}
        d["device idle inside the frame"] = statistics.mean(x.device_span_ms - sum(x.stage_ms.values()) for x in group)
        d["host outside the device's span"] = statistics.mean(x.total_ms - x.device_span_ms for x in group)
        d["total"] = statistics.mean(x.total_ms for x in group)
        return d
    return {"median_ms": _median([x.total_ms for x in s]), "fastest_ms": s[0].total_ms, "slowest_ms": s[-1].total_ms,
            "fast_half": parts(fast), "slow_half": parts(slow)}


def peer(args):
    """(level -> peer frame ms, ours ms around it) at args.size, or an error line."""
    import patchcl
    from patchcl import bench
    python = args.peer_python or os.environ.get("PATCHCL_PEER_PYTHON")
    if not python:
        return {"error": "no --peer-python (a Python with moderngl, numpy and pillow: ../shared/peers/README.md)"}
    ns = argparse.Namespace(peer_dir=args.peer_dir)
    script = bench.peer_dir(ns) / bench.PEER_SCRIPT
    if not script.is_file():
        return {"error": f"no peer renderer at {script}"}
    scene = patchcl.load_scene(args.scene)
    renderer = patchcl.Renderer()
    opts = patchcl.RenderOptions(width=args.size, height=args.size)
    block = lambda: [x.total_ms for x in _frames(renderer, scene, opts, args.frames)]
    _frames(renderer, scene, opts, 2)
    out = {}
    with tempfile.TemporaryDirectory(prefix="patchcl-cpu-report-") as tmp:
        bpt = Path(tmp, "scene.bpt")
        bench.write_bpt(bpt, scene.patches)
        before = block()
        for level in (32, 64):
            res, err = bench.run_peer(python, script, bpt, level, args.size, args.size, args.frames, 2,
                                      Path(tmp, f"gl{level}"))
            if err:
                return {"error": err}
            after = block()
            ours = _median(before + after)
            out[level] = {"peer_ms": res["frame_ms_median"], "ours_ms": ours, "ratio": ours / res["frame_ms_median"]}
            before = after
    return out


# ---------------------------------------------------------------------------------------------
# the report

def markdown(rep, args):
    f = rep["cpu"]
    lines = [f"# CPU report: {f['model']}", "",
             f"`python3 tools/cpu_report.py --size {args.size} --frames {args.frames}`, {time.strftime('%Y-%m-%d')}, "
             f"the teapot at {args.size}x{args.size}.", "",
             "## The CPU", "",
             f"- {f['logical_cpus']} logical CPUs ({f['affinity']} usable); flags: "
             + ", ".join(k for k, v in f["flags"].items() if v) + "; not: "
             + ", ".join(k for k, v in f["flags"].items() if not v),
             f"- PoCL device: {f['device']}, {f['compute_units']} compute units; compiles for `{f['device_cpu']}`",
             f"- PoCL's kernel library: {f['library']}; TARGET_ARCH: `{f['target_arch']}` ({f['target_why']})",
             f"- x86 memory paths (NONTEMPORAL_STORES, PREFETCH): {'on' if f['x86_paths'] else 'off'}", ""]
    m = rep.get("machine")
    if m:
        lines += ["## The machine without OpenCL", "",
                  f"- a pure-Python loop: {m['busy_one_s']:.2f} s alone, {m['busy_two_s']:.2f} s with a second at once "
                  f"({m['busy_ratio']:.2f}x: 1.00 is two full cores)",
                  f"- a float32 matrix product on one BLAS thread (vector FMA work): {m['matmul_one_s']:.2f} s alone, "
                  f"{m['matmul_two_s']:.2f} s with a second at once ({m['matmul_ratio']:.2f}x; two cores that share "
                  f"their vector units, SMT siblings, show up to 2x)",
                  f"- a 256 MiB copy: {m['copy_one_gbs']:.1f} GB/s alone, {m['copy_each_of_two_gbs']:.1f} GB/s each "
                  f"of two at once", ""]
    t = rep.get("threads")
    if t:
        one = t.get(1, {})
        stages = sorted({k for row in t.values() for k in row.get("stages", {})})
        lines += ["## PoCL's thread scaling (POCL_MAX_PTHREAD_COUNT)", "",
                  "| threads | median ms | fastest ms | CPU ms per frame | " + " | ".join(stages) + " |",
                  "|---" * (4 + len(stages)) + "|"]
        for n, row in sorted(t.items()):
            if "error" in row:
                lines.append(f"| {n} | {row['error']} |")
                continue
            sp = lambda a, b: f" ({a / b:.2f}x)" if n > 1 and b else ""
            lines.append(f"| {n} | {row['median_ms']:.1f}{sp(one.get('median_ms', 0), row['median_ms'])} | "
                         f"{row['fastest_ms']:.1f} | {row['cpu_ms']:.1f} | "
                         + " | ".join(f"{row['stages'].get(k, 0):.2f}{sp(one.get('stages', {}).get(k, 0), row['stages'].get(k, 0))}"
                                      for k in stages) + " |")
        lines += ["", "(x: the speed-up over one thread)", ""]
    v = rep.get("toggles")
    if v:
        d = v["default"]
        stages = list(d["stages"])
        lines += ["## CPU-specific paths and tuning, one at a time (one process, frames in turn)", "",
                  "| variant | median ms | x default | fastest ms | x default | " + " | ".join(stages)
                  + " | identical frame |", "|---" * (6 + len(stages)) + "|"]
        for name, s in v.items():
            lines.append(f"| {name} | {s['median_ms']:.1f} | {s['median_ms'] / d['median_ms']:.2f} | {s['fastest_ms']:.1f} | "
                         f"{s['fastest_ms'] / d['fastest_ms']:.2f} | "
                         + " | ".join(f"{s['stages'].get(k, 0):.2f}" for k in stages)
                         + f" | {'yes' if s['identical'] else 'NO'} |")
        lines.append("")
    s = rep.get("spread")
    if s:
        lines += ["## The spread (the default's frames)", "",
                  f"median {s['median_ms']:.1f} ms, fastest {s['fastest_ms']:.1f}, slowest {s['slowest_ms']:.1f}: "
                  f"median / fastest {s['median_ms'] / s['fastest_ms']:.2f}", "",
                  "| part (mean ms) | fast half | slow half | difference |", "|---|---|---|---|"]
        for k in s["slow_half"]:
            a, b = s["fast_half"].get(k, 0.0), s["slow_half"][k]
            lines.append(f"| {k} | {a:.2f} | {b:.2f} | {b - a:+.2f} |")
        lines.append("")
    p = rep.get("peer")
    if p:
        lines += ["## The peer (OpenGL tessellation on llvmpipe, same machine, blocks in turn)", ""]
        if "error" in p:
            lines.append(f"not run: {p['error']}")
        else:
            lines += ["| level | peer frame ms | ours ms | ours / peer |", "|---|---|---|---|"]
            for level, row in p.items():
                lines.append(f"| {level} | {row['peer_ms']:.1f} | {row['ours_ms']:.1f} | {row['ratio']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024, help="image width and height (default: 1024)")
    ap.add_argument("--frames", type=int, default=21, help="timed frames per measurement (default: 21)")
    ap.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene file (default: scenes/teapot.json)")
    ap.add_argument("--peer-python", default=None, metavar="PATH",
                    help="a Python with moderngl for the peer (default: PATCHCL_PEER_PYTHON; none: no peer)")
    ap.add_argument("--peer-dir", default=None, metavar="DIR", help="the peers folder (default: ../shared/peers)")
    ap.add_argument("--skip", default="", help="sections to leave out, comma-separated: machine, threads, toggles, "
                                               "peer")
    ap.add_argument("--json-out", metavar="FILE", help="also write the measurements as JSON")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.size < 16 or args.frames < 3:
        ap.error("--size must be at least 16 and --frames at least 3")
    if args.child:
        return child(args)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    say = lambda msg: print(f"cpu_report: {msg}", file=sys.stderr, flush=True)
    rep = {"cpu": cpu_facts()}
    if "machine" not in skip:
        say("the machine without OpenCL")
        rep["machine"] = machine_scaling()
    if "threads" not in skip:
        say("PoCL thread scaling")
        rep["threads"] = thread_scaling(args, max(1, rep["cpu"]["compute_units"]))
    if "toggles" not in skip:
        say("CPU-specific paths, one at a time")
        rep["toggles"], default_frames = toggles(args)
        rep["spread"] = spread(default_frames)
    if "peer" not in skip:
        say("the peer")
        rep["peer"] = peer(args)
    text = markdown(rep, args)
    print(text)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(rep, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
