"""Headless batch renders: frame sequences of a JSON scene's animation or a RIB file's frames, on
one Renderer (context, programs and buffers made once), each frame written by a writer thread
while the next renders, with progress, a JSON log, resume and per-frame failures.

    patchcl render scenes/turntable.json --frames 1-24 -o out/turntable.%04d.png

Frame ranges are fileseq's grammar (1-10, 1-10x3, 1,5,9, negative frames); the output names a
frame by printf padding (%04d) or a digit a # or @ (#### = 4 digits), as fileseq reads them.

Animation (a JSON scene's top-level "animation"; docs/scene-format.md):
  "turntable": {"frames": N, "axis": [x, y, z], "first": F}   the eye orbits the look-at point
                                                  about the axis (default the camera's up) through
                                                  it, one turn in N frames, the file's camera at F (1)
  "keys": [{"frame": f, "camera": {...}, "objects": {"NAME": {"transform": {...}}}, "lights":
           [{...}, ...]}, ...]                    values at key frames, any of the scene's numbers
  "interpolation": "linear" | "catmull-rom"       between keys (catmull-rom: through every key)
Frame f's scene is the file's with every number a key gives interpolated at f (held beyond the
first and last key).
"""
import copy
import json
import os
import queue
import sys
import threading
import time

import numpy as np

from .scene import DEFAULT_UP, _rotation, read_document, scene_from_dict

INTERPOLATIONS = ("linear", "catmull-rom")


class BatchError(ValueError):
    """A frame range, an output pattern or an animation that cannot be used (the message says which)."""


def frame_list(spec):
    """The frames of a fileseq range ('1-10', '1-10x3', '1,5,9', '-5-5'), in order, each once."""
    import fileseq
    try:
        frames = list(fileseq.FrameSet(str(spec)))
    except (fileseq.ParseException, ValueError) as e:
        raise BatchError(f"--frames {spec!r}: not a frame range ({e}); examples: 1-10, 1-10x3, 1,5,9") from None
    if not frames:
        raise BatchError(f"--frames {spec!r}: no frames")
    return [int(f) for f in dict.fromkeys(frames)]


def output_name(pattern, frame):
    """The output of one frame: pattern's %0Nd or # / @ padding (a digit each: #### is 4 digits,
    fileseq's hash-1 style) replaced by the frame number; BatchError where the pattern has none."""
    import fileseq
    try:
        seq = fileseq.FileSequence(pattern, pad_style=fileseq.PAD_STYLE_HASH1)
    except (fileseq.ParseException, ValueError) as e:
        raise BatchError(f"-o {pattern!r}: {e}") from None
    if not seq.padding():
        raise BatchError(f"-o {pattern!r}: a sequence needs the frame's place in the name: %04d or ####")
    return seq.frame(frame)


# ------------------------------------------------------------------------------------------------
# animation


def _numbers(tree, path=()):
    """{path: value} of every number (or list of numbers) in a JSON tree."""
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(_numbers(v, path + (k,)))
    elif isinstance(tree, list) and tree and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in tree):
        out[path] = np.asarray(tree, dtype=np.float64)
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out.update(_numbers(v, path + (i,)))
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        out[path] = np.float64(tree)
    return out


def _set(tree, path, value):
    for k in path[:-1]:
        tree = tree[k]
    tree[path[-1]] = value.tolist() if isinstance(value, np.ndarray) else float(value)


def _object_index(doc, name, where):
    for i, obj in enumerate(doc.get("objects", [])):
        if isinstance(obj, dict) and obj.get("name", f"objects[{i}]") == name:
            return i
    raise BatchError(f"{where}: no object named {name!r}")


class Animation:
    """A JSON scene document and its "animation": scene(frame) gives each frame's Scene."""

    def __init__(self, doc, path):
        self.doc, self.path = doc, path
        anim = doc.get("animation") or {}
        if not isinstance(anim, dict):
            raise BatchError(f"{path}: animation: expected an object")
        unknown = set(anim) - {"turntable", "keys", "interpolation"}
        if unknown:
            raise BatchError(f"{path}: animation.{sorted(unknown)[0]}: unknown key (turntable, keys, interpolation)")
        self.turntable = anim.get("turntable")
        self.interpolation = anim.get("interpolation", "linear")
        if self.interpolation not in INTERPOLATIONS:
            raise BatchError(f"{path}: animation.interpolation: {self.interpolation!r} (allowed: linear, catmull-rom)")
        self.keys = self._keys(anim.get("keys", []))
        if self.turntable is not None:
            t = self.turntable
            if not isinstance(t, dict) or not isinstance(t.get("frames"), int) or isinstance(t.get("frames"), bool) \
                    or t["frames"] < 1:
                raise BatchError(f"{path}: animation.turntable.frames: expected an integer >= 1")
            extra = set(t) - {"frames", "axis", "first"}
            if extra:
                raise BatchError(f"{path}: animation.turntable.{sorted(extra)[0]}: unknown key (frames, axis, first)")
            axis = self._axis(doc.get("camera", {}))
            if not (isinstance(axis, list) and len(axis) == 3 and all(isinstance(x, (int, float)) for x in axis)
                    and any(axis)):
                raise BatchError(f"{path}: animation.turntable.axis: expected a non-zero vector [x, y, z]")
            if not isinstance(t.get("first", 1), (int, float)):
                raise BatchError(f"{path}: animation.turntable.first: expected a frame number")

    def _axis(self, camera):
        """The turntable's axis: its own, else the camera's up (the scene's default up if none)."""
        return self.turntable.get("axis", camera.get("up", list(DEFAULT_UP)))

    def _keys(self, keys):
        """[(frame, {path in the document: value})], by frame; a key's paths name the document's."""
        if not isinstance(keys, list):
            raise BatchError(f"{self.path}: animation.keys: expected a list")
        out = []
        for k, key in enumerate(keys):
            where = f"{self.path}: animation.keys[{k}]"
            if not isinstance(key, dict) or not isinstance(key.get("frame"), (int, float)) \
                    or isinstance(key.get("frame"), bool):
                raise BatchError(f"{where}.frame: expected a number")
            values = {}
            for part, tree in key.items():
                if part == "frame":
                    continue
                if part == "camera":
                    values.update({("camera",) + p: v for p, v in _numbers(tree).items()})
                elif part == "lights":
                    if not isinstance(tree, list):
                        raise BatchError(f"{where}.lights: expected a list (one object per light, in order)")
                    values.update({("lights",) + p: v for p, v in _numbers(tree).items()})
                elif part == "objects":
                    if not isinstance(tree, dict):
                        raise BatchError(f"{where}.objects: expected an object mapping object names to values")
                    for name, obj in tree.items():
                        i = _object_index(self.doc, name, f"{where}.objects")
                        values.update({("objects", i) + p: v for p, v in _numbers(obj).items()})
                else:
                    raise BatchError(f"{where}.{part}: unknown key (frame, camera, objects, lights)")
            for p, v in values.items():
                try:
                    base = self.doc
                    for step in p:
                        base = base[step]
                except (KeyError, IndexError, TypeError):
                    raise BatchError(f"{where}: {'.'.join(map(str, p))}: not in the scene (a key animates what "
                                     f"the scene gives)") from None
                if np.shape(base) != np.shape(v):
                    raise BatchError(f"{where}: {'.'.join(map(str, p))}: expected the scene's shape "
                                     f"{list(np.shape(base))}, got {list(np.shape(v))}")
            out.append((float(key["frame"]), values))
        out.sort(key=lambda kv: kv[0])
        return out

    def values_at(self, frame):
        """{path: value} of the keyed numbers at frame (linear or Catmull-Rom between keys)."""
        out = {}
        paths = {p for _, values in self.keys for p in values}
        for p in paths:
            ks = [(f, v[p]) for f, v in self.keys if p in v]
            frames = [f for f, _ in ks]
            if frame <= frames[0]:
                out[p] = ks[0][1]
                continue
            if frame >= frames[-1]:
                out[p] = ks[-1][1]
                continue
            i = int(np.searchsorted(frames, frame, side="right")) - 1
            (f0, v0), (f1, v1) = ks[i], ks[i + 1]
            t = (frame - f0) / (f1 - f0)
            if self.interpolation == "linear":
                out[p] = v0 + t * (v1 - v0)
            else:   # Catmull-Rom through the keys, the ends' neighbours mirrored
                vm = ks[i - 1][1] if i > 0 else 2 * v0 - v1
                vp = ks[i + 2][1] if i + 2 < len(ks) else 2 * v1 - v0
                out[p] = 0.5 * ((2 * v0) + (-vm + v1) * t + (2 * vm - 5 * v0 + 4 * v1 - vp) * t * t
                                + (-vm + 3 * v0 - 3 * v1 + vp) * t ** 3)
        return out

    def document(self, frame):
        """The frame's scene document (the animation applied, the animation key itself gone)."""
        doc = copy.deepcopy({k: v for k, v in self.doc.items() if k != "animation"})
        for p, v in self.values_at(frame).items():
            _set(doc, p, v)
        if self.turntable is not None:
            cam = doc["camera"]
            eye, at = np.asarray(cam["eye"], float), np.asarray(cam["look_at"], float)
            axis = np.asarray(self._axis(cam), float)
            n = np.linalg.norm(axis)
            if not n > 0:
                raise BatchError(f"{self.path}: animation.turntable.axis: must be a non-zero vector")
            degrees = 360.0 * (frame - self.turntable.get("first", 1)) / self.turntable["frames"]
            cam["eye"] = (at + _rotation(degrees, axis / n) @ (eye - at)).tolist()   # the scene's "rotate"
        return doc

    def scene(self, frame):
        return scene_from_dict(self.document(frame), path=self.path, base_dir=os.path.dirname(self.path))


def load_animation(path):
    """A JSON scene file as an Animation (a scene without "animation" is one still frame)."""
    label = os.fsdecode(path)
    doc = read_document(label)
    scene_from_dict(doc, path=label, base_dir=os.path.dirname(label))   # the file's own errors first, as always
    return Animation(doc, label)


# ------------------------------------------------------------------------------------------------
# the frame loop


class Writer:
    """A thread writing finished frames (submit(key, fn)) while the next renders; errors come back
    with the key of the frame that had them (results())."""

    def __init__(self):
        self.jobs = queue.Queue(maxsize=2)
        self.done = queue.Queue()
        self.thread = threading.Thread(target=self._run, daemon=True, name="patchcl-writer")
        self.thread.start()

    def _run(self):
        while True:
            job = self.jobs.get()
            if job is None:
                return
            key, fn = job
            t0 = time.perf_counter()
            try:
                fn()
                self.done.put((key, None, time.perf_counter() - t0))
            except BaseException as e:  # noqa: BLE001 - reported with its frame
                self.done.put((key, e, time.perf_counter() - t0))

    def submit(self, key, fn):
        self.jobs.put((key, fn))

    def results(self):
        while True:
            try:
                yield self.done.get_nowait()
            except queue.Empty:
                return

    def close(self):
        self.jobs.put(None)
        self.thread.join()


def _progress(total, quiet):
    """A tqdm bar on a terminal, one plain line per frame otherwise (None), nothing when quiet."""
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)


class Report:
    """What a sequence says as it goes: a line (or the tqdm bar's step) per frame, the JSON log's
    line, and the summary dict (rendered, skipped, failed [(frame, reason)], frame_ms, seconds)."""

    def __init__(self, total, quiet=False, json_log=None, say=None):
        self.quiet, self.say = quiet, say or (lambda m: print(m, file=sys.stderr))
        self.log = open(json_log, "a", encoding="utf-8") if json_log else None
        self.bar = _progress(total, quiet)
        self.summary = {"rendered": 0, "skipped": 0, "failed": [], "frame_ms": []}
        self.t_start = time.perf_counter()

    def rendered(self, frame, paths, ms, stats, worker=None):
        self.summary["rendered"] += 1
        self.summary["frame_ms"].append(ms)
        self._record(frame, "rendered", paths, ms, stats, worker=worker)

    def skipped(self, frame, paths):
        self.summary["skipped"] += 1
        self._record(frame, "skipped (exists)", paths)

    def failed(self, frame, paths, error, worker=None):
        reason = error if isinstance(error, str) else _reason(error)
        self.summary["failed"].append((frame, reason))
        self._record(frame, "FAILED", paths, reason=reason, worker=worker)

    def _record(self, frame, status, paths, ms=None, stats=None, reason=None, worker=None):
        line = f"frame {frame}: {status}" + (f" {', '.join(paths)}" if paths else "") \
            + (f" ({ms:.0f} ms)" if ms is not None else "") + (f": {reason}" if reason else "")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(f"frame {frame} {status}" + (f" {ms:.0f} ms" if ms is not None else ""))
            if status == "FAILED":
                self.bar.write(f"patchcl: {line}", file=sys.stderr)
        elif not self.quiet or status == "FAILED":
            self.say(f"patchcl: {line}")
        if self.log is not None:
            entry = {"frame": frame, "files": paths, "status": status, "ms": ms, "reason": reason}
            if stats is not None:
                entry["stats"] = {"total_ms": stats.total_ms, "leaves": stats.leaves, "width": stats.width,
                                  "height": stats.height, "samples": stats.samples}
            if worker is not None:
                entry["worker"] = worker
            self.log.write(json.dumps(entry) + "\n")
            self.log.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()
        if self.log is not None:
            self.log.close()
        self.summary["seconds"] = time.perf_counter() - self.t_start
        return self.summary


def to_render(frame, outputs, overwrite, report):
    """The frame's output paths, or None where they all exist and overwrite is off (reported skipped)."""
    paths = [p for p, _ in outputs]
    if not overwrite and all(os.path.exists(p) for p in paths):
        report.skipped(frame, paths)
        return None
    return paths


def render_frames(jobs, options, *, overwrite=False, quiet=False, json_log=None, write=None, say=None):
    """Render [(frame, scene getter, [(path, how)])] in order on one Renderer, writing frame k
    (write(path, result, how)) on a writer thread while k + 1 renders; frames whose outputs all
    exist are skipped unless overwrite. A frame that fails (its scene, the device, the disk) is
    reported with its number and reason and the rest go on. Returns the summary dict (rendered,
    skipped, failed [(frame, reason)], seconds, frame_ms: ms per rendered frame)."""
    from . import render
    report = Report(len(jobs), quiet, json_log, say)
    writer = Writer()
    pending = {}   # job index -> (frame, ms, paths, stats)

    def collect():
        for k, error, _ in writer.results():
            frame, ms, paths, stats = pending.pop(k)
            if error is None:
                report.rendered(frame, paths, ms, stats)
            else:
                report.failed(frame, paths, error)

    try:
        for k, (frame, get_scene, outputs) in enumerate(jobs):
            collect()
            paths = to_render(frame, outputs, overwrite, report)
            if paths is None:
                continue
            t0 = time.perf_counter()
            try:
                result = render(get_scene(), options)
            except (ValueError, RuntimeError, OSError) as e:   # SceneError and BatchError among them
                report.failed(frame, paths, e)
                continue
            pending[k] = (frame, 1e3 * (time.perf_counter() - t0), paths, result.stats)
            writer.submit(k, lambda result=result, outputs=outputs: [write(p, result, c) for p, c in outputs])
    finally:
        writer.close()   # the frames rendered are written whole, also on an interrupt
        collect()
        summary = report.close()
    return summary


def _reason(e):
    text = " ".join(str(e).split())
    return text if isinstance(e, (ValueError, OSError)) else f"{type(e).__name__}: {text}"


def summary_line(s):
    ms = s["frame_ms"]
    per = f", {np.mean(ms):.0f} ms a frame (median {np.median(ms):.0f})" if ms else ""
    failed = f", {len(s['failed'])} failed ({', '.join(str(f) for f, _ in s['failed'][:10])}" \
             f"{', ...' if len(s['failed']) > 10 else ''})" if s["failed"] else ""
    return (f"patchcl: {s['rendered']} rendered, {s['skipped']} skipped{failed} in {s['seconds']:.1f} s{per}")
