"""patchcl explain: what a render of a scene with these options compiles, without rendering.

    patchcl explain scenes/teapot.json                    # features, defines, build options, caches
    patchcl explain scenes/teapot.json --aov normal --no-specialise --source

Prints the features that the scene and options turn on and off (lights by kind, specular,
two-sided, AOVs, z-buffer mode, refinement, leaf size, level caps), the one defines dict
(patchcl.device.kernel_defines), the build options of each kernel file
(patchcl.device.build_options), where built programs are cached, and with --source the
preprocessed source of each program. OpenCL has no call that returns a program's preprocessed
source, and neither PoCL nor NVIDIA's driver exposes its compiler's preprocessor output, so --source
runs a C preprocessor on the kernel files with the same -D and -I options (and says which).
No context is created and nothing is built (the device is only looked up, for the z-buffer mode).
"""
import json
import os
import shutil
import subprocess
import sys

from .options import from_args

# Preprocessors tried in order for --source: (command, arguments before the -D/-I options).
PREPROCESSORS = (("cpp", ["-P", "-x", "c"]), ("gcc", ["-E", "-P", "-x", "c"]),
                 ("clang", ["-E", "-P", "-x", "cl", "-cl-std=CL1.2"]))


def add_arguments(parser):
    """The flags of `patchcl explain` besides the render flags (which cli.py adds)."""
    parser.add_argument("scene", help="scene file (.json)")
    parser.add_argument("--source", action="store_true",
                        help="also print the preprocessed source of each kernel program")
    parser.add_argument("--cpp", metavar="CMD", default=None,
                        help="preprocessor for --source, e.g. 'cpp -P' (default: the first of cpp, gcc -E, "
                             "clang -E found)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def run(args):
    import patchcl
    options = from_args(args, "explain")
    scene = patchcl.load_scene(args.scene)
    info = explain(scene, options, source=args.source, cpp=args.cpp)
    print(json.dumps(info, indent=1) if args.json else text(info))
    return 0


def _device_and_zbuffer(options):
    """(device or None, device description, atomic64, reason) as render() would choose, without a context."""
    from . import device as devmod
    try:
        dev = devmod.select_device(options.device)
    except devmod.DeviceError as e:
        if options.device is not None:
            raise          # a device asked for by name that is not there is the user's mistake
        dev, label = None, f"none ({e})"
    else:
        label = devmod.describe(dev)
    has64 = devmod.has_atomic64(dev) if dev is not None else None
    if options.zbuffer == "auto":
        if dev is None:
            return None, label, True, "auto; no device to ask, atomic64 assumed"
        return dev, label, has64, ("auto: the device has cl_khr_int64_extended_atomics" if has64 else
                                   "auto: the device lacks cl_khr_int64_extended_atomics")
    return dev, label, options.zbuffer == "atomic64", f"--zbuffer {options.zbuffer}"


def features(scene, options, defines, zreason, arch_why=""):
    """[(feature, 'on'/'off'/value, why)], from the scene, the options and the defines (arch_why:
    device.target_arch's reason)."""
    import numpy as np
    kinds = [l.kind for l in scene.lights]
    used = sorted(set(int(m) for m in np.unique(scene.patch_material))) if len(scene.patch_material) else []
    spec_mats = [scene.materials[m].name for m in used if scene.materials[m].ks > 0]
    onoff = lambda x: "on" if x else "off"
    d = defines
    if d.get("N_DISTANT", 0) < 0 or d.get("N_POINT", 0) < 0:
        light_how = "light counts are kernel arguments (specialise off)"
    else:
        light_how = (f"compiled in: N_DISTANT {d.get('N_DISTANT')}, N_POINT {d.get('N_POINT')}, N_SPOT {d.get('N_SPOT')}"
                     + (", shadow maps (SHADOWS)" if d.get("SHADOWS") else ""))
    if not options.specialise:
        spec_why = "specialise off: compiled in"
    elif d.get("HAS_SPECULAR"):
        spec_why = "a lit material with ks > 0: " + ", ".join(spec_mats)
    elif not spec_mats:
        spec_why = "no material in use has ks > 0"
    else:
        spec_why = "no distant, point or spot light"
    aovs = [a for a, k in (("normal", "AOV_NORMAL"), ("uv", "AOV_UV")) if d.get(k)]
    out = [
        ("image", f"{options.width or scene.width}x{options.height or scene.height}",
         "options" if options.width or options.height else "the scene's image"),
        ("patches", f"{len(scene.patches)} in {len(scene.objects)} object{'s' * (len(scene.objects) != 1)}",
         f"{len(used)} material{'s' * (len(used) != 1)} used"),
        ("lights", f"{kinds.count('ambient')} ambient, {kinds.count('distant')} distant, {kinds.count('point')} point, "
                   f"{kinds.count('spot')} spot",
         light_how),
        ("specular", onoff(d.get("HAS_SPECULAR")), spec_why + " (HAS_SPECULAR)"),
        ("exponent", str(d["SPECULAR_POWER"]) + " by squaring" if d.get("SPECULAR_POWER") else "exp2(e log2 rv)",
         ("every specular material's, an integer" if d.get("SPECULAR_POWER") else
          "specialise off, or the specular materials' exponents differ or are not integers in [1, 256]")
         + " (SPECULAR_POWER, SPECULAR_CUTOFF)"),
        ("two-sided", onoff(d.get("TWO_SIDED")), "--two-sided / --no-two-sided (TWO_SIDED)"),
        ("rational", onoff(d.get("RATIONAL")), ("specialise off" if not options.specialise else
                                                 "an object with weights (RIB Pw)" if d.get("RATIONAL") else
                                                 "every patch polynomial") + " (RATIONAL, WEIGHT_MIN, WEIGHT_MAX)"),
        ("one-sided", onoff(d.get("CULL")), ("specialise off" if not options.specialise else
                                             "an object with \"sides\": 1 (RIB Sides 1)" if d.get("CULL") else
                                             "every object shows both sides") + " (CULL)"),
        ("AOVs", ", ".join(aovs) or "none",
         ("specialise off: both written" if not options.specialise else "--aov") + " (AOV_NORMAL, AOV_UV)"),
        ("z-buffer", "atomic64" if d.get("ZBUF_ATOMIC64") else "two-pass", zreason + " (ZBUF_ATOMIC64)"),
        ("leaf writes", "by tile" if d.get("OWNED_TILES") else "atomic",
         (f"--leaf-writes {options.leaf_writes}" + (" on a CPU" if options.leaf_writes == "auto" and
                                                    d.get("OWNED_TILES") else " on a device that is no CPU"
                                                    if options.leaf_writes == "auto" else "") + ": "
          + ("one work-item per row (or band of a row) of screen tiles, launches of rows two apart, plain "
             "z-buffer writes, each sample shaded as it is won (no hit records, no shade pass)"
             if d.get("OWNED_TILES") else "one work-item per leaf, atomic_min, then commit and shade"))
         + " (OWNED_TILES, SORT_TILE)"),
        ("early z", "plain loads" if d.get("OWNED_TILES") else
         "relaxed loads" if d.get("ZBUF_RELAXED_LOAD") else "atomic OR",
         "leaves read the z-buffer that way: " + ("their tile's own" if d.get("OWNED_TILES") else "the device "
         + ("has" if d.get("ZBUF_RELAXED_LOAD") else "lacks") + " OpenCL C 3.0 device-scope atomics")
         + " (ZBUF_RELAXED_LOAD)"),
        ("target", d.get("TARGET_ARCH") or "the device's own", arch_why + " (kernels/target.h, TARGET_ARCH)"),
        ("x86 memory", ", ".join(n for n, k in (("non-temporal stores", "NONTEMPORAL_STORES"), ("prefetches", "PREFETCH"))
                                 if d.get(k)) or "plain",
         "PoCL on x86-64: the clear streams past the caches, write_tiles prefetches leaf records and the "
         "lines it writes (NONTEMPORAL_STORES, PREFETCH)"),
        ("refine", onoff(d.get("REFINE", options.refine)), "--refine (REFINE)"),
        ("leaf size", f"{options.leaf_size:g} sample{'s' * (options.leaf_size != 1)}",
         f"a leaf writes at most {d.get('LEAF_SAMPLES', '?')} samples (LEAF_SIZE, LEAF_SAMPLES)"),
        ("levels", f"max {options.max_level}, eye splits {options.max_eye_splits}",
         f"shrink check from level {d.get('STALL_LEVEL', '?')} (MAX_LEVEL, MAX_EYE_SPLITS, STALL_LEVEL)"),
        ("specialise", onoff(options.specialise),
         "only what the scene uses is compiled in" if options.specialise else "every feature compiled in"),
        ("work-group", str(options.work_group_size), "subdivision kernels (a kernel argument, no rebuild)"),
    ]
    return out


def caches(dev, build_opts):
    """Where built programs live: in this process, pyopencl's disk cache, PoCL's (or NVIDIA's) cache."""
    from . import device as devmod
    out = {"in_process": {
        "where": "patchcl.device._built: a dict keyed by (context, program name, build options); "
                 "one context per device (patchcl.device.shared_context), shared by every Renderer, so "
                 "each program is built once per process and defines",
        "entries_now": len(devmod._built)}}
    try:
        import platformdirs
        import pyopencl as cl
        from pyopencl import cache as clcache
        from pyopencl.characterize import has_src_build_cache
        pyo_dir = os.path.join(platformdirs.user_cache_dir("pyopencl", "pyopencl"),
                               "pyopencl-compiler-cache-v2-py" + ".".join(str(i) for i in sys.version_info))
        disabled = os.environ.get("PYOPENCL_NO_CACHE", "").lower() in ("1", "true", "yes", "on")
        icd = has_src_build_cache(dev) if dev is not None else None
        entry = {"dir": pyo_dir, "key": "pyopencl.cache.get_cache_key: a hash of the source, the build options "
                                        "(with pyopencl's own -I) and the device (pyopencl version, platform and "
                                        "device name, version, driver); an entry also records the included "
                                        "headers and is rebuilt when one changes"}
        if disabled:
            entry["used"] = "no: PYOPENCL_NO_CACHE is set"
        elif icd:
            entry["used"] = ("no: for this device pyopencl leaves caching to the driver "
                             "(pyopencl.characterize.has_src_build_cache is true for PoCL and NVIDIA)")
        else:
            entry["used"] = "yes" if dev is not None else "unknown (no device)"
            if dev is not None:
                fake_ctx = type("Ctx", (), {"devices": [dev]})()
                keys = {}
                for name, opts in build_opts.items():
                    ob, _ = cl.Program._process_build_options(fake_ctx, opts)
                    keys[name] = clcache.get_cache_key(dev, ob, devmod.program_source(name))
                entry["keys"] = keys
        out["pyopencl"] = entry
    except Exception as e:  # noqa: BLE001 - private pyopencl details: report, don't fail
        out["pyopencl"] = {"error": f"{type(e).__name__}: {e}"}
    platform = dev.platform.name if dev is not None else ""
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    pocl_dir = os.environ.get("POCL_CACHE_DIR") or os.path.join(xdg, "pocl", "kcache")
    pocl = {"dir": pocl_dir, "dir_from": "POCL_CACHE_DIR" if os.environ.get("POCL_CACHE_DIR") else
            "$XDG_CACHE_HOME/pocl/kcache, else ~/.cache/pocl/kcache",
            "used": "no: POCL_KERNEL_CACHE=0" if os.environ.get("POCL_KERNEL_CACHE") == "0" else
                    ("yes" if devmod.POCL_PLATFORM in platform else "only for PoCL devices"),
            "layout": "one folder XX/YYYY... per program (a hash of the device, source and build options) "
                      "holding program.bc and one compiled kernel per kernel name and work-group size "
                      "(compiled at the first launch with that size); POCL_KERNEL_CACHE=0 disables it"}
    if os.path.isdir(pocl_dir):
        size, programs = _tree_size(pocl_dir)
        pocl["size_mib"], pocl["programs"] = round(size / 2**20, 2), programs
    out["pocl"] = pocl
    if "NVIDIA" in platform:
        out["nvidia"] = {"dir": os.environ.get("CUDA_CACHE_PATH") or os.path.expanduser("~/.nv/ComputeCache"),
                         "note": "NVIDIA's driver cache of compiled OpenCL programs (CUDA_CACHE_PATH, "
                                 "CUDA_CACHE_DISABLE=1 disables, CUDA_CACHE_MAXSIZE)"}
    return out


def _tree_size(top):
    """(bytes of the files under `top`, folders two levels down: one a program), skipping whatever
    vanishes while it is walked (PoCL renames and removes its temporary files as other processes
    build)."""
    size, programs, stack = 0, 0, [(top, 0)]
    while stack:
        folder, depth = stack.pop()
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue
        for e in entries:
            try:
                if e.is_dir(follow_symlinks=False):
                    programs += depth == 1
                    stack.append((e.path, depth + 1))
                elif e.is_file(follow_symlinks=False):
                    size += e.stat(follow_symlinks=False).st_size
            except OSError:
                continue
    return size, programs


def _preprocessor(cpp):
    if cpp:
        parts = cpp.split()
        return parts[0], parts[1:]
    for cmd, extra in PREPROCESSORS:
        if shutil.which(cmd):
            return cmd, extra
    return None, None


def preprocess(name, options, cpp=None):
    """(command line, preprocessed source or None, error) of program `name` (its kernel files,
    device.PROGRAM_FILES) with these build options."""
    from . import device as devmod
    cmd, extra = _preprocessor(cpp)
    if cmd is None:
        return None, None, "no C preprocessor found (cpp, gcc or clang); give one with --cpp"
    argv = [cmd, *extra, *(o for o in options if not o.startswith("-cl-")), "-"]   # -D and -I only
    try:
        p = subprocess.run(argv, input=devmod.program_source(name), capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return " ".join(argv), None, f"{type(e).__name__}: {e}"
    if p.returncode != 0:
        return " ".join(argv), None, p.stderr.strip()
    return " ".join(argv), p.stdout, None


def explain(scene, options, source=False, cpp=None):
    from . import device as devmod
    dev, label, atomic64, zreason = _device_and_zbuffer(options)
    arch_why = devmod.target_arch(dev)[1] if dev is not None else "no device"
    traits = devmod.device_traits(dev) if dev is not None else dict(cpu=True)
    defines = devmod.kernel_defines(scene, options, atomic64, **traits)
    build = {name: devmod.build_options(name, defines) for name in devmod.PROGRAM_DEFINES}
    info = {"scene": scene.path, "device": label,
            "features": [{"feature": f, "value": v, "why": w} for f, v, w in features(scene, options, defines, zreason, arch_why)],
            "defines": {k: (int(v) if isinstance(v, bool) else v) for k, v in defines.items()},
            "programs": {name: {"files": [f + ".cl" for f in devmod.PROGRAM_FILES[name]],
                                "reads": list(devmod.PROGRAM_DEFINES[name]), "build_options": opts}
                         for name, opts in build.items()},
            "caches": caches(dev, build)}
    if source:
        for name, opts in build.items():
            cmdline, src, err = preprocess(name, opts, cpp)
            info["programs"][name]["preprocessed_with"] = cmdline
            info["programs"][name]["source" if err is None else "source_error"] = src if err is None else err
    return info


def text(info):
    from .device import _format
    L = [f"scene    {info['scene']}", f"device   {info['device']}", "", "features"]
    L += [f"  {f['feature']:<11} {f['value']:<30} {f['why']}" for f in info["features"]]
    L += ["", "defines (patchcl.device.kernel_defines)"]
    L += [f"  {k:<16} {_format(v) if not isinstance(v, int) or isinstance(v, bool) else v}"
          for k, v in info["defines"].items()]
    L += ["", "build options per program and its kernel files (patchcl.device.build_options)"]
    L += [f"  {name:<11} ({', '.join(p['files'])}) {' '.join(p['build_options'])}" for name, p in info["programs"].items()]
    c = info["caches"]
    L += ["", "program caches",
          f"  in process   {c['in_process']['where']} ({c['in_process']['entries_now']} entries now)"]
    pyo = c["pyopencl"]
    if "error" in pyo:
        L.append(f"  pyopencl     (cannot tell: {pyo['error']})")
    else:
        L.append(f"  pyopencl     {pyo['dir']}: used {pyo['used']}; key {pyo['key']}")
        for name, key in pyo.get("keys", {}).items():
            L.append(f"                 {name}: {key}")
    p = c["pocl"]
    L.append(f"  PoCL         {p['dir']} (from {p['dir_from']}): used {p['used']}"
             + (f"; now {p['programs']} programs, {p['size_mib']} MiB" if "programs" in p else "; empty")
             + f"; {p['layout']}")
    if "nvidia" in c:
        L.append(f"  NVIDIA       {c['nvidia']['dir']}: {c['nvidia']['note']}")
    for name, prog in info["programs"].items():
        if "preprocessed_with" not in prog and "source_error" not in prog:
            continue
        L += ["", f"==== program {name} ({', '.join(prog['files'])}) preprocessed with: {prog['preprocessed_with']} "
                  "(a C preprocessor with the build's -D/-I options; the OpenCL compiler does not expose its own) ===="]
        L.append(prog.get("source") or f"failed: {prog.get('source_error')}")
    return "\n".join(L)
