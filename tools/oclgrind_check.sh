#!/usr/bin/env bash
# Run patchcl's kernels on tiny scenes under Oclgrind (an OpenCL device simulator) with its
# data-race and API checks; fail if Oclgrind reports anything.
#
#   tools/oclgrind_check.sh [CASE...]     (cases: tools/oclgrind_scenes.py; default: its set)
#
# Needs patchcl installed (pip install . or -e .) and the oclgrind command (Debian/Ubuntu package
# `oclgrind`). Without it: as root with apt-get, installs it; otherwise prints a skip line, exit 0.
#
# How it runs: `oclgrind OPTIONS python3 ...` preloads Oclgrind's runtime (LD_PRELOAD of
# liboclgrind-rt.so), which answers the OpenCL calls of pyopencl's bundled ICD loader itself, so
# Oclgrind is the only platform the process sees (PoCL is hidden); PYOPENCL_CTX=Oclgrind picks it.
# (The loader route works too, without the wrapper: OCL_ICD_VENDORS=DIR holding a file
# oclgrind.icd that names /usr/lib/oclgrind/liboclgrind-rt-icd.so shows Oclgrind beside PoCL,
# and the checks are switched on with OCLGRIND_DATA_RACES=1 OCLGRIND_CHECK_API=1.)
#
# Options: OCLGRIND_CHECK_OPTS (default "--data-races --check-api"). --uninitialized is not in
# the default: Oclgrind 21.10 reports false positives here (what clEnqueueFillBuffer and
# clEnqueueCopyBuffer write, and struct copies within one buffer, stay "uninitialised" in its
# shadow memory) and crashes on some kernels.
#
# Exit status: 0 clean (or skipped), 1 Oclgrind reported something or a case failed, 2 the
# self-test found Oclgrind not reporting a known error (the checks are not working).
set -uo pipefail
cd "$(dirname "$0")/.."

if ! command -v oclgrind >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "oclgrind_check: installing oclgrind with apt-get" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -q oclgrind >/dev/null 2>&1 \
            || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q oclgrind >/dev/null 2>&1; } \
            || echo "oclgrind_check: apt-get install oclgrind failed" >&2
    fi
    if ! command -v oclgrind >/dev/null 2>&1; then
        echo "oclgrind_check: SKIPPED: oclgrind is not installed (apt-get install oclgrind, or see" \
             "https://github.com/jrprice/Oclgrind)"
        exit 0
    fi
fi

OPTS=${OCLGRIND_CHECK_OPTS:---data-races --check-api}
log=$(mktemp "${TMPDIR:-/tmp}/oclgrind_check.XXXXXX")
trap 'rm -f "$log" "$log.self"' EXIT
# Oclgrind's reports: API errors, every kernel diagnostic (each names its kernel on a line of its
# own), fatal errors and the "N errors generated" summary.
REPORT='^Oclgrind - |^OCLGRIND FATAL|^Oclgrind: |^[[:space:]]+Kernel: '
run() {  # run OUT ARGS...: the scene script under Oclgrind, its stdout and stderr in OUT
    local out=$1; shift
    # PYOPENCL_NO_CACHE: build from source every time, so compiler output is seen and no binary
    # cached for another device is offered to Oclgrind.
    # shellcheck disable=SC2086
    PYOPENCL_CTX=Oclgrind PYOPENCL_NO_CACHE=1 \
        oclgrind $OPTS python3 tools/oclgrind_scenes.py "$@" >"$out" 2>&1
}

start=$SECONDS
# Self-test: a known out-of-bounds write and a known race must be reported.
run "$log.self" selftest
if ! grep -q '^Invalid write' "$log.self" \
   || { [[ " $OPTS " == *" --data-races "* ]] && ! grep -q 'data race' "$log.self"; }; then
    cat "$log.self"
    echo "oclgrind_check: FAILED: Oclgrind did not report the self-test's known errors; the checks are not working"
    exit 2
fi

run "$log" "$@"
status=$?
cat "$log"
reports=$(grep -cE "$REPORT" "$log")
elapsed=$((SECONDS - start))
if [ "$status" != 0 ] || [ "$reports" != 0 ]; then
    echo "oclgrind_check: FAILED: $reports Oclgrind report line(s), scene script exit status $status" \
         "(oclgrind $OPTS, ${elapsed} s)"
    exit 1
fi
echo "oclgrind_check: ok: no Oclgrind reports (oclgrind $OPTS, $(oclgrind --version 2>/dev/null | grep -m1 Oclgrind), ${elapsed} s)"
