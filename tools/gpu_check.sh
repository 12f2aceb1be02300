#!/usr/bin/env bash
# One-shot check of patchcl on a machine with an NVIDIA GPU and no internet: install from wheels
# carried in the working tree, pick the NVIDIA OpenCL platform, run the device tests on it, and
# benchmark 1920x1080 and 3840x2160 on it. Everything goes under $OUT (default out/gpu_check/).
#
#   tools/gpu_check.sh                      # on the GPU machine (a few minutes, well under 10)
#   tools/gpu_check.sh --fetch-wheels       # here, with PyPI reachable: fill tools/wheels/ first
#
# Filling tools/wheels/ (git-ignored by tools/wheels/.gitignore; never commit wheels):
#   tools/gpu_check.sh --fetch-wheels [--python-version 3.11] [--with-pocl]
# runs `pip download --only-binary=:all:` of setup.py's install_requires (pyopencl without the
# [pocl] extra unless --with-pocl: PoCL's wheel is 58 MB and the GPU needs none of it) plus pytest,
# setuptools and wheel, for CPython --python-version (default: this python3's) on manylinux x86_64:
# about 27 MB, under the 64 MiB that a device run can carry (carry: ["tools/wheels"]). Fetch for
# the Python of the GPU machine; several versions may share the folder.
#
# On the GPU machine: a venv (--system-site-packages, $GPU_CHECK_VENV, default /tmp/patchcl-gpu-venv)
# gets `pip install --no-index --find-links tools/wheels` of the dependencies and of the project;
# if that fails, what is already installed is used (patchcl itself from this tree if need be).
# The pip wheel of pyopencl brings its own ocl-icd loader, which reads /etc/OpenCL/vendors/*.icd
# (or the folder in OCL_ICD_VENDORS instead); NVIDIA's driver installs nvidia.icd there, but a
# container often has libnvidia-opencl.so.1 without it: then this script writes an nvidia.icd into
# $OUT/icd and points OCL_ICD_VENDORS at that folder.
#
# Environment: OUT (output folder), PYTHON (default python3), GPU_CHECK_WHEELS (default
# tools/wheels), GPU_CHECK_VENV, GPU_CHECK_PLATFORM (a piece of the
# platform name, default NVIDIA), GPU_CHECK_SIZES (default 1920x1080,3840x2160), GPU_CHECK_RUNS
# (default 5), GPU_CHECK_TESTS (default "tests/test_render.py tests/test_bench.py").
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
WHEELS=${GPU_CHECK_WHEELS:-$ROOT/tools/wheels}
PY=${PYTHON:-python3}

if [[ ${1:-} == --fetch-wheels ]]; then
    shift
    pyver=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
    pocl=0
    while [[ $# -gt 0 ]]; do
        case $1 in
            --python-version) pyver=$2; shift 2 ;;
            --with-pocl) pocl=1; shift ;;
            *) echo "gpu_check: unknown argument $1" >&2; exit 2 ;;
        esac
    done
    mkdir -p "$WHEELS"
    mapfile -t reqs < <("$PY" - "$pocl" <<'EOF'
import ast, sys
tree = ast.parse(open("setup.py", encoding="utf-8").read())
for node in ast.walk(tree):
    if isinstance(node, ast.keyword) and node.arg == "install_requires":
        for r in ast.literal_eval(node.value):
            print(r if sys.argv[1] == "1" else r.replace("[pocl]", ""))
    if isinstance(node, ast.keyword) and node.arg == "extras_require":
        for r in ast.literal_eval(node.value).get("test", []):
            print(r)
print("setuptools"); print("wheel")
EOF
)
    echo "gpu_check: downloading for CPython $pyver: ${reqs[*]}"
    "$PY" -m pip download --only-binary=:all: --python-version "$pyver" --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        -d "$WHEELS" "${reqs[@]}" || exit 1
    du -sh "$WHEELS"
    exit 0
fi

OUT=${OUT:-$ROOT/out/gpu_check}
mkdir -p "$OUT"
LOG=$OUT/gpu_check.log
exec > >(tee -a "$LOG") 2>&1
T0=$SECONDS
echo "== gpu_check $(date -u +%FT%TZ) on $(hostname); output in $OUT"
command -v nvidia-smi >/dev/null && nvidia-smi -L 2>&1 | tee "$OUT/nvidia-smi.txt"

# --- 1. install -------------------------------------------------------------------------------
installed=0
if compgen -G "$WHEELS/*.whl" >/dev/null; then
    VENV=${GPU_CHECK_VENV:-/tmp/patchcl-gpu-venv}
    echo "== installing from $WHEELS into $VENV"
    if "$PY" -m venv --system-site-packages "$VENV" \
       && "$VENV/bin/python" -m pip install -q --no-index --find-links "$WHEELS" \
            pyopencl numpy OpenImageIO pytest \
       && "$VENV/bin/python" -m pip install -q --no-index --find-links "$WHEELS" --upgrade setuptools wheel \
       && rm -rf "$OUT/src" && mkdir -p "$OUT/src" && cp -r setup.py README.md host kernels "$OUT/src/" \
       && "$VENV/bin/python" -m pip install -q --no-index --find-links "$WHEELS" --no-deps \
            --no-build-isolation "$OUT/src"; then     # a copy: the build leaves nothing in the tree
        PY=$VENV/bin/python
        installed=1
    else
        echo "gpu_check: installing from the wheels failed; falling back to what is installed"
    fi
else
    echo "== no wheels in $WHEELS (fill it with tools/gpu_check.sh --fetch-wheels); using what is installed"
fi
if ! "$PY" -c "import pyopencl, numpy, OpenImageIO, pytest" 2>/dev/null; then
    echo "gpu_check: $PY lacks pyopencl, numpy, OpenImageIO or pytest, and the wheels did not install them"
    exit 3
fi
BIN=$OUT/bin
mkdir -p "$BIN"
if [[ $installed == 0 ]] && ! "$PY" -c "import patchcl" 2>/dev/null; then
    # patchcl straight from this tree: host/ is the package, kernels/ its subpackage.
    SHIM=$OUT/pyshim/patchcl
    rm -rf "$OUT/pyshim" && mkdir -p "$SHIM"
    for f in "$ROOT"/host/*.py; do ln -s "$f" "$SHIM/"; done
    ln -s "$ROOT/kernels" "$SHIM/kernels"
    export PYTHONPATH=$OUT/pyshim${PYTHONPATH:+:$PYTHONPATH}
    echo "== patchcl from the working tree (PYTHONPATH=$OUT/pyshim)"
fi
printf '#!/bin/sh\nexec "%s" -m patchcl "$@"\n' "$PY" > "$BIN/patchcl" && chmod +x "$BIN/patchcl"
export PATH=$BIN:$(dirname "$PY"):$PATH
"$PY" -c "import patchcl, pyopencl; print('patchcl', patchcl.__file__, '| pyopencl', pyopencl.VERSION_TEXT)"

# --- 2. the GPU platform ------------------------------------------------------------------------
WANT=${GPU_CHECK_PLATFORM:-NVIDIA}
find_ctx() {
    "$PY" - "$WANT" <<'EOF'
import sys
import pyopencl as cl
try:
    platforms = cl.get_platforms()
except cl.Error:
    platforms = []
for p, plat in enumerate(platforms):
    if sys.argv[1].lower() in plat.name.lower():
        for d, dev in enumerate(plat.get_devices()):
            print(f"{p}:{d}")
            sys.exit(0)
EOF
}
CTX=$(find_ctx)
if [[ -z $CTX && $WANT == NVIDIA && ! -e /etc/OpenCL/vendors/nvidia.icd ]]; then
    lib=$(ldconfig -p 2>/dev/null | awk '/libnvidia-opencl\.so\.1/ {print $NF; exit}')
    for d in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/local/nvidia/lib64 /usr/lib; do
        [[ -z $lib && -e $d/libnvidia-opencl.so.1 ]] && lib=$d/libnvidia-opencl.so.1
    done
    if [[ -n $lib ]]; then
        mkdir -p "$OUT/icd"
        cp /etc/OpenCL/vendors/*.icd "$OUT/icd/" 2>/dev/null
        echo "$lib" > "$OUT/icd/nvidia.icd"
        export OCL_ICD_VENDORS=$OUT/icd
        echo "== no /etc/OpenCL/vendors/nvidia.icd: OCL_ICD_VENDORS=$OCL_ICD_VENDORS with nvidia.icd -> $lib"
        CTX=$(find_ctx)
    fi
fi
patchcl devices | tee "$OUT/devices.txt"
if [[ -z $CTX ]]; then
    echo "gpu_check: no OpenCL platform named like '$WANT'; the ICD loader said:"
    OCL_ICD_DEBUG=7 "$PY" -c "import pyopencl as cl; print(cl.get_platforms())" > "$OUT/icd_debug.txt" 2>&1
    grep -E "Reading icd|Considering file|Loading ICD|valid vendor|Cannot|rror|Platform" "$OUT/icd_debug.txt" | head -20
    exit 4
fi
export PYOPENCL_CTX=$CTX
echo "== device $CTX: $("$PY" -c "import patchcl.device as d; print(d.describe(d.select_device('$CTX')))")"

# --- 3. device tests on it ----------------------------------------------------------------------
status=0
echo "== tests on $CTX (PYOPENCL_CTX): ${GPU_CHECK_TESTS:-tests/test_render.py tests/test_bench.py}"
# shellcheck disable=SC2086
timeout 300 "$PY" -m pytest -q -p no:cacheprovider --junitxml="$OUT/tests.xml" \
    ${GPU_CHECK_TESTS:-tests/test_render.py tests/test_bench.py} 2>&1 | tee "$OUT/tests.txt" | tail -25
[[ ${PIPESTATUS[0]} == 0 ]] || status=5

# --- 4. the benchmark on it ---------------------------------------------------------------------
echo "== bench on $CTX"
timeout 240 patchcl bench --scene "$ROOT/scenes/teapot.json" --device "$CTX" --sizes "${GPU_CHECK_SIZES:-1920x1080,3840x2160}" \
    --runs "${GPU_CHECK_RUNS:-5}" --warmup 2 --specialise-compare --json-out "$OUT/bench.json" \
    > "$OUT/bench.md"
[[ $? == 0 ]] || status=6
cat "$OUT/bench.md"
echo "== gpu_check done in $((SECONDS - T0)) s, status $status; files in $OUT"
exit $status
