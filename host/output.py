"""Images out through OpenImageIO, written so that nothing is lost on a bad disk or a kill.

- .exr: float, linear. Channels R G B A Z, then patch u v (aov 'uv') and N.x N.y N.z (aov 'normal'):
  the order in which OpenImageIO reads them back (OpenEXR stores channels sorted by name and
  OpenImageIO lists unlayered channels before layers).
- .png .tif .tiff: 8-bit sRGB-encoded RGBA. .jpg .jpeg: 8-bit sRGB-encoded RGB.
Metadata, in every format: Software, and ImageDescription holding a JSON object (render_ms, device,
scene, focal_px, near, camera_from_world); EXR also has them as typed attributes (patchcl:*) and
worldToCamera (OpenEXR's row-vector convention). PNG, TIFF and JPEG drop typed attributes.

Every file is encoded into memory first (a memfd on Linux: a full disk cannot truncate it, and
libjpeg, which ends the process on a failed write, never writes to the disk), checked by reopening
it, copied to a temporary file beside the target (NAME.PID-N.partial), flushed to the disk and
renamed over the target: the target holds either its old contents or the whole new image.
"""
import errno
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
    else:
        planes = [_srgb8(result.color)]
        if kind == "rgba8":
            planes.append(result.alpha[..., None])
        pixels = np.concatenate(planes, axis=-1, dtype=np.float32)
        names = ["R", "G", "B", "A"][: pixels.shape[-1]]
    del planes
    if channels is not None:
        missing = [c for c in channels if c not in names]
        if missing:
            raise ValueError(f"{path}: a {ext} file has no channel {', '.join(missing)} (it has {' '.join(names)})")
        keep = [k for k, c in enumerate(names) if c in channels]
        pixels, names = np.ascontiguousarray(pixels[..., keep]), [names[k] for k in keep]

    buf = oiio.ImageBuf(pixels)
    del pixels
    spec = buf.specmod()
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
        buf.set_write_format(oiio.UINT8)
    fmt = _OIIO_FORMAT[ext]

    def encode(target):
        if not buf.write(target, fileformat=fmt):
            raise WriteError(f"{path}: cannot write: {buf.geterror() or oiio.geterror() or 'OpenImageIO failed'}")
        got = oiio.ImageInput.open(target)
        if got is None:
            raise WriteError(f"{path}: the written {fmt} file does not read back: {oiio.geterror()}")
        s = got.spec()
        got.close()
        if (s.width, s.height, s.nchannels) != (buf.spec().width, buf.spec().height, len(names)):
            raise WriteError(f"{path}: the written {fmt} file reads back as {s.width}x{s.height} with "
                             f"{s.nchannels} channels, not {buf.spec().width}x{buf.spec().height} with {len(names)}")

    write_atomic(path, encode=encode)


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
    return {"render_ms": float(stats.total_ms), "device": stats.device,
            "scene": str(result.scene_path) if result.scene_path else None,
            "focal_px": float(view.focal_px), "near": float(view.near),
            "camera_from_world": [[float(x) for x in row] for row in view.camera_from_world]}


def _metadata(spec, result, kind):
    from . import __version__
    meta = metadata(result)
    spec.attribute("Software", f"patchcl {__version__}")
    spec.attribute("ImageDescription", json.dumps({"patchcl": meta}, separators=(",", ":")))
    spec.attribute("patchcl:render_ms", meta["render_ms"])
    spec.attribute("patchcl:device", meta["device"])
    if meta["scene"]:
        spec.attribute("patchcl:scene", meta["scene"])
    spec.attribute("patchcl:focal_px", meta["focal_px"])
    spec.attribute("patchcl:near", meta["near"])
    if kind == "float":
        # OpenEXR's matrices act on row vectors: the transpose of our column-vector matrix.
        spec.attribute("worldToCamera", oiio.TypeDesc("matrix"),
                       tuple(float(x) for x in result.view.camera_from_world.T.reshape(-1)))
