"""Host memory: what a render, its image file and --verify need, and what this process can have.

The need is estimated before anything large is allocated, from the image size, the options and the
device (on a device that shares the host's memory, PoCL, the device buffers are host memory too);
the estimate is an upper bound of the peak, per term below (tests/test_reliability.py checks it
against the measured peak). What the process can have is the least of the machine's available
memory, its memory cgroup's limit less what the cgroup uses (containers, batch schedulers) and the
address-space and data limits (ulimit -v, ulimit -d) less what the process has mapped.
"""
import functools
import os
import resource
import time

from .records import HIT_RECORD

MIB = 2**20
OUTPUT_BYTES = 20            # per pixel: colour (3 floats), alpha, depth
AREA_BYTES = 24              # per pixel with aa area: its run (colour sum and area), code and piece
AOV_BYTES = 12               # per pixel and AOV plane (3 floats)
UV_RESULT_BYTES = 48         # per pixel with aov uv: the (piece, u, v) -> (patch, u, v) conversion's arrays
PATCH_BYTES = 2048           # per scene patch: float64 pieces, their projections and device records
FIXED_BYTES = 64 * MIB       # kernels, small buffers, numpy temporaries
TRUTH_BYTES = 400            # per pixel for --verify: the float64 truth's arrays and the comparison's
# Bytes a pixel's channel keeps alive while an image is written (host/output.py): float32 twice (the
# channels, OpenImageIO's copy); 8-bit three times (the codes, made 64 rows at a time, OpenImageIO's
# copy and the encoded file held in memory before the disk).
WRITE_BYTES = {"float": 8, "rgba8": 3, "rgb8": 3}


class MemoryLimitError(ValueError):
    """A render needs more host memory than the process can have (the message says how much)."""


def tiled_samples(width, height, tile):
    """Samples in the z-buffer: the frame padded to whole tiles (kernels/zbuffer.h: ZBUF_INDEX)."""
    return -(-width // tile) * tile * (-(-height // tile) * tile)


def zbuffer_bytes(width, height, tile, owned):
    """The z-buffer's bytes: 8 a key, and where write_tiles owns the tiles (OWNED_TILES) their
    written mask behind them, a bit a sample (kernels/zbuffer.h: ZBUF_MASK)."""
    tiled = tiled_samples(width, height, tile)
    return 8 * tiled + (4 * (tiled // min(tile, 32)) if owned else 0)


def band_bytes(ws, rows, n_aovs, owned, tile, area=False):
    """(device bytes, the largest single buffer) of the sample buffers of a band of `rows` sample
    rows, ws wide: where write_tiles owns the tiles (OWNED_TILES) the z-buffer with its mask, else
    the keys and the hit records; then the outputs of every sample, and with Catmull's area
    averaging (area) each pixel's run (kernels/area.h)."""
    tiled = tiled_samples(ws, rows, tile)
    largest = zbuffer_bytes(ws, rows, tile, True) if owned else tiled * HIT_RECORD.itemsize
    total = (largest + (0 if owned else tiled * 8) + ws * rows * (OUTPUT_BYTES + AOV_BYTES * n_aovs)
             + (AREA_BYTES * ws * rows if area else 0))
    return total, max(largest, ws * rows * 12)


def frame_bytes(width, height, n_aovs, owned, tile, n=1, resolve=False, rows=None, area=False):
    """(device frame-buffer bytes, the largest single buffer) of a width x height image of n x n
    samples per pixel, rendered in bands of `rows` sample rows (None: one band): a band's sample
    buffers (band_bytes) and, where the samples are resolved into pixels (resolve), the pixels'
    outputs too."""
    total, largest = band_bytes(n * width, rows or n * height, n_aovs, owned, tile, area)
    return total + (width * height * (OUTPUT_BYTES + AOV_BYTES * n_aovs) if resolve else 0), largest


def render_bytes(width, height, n_patches, aovs, worklist_bytes, unified, owned, tile, samples=1, resolve=False,
                 rows=None, area=False):
    """Host bytes of one render: the returned arrays and their conversion; where the device shares
    the host's memory (unified), the frame buffers (of samples x samples per pixel, in bands of
    `rows` sample rows) and the worklist too."""
    n = width * height
    total = FIXED_BYTES + n_patches * PATCH_BYTES + n * (OUTPUT_BYTES + AOV_BYTES * len(aovs))
    if "uv" in aovs:
        total += n * UV_RESULT_BYTES
    if unified:
        device, _ = frame_bytes(width, height, len(aovs), owned, tile, samples, resolve, rows, area)
        total += device - n * (OUTPUT_BYTES + AOV_BYTES * len(aovs)) + worklist_bytes
    return total


def write_bytes(width, height, kind, n_aovs=0):
    """Host bytes of writing an image of this kind (output.FORMATS) on top of the render's arrays."""
    n = width * height
    channels = {"float": 5 + 3 * n_aovs, "rgba8": 4, "rgb8": 3}[kind]
    return n * (channels * WRITE_BYTES[kind] + (8 if kind == "float" and n_aovs else 0))


def _read(path):
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return None


def _field(text, name):
    """The number after `name` in a /proc or cgroup listing (kB as bytes), or None."""
    at = text.find(name) if text else -1
    if at < 0 or (at > 0 and text[at - 1] not in b"\n"):
        return None
    parts = text[at + len(name):].split(b"\n", 1)[0].replace(b":", b" ").split()
    if not parts or not parts[0].isdigit():
        return None
    return int(parts[0]) * (1024 if parts[1:2] == [b"kB"] else 1)


@functools.lru_cache(maxsize=None)
def _cgroup_folders():
    """((folder, limit file, usage file, inactive-page field), ...) of this process's memory cgroups,
    found once: v2 and v1, in the cgroup's own folder or at the mount's root, where a cgroup
    namespace puts it."""
    found = []
    for line in (_read("/proc/self/cgroup") or b"").decode("ascii", "replace").splitlines():
        _, controllers, path = line.split(":", 2)
        if controllers == "":
            names, roots = ("memory.max", "memory.current", b"inactive_file"), ("/sys/fs/cgroup", "/sys/fs/cgroup/unified")
        elif "memory" in controllers.split(","):
            names, roots = ("memory.limit_in_bytes", "memory.usage_in_bytes", b"total_inactive_file"), ("/sys/fs/cgroup/memory",)
        else:
            continue
        folder = next((f for f in [r + path.rstrip("/") for r in roots] + list(roots)
                       if os.path.isfile(os.path.join(f, names[0]))), None)
        if folder is not None:
            found.append((folder,) + names)
    return tuple(found)


def _cgroup_room():
    """(bytes the memory cgroups still allow, a description), or None where they set no limit."""
    rooms = []
    for folder, limit_file, usage_file, inactive_field in _cgroup_folders():
        limit = (_read(os.path.join(folder, limit_file)) or b"").strip()
        if not (limit.isdigit() and int(limit) < 2**60):
            continue                                 # 'max', or v1's 'unlimited' (2^63 - a page)
        usage = (_read(os.path.join(folder, usage_file)) or b"0").strip()
        inactive = _field(_read(os.path.join(folder, "memory.stat")), inactive_field) or 0
        used = max(0, int(usage or 0) - inactive)    # page cache the kernel can drop does not count
        rooms.append((int(limit) - used, f"the memory cgroup's limit ({folder}/{limit_file}: "
                                         f"{int(limit) / 2**30:.2f} GiB, {used / 2**30:.2f} GiB used)"))
    return min(rooms) if rooms else None


def available():
    """(bytes this process can still allocate, which limit that is)."""
    rooms = []
    avail = _field(_read("/proc/meminfo"), b"MemAvailable")
    if avail is not None:
        rooms.append((avail, f"the machine's available memory ({avail / 2**30:.2f} GiB)"))
    cg = _cgroup_room()
    if cg:
        rooms.append(cg)
    status = None
    for limit, field, what in ((resource.RLIMIT_AS, b"VmSize", "address-space limit (ulimit -v"),
                               (resource.RLIMIT_DATA, b"VmData", "data limit (ulimit -d")):
        soft, _ = resource.getrlimit(limit)
        if soft == resource.RLIM_INFINITY:
            continue
        status = status if status is not None else _read("/proc/self/status")
        used = _field(status, field) or 0
        rooms.append((soft - used, f"the process's {what}: {soft / 2**30:.2f} GiB, {used / 2**30:.2f} GiB mapped)"))
    return min(rooms) if rooms else (2**63, "no limit known")


RECHECK_SECONDS = 1.0
_passed = [0, -RECHECK_SECONDS]   # the last need that passed, and when


def check(needed, what):
    """Raise MemoryLimitError when `needed` bytes exceed what the process can have; `what` names
    the work (e.g. 'a 20000x20000 render to w.png'). A need no larger than the last one that passed,
    within RECHECK_SECONDS, is not checked again (a batch of frames reads /proc once a second, not
    every frame)."""
    now = time.monotonic()
    if needed <= _passed[0] and now - _passed[1] < RECHECK_SECONDS:
        return
    room, limit = available()
    _passed[:] = [needed, now] if needed <= room else _passed
    if needed > room:
        raise MemoryLimitError(f"{what} needs about {needed / 2**30:.2f} GiB of host memory; {limit} leaves "
                               f"{max(room, 0) / 2**30:.2f} GiB: render a smaller image or fewer outputs")
