"""Reconstruction filters for many samples per pixel (thesis chapter 7), in float64: the filters,
the stratified samples' positions, and the resolve of samples into pixels in
NumPy (the twin of kernels/frame.cl: resolve). Imports numpy only, no pyopencl.

A pixel (i, j) covers [i, i + 1) x [j, j + 1); with n samples per axis, sample (I, J) sits at
((I + 0.5) / n, (J + 0.5) / n) in pixels on the grid (i + (a + 0.5) / n), or stratified at
((I + jx) / n, (J + jy) / n), jx, jy = sample_jitter(I, J, 0 | 1) in [0, 1); pixel (i, j)'s own
samples are I = n i .. n i + n - 1. A filter of radius r (half its width, in pixels) weights a
sample at offset d from the pixel's centre by f(dx) f(dy). The radii are pbrt-v3's defaults (box
0.5, triangle 2, gaussian 2 with alpha 2, mitchell 2 with B = C = 1/3, lanczos 4 with tau 3), and
catmull-rom is Mitchell's B = 0, C = 1/2 at radius 2 (RenderMan's width 4).
"""
import math

import numpy as np

FILTERS = ("box", "triangle", "gaussian", "mitchell", "catmull-rom", "lanczos")
DEFAULT_RADIUS = {"box": 0.5, "triangle": 2.0, "gaussian": 2.0, "mitchell": 2.0, "catmull-rom": 2.0, "lanczos": 4.0}
GAUSSIAN_ALPHA = 2.0
LANCZOS_TAU = 3.0


def _mitchell(x, b, c):
    x = np.abs(x)
    return np.where(x < 1, ((12 - 9 * b - 6 * c) * x**3 + (-18 + 12 * b + 6 * c) * x**2 + (6 - 2 * b)) / 6,
                    np.where(x < 2, ((-b - 6 * c) * x**3 + (6 * b + 30 * c) * x**2 + (-12 * b - 48 * c) * x
                                     + (8 * b + 24 * c)) / 6, 0.0))


def evaluate(name, radius, d):
    """The 1D filter `name` of `radius` pixels at offsets d (pixels, an array)."""
    d = np.asarray(d, dtype=np.float64)
    inside = np.abs(d) < radius
    if name == "box":
        inside = (d >= -radius) & (d < radius)   # half-open: radius 0.5 weighs exactly the own cells
        w = np.ones_like(d)
    elif name == "triangle":
        w = np.maximum(0.0, radius - np.abs(d))
    elif name == "gaussian":
        w = np.maximum(0.0, np.exp(-GAUSSIAN_ALPHA * d * d) - math.exp(-GAUSSIAN_ALPHA * radius * radius))
    elif name in ("mitchell", "catmull-rom"):
        b, c = (1 / 3, 1 / 3) if name == "mitchell" else (0.0, 0.5)
        w = _mitchell(2 * d / radius, b, c)
    elif name == "lanczos":
        w = np.sinc(d) * np.sinc(d / LANCZOS_TAU)   # pbrt's windowed sinc, cut off at the radius
    else:
        raise ValueError(f"filter: unknown {name!r} (known: {', '.join(FILTERS)})")
    return np.where(inside, w, 0.0)


def radius_of(name, width):
    """The radius in pixels: half of `width`, or the filter's default where width is None."""
    return DEFAULT_RADIUS[name] if width is None else 0.5 * float(width)


def sample_jitter(i, j, axis):
    """The position of sample (i, j) of the sample grid in its cell along axis 0 (x) or 1 (y), in
    [0, 1), for stratified sampling: kernels/shading.h's sample_jitter, in the same uint32
    arithmetic (float32 exact)."""
    u = lambda v: np.asarray(v, dtype=np.uint32)
    with np.errstate(over="ignore"):
        h = u(i) * np.uint32(0x9E3779B1) + u(j) * np.uint32(0x85EBCA77) + u(axis) * np.uint32(0xC2B2AE3D) \
            + np.uint32(0x27D4EB2F)
        h ^= h >> np.uint32(16)
        h *= np.uint32(0x85EBCA6B)
        h ^= h >> np.uint32(13)
        h *= np.uint32(0xC2B2AE35)
        h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float64) * 2.0**-24


def weights(name, radius, n):
    """(k0, w): the weights of the samples at offsets k = k0 .. k0 + len(w) - 1 from a pixel's first
    own sample (I = n i + k), the same for every pixel: f(((k + 0.5) / n) - 0.5), the filter at
    the samples' cell centres (stratified samples are weighed as if they sat there, so the filter
    stays separable: one table). Offsets whose weight is 0 at both ends are left out."""
    reach = int(math.ceil(radius * n)) + n
    k = np.arange(-reach, reach + n)
    w = evaluate(name, radius, (k + 0.5) / n - 0.5)
    nz = np.flatnonzero(w != 0.0)
    if not len(nz):
        raise ValueError(f"filter {name} of width {2 * radius:g} reaches no sample at {n} samples per axis: "
                         f"use a wider filter")
    return int(k[nz[0]]), w[nz[0]:nz[-1] + 1]


def resolve(samples, n, k0, w):
    """The filtered pixels of a sample image (H n, W n, C) float: each pixel the weighted mean of the
    samples its filter reaches inside the image, weights normalised per pixel (float64)."""
    sh, sw = samples.shape[:2]
    h, wd = sh // n, sw // n
    out = np.zeros((h, wd) + samples.shape[2:])
    norm = np.zeros((h, wd))
    s = samples.astype(np.float64)
    for ky, wy in enumerate(w):
        for kx, wx in enumerate(w):
            rows = n * np.arange(h) + k0 + ky
            cols = n * np.arange(wd) + k0 + kx
            ok = ((rows >= 0) & (rows < sh))[:, None] & ((cols >= 0) & (cols < sw))[None, :]
            vals = s[np.clip(rows, 0, sh - 1)][:, np.clip(cols, 0, sw - 1)]
            ww = wy * wx * ok
            out += (ww.reshape(ww.shape + (1,) * (s.ndim - 2))) * vals
            norm += ww
    return out / norm.reshape(norm.shape + (1,) * (s.ndim - 2))
