"""Shared fixtures: small scenes built in code, and the project's own teapot."""
from pathlib import Path

import numpy as np
import pytest

import patchcl

ROOT = Path(__file__).resolve().parents[1]
TEAPOT = ROOT / "scenes" / "teapot.json"


def flat_patch(corners):
    """A bilinear (flat if the corners are coplanar) bicubic patch from its 4 corners
    c00, c30, c03, c33 (u along the first index): control points on the uniform 4x4 grid."""
    c00, c30, c03, c33 = (np.asarray(c, dtype=np.float64) for c in corners)
    s = np.linspace(0.0, 1.0, 4)
    u, v = s[:, None, None], s[None, :, None]
    return (1 - u) * (1 - v) * c00 + u * (1 - v) * c30 + (1 - u) * v * c03 + u * v * c33


def scene_dict(patches, width=64, height=64, eye=(0, 0, 0), look_at=(0, 0, -1), up=(0, 1, 0),
               fov_y=90.0, near=0.1, lights=None, material=None):
    return {
        "image": {"width": width, "height": height},
        "camera": {"eye": list(eye), "look_at": list(look_at), "up": list(up), "fov_y": fov_y, "near": near},
        "lights": lights if lights is not None else [{"type": "ambient", "intensity": 0.25},
                                                     {"type": "distant", "to_light": [0, 0, 1]}],
        "materials": {"m": material or {"color": [0.5, 0.6, 0.7], "ka": 1, "kd": 1, "ks": 0}},
        "objects": [{"patches": [np.asarray(p).tolist()], "material": "m"} for p in patches],
    }


def _ring(mask):
    """Pixels of `mask` or next to it (3x3 dilation)."""
    p = np.pad(mask, 1)
    out = np.zeros_like(mask)
    for dj in range(3):
        for di in range(3):
            out |= p[dj:dj + mask.shape[0], di:di + mask.shape[1]]
    return out


def boundary(mask):
    """Pixels with a 3x3 neighbour on the other side of `mask`'s edge: where the leaf test may
    decide either way (Catmull's silhouette dilation, boundary ties)."""
    return _ring(mask) & _ring(~mask)


def make_scene(patches, **kw):
    return patchcl.scene_from_dict(scene_dict(patches, **kw))


@pytest.fixture(scope="session")
def teapot():
    return patchcl.load_scene(TEAPOT)
