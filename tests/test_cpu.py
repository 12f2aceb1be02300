"""host/cpu.py: which kernel library PoCL picks for a CPU, the device's LLVM CPU, and when the kernels
are compiled for the library's CPU (TARGET_ARCH), against PoCL's own selection rule and the wheel's
libraries themselves (read with llvm-dis where it is installed).

The frames with each CPU-specific path on and off are compared in tests/test_render.py
(test_cpu_specific_paths_and_their_fallbacks_give_the_identical_image)."""
import re
import shutil
import subprocess

import pytest

from patchcl import cpu

HASWELL_FLAGS = frozenset("fpu mmx cx8 sse sse2 pni ssse3 cx16 lahf_lm sse4_1 sse4_2 popcnt avx f16c avx2 "
                          "bmi1 bmi2 fma abm movbe".split())


@pytest.mark.parametrize("flags, variant, lib_cpu", [
    ("sse sse2", "sse2", "athlon64"),
    ("sse2 ssse3 cx16", "ssse3", "core2"),
    ("sse2 ssse3 sse4_1 cx16", "sse41", "penryn"),
    ("sse2 sse4_1 cx16 avx popcnt", "avx", "sandybridge"),
    ("sse2 sse4_1 cx16 avx popcnt f16c", "avx_f16c", "ivybridge"),
    ("sse2 cx16 avx popcnt xop fma4", "avx_fma4", "bdver1"),
    (" ".join(HASWELL_FLAGS), "avx2", "haswell"),
    (" ".join(HASWELL_FLAGS - {"bmi2"}), "avx_f16c", "ivybridge"),   # avx2 wants all nine
    ("sse2 avx512f", "avx512", "skylake-avx512"),
])
def test_pocl_library_follows_pocls_rule(flags, variant, lib_cpu):
    """PoCL's getX86KernelLibName: the last variant whose features the CPU has (cpuinfo names
    mapped to LLVM's: abm is lzcnt, bmi1 bmi, sse4_1 sse4.1)."""
    assert cpu.pocl_library(frozenset(flags.split())) == (variant, lib_cpu)


def test_device_cpu_reads_the_hstr():
    assert cpu.device_cpu("OpenCL 3.0 PoCL HSTR: pthread-x86_64-unknown-linux-gnu-znver1") == "znver1"
    assert cpu.device_cpu("OpenCL 3.0 PoCL HSTR: pthread-x86_64-unknown-linux-gnu-skylake-avx512") == "skylake-avx512"
    assert cpu.device_cpu("OpenCL 3.0 PoCL HSTR: pthread-aarch64-unknown-linux-gnu-cortex-a72") is None
    assert cpu.device_cpu("OpenCL 3.0 CUDA") is None


def test_target_arch_only_where_the_cpu_has_the_library_cpus_instruction_sets(monkeypatch):
    monkeypatch.setattr(cpu, "wheel_library", lambda variant: f"kernel-{variant}.bc")
    znver1 = "OpenCL 3.0 PoCL HSTR: pthread-x86_64-unknown-linux-gnu-znver1"
    assert cpu.target_arch(znver1, HASWELL_FLAGS)[0] == "haswell"
    # a CPU (or a virtual machine) that hides MOVBE: haswell code could use it
    arch, why = cpu.target_arch(znver1, HASWELL_FLAGS - {"movbe"})
    assert arch is None and "movbe" in why
    # the device already compiles for the library's CPU
    assert cpu.target_arch(znver1.replace("znver1", "haswell"), HASWELL_FLAGS)[0] is None
    assert cpu.target_arch("OpenCL 3.0 CUDA", HASWELL_FLAGS)[0] is None
    monkeypatch.setattr(cpu, "wheel_library", lambda variant: None)   # another PoCL build
    assert cpu.target_arch(znver1, HASWELL_FLAGS)[0] is None


# Features the compiler emits only through intrinsics (host/cpu.py: CPU_ISA leaves them out).
_INTRINSIC_ONLY = {"aes", "pclmul", "crc32", "rdrnd", "rdseed", "fsgsbase", "invpcid", "clflushopt", "clwb", "pku",
                   "fxsr", "lwp", "xsave", "xsaveopt", "xsavec", "xsaves"}


@pytest.mark.skipif(shutil.which("llvm-dis") is None, reason="llvm-dis (Debian: llvm) is not installed")
@pytest.mark.parametrize("variant, lib_cpu", [(v, c) for v, c, _ in cpu.POCL_LIBRARIES])
def test_cpu_isa_matches_the_wheels_libraries(variant, lib_cpu, tmp_path):
    """Each of the wheel's kernel libraries is compiled for the CPU POCL_LIBRARIES names, and every
    instruction set its functions carry is in CPU_ISA (or reached only through intrinsics)."""
    path = cpu.wheel_library(variant)
    if path is None:
        pytest.skip("PoCL's pip wheel is not installed")
    text = subprocess.run(["llvm-dis", str(path), "-o", "-"], capture_output=True, text=True, check=True).stdout
    assert set(re.findall(r'"target-cpu"="([^"]+)"', text)) == {lib_cpu}
    features = set()
    for attr in re.findall(r'"target-features"="([^"]+)"', text):
        features |= {f[1:] for f in attr.split(",") if f.startswith("+")}
    assert features - _INTRINSIC_ONLY == set(cpu.CPU_ISA[lib_cpu])
