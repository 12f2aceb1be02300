"""The host CPU as PoCL sees it: /proc/cpuinfo's flags, the kernel library PoCL links the kernels
against, and the target the kernels are compiled for so that its builtins inline (TARGET_ARCH,
kernels/target.h). Used by device.kernel_defines, `patchcl explain` and tools/cpu_report.py.

PoCL's pip wheel ships its builtins (fmax, select, the atomics, vload8...) as "distro" kernel
libraries, one per x86 feature level, each compiled for one LLVM CPU (below). PoCL compiles the
kernels for the host's own LLVM CPU (znver1, rocketlake, ...), and LLVM inlines no function into
one whose subtarget lacks any of the callee's features, tuning bits included (haswell's ERMSB, which
a target attribute cannot name): every builtin then stays a call, and PoCL vectorises no loop over
work-items that holds one. Compiling the kernels for the library's own CPU (target("arch=...")) makes
the two match. That is done only where the CPU has every instruction set the library's CPU implies,
so that no instruction the CPU lacks can appear (docs/performance.md, "PoCL's kernel library").
"""
import functools
import importlib.util
import re
from pathlib import Path

# PoCL's distro kernel libraries, in its order of preference (the last whose features the CPU has
# wins): (variant, the LLVM CPU it is compiled for, the features PoCL selects it by).
POCL_LIBRARIES = (
    ("sse2", "athlon64", ("sse2",)),
    ("ssse3", "core2", ("ssse3", "cx16")),
    ("sse41", "penryn", ("sse4.1", "cx16")),
    ("avx", "sandybridge", ("avx", "cx16", "popcnt")),
    ("avx_f16c", "ivybridge", ("avx", "cx16", "popcnt", "f16c")),
    ("avx_fma4", "bdver1", ("avx", "cx16", "popcnt", "xop", "fma4")),
    ("avx2", "haswell", ("avx", "avx2", "cx16", "popcnt", "lzcnt", "f16c", "fma", "bmi", "bmi2")),
    ("avx512", "skylake-avx512", ("avx512f",)),
)

# The instruction sets each library CPU implies that generated code may use (LLVM 14, as the
# wheel's libraries carry them). Left out: those reached only through intrinsics the kernels do not
# call (aes, pclmul, crc32, rdrnd, rdseed, fsgsbase, invpcid, clflushopt, clwb, pku, fxsr, lwp, the
# xsave family).
_BASE = ("x87", "mmx", "cx8", "sse", "sse2")
_SSE4 = _BASE + ("cx16", "sahf", "sse3", "ssse3", "sse4.1")
_AVX2 = _SSE4 + ("sse4.2", "popcnt", "avx", "f16c", "avx2", "bmi", "bmi2", "fma", "lzcnt", "movbe")
CPU_ISA = {
    "athlon64": _BASE + ("3dnow", "3dnowa"),
    "core2": _BASE + ("cx16", "sahf", "sse3", "ssse3"),
    "penryn": _SSE4,
    "sandybridge": _SSE4 + ("sse4.2", "popcnt", "avx"),
    "ivybridge": _SSE4 + ("sse4.2", "popcnt", "avx", "f16c"),
    "bdver1": _SSE4 + ("sse4.2", "popcnt", "avx", "sse4a", "fma4", "xop", "lzcnt", "prfchw"),
    "haswell": _AVX2,
    "skylake-avx512": _AVX2 + ("adx", "prfchw", "avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"),
}

# /proc/cpuinfo's name of a feature where LLVM's differs.
_CPUINFO_NAMES = {"x87": "fpu", "sse3": "pni", "sse4.1": "sse4_1", "sse4.2": "sse4_2", "sahf": "lahf_lm",
                  "bmi": "bmi1", "lzcnt": "abm", "3dnowa": "3dnowext", "prfchw": "3dnowprefetch"}


@functools.lru_cache(maxsize=None)
def cpuinfo():
    """{'model': the first CPU's model name, 'flags': frozenset of its flags} from /proc/cpuinfo
    (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return {"model": "", "flags": frozenset()}
    field = lambda name: next((l.partition(":")[2].strip() for l in text.splitlines() if l.startswith(name)), "")
    return {"model": field("model name"), "flags": frozenset(field("flags").split())}


def has(feature, flags):
    """Whether a CPU with these /proc/cpuinfo flags has the LLVM-named feature."""
    return _CPUINFO_NAMES.get(feature, feature) in flags


def pocl_library(flags):
    """(variant, LLVM CPU) of the distro kernel library PoCL picks for a CPU with these flags."""
    pick = POCL_LIBRARIES[0]
    for entry in POCL_LIBRARIES:
        if all(has(f, flags) for f in entry[2]):
            pick = entry
    return pick[0], pick[1]


def device_cpu(version):
    """The LLVM CPU a PoCL CPU device compiles for, from its version string ('... HSTR:
    pthread-x86_64-unknown-linux-gnu-znver1'); None where it names none (not x86-64 PoCL)."""
    m = re.search(r"HSTR: \S*?x86_64-[^-\s]+-[^-\s]+-[^-\s]+-(\S+)", version)
    return m.group(1) if m else None


def wheel_library(variant):
    """The path of the pip wheel's kernel library of this variant, or None where the wheel (PoCL from
    pip, as pyopencl[pocl] installs it) is not there."""
    spec = importlib.util.find_spec("pocl_binary_distribution")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = (Path(list(spec.submodule_search_locations)[0]) / ".libs" / "share" / "pocl"
            / f"kernel-x86_64-unknown-linux-gnu-{variant}.bc")
    return path if path.exists() else None


def target_arch(version, flags=None):
    """(TARGET_ARCH, why) for a PoCL CPU device of this version string: the LLVM CPU of the kernel
    library, where it differs from the device's and the CPU has every instruction set it implies;
    else None, and why not."""
    flags = cpuinfo()["flags"] if flags is None else flags
    own = device_cpu(version)
    if own is None:
        return None, "not an x86-64 PoCL device"
    variant, lib_cpu = pocl_library(flags)
    if wheel_library(variant) is None:
        return None, f"PoCL's kernel library is not the pip wheel's (no kernel-...-{variant}.bc there)"
    if lib_cpu == own:
        return None, f"the device compiles for {own}, as PoCL's {variant} library is"
    missing = [f for f in CPU_ISA[lib_cpu] if not has(f, flags)]
    if missing:
        return None, (f"PoCL's {variant} library is compiled for {lib_cpu}, but this CPU lacks "
                      f"{', '.join(missing)}: its builtins stay calls")
    return lib_cpu, f"the device compiles for {own}; PoCL's {variant} library for {lib_cpu}"
