"""Patches to the device's two forms, in float64 until the last step.

- clip: raster-homogeneous (X, Y, W) in sample units (host/camera.py), what subdivision bounds.
- world: world axes with the eye at the origin, what shading evaluates; camera-relative so that a
  scene far from the origin keeps float32 precision where it is seen.
Bezier patches only for now; other bases convert to Bezier control points before this step.
"""
import numpy as np

from .records import CLIP_PATCH, WORLD_PATCH


def to_clip(patches, view, samples_per_axis=1):
    """(P, 4, 4, 3) world control points -> (P,) CLIP_PATCH records."""
    rel = np.asarray(patches, dtype=np.float64).reshape(-1, 16, 3) - view.eye
    rotation = view.camera_from_world[:3, :3]
    cam = rel @ rotation.T                      # the eye is already at the origin
    xyw = cam @ view.raster_from_camera[:, :3].T  # (P, 16, 3): X, Y, W
    xyw[..., :2] *= samples_per_axis
    out = np.zeros(len(rel), dtype=CLIP_PATCH)
    with np.errstate(over="ignore"):
        out["x"], out["y"], out["w"] = xyw[..., 0], xyw[..., 1], xyw[..., 2]
    bad = ~(np.isfinite(out["x"]).all(1) & np.isfinite(out["y"]).all(1) & np.isfinite(out["w"]).all(1))
    if bad.any():
        raise ValueError(f"patch {int(np.flatnonzero(bad)[0])}: control points beyond float32 range "
                         f"after projection ({int(bad.sum())} such patches)")
    return out


def to_world(patches, view):
    """(P, 4, 4, 3) world control points -> (P,) WORLD_PATCH records relative to the eye."""
    rel = np.asarray(patches, dtype=np.float64).reshape(-1, 16, 3) - view.eye
    out = np.zeros(len(rel), dtype=WORLD_PATCH)
    out["x"], out["y"], out["z"] = rel[..., 0], rel[..., 1], rel[..., 2]
    return out
