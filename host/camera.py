"""The view, in float64: matrices named by the direction they map (pbrt's habit).

Camera space is right-handed and looks down -Z with +Y up; raster space has x right and y down in
pixel units, so that pixel (i, j) samples at (i + 0.5, j + 0.5). Depth Z = -z_camera.
Raster-homogeneous coordinates (X, Y, W) = raster_from_camera @ (x, y, z, 1) give raster
(X / W, Y / W) and W = Z: a Bezier patch stays exact under this projective map, so the kernels
subdivide in (X, Y, W) and divide only to bound.
"""
from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class View:
    width: int
    height: int
    eye: np.ndarray                 # (3,) world position of the camera
    camera_from_world: np.ndarray   # (4, 4)
    raster_from_camera: np.ndarray  # (3, 4): (X, Y, W) from (x, y, z, 1) in camera space
    focal_px: float                 # f = (H / 2) / tan(fov_y / 2)
    near: float

    @property
    def raster_from_world(self):
        """(3, 4) map from world points (x, y, z, 1) to raster-homogeneous (X, Y, W)."""
        return self.raster_from_camera @ self.camera_from_world


# 3-vectors as Python floats: numpy calls on 3 elements are slow right after a render (cold caches).
def _unit(v):
    m = max(abs(c) for c in v)
    v = [c / m for c in v]  # scaled first, so that tiny or huge vectors normalise too
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return [c / n for c in v]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def camera_from_world(eye, look_at, up):
    """Rigid map with the camera at the origin looking down -Z, `up` projected to +Y."""
    eye = [float(c) for c in eye]
    forward = _unit([float(a) - e for a, e in zip(look_at, eye)])
    right = _unit(_cross(forward, _unit([float(c) for c in up])))
    true_up = _cross(right, forward)
    rows = (right, true_up, [-c for c in forward])
    return np.array([[*r, -(r[0] * eye[0] + r[1] * eye[1] + r[2] * eye[2])] for r in rows] + [[0.0, 0.0, 0.0, 1.0]])


def raster_from_camera(width, height, fov_y_deg):
    half = math.tan(math.radians(fov_y_deg) / 2.0)
    f = (height / 2.0) / half if half > 0.0 else math.inf   # a fov_y that underflows: render() refuses it
    m = np.array([[f, 0.0, -width / 2.0, 0.0],
                  [0.0, -f, -height / 2.0, 0.0],
                  [0.0, 0.0, -1.0, 0.0]])
    return m, f


def make_view(camera, width, height):
    """The View of a scene.Camera for an image of width x height pixels."""
    r, f = raster_from_camera(width, height, camera.fov_y)
    return View(width=width, height=height, eye=np.asarray(camera.eye, dtype=np.float64),
                camera_from_world=camera_from_world(camera.eye, camera.look_at, camera.up),
                raster_from_camera=r, focal_px=f, near=float(camera.near))
