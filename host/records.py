"""Numpy mirrors of kernels/records.h (one definition each; host/device.py checks the layouts
against the compiled kernels before the first render)."""
import numpy as np

WORK_ITEM = np.dtype([("patch", "<u4"), ("u0", "<u4"), ("v0", "<u4"), ("levels", "<u4")])
CLIP_PATCH = np.dtype([("x", "<f4", 16), ("y", "<f4", 16), ("w", "<f4", 16)])
WORLD_PATCH = np.dtype([("x", "<f4", 16), ("y", "<f4", 16), ("z", "<f4", 16)])
LEAF_SLOT = np.dtype([("sample", "<u4"), ("depth_bits", "<u4"), ("s", "<f4"), ("t", "<f4"),
                      ("normal", "<f4", 3), ("pad", "<u4")])
LEAF_RECORD = np.dtype([("item", WORK_ITEM), ("i0", "<i4"), ("j0", "<i4"), ("ni", "<i4"), ("nj", "<i4"),
                        ("folds", "<i4"), ("k2", "<f4")])
HIT_RECORD = np.dtype([("patch", "<u4"), ("u", "<f4"), ("v", "<f4"), ("levels", "<u4"),
                       ("normal", "<f4", 3), ("pad", "<u4")])
MATERIAL = np.dtype([("color", "<f4", 3), ("ka", "<f4"), ("kd", "<f4"), ("ks", "<f4"),
                     ("specular_color", "<f4", 3), ("exponent", "<f4")])

NO_SAMPLE = 0xFFFFFFFF
ZBUF_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)

# Subpatch classes, in the order of CLS_* in records.h: one statistics counter each.
STAT_NAMES = ("leaves", "empty", "offscreen", "behind_eye", "splits", "eye_splits",
              "eye_discards", "depth_limit", "precision_limit", "overflow")
# Then the counters after them in the statistics buffer (STAT_* in records.h).
EXTRA_STATS = ("samples_written", "samples_rejected", "samples_occluded", "samples_covered", "max_error_bits")

# What layout_check (kernels/layout.cl) reports, computed from the dtypes above.
def expected_layout():
    return [WORK_ITEM.itemsize, WORK_ITEM.fields["u0"][1], WORK_ITEM.fields["levels"][1],
            CLIP_PATCH.itemsize, CLIP_PATCH.fields["y"][1], CLIP_PATCH.fields["w"][1],
            WORLD_PATCH.itemsize, WORLD_PATCH.fields["y"][1], WORLD_PATCH.fields["z"][1],
            LEAF_SLOT.itemsize, LEAF_SLOT.fields["depth_bits"][1], LEAF_SLOT.fields["t"][1],
            LEAF_SLOT.fields["normal"][1],
            LEAF_RECORD.itemsize, LEAF_RECORD.fields["i0"][1], LEAF_RECORD.fields["k2"][1],
            HIT_RECORD.itemsize, HIT_RECORD.fields["u"][1], HIT_RECORD.fields["levels"][1],
            HIT_RECORD.fields["normal"][1],
            MATERIAL.itemsize, MATERIAL.fields["ka"][1], MATERIAL.fields["specular_color"][1],
            MATERIAL.fields["exponent"][1]]


def levels_of(levels):
    """(lu, lv, eye_splits) of packed `levels` values (numpy arrays or ints)."""
    return levels & 0xFF, (levels >> 8) & 0xFF, (levels >> 16) & 0xFF


def _fmix32(h):
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x85EBCA6B)
    h = h ^ (h >> np.uint32(13))
    h = h * np.uint32(0xC2B2AE35)
    return h ^ (h >> np.uint32(16))


def item_hash(patch, u0, v0, levels):
    """The z-buffer payload of a subpatch (kernels/zbuffer.h: item_hash), on uint32 arrays."""
    u32 = lambda a: np.asarray(a, dtype=np.uint32)
    with np.errstate(over="ignore"):
        h = _fmix32(u32(levels) ^ np.uint32(0x9E3779B9))
        h = _fmix32(h ^ (u32(v0) * np.uint32(0x85EBCA77)))
        h = _fmix32(h ^ (u32(u0) * np.uint32(0xC2B2AE3D)))
        return _fmix32(h ^ (u32(patch) * np.uint32(0x27D4EB2F)))


# The first launch starts from patches split uniformly on the device into 4^L subpatches each, as
# many levels L (at most MAX_ROOT_LEVEL) as keep the roots within ROOT_ITEMS and one per
# ROOT_SAMPLES samples: the first levels of a small scene then cost one launch and one host round
# trip instead of one each.
ROOT_ITEMS = 2048
ROOT_SAMPLES = 64
MAX_ROOT_LEVEL = 3


def root_level(n_patches, max_level, samples):
    """L: each patch starts as its 2^L x 2^L subpatches."""
    most = min(ROOT_ITEMS, samples // ROOT_SAMPLES)
    level = 0
    while level < min(MAX_ROOT_LEVEL, max_level) and n_patches * 4 ** (level + 1) <= most:
        level += 1
    return level


def root_items(n_patches, level):
    """The roots: (patch, u0, v0, levels) of each patch's 2^L x 2^L subpatches, patch by patch."""
    side = 2**level
    roots = np.zeros(n_patches * side * side, dtype=WORK_ITEM)
    roots["patch"] = np.repeat(np.arange(n_patches, dtype=np.uint32), side * side)
    roots["u0"] = np.tile(np.repeat(np.arange(side, dtype=np.uint32), side), n_patches)
    roots["v0"] = np.tile(np.arange(side, dtype=np.uint32), side * n_patches)
    roots["levels"] = level | (level << 8)
    return roots
