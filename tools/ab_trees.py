#!/usr/bin/env python3
"""Side-by-side timing of two patchcl source trees in one process: the installed patchcl (A) and
the tree at OTHER (B, e.g. a `git worktree add /tmp/base HEAD~3`), rendering the same scene in
alternating order, frame by frame. Machine speed drifts from minute to minute, so only such
side-by-side ratios mean anything; each step in docs/experiments.md was judged this way.

    python3 tools/ab_trees.py /tmp/base --size 1024 --runs 40

Prints whether the two frames are identical (colour, depth), then for each tree the median, the
fastest and the first quartile of the frame time (RenderStats.total_ms), the median of the
process's CPU time per frame, each as a ratio to B, and the median device ms of each stage.
"""
import argparse
import importlib.util
import pathlib
import statistics
import sys
import time

import numpy as np


def load_tree(root):
    """The patchcl package of a source tree (its host/ and kernels/), imported as patchcl_b."""
    root = pathlib.Path(root).resolve()
    if not (root / "host" / "__init__.py").is_file() or not (root / "kernels").is_dir():
        raise SystemExit(f"ab_trees: {root}: not a patchcl source tree (no host/__init__.py or kernels/)")
    spec = importlib.util.spec_from_file_location("patchcl_b", root / "host" / "__init__.py",
                                                  submodule_search_locations=[str(root / "host")])
    module = importlib.util.module_from_spec(spec)
    sys.modules["patchcl_b"] = module
    spec.loader.exec_module(module)
    import patchcl_b.device
    patchcl_b.device.kernel_dir = lambda: root / "kernels"
    import patchcl_b.options
    import patchcl_b.scene
    return module


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("other", help="the other source tree (B): a folder holding host/ and kernels/")
    ap.add_argument("--scene", default=str(pathlib.Path(__file__).resolve().parent.parent / "scenes" / "teapot.json"),
                    help="scene file (default: scenes/teapot.json)")
    ap.add_argument("--size", type=int, default=1024, help="image width and height (default: 1024)")
    ap.add_argument("--runs", type=int, default=40, help="timed frames per tree, after 2 untimed (default: 40)")
    args = ap.parse_args(argv)
    if args.size < 1 or args.runs < 1:
        ap.error("--size and --runs must be at least 1")
    import patchcl
    from patchcl.options import RenderOptions
    from patchcl.scene import load_scene
    b = load_tree(args.other)
    trees = {"A (installed)": (patchcl, load_scene(args.scene), RenderOptions(width=args.size, height=args.size)),
             f"B ({args.other})": (b, b.scene.load_scene(args.scene),
                                   b.options.RenderOptions(width=args.size, height=args.size))}
    frames = {}
    for name, (m, scene, opts) in trees.items():
        for _ in range(2):
            frames[name] = m.render(scene, opts)
    ra, rb = frames.values()
    print(f"identical colour {np.array_equal(ra.color, rb.color)}, depth {np.array_equal(ra.z, rb.z)}; "
          f"pixels differing in colour: {int(np.count_nonzero(np.any(ra.color != rb.color, axis=-1)))}")
    total = {k: [] for k in trees}
    cpu = {k: [] for k in trees}
    stages = {k: {} for k in trees}
    order = list(trees.items())
    for i in range(args.runs):
        for name, (m, scene, opts) in (order if i % 2 else order[::-1]):
            c0 = time.process_time()
            r = m.render(scene, opts)
            cpu[name].append(1e3 * (time.process_time() - c0))
            total[name].append(r.stats.total_ms)
            for stage, ms in r.stats.stage_ms.items():
                stages[name].setdefault(stage, []).append(ms)
    ref = list(trees)[1]
    q1 = lambda xs: sorted(xs)[len(xs) // 4]
    for name in trees:
        t, tb = total[name], total[ref]
        med, cmed = statistics.median(t), statistics.median(cpu[name])
        print(f"{name}: frame {med:.1f} ms ({med / statistics.median(tb):.2f}x), fastest {min(t):.1f} "
              f"({min(t) / min(tb):.2f}x), first quartile {q1(t):.1f} ({q1(t) / q1(tb):.2f}x), "
              f"CPU {cmed:.1f} ms ({cmed / statistics.median(cpu[ref]):.2f}x); stages: "
              + ", ".join(f"{s} {statistics.median(x):.2f}" for s, x in stages[name].items()
                          if statistics.median(x) >= 0.05))


if __name__ == "__main__":
    main()
