#!/usr/bin/env python3
"""Benchmark a scene on one OpenCL device: median device time per stage and in total over several
runs after a warm-up, leaves per second, and the speed ratio against the float64 NumPy reference
(host/reference.py, subdivision and shading) measured in the same run at a size it can do.

    python tools/bench.py                                # teapot, 512x512 and 1024x1024, PoCL
    python tools/bench.py --sizes 256 --runs 3 --device 0:0 --json

Times are medians over --runs renders after --warmup renders. 'total' is the wall time of
patchcl.render (upload to readback; program builds excluded); stage times come from OpenCL
profiling events. Speed claims are the ratios, measured side by side in this run.
"""
import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import patchcl
from patchcl import reference

ROOT = Path(__file__).resolve().parents[1]


def bench_render(scene, size, runs, warmup, device):
    options = patchcl.RenderOptions(width=size, height=size, device=device)
    for _ in range(warmup):
        patchcl.render(scene, options)
    stats = [patchcl.render(scene, options).stats for _ in range(runs)]
    stages = {k: statistics.median(s.stage_ms.get(k, 0.0) for s in stats) for k in stats[0].stage_ms}
    total = [s.total_ms for s in stats]
    med = statistics.median(total)
    return {"size": size, "runs": runs, "total_ms_median": med, "total_ms_min": min(total),
            "total_ms_max": max(total), "stage_ms_median": stages, "leaves": stats[0].leaves,
            "leaves_per_s": stats[0].leaves / (med * 1e-3), "device": stats[0].device}


def bench_reference(scene, size, runs):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        frame = reference.subdivide(scene, size, size)
        hit = frame.covered
        uv = frame.uv()
        reference.shade(scene, frame.patch[hit], uv[hit][:, 0], uv[hit][:, 1])
        times.append(1e3 * (time.perf_counter() - t))
    return statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "teapot.json"), help="scene file (default: the teapot)")
    ap.add_argument("--sizes", default="512,1024", help="square image sizes, comma-separated (default: 512,1024)")
    ap.add_argument("--runs", type=int, default=5, help="timed renders per size (default: 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed renders first (default: 1)")
    ap.add_argument("--device", default=None, help="OpenCL device, as patchcl render --device (default: PoCL)")
    ap.add_argument("--reference-size", type=int, default=128,
                    help="size at which the NumPy reference is timed against the device (default: 128)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    a = ap.parse_args(argv)
    try:
        sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
        scene = patchcl.load_scene(a.scene)
    except (ValueError, patchcl.SceneError) as e:
        ap.error(str(e))
    if a.runs < 1 or a.warmup < 0 or not sizes or min(sizes) < 1:
        ap.error("--runs must be >= 1, --warmup >= 0 and sizes >= 1")

    rows = [bench_render(scene, s, a.runs, a.warmup, a.device) for s in sizes]
    ref_ms = bench_reference(scene, a.reference_size, max(1, min(a.runs, 3)))
    ours = bench_render(scene, a.reference_size, a.runs, a.warmup, a.device)["total_ms_median"]
    out = {"scene": a.scene, "device": rows[0]["device"], "renders": rows,
           "reference": {"size": a.reference_size, "reference_ms_median": ref_ms, "device_ms_median": ours,
                         "speedup": ref_ms / ours}}
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"# {Path(a.scene).name} on {out['device']}\n")
    stages = list(dict.fromkeys(k for r in rows for k in r["stage_ms_median"]))
    print("| size | total ms (median, min-max) | " + " | ".join(f"{s} ms" for s in stages) + " | leaves | leaves/s |")
    print("|---" * (len(stages) + 4) + "|")
    for r in rows:
        cells = " | ".join(f"{r['stage_ms_median'].get(s, 0.0):.2f}" for s in stages)
        print(f"| {r['size']} | {r['total_ms_median']:.1f} ({r['total_ms_min']:.1f}-{r['total_ms_max']:.1f}) | "
              f"{cells} | {r['leaves']} | {r['leaves_per_s'] / 1e6:.2f} M |")
    ref = out["reference"]
    print(f"\nreference (float64 NumPy) at {ref['size']}x{ref['size']}: {ref['reference_ms_median']:.1f} ms, "
          f"device {ref['device_ms_median']:.1f} ms: device is {ref['speedup']:.1f}x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
