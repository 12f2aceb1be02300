#!/usr/bin/env python3
"""Error against run time: sweep the knobs that trade one for the other, measure both.

    python tools/error_vs_time.py                                   # teapot, teacup, teaspoon at 512x512
    python tools/error_vs_time.py --scenes scenes/teapot.json --size 256 --runs 3 --out /tmp/evt

For each scene the exact float64 ray-cast truth (patchcl.truth) is cast once; then every setting
(leaf size t in samples x Newton refinement off/on) is rendered --runs times after one warm-up,
its median total time taken (patchcl.render wall time, program builds excluded), and its error
measured against the truth (patchcl.metrics). Writes OUT.csv, OUT.md (one table per scene) and
OUT.png (log-log error against time, one panel per metric, the Pareto front of each scene drawn
as a line: the settings no other setting beats in both time and that error). Times are from one
run of this script on one machine; compare them only with each other.

    python tools/error_vs_time.py --samples 1,2,4,8 --size 96 --out /tmp/aa    # anti-aliasing

With --samples, the sweep is the samples per pixel along each axis instead, on the grid and
stratified (box filter, default leaf size and refinement): the truth is cast at 16 x 16 samples a pixel and box-filtered into
pixels (each pixel's colour the mean of its samples' shaded colours, its coverage the fraction of
them that hit), and each setting gets the RMSE of colour and of alpha over every pixel, and of
alpha over the edge pixels (truth coverage strictly between 0 and 1). Writes OUT_aa.csv, OUT_aa.md
and OUT_aa.png. --aa area adds Catmull's area averaging (sampler 'area') to the sweep.

    python tools/error_vs_time.py --texture --size 128 --out /tmp/tex      # texture filters

With --texture, the sweep is the texture filter (nearest, trilinear, ewa, area) at each of --samples (default
1,2,4) samples a pixel, on the textured scenes (teapot_photo, checker_floor): against the truth
cast at 32 x 32 samples a pixel whose colour takes the texture bilinear at each hit's exact (s, t)
(patchcl.reference.texture_factor), box-filtered; per setting the time, the colour RMSE and the
worst 1% of pixels (the 99th percentile of the largest channel's error). Writes OUT_texture.csv
and OUT_texture.md.
"""
import argparse
import csv
import statistics
import sys
from pathlib import Path


import patchcl
from patchcl import metrics, truth

ROOT = Path(__file__).resolve().parents[1]
SCENES = [ROOT / "scenes" / f"{name}.json" for name in ("teapot", "teacup", "teaspoon")]
TEXTURED_SCENES = [ROOT / "scenes" / f"{name}.json" for name in ("teapot_photo", "checker_floor")]
LEAF_SIZES = (16.0, 8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
# (column, what it is): the errors plotted, smaller is better
PLOTTED = [("geometric_p99_px", "geometric error p99 (px)"), ("depth_rel_p99", "depth relative error p99"),
           ("coverage_mismatch", "coverage mismatches (samples)"), ("normal_p99_deg", "normal error p99 (deg)")]


def timed(scene, options, runs):
    """(the last result, the total times in ms) of `runs` renders after one warm-up (kernel builds)."""
    patchcl.render(scene, options)
    results = [patchcl.render(scene, options) for _ in range(runs)]
    return results[-1], [r.stats.total_ms for r in results]


def row_of(scene_name, size, leaf_size, refine, times, m, stats):
    c = m["coverage"]
    return {
        "scene": scene_name, "size": size, "leaf_size": leaf_size, "refine": int(refine),
        "median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times),
        "subpatches": sum(stats.items_per_level), "samples_written": stats.samples_written,
        "bound_px": stats.error_bound_px, "measured_max_px": stats.max_error_px,
        "ours_only_sil": c["ours_only_silhouette"], "ours_only_int": c["ours_only_interior"],
        "truth_only_sil": c["truth_only_silhouette"], "truth_only_int": c["truth_only_interior"],
        "coverage_mismatch": sum(c[k] for k in ("ours_only_silhouette", "ours_only_interior",
                                                 "truth_only_silhouette", "truth_only_interior")),
        "silhouette_px": m["silhouette_adjacent_pixels"],
        "depth_rel_p99": m["depth_rel"]["p99"], "depth_rel_max": m["depth_rel"]["max"],
        "normal_p99_deg": m["normal_deg"]["p99"], "normal_max_deg": m["normal_deg"]["max"],
        "geometric_p99_px": m["geometric_px"]["p99"], "geometric_max_px": m["geometric_px"]["max"],
        "psnr_db": m["image"]["psnr_db"], "max_abs": m["image"]["max_abs"],
    }


def pareto(points):
    """Indices of the points (time, error) that no other point beats in both (ties kept)."""
    front = []
    for k, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in points):
            front.append(k)
    return sorted(front, key=lambda k: points[k][0])


def sweep(scene_path, size, runs, leaf_sizes, device, log):
    scene = patchcl.load_scene(scene_path)
    name = Path(scene_path).stem
    log(f"{name}: casting the truth at {size}x{size} ...")
    t = truth.cast(scene, size, size)
    log(f"{name}: truth took {t.seconds:.1f} s")
    rows = []
    for refine in (False, True):
        for leaf_size in leaf_sizes:
            options = patchcl.RenderOptions(width=size, height=size, aovs=("normal", "uv"), leaf_size=leaf_size,
                                            refine=refine, device=device)
            result, times = timed(scene, options, runs)
            m = metrics.compare(result, t, scene.patches, result.view)
            rows.append(row_of(name, size, leaf_size, refine, times, m, result.stats))
            r = rows[-1]
            log(f"  t={leaf_size:<5g} refine={int(refine)}  {r['median_ms']:8.1f} ms  geometric p99 "
                f"{r['geometric_p99_px']:.2e} px  depth p99 {r['depth_rel_p99']:.2e}  coverage "
                f"{r['coverage_mismatch']} ({r['ours_only_int'] + r['truth_only_int']} interior)")
    return rows


TRUTH_SAMPLES = 16  # per axis, the anti-aliasing truth's
TEXTURE_TRUTH_SAMPLES = 32  # per axis, the textured truth's (each sample's texture bilinear at its exact (s, t))


def sweep_samples(scene_path, size, runs, samples, device, log, area=False):
    """Rows of the anti-aliasing sweep of one scene (the module's docstring)."""
    import numpy as np
    scene = patchcl.load_scene(scene_path)
    name = Path(scene_path).stem
    m = TRUTH_SAMPLES
    log(f"{name}: casting the truth at {size}x{size}, {m}x{m} samples a pixel ...")
    t = truth.cast(scene, size, size, samples_per_axis=m)
    log(f"{name}: truth took {t.seconds:.1f} s")
    block = lambda a: a.reshape(size, m, size, m, *a.shape[2:]).mean(axis=(1, 3))
    t_color, t_alpha = block(t.color), block(t.hit.astype(np.float64))
    edge = (t_alpha > 0) & (t_alpha < 1)
    rows = []
    settings = [(sp, n) for sp in ("grid", "stratified") for n in samples if n > 1 or sp == "grid"]
    for sampler, n in settings + ([("area", 1)] if area else []):
        options = (patchcl.RenderOptions(width=size, height=size, aa="area", device=device) if sampler == "area" else
                   patchcl.RenderOptions(width=size, height=size, samples=n, sampler=sampler, filter="box",
                                         device=device))
        result, times = timed(scene, options, runs)
        d_alpha = result.alpha.astype(np.float64) - t_alpha
        rows.append({"scene": name, "size": size, "samples": n, "sampler": sampler, "median_ms": statistics.median(times),
                     "min_ms": min(times), "color_rmse": float(np.sqrt(((result.color - t_color) ** 2).mean())),
                     "alpha_rmse": float(np.sqrt((d_alpha ** 2).mean())),
                     "edge_alpha_rmse": float(np.sqrt((d_alpha[edge] ** 2).mean())) if edge.any() else 0.0,
                     "edge_alpha_max": float(np.abs(d_alpha[edge]).max()) if edge.any() else 0.0,
                     "edge_pixels": int(edge.sum())})
        r = rows[-1]
        log(f"  {n}x{n} {sampler:<10} {r['median_ms']:8.1f} ms  colour RMSE {r['color_rmse']:.2e}  alpha RMSE "
            f"{r['alpha_rmse']:.2e}  edge alpha RMSE {r['edge_alpha_rmse']:.2e}")
    return rows


def sweep_texture(scene_path, size, runs, samples, device, log):
    """Rows of the texture sweep of one scene: each texture filter at each sample count against the
    truth at TEXTURE_TRUTH_SAMPLES^2 samples a pixel, each sample's colour with the texture bilinear at
    its exact (s, t) (reference.texture_factor), box-filtered into pixels."""
    import numpy as np
    scene = patchcl.load_scene(scene_path)
    name = Path(scene_path).stem
    m = TEXTURE_TRUTH_SAMPLES
    h = size * scene.height // scene.width
    log(f"{name}: casting the textured truth at {size}x{h}, {m}x{m} samples a pixel ...")
    t = truth.cast(scene, size, h, samples_per_axis=m)
    log(f"{name}: truth took {t.seconds:.1f} s")
    t_color = t.color.reshape(h, m, size, m, 3).mean(axis=(1, 3))
    rows = []
    for filt in ("nearest", "trilinear", "ewa", "area"):
        for n in samples:
            options = patchcl.RenderOptions(width=size, height=h, samples=n, filter="box", texture_filter=filt,
                                            device=device)
            result, times = timed(scene, options, runs)
            err = np.abs(result.color.astype(np.float64) - t_color).max(axis=-1)
            rows.append({"scene": name, "size": size, "texture_filter": filt, "samples": n,
                         "median_ms": statistics.median(times), "min_ms": min(times),
                         "color_rmse": float(np.sqrt((err ** 2).mean())), "worst_1pct": float(np.percentile(err, 99)),
                         "max_abs": float(err.max())})
            r = rows[-1]
            log(f"  {filt:<8} {n}x{n} {r['median_ms']:8.1f} ms  colour RMSE {r['color_rmse']:.2e}  worst 1% "
                f"{r['worst_1pct']:.2e}")
    return rows


def markdown_texture(rows):
    cols = [("texture_filter", "texture filter"), ("samples", "samples/axis"), ("median_ms", "ms (median)"),
            ("color_rmse", "colour RMSE"), ("worst_1pct", "worst 1% (p99 abs)"), ("max_abs", "max abs")]
    return _tables(rows, cols, lambda r: f"{r['scene']}, {r['size']} wide, against the {TEXTURE_TRUTH_SAMPLES}x"
                                         f"{TEXTURE_TRUTH_SAMPLES} textured truth, box-filtered")


def markdown_samples(rows):
    cols = [("samples", "samples/axis"), ("sampler", "sampler"), ("median_ms", "ms (median)"),
            ("color_rmse", "colour RMSE"), ("alpha_rmse", "alpha RMSE"), ("edge_alpha_rmse", "edge alpha RMSE"),
            ("edge_alpha_max", "edge alpha max")]
    return _tables(rows, cols, lambda r: f"{r['scene']}, {r['size']}x{r['size']}, against {TRUTH_SAMPLES}x"
                                         f"{TRUTH_SAMPLES} box-filtered truth ({r['edge_pixels']} edge pixels)")


def _tables(rows, cols, title):
    """One Markdown table per scene: `cols` [(key, header)], each headed by title(first row)."""
    out = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        rs = [r for r in rows if r["scene"] == scene]
        out += [f"### {title(rs[0])}", "", "| " + " | ".join(h for _, h in cols) + " |", "|" + "---|" * len(cols)]
        for r in rs:
            out.append("| " + " | ".join(_fmt(r.get(k, "")) for k, _ in cols) + " |")
        out.append("")
    return "\n".join(out)


def _pyplot():
    """matplotlib.pyplot on the Agg backend, or None where matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_samples(rows, path):
    plt = _pyplot()
    if plt is None:
        return False
    keys = [("color_rmse", "colour RMSE"), ("alpha_rmse", "alpha RMSE"), ("edge_alpha_rmse", "edge alpha RMSE")]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 4.2))
    for ax, (key, label) in zip(axes, keys):
        for k, scene in enumerate(dict.fromkeys(r["scene"] for r in rows)):
            for sampler, style in (("grid", "o-"), ("stratified", "s--"), ("area", "*")):
                rs = [r for r in rows if r["scene"] == scene
                      and (r["sampler"] == sampler or sampler != "area" and r["sampler"] == "grid" and r["samples"] == 1)]
                if not rs:
                    continue
                ax.plot([r["median_ms"] for r in rs], [max(r[key], 1e-9) for r in rs], style, color=f"C{k}",
                        label=f"{scene}, {sampler}")
            rs = [r for r in rows if r["scene"] == scene]
            for r in rs:
                label = "area" if r["sampler"] == "area" else f"{r['samples']}x{r['samples']}"
                ax.annotate(label, (r["median_ms"], max(r[key], 1e-9)), fontsize=6,
                            xytext=(2, 2), textcoords="offset points")
        ax.set_xscale("log"); ax.set_yscale("log")
        ax.set_xlabel("median render time (ms)"); ax.set_ylabel(label)
        ax.grid(True, which="both", lw=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def markdown(rows):
    cols = [("leaf_size", "t"), ("refine", "refine"), ("median_ms", "ms (median)"),
            ("geometric_p99_px", "geom p99 px"), ("geometric_max_px", "geom max px"),
            ("depth_rel_p99", "depth p99"), ("normal_p99_deg", "normal p99 deg"),
            ("ours_only_sil", "ours-only sil"), ("truth_only_sil", "truth-only sil"),
            ("ours_only_int", "ours-only int"), ("truth_only_int", "truth-only int"),
            ("psnr_db", "PSNR dB"), ("pareto", "Pareto")]
    return _tables(rows, cols, lambda r: f"{r['scene']}, {r['size']}x{r['size']} ({r['silhouette_px']} "
                                         f"silhouette-adjacent px)")


def plot(rows, path):
    """Writes the plot; False (and no file) where matplotlib is not installed."""
    plt = _pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(5 * len(PLOTTED), 4.2))
    for ax, (key, label) in zip(axes, PLOTTED):
        for k, scene in enumerate(dict.fromkeys(r["scene"] for r in rows)):
            rs = [r for r in rows if r["scene"] == scene and r[key] is not None]
            floor = 1e-9 if key != "coverage_mismatch" else 0.5   # log axes: zero drawn at the floor
            pts = [(r["median_ms"], max(r[key], floor)) for r in rs]
            colour = f"C{k}"
            for r, (t, e) in zip(rs, pts):
                ax.scatter(t, e, color=colour, marker="o" if r["refine"] else "x", s=28)
                ax.annotate(f"{r['leaf_size']:g}", (t, e), fontsize=6, xytext=(2, 2), textcoords="offset points")
            front = pareto(pts)
            ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], color=colour, lw=1, label=scene)
        ax.set_xscale("log"); ax.set_yscale("log")
        ax.set_xlabel("median render time (ms)"); ax.set_ylabel(label)
        ax.grid(True, which="both", lw=0.3)
    axes[0].legend(title="Pareto front; o refine, x not; label t", fontsize=7, title_fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def _write_csv(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=[str(p) for p in SCENES], help="scene files (default: teapot, teacup, teaspoon)")
    ap.add_argument("--size", type=int, default=512, help="image width and height (default 512)")
    ap.add_argument("--runs", type=int, default=5, help="timed renders per setting after one warm-up (default 5)")
    ap.add_argument("--leaf-sizes", default=",".join(f"{t:g}" for t in LEAF_SIZES),
                    help="comma-separated leaf sizes t in samples (default %(default)s)")
    ap.add_argument("--samples", default=None, metavar="LIST",
                    help="sweep samples per pixel along each axis instead, comma-separated (e.g. 1,2,4,8), "
                         f"against a {TRUTH_SAMPLES}x{TRUTH_SAMPLES} box-filtered truth")
    ap.add_argument("--aa", choices=("samples", "area"), default="samples",
                    help="with --samples: area adds Catmull's area averaging (patchcl render --aa area) to the "
                         "sweep, as the sampler 'area'")
    ap.add_argument("--texture", action="store_true",
                    help="sweep the texture filters (nearest, trilinear, ewa, area) at --samples (default 1,2,4) on the textured "
                         "scenes (default teapot_photo, checker_floor) against a textured truth instead")
    ap.add_argument("--device", default=None, help="OpenCL device, as patchcl render --device")
    ap.add_argument("--out", default="error_vs_time", help="output prefix: OUT.csv, OUT.md, OUT.png")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    args = ap.parse_args(argv)
    if args.size < 1 or args.runs < 1:
        ap.error("--size and --runs must be positive")
    try:
        leaf_sizes = [float(x) for x in args.leaf_sizes.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--leaf-sizes {args.leaf_sizes!r}: expected numbers separated by commas")
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    def sample_list(text):
        try:
            samples = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            ap.error(f"--samples {text!r}: expected integers separated by commas")
        if not samples or min(samples) < 1 or max(samples) > 16:
            ap.error("--samples: each in 1..16")
        return samples

    if args.texture:
        samples = sample_list(args.samples or "1,2,4")
        scenes = args.scenes if args.scenes != [str(p) for p in SCENES] else [str(p) for p in TEXTURED_SCENES]
        rows = []
        for path in scenes:
            rows += sweep_texture(path, args.size, args.runs, samples, args.device, log)
        out = Path(str(args.out) + "_texture")
        _write_csv(out.with_suffix(".csv"), rows)
        out.with_suffix(".md").write_text(markdown_texture(rows) + "\n")
        print(markdown_texture(rows))
        print(f"wrote {out.with_suffix('.csv')}, {out.with_suffix('.md')}")
        return 0
    if args.aa == "area" and not args.samples:
        args.samples = "1"
    if args.samples:
        samples = sample_list(args.samples)
        rows = []
        for path in args.scenes:
            rows += sweep_samples(path, args.size, args.runs, samples, args.device, log, args.aa == "area")
        out = Path(str(args.out) + "_aa")
        _write_csv(out.with_suffix(".csv"), rows)
        out.with_suffix(".md").write_text(markdown_samples(rows) + "\n")
        plotted = plot_samples(rows, out.with_suffix(".png"))
        print(markdown_samples(rows))
        print(f"wrote {out.with_suffix('.csv')}, {out.with_suffix('.md')}" + (f", {out.with_suffix('.png')}" if plotted else ""))
        return 0
    rows = []
    for path in args.scenes:
        rows += sweep(path, args.size, args.runs, leaf_sizes, args.device, log)
    for scene in dict.fromkeys(r["scene"] for r in rows):
        rs = [r for r in rows if r["scene"] == scene]
        front = set(pareto([(r["median_ms"], r["geometric_p99_px"]) for r in rs]))
        for k, r in enumerate(rs):
            r["pareto"] = "yes" if k in front else ""
    out = Path(args.out)
    _write_csv(out.with_suffix(".csv"), rows)
    out.with_suffix(".md").write_text(markdown(rows) + "\n")
    plotted = plot(rows, out.with_suffix(".png"))
    print(markdown(rows))
    print(f"wrote {out.with_suffix('.csv')}, {out.with_suffix('.md')}"
          + (f", {out.with_suffix('.png')}" if plotted else
             f"; not {out.with_suffix('.png')}: the plot needs matplotlib (pip install matplotlib)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
