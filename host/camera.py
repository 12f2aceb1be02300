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


def _unit(v):
    v = v / np.abs(v).max()  # scaled first, so that tiny or huge vectors normalise too
    return v / np.linalg.norm(v)


def camera_from_world(eye, look_at, up):
    """Rigid map with the camera at the origin looking down -Z, `up` projected to +Y."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = _unit(np.asarray(look_at, dtype=np.float64) - eye)
    right = _unit(np.cross(forward, _unit(np.asarray(up, dtype=np.float64))))
    true_up = np.cross(right, forward)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = right, true_up, -forward
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def raster_from_camera(width, height, fov_y_deg):
    f = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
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
