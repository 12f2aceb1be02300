"""The patchcl command: a thin layer over patchcl.render. Its render flags are built from the fields
of RenderOptions, so --help documents every option with its default."""
import argparse
import dataclasses
import os
import signal
import sys
import threading
import warnings

from .options import add_flags, from_args

AREA_TRUTH_SAMPLES = 32  # per axis: --verify's truth for --aa area, box-filtered into each pixel's coverage
VERIFY_MAX_SAMPLES = 4096 * 4096  # the truth holds a few float64 arrays per sample


def build_parser():
    from . import __version__
    parser = argparse.ArgumentParser(
        prog="patchcl", description="Render bicubic patches by Catmull subdivision on an OpenCL device.",
        epilog="Exit status: 0 done; 2 the command or scene is wrong (one 'patchcl: error:' line says "
               "where); 1 the command was right but the device or the disk failed; 130 on SIGINT and 143 "
               "on SIGTERM (the line says whether the output was written).")
    parser.add_argument("--version", action="version", version=f"patchcl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("render", help="render a scene to an image",
                       description="Render a scene file (JSON: docs/scene-format.md) to an image. The output's "
                                   "extension picks the format: .png .tif .jpg (8-bit sRGB) or .exr "
                                   "(float linear: R G B A Z and the --aov channels).")
    r.add_argument("scene", help="scene file: .json, or .rib (ASCII RenderMan RIB: every frame, in order; "
                                 "docs/scene-format.md)")
    r.add_argument("-o", "--output", help="image to write (.png, .tif, .jpg or .exr); required for a JSON scene; "
                                          "for a RIB file of one frame it replaces the Display names, without it "
                                          "each frame writes its Displays (relative to the current folder)")
    r.add_argument("--stats", action="store_true",
                   help="print per-stage device times and subdivision statistics")
    r.add_argument("-q", "--quiet", action="store_true", help="print nothing but warnings and errors")
    r.add_argument("--verify", action="store_true",
                   help="also cast the exact float64 ray-traced truth at the same camera and sample "
                        "positions (patchcl.truth; with --samples, resolved by the same filter; with --aa area, "
                        "at 32x32 samples a pixel, box-filtered: the coverage truth) and print the measured "
                        "error of the render against it (patchcl.metrics)")
    r.add_argument("--verify-max-seconds", type=float, default=300.0, metavar="SECONDS",
                   help="refuse --verify when the truth is estimated to take longer than this (default: 300)")
    r.add_argument("--frames", metavar="RANGE",
                   help="render a sequence: frames in fileseq's grammar (1-240x2, 1,5,9, -10-10), of the JSON "
                        "scene's animation or of a RIB file's FrameBegin numbers; -o then names each frame by "
                        "%%04d or #### (a digit a #); frames whose output exists are skipped (--overwrite), a "
                        "frame that fails is reported and the rest go on (exit status 1)")
    r.add_argument("--overwrite", action="store_true",
                   help="with --frames: render frames whose output already exists too (default: skip them)")
    r.add_argument("--json-log", metavar="FILE",
                   help="with --frames: append one JSON line per frame to FILE (frame, files, status, ms, reason, "
                        "stats, and with --workers/--scheduler the worker)")
    r.add_argument("--workers", type=int, metavar="N",
                   help="with --frames: render on N worker processes of a Dask LocalCluster on this machine, each "
                        "holding one Renderer (pip install 'patchcl[dist]'); frames are identical to a run "
                        "without it")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="with --frames: render on the workers of a running Dask cluster (tcp://HOST:8786; start "
                        "it with 'dask scheduler' and 'dask worker ADDRESS --nthreads 1 --resources opencl=1'); "
                        "the scene's patches go to the workers, its textures and shadow maps they read at the "
                        "same paths")
    r.add_argument("--write-on", choices=("workers", "client"),
                   help="with --workers/--scheduler: who writes each frame's files: the worker that rendered it "
                        "(the default; the output folder must be the same path on every worker: this machine or "
                        "a shared filesystem), or this process, from the arrays the workers return")
    add_flags(r, "render")
    sub.add_parser("devices", help="list OpenCL platforms and devices",
                   description="List OpenCL platforms and devices with the P:D indices that --device "
                               "and PYOPENCL_CTX take.")
    from . import bench, explain
    b = sub.add_parser("bench", help="time a scene per stage, per size and per device (and against a peer)",
                       description=bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_arguments(b)
    e = sub.add_parser("explain", help="show the kernel features, defines and build options of a render",
                       description=explain.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    explain.add_arguments(e)
    add_flags(e, "explain")
    return parser


def _devices():
    from .device import POCL_PLATFORM, has_atomic64, list_devices
    found = list_devices()
    if not found:
        print("no OpenCL platform found: install PoCL with pip install 'pyopencl[pocl]'")
        return 1
    default = next((f"{p}:{d}" for p, d, plat, _ in found if POCL_PLATFORM in plat.name), None)
    for p, d, plat, dev in found:
        mark = "  (default)" if f"{p}:{d}" == default else ""
        z = "atomic64" if has_atomic64(dev) else "two-pass z-buffer"
        print(f"{p}:{d}  {dev.name.strip()}  [{plat.name.strip()}; {dev.version.strip()}; "
              f"{dev.max_compute_units} compute units, {dev.global_mem_size / 2**30:.1f} GiB; {z}]{mark}")
    return 0



def _jobs(args):
    """[(frame number, scene getter, [(output path, channels or None)], RibFrame or None)]: one for a
    JSON scene (a frame each of --frames), one per RIB frame (those --frames names)."""
    from . import load_scene
    from .batch import frame_list, load_animation, output_name
    wanted = frame_list(args.frames) if args.frames else None
    if not args.scene.lower().endswith(".rib"):
        if not args.output:
            raise ValueError("render: -o/--output is required for a JSON scene")
        if wanted is None:
            scene = load_scene(args.scene)
            return [(None, lambda: scene, [(args.output, None)], None)]
        anim = load_animation(args.scene)
        return [(f, lambda f=f: anim.scene(f), [(output_name(args.output, f), None)], None) for f in wanted]
    from .rib import RIB_CHANNELS, read_rib
    frames = read_rib(args.scene)
    if wanted is not None:
        missing = sorted(set(wanted) - {f.number for f in frames})
        if missing:
            raise ValueError(f"--frames: {args.scene} has no frame {missing[0]} (its frames: "
                             f"{', '.join(str(f.number) for f in frames[:20])})")
        frames = [f for f in frames if f.number in set(wanted)]
    jobs = []
    for f in frames:
        if args.output:
            if len(frames) > 1 and wanted is None:
                raise ValueError(f"render: -o names one file, and {args.scene} has {len(frames)} frames: leave -o "
                                 f"out, and each frame writes its Display")
            outputs = [(output_name(args.output, f.number) if wanted is not None else args.output, None)]
        elif not f.displays:
            raise ValueError(f"{args.scene}: frame {f.number} has no Display and no -o names its output")
        else:
            outputs = [(name, "shadow" if kind in ("zfile", "shadow") else RIB_CHANNELS[mode])
                       for name, kind, mode in f.displays]
        jobs.append((f.number if wanted is not None or len(frames) > 1 else None, lambda f=f: f.scene, outputs, f))
    return jobs


def _render(args):
    from .output import check_output_path
    if not args.verify_max_seconds > 0:
        raise ValueError(f"--verify-max-seconds: expected a number of seconds > 0, got {args.verify_max_seconds:g}")
    if args.output:
        check_output_path(args.output)
    if not args.frames and (args.overwrite or args.json_log or args.workers is not None or args.scheduler):
        raise ValueError("--overwrite, --json-log, --workers and --scheduler go with --frames (a sequence)")
    if args.workers is not None and args.scheduler:
        raise ValueError("--workers starts a cluster here and --scheduler uses a running one: give one of them")
    if args.write_on and args.workers is None and not args.scheduler:
        raise ValueError("--write-on goes with --workers or --scheduler (without them this process writes)")
    if args.workers is not None or args.scheduler:   # workers read the scene's files by absolute path
        args.scene = os.path.abspath(args.scene)
    jobs = _jobs(args)
    from .output import check_folder
    for _, _, outputs, _ in jobs:  # every output's format and folder, before the first render
        for path, channels in outputs:
            (check_folder if channels == "shadow" else check_output_path)(path)   # a map is EXR by any name
    if args.json_log:
        check_folder(args.json_log)
    if args.frames:
        return _render_sequence(args, jobs)
    for _, get_scene, outputs, frame in jobs:
        _make_shadows(frame)
        _render_one(args, get_scene(), outputs, frame)
    return 0


def _render_sequence(args, jobs):
    """--frames: the frames in order on one Renderer (host/batch.py: render_frames); exit status 1
    if any failed."""
    from .batch import render_frames, summary_line
    from .output import write_output
    if args.verify or args.stats:
        raise ValueError("--verify and --stats render one frame: leave --frames out")
    options = from_args(args, "render")
    distributed = args.workers is not None or args.scheduler
    if distributed and any(f is not None and (f.make_shadows or any(c == "shadow" for _, c in outs))
                           for _, _, outs, f in jobs):
        raise ValueError(f"{args.scene}: a frame writes a depth map (a \"zfile\" or \"shadow\" Display, MakeShadow) "
                         f"that later frames read, so its frames render in order here: leave --workers and "
                         f"--scheduler out")

    def scene_of(get_scene, frame):
        def get():
            _make_shadows(frame)
            return get_scene()
        return get

    def write(path, result, how):   # how: (channels, the RIB frame's ours_from_rib or None)
        write_output(path, result, *how, aovs=options.aovs)
        _state["written"] = path

    frames = [(n, scene_of(g, f), [(p, (c, f and f.ours_from_rib)) for p, c in outs]) for n, g, outs, f in jobs]
    settings = dict(overwrite=args.overwrite, quiet=args.quiet, json_log=args.json_log, write=write)
    if distributed:
        from .dist import Cluster, render_frames_dask
        with Cluster(args.workers, args.scheduler) as cluster:
            summary = render_frames_dask(frames, options, cluster, write_on=args.write_on or "workers",
                                         done=lambda paths: _state.update(written=paths[-1]), **settings)
    else:
        summary = render_frames(frames, options, **settings)
    if not args.quiet or summary["failed"]:
        print(summary_line(summary), file=sys.stderr)
    return 1 if summary["failed"] else 0


def _make_shadows(frame):
    """RIB MakeShadow, before the frame (a RibFrame or None) that follows it: each depth map a "zfile"
    Display wrote becomes the shadow map, copied to its name."""
    from .shadow import read_map, write_map
    for source, target, where in (frame.make_shadows if frame else ()):
        if not os.path.isfile(source):
            raise ValueError(f"{where}: MakeShadow: no depth file {source} (a \"zfile\" Display of an earlier frame "
                             f"writes it)")
        write_map(target, read_map(source))


def _render_one(args, scene, outputs, frame=None):
    from . import memory, render
    from .device import select_device
    from .output import format_kind, write_output
    from .render import check_frame, sampling
    kinds = ["float" if channels == "shadow" else format_kind(path) for path, channels in outputs]
    float_out = "float" in kinds
    options = from_args(args, "render")
    if options.aovs and not float_out:
        print(f"patchcl: warning: --aov {','.join(options.aovs)} is written only to .exr files; "
              f"{', '.join(p for p, _ in outputs)} gets colour only", file=sys.stderr)
    w, h = options.width or scene.width, options.height or scene.height
    written_aovs = options.aovs
    n, jitter, name, radius, resolving = sampling(scene, options)
    if args.verify and options.aa == "area":   # the coverage truth: AREA_TRUTH_SAMPLES^2 a pixel, box-filtered
        n, name, radius, resolving = AREA_TRUTH_SAMPLES, "box", 0.5, True
    if args.verify:
        from . import truth
        if w * h * n * n > VERIFY_MAX_SAMPLES:
            raise ValueError(f"--verify: the float64 truth casts at most {VERIFY_MAX_SAMPLES} samples "
                             f"(4096x4096); {w}x{h}" + (f" at {n}x{n} samples a pixel" if n > 1 else "")
                             + f" is {w * h * n * n}: verify at a smaller --width/--height")
        options = dataclasses.replace(options, aovs=tuple(dict.fromkeys(written_aovs + ("normal", "uv"))))
    # The frame and the host memory of the whole command, checked before anything large is allocated.
    extra = (sum(memory.write_bytes(w, h, kind, len(written_aovs) if kind == "float" else 0) for kind in kinds)
             + (memory.TRUTH_BYTES * w * h * n * n if args.verify else 0))
    check_frame(scene, options, select_device(options.device), extra, outputs[0][0])
    if args.verify:
        estimate = truth.estimate_seconds(scene, n * w, n * h)
        if not estimate <= args.verify_max_seconds:
            raise ValueError(f"--verify: the float64 truth at {w}x{h} would take about {estimate:.0f} s here, "
                             f"more than --verify-max-seconds {args.verify_max_seconds:g}; verify at a "
                             f"smaller --width/--height or raise the limit")
    result = render(scene, options)
    for path, channels in outputs:
        write_output(path, result, channels, frame and frame.ours_from_rib, aovs=written_aovs)
        _state["written"] = path
    if args.stats:
        print(result.stats.table())
    if args.verify:
        from .metrics import compare, format_metrics
        if not args.quiet:
            print(f"patchcl: casting the truth at {w}x{h} (about {estimate:.0f} s)", file=sys.stderr)
        t = truth.cast(scene, w, h, n, progress=not args.quiet, jitter=jitter)
        if resolving:
            from . import filters
            from .metrics import compare_resolved, format_resolved
            k0, weights = filters.weights(name, radius, n)
            m = compare_resolved(result, t, n, k0, weights)
            print(format_resolved(m, "the coverage truth, box-filtered" if options.aa == "area" else
                                  "the truth at the same sample positions, resolved alike"))
        else:
            print(format_metrics(compare(result, t, scene.patches, result.view)))
    if not args.quiet:
        s = result.stats
        print(f"wrote {', '.join(p for p, _ in outputs)} ({s.width}x{s.height}, {s.patches} patches, "
              f"{s.total_ms:.0f} ms on {s.device.split(' (')[0]})")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like SIGINT's KeyboardInterrupt, so that temporary files
    are removed on the way out."""


def _on_sigterm(signum, frame):
    raise Terminated()


_state = {}   # what the command has finished, for the message on an interrupt


def main(argv=None):
    from .device import DeviceError
    from .output import WriteError
    from .scene import SceneError
    from .subdivide import RenderError
    args = build_parser().parse_args(argv)

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"patchcl: warning: {message}", file=sys.stderr)

    warnings.showwarning = show_warning
    _state.clear()
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
    try:
        if args.command in ("bench", "explain"):
            from . import bench, explain
            return (bench if args.command == "bench" else explain).run(args)
        return _devices() if args.command == "devices" else _render(args)
    except BrokenPipeError:           # the reader of the output went away (`| head`): quietly, as SIGPIPE
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit's flush
        return 128 + signal.SIGPIPE
    except WriteError as e:           # the command was right; the disk or the encoder failed
        print(f"patchcl: error: {e}", file=sys.stderr)
        return 1
    except (SceneError, ValueError, OSError, RenderError) as e:
        print(f"patchcl: error: {e}", file=sys.stderr)
        return 2
    except DeviceError as e:
        print(f"patchcl: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        term = isinstance(e, Terminated)
        output = _state.get("written") or getattr(e, "written", None)
        target = getattr(args, "output", None)
        done = (f"; {output} was written" if output else
                f"; {target} was not written (a file there before is unchanged)" if target else "")
        print(f"patchcl: {'terminated' if term else 'interrupted'}{done}", file=sys.stderr)
        return 128 + (signal.SIGTERM if term else signal.SIGINT)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
