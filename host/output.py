"""Images out through OpenImageIO, written so that nothing is lost on a bad disk or a kill.

- .exr: float, linear. Channels R G B A Z, then patch u v (aov 'uv') and N.x N.y N.z (aov 'normal'):
  the order in which OpenImageIO reads them back (OpenEXR stores channels sorted by name and
  OpenImageIO lists unlayered channels before layers).
- .png .tif .tiff: 8-bit sRGB-encoded RGBA with unassociated alpha: where a pixel is partly
  covered, its colour is the surface's own (colour = alpha S + (1 - alpha) background, solved for
  S), so that a viewer composites it over anything. .jpg .jpeg: 8-bit sRGB-encoded RGB, the colour
  as rendered (over the background), as EXR's.
Metadata, in every format: Software, and ImageDescription holding a JSON object (device, scene (its
absolute path), focal_px, near, camera_from_world); EXR also has them as typed attributes
(patchcl:*) and worldToCamera (OpenEXR's row-vector convention). PNG, TIFF and JPEG drop typed
attributes. No time goes into a file (not even OpenEXR's capDate), so the same render gives the
same file, byte for byte.

Every file is encoded into memory first (a memfd on Linux: a full disk cannot truncate it, and
libjpeg, which ends the process on a failed write, never writes to the disk), checked by reopening
it, copied to a temporary file beside the target (NAME.PID-N.partial), flushed to the disk and
renamed over the target: the target holds either its old contents or the whole new image.
"""
import errno
import functools
import itertools
import json
import os
import signal
import threading

import numpy as np
import OpenImageIO as oiio

FORMATS = {".exr": "float", ".png": "rgba8", ".tif": "rgba8", ".tiff": "rgba8", ".jpg": "rgb8", ".jpeg": "rgb8"}
_OIIO_FORMAT = {".exr": "openexr", ".png": "png", ".tif": "tiff", ".tiff": "tiff", ".jpg": "jpeg", ".jpeg": "jpeg"}
PARTIAL_SUFFIX = ".partial"
_serial = itertools.count()


class WriteError(OSError):
    """An output that could not be written (the message names the file and the reason); whatever
    the target held before is left as it was."""


def _srgb8(color):
    """Linear float RGB -> sRGB-encoded values in [0, 1] (OpenImageIO's colour conversion)."""
    buf = oiio.ImageBuf(np.ascontiguousarray(np.clip(color, 0.0, None), dtype=np.float32))
    out = oiio.ImageBufAlgo.colorconvert(buf, "linear", "sRGB")
    if out.has_error:
        raise RuntimeError(f"OpenImageIO colour conversion failed: {out.geterror()}")
    return np.clip(out.get_pixels(oiio.FLOAT), 0.0, 1.0)


_ONE = int(np.float32(1.0).view(np.uint32))
_BUCKET = 12   # a table entry per 4096 float32s (float32 bits >> 12): finer than any two 8-bit steps


@functools.cache
def _code_table(curve):
    """OpenImageIO's 8-bit code of a float32 value as tables: curve "srgb" is _srgb8 and then
    OpenImageIO's float -> uint8 conversion, "linear" the conversion alone. The code is a step
    function of the value; its 255 steps are found by bisection on float32 bit patterns: lut[b] the
    code at the start of bucket b (bits >> 12), step[b] the value inside the bucket where the code
    goes up by one (NaN where none). OpenImageIO's own curve is not monotone within a few ulps of a
    step, so there (3 values in a million) the table's code may be one off its."""
    def code(bits):
        x = bits.astype(np.uint32).view(np.float32)[None, :, None]
        if curve == "srgb":
            x = _srgb8(np.repeat(x, 3, axis=2))[..., :1]
        return oiio.ImageBuf(np.ascontiguousarray(x, dtype=np.float32)).get_pixels(oiio.UINT8).ravel()

    k = np.arange(1, 256)
    lo, hi = np.zeros(255, np.int64), np.full(255, _ONE + 1, np.int64)
    while (lo < hi).any():   # lo: the first bit pattern whose code reaches k
        mid = (lo + hi) // 2
        up = code(mid) >= k
        hi, lo = np.where(up, mid, hi), np.where(up | (lo >= hi), lo, mid + 1)
    starts = np.arange((_ONE >> _BUCKET) + 2, dtype=np.int64) << _BUCKET
    lut = np.searchsorted(lo, starts, side="right").astype(np.uint8)
    step = np.full(len(starts), np.nan, np.float32)   # no step: x >= NaN is false, also for x = inf
    inside = lo[(lo & ((1 << _BUCKET) - 1)) != 0]
    if len(np.unique(inside >> _BUCKET)) != len(inside) or lut[-1] != 255 or code(np.array([0]))[0] != 0:
        raise RuntimeError(f"OpenImageIO's {curve} 8-bit codes are not a step function of 4096-float buckets")
    step[inside >> _BUCKET] = inside.astype(np.uint32).view(np.float32)
    return lut, step


def _code8(values, curve):
    """values (float) as the uint8 codes OpenImageIO writes (its colour conversion for "srgb"), by
    _code_table: a table lookup instead of a conversion pass per image."""
    lut, step = _code_table(curve)
    x = np.fmax(np.asarray(values, dtype=np.float32), np.float32(0))   # NaN, -0 and below -> +0, as OpenImageIO
    b = x.view(np.uint32) >> _BUCKET
    return lut.take(b, mode="clip") + (x >= step.take(b, mode="clip"))


_ROWS = 64   # image rows encoded at a time, so that the temporaries stay small


def _pixels8(result, kind, straight):
    """The 8-bit pixels of a PNG or TIFF ("rgba8": RGBA) or of a JPEG ("rgb8": RGB). straight: the
    colour for unassociated alpha, a partly covered pixel's being the surface's own S, from
    colour = alpha S + (1 - alpha) background; else the colour as rendered, over the background."""
    color, alpha = result.color, result.alpha
    height, width = alpha.shape
    rgba = kind == "rgba8"
    out = np.empty((height, width, 4 if rgba else 3), np.uint8)
    bg = np.asarray(result.background, np.float32)
    for r in range(0, height, _ROWS):
        c, a = color[r:r + _ROWS], alpha[r:r + _ROWS]
        part = (a > 0) & (a < 1)
        if straight and part.any():
            c = c.copy()
            ap = a[part][:, None]
            c[part] = (c[part] - (1 - ap) * bg) / ap
        if rgba:
            out[r:r + _ROWS, :, 3] = _code8(a, "linear")
        out[r:r + _ROWS, :, :3] = _code8(c, "srgb")
    return out


def format_kind(path):
    """The format kind (FORMATS) of an image path's extension; ValueError naming the path otherwise."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in FORMATS:
        raise ValueError(f"{os.fspath(path)}: unsupported image format {ext or '(none)'!r} "
                         f"(use one of {', '.join(FORMATS)})")
    return FORMATS[ext]


def check_output_path(path):
    """The checks that can be made before rendering: a known extension and a folder that exists
    and can be written. Returns the format kind."""
    kind = format_kind(path)
    check_folder(path)
    return kind


def check_folder(path):
    """ValueError naming the path unless its folder (the folder of the file a symbolic link names)
    exists and this process may write in it."""
    folder = os.path.dirname(os.path.realpath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: folder {folder} is not writable")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a folder")


def write_image(path, result, aovs=None, channels=None):
    """Write a RenderResult to `path`; the extension picks the format. `aovs` (default: those the
    render made) selects the extra EXR channels; `channels` (default: all), a subset of the
    format's channel names to write, in its order (a RIB Display's mode: ("R", "G", "B") for rgb,
    ("Z",) for z). Raises ValueError for an unknown extension, a missing AOV or a channel the format
    lacks, and WriteError (an OSError) when the file cannot be written; in every case the file
    at `path`, if any, is left as it was (an interrupt too: a KeyboardInterrupt raised after the new
    file is in place has the attribute `written` set to the path)."""
    path = os.fspath(path)
    kind = format_kind(path)
    ext = os.path.splitext(path)[1].lower()
    aovs = result.aovs if aovs is None else tuple(aovs)
    if kind == "float":
        planes = [result.color, result.alpha[..., None], result.z[..., None]]
        names = ["R", "G", "B", "A", "Z"]
        if "uv" in aovs:
            if result.uv is None:
                raise ValueError(f"{path}: aov 'uv' was not rendered (render with aovs=('uv',))")
            planes += [result.patch[..., None].astype(np.float32), result.uv.astype(np.float32)]
            names += ["patch", "u", "v"]
        if "normal" in aovs:
            if result.normal is None:
                raise ValueError(f"{path}: aov 'normal' was not rendered (render with aovs=('normal',))")
            planes.append(result.normal)
            names += ["N.x", "N.y", "N.z"]
        pixels = np.concatenate(planes, axis=-1, dtype=np.float32)
        del planes
    else:   # with alpha written, unassociated (the surface's colour); without, the colour as rendered
        pixels = _pixels8(result, kind, straight=kind == "rgba8" and (channels is None or "A" in channels))
        names = ["R", "G", "B", "A"][: pixels.shape[-1]]
    if channels is not None:
        missing = [c for c in channels if c not in names]
        if missing:
            raise ValueError(f"{path}: a {ext} file has no channel {', '.join(missing)} (it has {' '.join(names)})")
        keep = [k for k, c in enumerate(names) if c in channels]
        pixels, names = np.ascontiguousarray(pixels[..., keep]), [names[k] for k in keep]

    height, width, nchannels = pixels.shape
    spec = oiio.ImageSpec(width, height, nchannels, oiio.FLOAT if kind == "float" else oiio.UINT8)
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = names.index("A")
    if "Z" in names:
        spec.z_channel = names.index("Z")
    _metadata(spec, result, kind)
    if kind == "float":
        spec.attribute("compression", "zip")
        spec.attribute("oiio:ColorSpace", "lin_rec709")
    else:
        spec.attribute("oiio:ColorSpace", "sRGB")
        if "A" in names:
            spec.attribute("oiio:UnassociatedAlpha", 1)   # the colour is _pixels8's: OpenImageIO must not divide it
        if ext == ".png":
            spec.attribute("png:filter", 16)   # PNG_FILTER_SUB: as small as libpng's adaptive choice here, 1.5x faster
    fmt = _OIIO_FORMAT[ext]

    def encode(target):
        out = oiio.ImageOutput.create(fmt)
        ok = out is not None and out.open(target, spec)
        try:
            ok = ok and out.write_image(pixels)
        finally:
            ok = out is not None and out.close() and ok
        if not ok:
            error = (out.geterror() if out is not None else "") or oiio.geterror() or "OpenImageIO failed"
            raise WriteError(f"{path}: cannot write: {error}")
        got = oiio.ImageInput.open(target)
        if got is None:
            raise WriteError(f"{path}: the written {fmt} file does not read back: {oiio.geterror()}")
        s = got.spec()
        got.close()
        if (s.width, s.height, s.nchannels) != (width, height, nchannels):
            raise WriteError(f"{path}: the written {fmt} file reads back as {s.width}x{s.height} with "
                             f"{s.nchannels} channels, not {width}x{height} with {nchannels}")

    write_atomic(path, encode=encode)


def write_output(path, result, channels=None, ours_from_rib=None, aovs=None):
    """One output of a render: an image (write_image; channels as a RIB Display's mode), or where
    channels is "shadow" the frame's depth as a shadow map in the RIB's world, ours_from_rib the
    frame's matrix from RIB world to ours (host/shadow.py)."""
    if channels == "shadow":
        from .shadow import ShadowMap, write_map
        m = result.view.raster_from_world @ ours_from_rib
        m[:2] /= result.stats.samples   # from the sample raster to the pixels'
        write_map(path, ShadowMap(z=result.z, raster_from_world=m))
    else:
        write_image(path, result, aovs=aovs, channels=channels)


def write_atomic(path, data=None, encode=None):
    """Put a whole new file at `path`, or leave what is there: `data` (bytes), or `encode(target)`,
    which writes the file at the path it is given (into memory where the OS allows: a memfd). It
    goes to PATH.PID-N.partial in the same folder, is flushed to the disk, given the old file's
    permissions and renamed over `path`. Raises WriteError with the reason; the temporary file is
    removed on every error and interrupt (a SIGKILL can leave it, under that name). A
    KeyboardInterrupt once the new file is in place has `written` = path."""
    path = os.fspath(path)
    target = os.path.realpath(path)           # through a symbolic link, to the file it names
    tmp = None
    try:
        tmp, fd = _create_partial(target)
        with os.fdopen(fd, "wb") as out:
            if data is not None:
                out.write(data)
            else:
                memfd = _memfd()
                if memfd is None:             # no memory file here: encoded straight into tmp
                    encode(tmp)
                else:
                    try:
                        encode(f"/proc/self/fd/{memfd}")
                        _copy(memfd, out.fileno())
                    finally:
                        os.close(memfd)
            out.flush()
            os.fsync(out.fileno())
        try:
            os.chmod(tmp, os.stat(target).st_mode & 0o7777)
        except FileNotFoundError:
            pass
        _replace(tmp, target)
        tmp = None
        try:
            dirfd = os.open(os.path.dirname(target), os.O_RDONLY)
            try:
                os.fsync(dirfd)               # the rename itself, on the disk
            finally:
                os.close(dirfd)
        except OSError:
            pass                              # a file system that cannot sync a folder
    except WriteError:
        raise
    except OSError as e:
        raise WriteError(f"{path}: cannot write: {e.strerror or e}") from None
    except KeyboardInterrupt as e:
        if tmp is None or getattr(e, "written", None):   # after the rename: the new file is in place
            e.written = path
        raise
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _memfd():
    if not hasattr(os, "memfd_create") or not os.path.isdir("/proc/self/fd"):
        return None
    try:
        return os.memfd_create("patchcl-output", getattr(os, "MFD_CLOEXEC", 0))
    except OSError:
        return None


def _create_partial(target):
    """A new, empty PATH.PID-N.partial beside the target: (its path, an open descriptor)."""
    while True:
        tmp = f"{target}.{os.getpid()}-{next(_serial)}{PARTIAL_SUFFIX}"
        try:
            return tmp, os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:
            continue


def _write_all(fd, data):
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _copy(src, dst):
    size = os.fstat(src).st_size
    offset = 0
    while offset < size:
        try:
            sent = os.sendfile(dst, src, offset, min(size - offset, 2**30))
        except OSError as e:
            if e.errno not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
                raise
            break                             # a file system sendfile cannot write to: plain writes
        if sent == 0:
            raise OSError(0, "the copy stopped short")
        offset += sent
    while offset < size:
        chunk = os.pread(src, min(size - offset, 2**24), offset)
        if not chunk:
            raise OSError(0, "the copy stopped short")
        _write_all(dst, chunk)
        offset += len(chunk)


def _replace(tmp, target):
    """os.replace with SIGINT and SIGTERM deferred, so that an interrupt is known to have come
    either before the new file was in place or after: one that comes during the rename is passed
    to its handler afterwards, and the KeyboardInterrupt it raises gets `written` = the target.
    (Signals reach Python's handlers in the main thread only, so only there is anything deferred.)"""
    caught, previous, done = [], {}, False
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda n, frame: caught.append(n))
    try:
        os.replace(tmp, target)
        done = True
    except OSError as e:
        raise WriteError(f"{target}: cannot replace: {e.strerror or e}") from None
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in caught:
            handler = previous[signum]
            if callable(handler):
                try:
                    handler(signum, None)
                except KeyboardInterrupt as e:
                    if done:
                        e.written = target
                    raise
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


def metadata(result):
    """The render's metadata as a dict (in every file's ImageDescription, as JSON)."""
    stats, view = result.stats, result.view
    return {"device": stats.device,
            "scene": os.path.abspath(result.scene_path) if result.scene_path else None,
            "focal_px": float(view.focal_px), "near": float(view.near),
            "camera_from_world": [[float(x) for x in row] for row in view.camera_from_world]}


def _metadata(spec, result, kind):
    from . import __version__
    meta = metadata(result)
    spec.attribute("Software", f"patchcl {__version__}")
    spec.attribute("DateTime", "")   # else OpenEXR's capDate, the second it was written: a file per render
    spec.attribute("ImageDescription", json.dumps({"patchcl": meta}, separators=(",", ":")))
    spec.attribute("patchcl:device", meta["device"])
    if meta["scene"]:
        spec.attribute("patchcl:scene", meta["scene"])
    spec.attribute("patchcl:focal_px", meta["focal_px"])
    spec.attribute("patchcl:near", meta["near"])
    if kind == "float":
        # OpenEXR's matrices act on row vectors: the transpose of our column-vector matrix.
        spec.attribute("worldToCamera", oiio.TypeDesc("matrix"),
                       tuple(float(x) for x in result.view.camera_from_world.T.reshape(-1)))
