"""OpenCL devices and programs: device choice, the one defines dict, and the program cache.

Every specialisation of the kernels flows through kernel_defines(); each kernel file is built with
the subset of those defines it reads (PROGRAM_DEFINES), once per context and defines. Across
processes the driver keeps built binaries: PoCL in its kernel cache ($POCL_CACHE_DIR, else
~/.cache/pocl/kcache, one compiled kernel per work-group size, made at first launch), NVIDIA in
~/.nv/ComputeCache; pyopencl leaves caching to such drivers (`patchcl explain` says where).
"""
import functools
import importlib.resources
import os
from pathlib import Path

import numpy as np
import pyopencl as cl

from .bezier import (EDGE_TOL, FOLD_FLAT, FOLD_STARTS, PINCH, REFINE_ITERATIONS, REFINE_TOL, SORT_TILE,
                     STALL_LEVEL)
from . import cpu as host_cpu
from .options import SUBDIVISION_FORMS

POCL_PLATFORM = "Portable Computing Language"

# The programs and the kernel files each is built from: the three subdivision stages as one program
# (one build and one cache entry; built apart, their two more programs cost about 0.14 s of every
# process's first render with PoCL's cache filled: docs/experiments.md).
PROGRAM_FILES = {
    "layout": ("layout",),
    "subdivide": ("bound_split", "leaf_sort", "write_leaves"),
    "commit": ("commit",),
    "shade": ("frame", "shade"),
}

# Which defines each kernel file reads (its head comment documents them); a program reads its files'.
FILE_DEFINES = {
    "layout": (),
    "bound_split": ("MAX_LEVEL", "MAX_EYE_SPLITS", "STALL_LEVEL", "LEAF_SIZE", "LEAF_CATMULL", "REFINE", "FOLD_FLAT",
                    "PINCH", "SUBDIVISION", "SORT_TILE", "JITTER", "AA_AREA", "TARGET_ARCH", "RATIONAL", "WEIGHT_MIN",
                    "WEIGHT_MAX"),
    "leaf_sort": ("AA_AREA", "TARGET_ARCH"),
    "write_leaves": ("LEAF_SAMPLES", "REFINE", "REFINE_TOL", "REFINE_ITERATIONS", "EDGE_TOL", "FOLD_STARTS_S",
                     "FOLD_STARTS_T", "SUBDIVISION", "OWNED_TILES", "SORT_TILE", "ZBUF_ATOMIC64", "ZBUF_RELAXED_LOAD",
                     "TARGET_ARCH", "N_DISTANT", "N_POINT", "HAS_SPECULAR", "SPECULAR_POWER", "SPECULAR_CUTOFF",
                     "TWO_SIDED", "AOV_NORMAL", "AOV_UV", "HIT_FOOTPRINT", "PREFETCH", "JITTER", "AA_AREA", "TEXTURE",
                     "TEXTURE_AREA", "TEXTURE_MIP", "CULL", "N_SPOT", "SHADOWS", "RATIONAL", "WEIGHT_MIN", "WEIGHT_MAX"),
    "commit": ("LEAF_SAMPLES", "ZBUF_ATOMIC64", "TARGET_ARCH"),
    "frame": ("SORT_TILE", "AOV_NORMAL", "AOV_UV", "NONTEMPORAL_STORES", "JITTER", "AA_AREA", "TEXTURE", "TEXTURE_AREA",
              "TEXTURE_MIP", "TARGET_ARCH"),
    "shade": ("REFINE", "TARGET_ARCH", "SORT_TILE", "ZBUF_ATOMIC64", "N_DISTANT", "N_POINT", "HAS_SPECULAR", "SPECULAR_POWER", "SPECULAR_CUTOFF", "TWO_SIDED", "AOV_NORMAL", "AOV_UV", "HIT_FOOTPRINT", "JITTER", "TEXTURE", "TEXTURE_AREA",
              "TEXTURE_MIP", "N_SPOT", "SHADOWS"),
}
PROGRAM_DEFINES = {p: tuple(dict.fromkeys(k for f in files for k in FILE_DEFINES[f]))
                   for p, files in PROGRAM_FILES.items()}


class DeviceError(RuntimeError):
    """No usable OpenCL device, or a kernel that does not build; the message says which and why."""


@functools.lru_cache(maxsize=None)
def kernel_dir():
    """The folder of the kernel sources (importlib.resources is slow: asked once)."""
    return Path(str(importlib.resources.files("patchcl.kernels")))


@functools.lru_cache(maxsize=None)
def list_devices():
    """((platform index, device index, platform, device), ...) of every OpenCL device present,
    found once per process (enumerating them is slow)."""
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    out = []
    for p, platform in enumerate(platforms):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        out.extend((p, d, platform, dev) for d, dev in enumerate(devices))
    return tuple(out)


def select_device(spec=None):
    """The device named by `spec` ('P', 'P:D' or a piece of a name), else by PYOPENCL_CTX, else PoCL."""
    if spec is not None and not spec.strip():
        raise DeviceError("--device '': empty; give P, P:D or a piece of a device name (see 'patchcl devices')")
    if spec is None and os.environ.get("PYOPENCL_CTX"):
        spec = os.environ["PYOPENCL_CTX"]
        source = "PYOPENCL_CTX"
    else:
        source = "--device"
    found = list_devices()
    if not found:
        raise DeviceError("no OpenCL platform found: install PoCL with pip install 'pyopencl[pocl]'")
    if spec is None:
        for _, _, platform, dev in found:
            if POCL_PLATFORM in platform.name:
                return dev
        raise DeviceError("PoCL's CPU device was not found: install it with pip install "
                          "'pyopencl[pocl]', or pick a device with --device (see 'patchcl devices')")
    parts = spec.split(":")
    if all(x.isdigit() for x in parts) and 1 <= len(parts) <= 2:
        p, d = int(parts[0]), int(parts[1]) if len(parts) == 2 else 0
        for fp, fd, _, dev in found:
            if (fp, fd) == (p, d):
                return dev
        raise DeviceError(f"{source} {spec!r}: no device {p}:{d} (see 'patchcl devices')")
    matches = [dev for _, _, platform, dev in found
               if spec.lower() in platform.name.lower() or spec.lower() in dev.name.lower()]
    if not matches:
        raise DeviceError(f"{source} {spec!r}: no platform or device name contains it (see 'patchcl devices')")
    return matches[0]


_described = {}


def describe(dev):
    """The device's name, platform and version (cached: the queries are slow on PoCL)."""
    text = _described.get(dev.int_ptr)
    if text is None:
        text = _described[dev.int_ptr] = f"{dev.name.strip()} ({dev.platform.name.strip()}, {dev.version.strip()})"
    return text


def kernel_work_group_limit(kernel, dev):
    """The largest work-group the device runs this kernel with."""
    return int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, dev))


def has_atomic64(dev):
    return "cl_khr_int64_extended_atomics" in dev.extensions


def has_relaxed_loads(dev):
    """Whether the device compiles OpenCL C 3.0 with device-scope atomics, so that early z can read
    the z-buffer with relaxed atomic loads (zbuffer.h: ZBUF_RELAXED_LOAD)."""
    try:
        c3 = any(v.version >> 22 >= 3 for v in dev.opencl_c_all_versions)
        return c3 and "__opencl_c_atomic_scope_device" in {f.name for f in dev.opencl_c_features}
    except (cl.Error, AttributeError):   # an OpenCL 1.x runtime or pyopencl without these queries
        return False


def target_arch(dev):
    """(TARGET_ARCH, why) for a device (kernels/target.h; host/cpu.py: target_arch): a PoCL CPU
    device's kernels compiled for its kernel library's CPU, where that differs; else None."""
    if not (POCL_PLATFORM in dev.platform.name and dev.type & cl.device_type.CPU):
        return None, "not a PoCL CPU device"
    return host_cpu.target_arch(dev.version)


def device_traits(dev):
    """What kernel_defines needs to know of a device, as its keyword arguments: cpu (a CPU device),
    relaxed (has_relaxed_loads), arch (target_arch), x86 (a PoCL CPU device on x86-64, whose
    clang takes x86 builtins: non-temporal stores, prefetches)."""
    pocl_cpu = POCL_PLATFORM in dev.platform.name and bool(dev.type & cl.device_type.CPU)
    return dict(cpu=bool(dev.type & cl.device_type.CPU), relaxed=has_relaxed_loads(dev), arch=target_arch(dev)[0],
                x86=pocl_cpu and host_cpu.device_cpu(dev.version) is not None)


@functools.lru_cache(maxsize=None)
def shared_context(dev):
    """The context of a device, made once per process and shared by every Renderer on it (contexts
    and built programs may be used from any thread; queues, kernels and buffers are a Renderer's
    own)."""
    return cl.Context([dev])


def _format(value):
    if isinstance(value, tuple):      # a vector literal's components
        return ",".join(_format(v) for v in value)
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        text = f"{value:.9g}"
        return (text if any(c in text for c in ".en") else text + ".0") + "f"
    return str(value)


def build_options(name, defines):
    key = (name, tuple(defines.items()))
    options = _build_options.get(key)
    if options is None:
        options = _build_options[key] = _make_build_options(name, defines)
    return options


_build_options = {}   # (program, defines) -> its build options, formatted once rather than every frame


def _make_build_options(name, defines):
    std = ["-cl-std=CL3.0"] if "ZBUF_RELAXED_LOAD" in PROGRAM_DEFINES[name] and defines["ZBUF_RELAXED_LOAD"] else []
    # -cl-kernel-arg-info: the host sets arguments by the names the kernels give them (KernelArgs)
    # a define whose value is None is left undefined (TARGET_ARCH: #ifdef)
    return ([f"-D{k}={_format(defines[k])}" for k in PROGRAM_DEFINES[name] if defines[k] is not None] + std
            + ["-cl-kernel-arg-info", "-I", str(kernel_dir())])


def program_source(name):
    """The source of a program (PROGRAM_FILES): its kernel files one after the other."""
    return "\n".join(file_source(f) for f in PROGRAM_FILES[name])


def file_source(name):
    path = kernel_dir() / f"{name}.cl"
    # The line marker makes compiler messages point at the real file.
    return f'#line 1 "{path}"\n' + path.read_text(encoding="utf-8")


class Kernels:
    """The kernels of one built program for one Renderer: each a cl.Kernel made at first use. The
    host sets a kernel's arguments every frame, so two Renderers (two threads) never share one."""

    def __init__(self, program):
        self.program = program
        self._kernels = {}

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        k = self._kernels.get(name)
        if k is None:
            k = self._kernels[name] = cl.Kernel(self.program, name)
        return k


_built = {}   # (context, program name, build options) -> cl.Program: a build costs seconds


def build_program(ctx, name, defines):
    """The program `name` (PROGRAM_FILES) built for these defines, once per context and defines."""
    options = build_options(name, defines)
    key = (ctx.int_ptr, name, tuple(options))
    prog = _built.get(key)
    if prog is None:
        try:
            prog = cl.Program(ctx, program_source(name)).build(options=options)
        except cl.Error as e:
            raise DeviceError(f"kernels/{'.cl, '.join(PROGRAM_FILES[name])}.cl failed to build on {describe(ctx.devices[0])} "
                              f"with options {' '.join(options)}:\n{e}") from None
        _built[key] = prog
    return prog


def release(hold):
    """Let a queue held behind the user event `hold` run (idempotent)."""
    if hold.command_execution_status != cl.command_execution_status.COMPLETE:
        hold.set_status(cl.command_execution_status.COMPLETE)


_typed = {}   # id(kernel) -> the kernel, whose scalar argument types are declared (set_args)


def set_args(kernel, *args):
    """kernel.set_args(*args), with the kernel's scalar argument types declared at its first call:
    those of the numpy scalars given, and raw bytes for numpy arrays (vector values such as
    float4); buffers stay untyped. pyopencl then packs the scalars itself, far faster than its
    generic path (docs/experiments.md). Each kernel must get the same kinds of values at the same
    places every call."""
    if id(kernel) not in _typed:
        kernel.set_scalar_arg_dtypes([a.dtype if isinstance(a, np.generic) else
                                      np.dtype((np.void, a.nbytes)) if isinstance(a, np.ndarray) else None
                                      for a in args])
        _typed[id(kernel)] = kernel   # kept alive: no other kernel can take its id
    kernel.set_args(*args)


class KernelArgs:
    """A kernel's arguments for a frame, by the names its source gives its parameters (read from the
    kernel: programs are built with -cl-kernel-arg-info): set(name=value, ...) changes some and
    sets them all again in one typed call (set_args). Every scalar is given at construction (its
    type is fixed then: a placeholder until the launch's value); a buffer not yet given is None."""

    def __init__(self, kernel, **values):
        self.kernel = kernel
        names = _arg_names.get(kernel.int_ptr)
        if names is None:
            names = _arg_names[kernel.int_ptr] = {
                kernel.get_arg_info(i, cl.kernel_arg_info.NAME): i for i in range(kernel.num_args)}
        self.index = names
        self.values = [None] * len(names)
        self.set(**values)

    def set(self, **values):
        for name, value in values.items():
            i = self.index.get(name)
            if i is None:
                raise TypeError(f"kernel {self.kernel.function_name} has no parameter {name!r} "
                                f"(it has {', '.join(self.index)})")
            self.values[i] = value
        set_args(self.kernel, *self.values)


_arg_names = {}   # cl.Kernel -> {parameter name: index}


def kernel_defines(scene, options, atomic64, cpu=False, relaxed=False, arch=None, x86=False, samples=1,
                   jitter=False):
    """The one dict of -D defines that specialises the kernels to a scene and its options.
    With options.specialise off every feature is compiled in: light counts become kernel arguments
    (N_DISTANT = N_POINT = -1), specular and both AOVs on (their buffers are then written too).
    cpu: the device is a CPU (owned_tiles); relaxed: it has relaxed atomic loads
    (has_relaxed_loads); arch: the CPU the kernels are compiled for (target_arch), or None; x86:
    PoCL on x86-64 (device_traits); samples: per axis, n x n a pixel (the leaf test's bound and the
    tiles in samples follow it: leaf_size_samples, sort_tile); jitter: stratified samples (JITTER)."""
    kinds = [light.kind for light in scene.lights]
    n_lit = kinds.count("distant") + kinds.count("point") + kinds.count("spot")
    used = set(np.asarray(scene.patch_material).tolist())
    every = not options.specialise
    power = 0 if every else specular_power(scene.materials[m] for m in used)
    owned = owned_tiles(options, cpu)
    textured = [scene.materials[m] for m in used if scene.materials[m].texture is not None]
    filters_used = {m.texture_filter or options.texture_filter or "area" for m in textured}
    by_area, by_mip = "area" in filters_used, bool(filters_used & {"trilinear", "ewa"})
    area = options.aa == "area"
    weights = scene.patch_weights
    rational = every or weights is not None
    cells = bool(jitter) or area   # a leaf's box: the cells its bound touches (bound_split.cl: samples_in)
    return {
        "MAX_LEVEL": options.max_level,
        "MAX_EYE_SPLITS": options.max_eye_splits,
        "STALL_LEVEL": STALL_LEVEL,
        "LEAF_SIZE": leaf_size_samples(options.leaf_size, samples),
        "LEAF_CATMULL": bool(np.float32(options.leaf_size) >= 1.0) and not area,
        "LEAF_SAMPLES": leaf_samples(leaf_size_samples(options.leaf_size, samples), cells),
        "REFINE": bool(options.refine),
        "REFINE_TOL": REFINE_TOL,
        "REFINE_ITERATIONS": REFINE_ITERATIONS,
        "EDGE_TOL": EDGE_TOL,
        "FOLD_FLAT": FOLD_FLAT,
        "PINCH": PINCH,
        "FOLD_STARTS_S": FOLD_STARTS[0],
        "FOLD_STARTS_T": FOLD_STARTS[1],
        "SUBDIVISION": SUBDIVISION_FORMS.index(options.subdivision),
        "OWNED_TILES": owned,
        "SORT_TILE": sort_tile(leaf_size_samples(options.leaf_size, samples), cells),
        "JITTER": bool(jitter),
        "AA_AREA": area,
        "ZBUF_ATOMIC64": bool(atomic64),
        "ZBUF_RELAXED_LOAD": bool(relaxed) and not owned,  # write_tiles reads its tiles plainly
        "TARGET_ARCH": arch,
        "NONTEMPORAL_STORES": bool(x86),   # the clear streams its background past the caches
        "PREFETCH": bool(x86) and owned,   # write_tiles prefetches leaf records and output lines
        "N_DISTANT": -1 if every else kinds.count("distant"),
        "N_POINT": -1 if every else kinds.count("point"),
        "N_SPOT": -1 if every else kinds.count("spot"),
        "SHADOWS": every or any(l.kind == "spot" and l.shadow is not None for l in scene.lights),
        "HAS_SPECULAR": every or (n_lit > 0 and any(scene.materials[m].ks > 0 for m in used)),
        "SPECULAR_POWER": power,
        "SPECULAR_CUTOFF": float(np.float32(2.0 ** (-100.0 / power))) if power else 0.0,
        "TWO_SIDED": bool(options.two_sided),
        "AOV_NORMAL": every or "normal" in options.aovs,
        "AOV_UV": every or "uv" in options.aovs,
        "HIT_FOOTPRINT": by_area or by_mip,   # the area and trilinear filters read each hit's footprint (shading.h)
        "TEXTURE": bool(textured),  # texture.h, where a material the scene uses has a texture
        "TEXTURE_AREA": by_area,    # and its summed-area tables, where one filters by area
        "TEXTURE_MIP": by_mip,      # and its pyramids, where one filters trilinearly
        "CULL": every or scene.patch_cull is not None,   # an object shows one side (sides 1)
        "RATIONAL": rational,   # rational patches (Scene.patch_weights): depth W / H, piece_w
        "WEIGHT_MIN": float(np.float32(weights.min() * (1 - 1e-6))) if weights is not None and len(weights) else 1.0,
        "WEIGHT_MAX": float(np.float32(weights.max() * (1 + 1e-6))) if weights is not None and len(weights) else 1.0,
    }


def owned_tiles(options, cpu):
    """Whether leaves are written by write_tiles (OWNED_TILES: plain writes into owned screen tiles,
    shading as they write) rather than write_leaves' atomics: options.leaf_writes, where 'auto' is
    owned on CPUs (no atomics in the hot loop, no hit records, no shading pass)."""
    return cpu if options.leaf_writes == "auto" else options.leaf_writes == "owned"


MAX_SPECULAR_POWER = 256  # an integer exponent up to this is compiled in as products (SPECULAR_POWER)


def specular_power(materials):
    """The Phong exponent, when every material with a specular term has the same one and it is an
    integer in [1, MAX_SPECULAR_POWER]; else 0 (kernels/shade.cl: SPECULAR_POWER)."""
    exponents = {m.exponent for m in materials if m.ks > 0}
    if len(exponents) != 1:
        return 0
    e = exponents.pop()
    return int(e) if e == int(e) and 1 <= e <= MAX_SPECULAR_POWER else 0


MAX_LEAF_SIDE = 64  # samples: with many samples a pixel, the most a leaf's bound spans (box indices are 8 bits)


def leaf_size_samples(leaf_size, n):
    """The leaf test's bound in samples at n x n samples a pixel: leaf_size pixels, so that the
    subdivision of many samples is the one of one sample (each leaf writes more samples), at most
    MAX_LEAF_SIDE samples."""
    return float(leaf_size) if n == 1 else min(float(leaf_size) * n, float(MAX_LEAF_SIDE))


def sort_tile(t, jitter=False):
    """The side of the tiles the leaf list is sorted by for leaf bounds of t samples: SORT_TILE, or
    the multiple of 32 (zbuffer.h: ZBUF_MASK) that holds a leaf's box (leaf_samples' side)."""
    side = int(np.float32(t)) + 1 + bool(jitter)
    return SORT_TILE if side <= SORT_TILE else -(-side // 32) * 32


def error_bound(options, n=1):
    """The largest screen distance, in samples, between a written sample and the projection of the
    surface point recorded for it that the settings allow (for leaves wholly in front of the near
    plane). With refine: Newton's acceptance tolerance on the float32 residual (the float64 distance
    can exceed it by float32 rounding). Without: the diagonal of the largest leaf bound, since both
    the sample and the leaf's centre lie in that box; a bound holding one sample (Catmull's test,
    leaf_size >= 1) is less than 2 samples wide. With Catmull's area averaging (aa 'area'), a pixel's
    depth, normal and (u, v) are a leaf's centre's whose bound, at most a pixel wide, overlaps it:
    at most a pixel from the pixel's centre along each axis."""
    if options.aa == "area":
        return 2.0**0.5
    if options.refine:
        return REFINE_TOL
    t = leaf_size_samples(options.leaf_size, n)
    return 2.0**0.5 * (max(t, 2.0) if options.leaf_size >= 1.0 else t)


def leaf_samples(leaf_size, jitter=False):
    """Most samples one leaf writes: a bound at most t wide holds floor(t) + 1 sample columns (the
    cells it touches with stratified samples: floor(t) + 2), and Catmull's one-sample leaves (t >=
    1) hold one. t as the kernels see it, in float32."""
    return (int(np.float32(leaf_size)) + 1 + bool(jitter)) ** 2
