"""The float64 mathematics the host shares with the kernels, for the references (reference.py,
truth.py, metrics.py) and the defines: the cubic Bernstein basis (kernels/bezier.h) and the
constants the kernels are built with (device.kernel_defines passes them as -D). Imports numpy
only, no pyopencl.
"""
import numpy as np

# From this subdivision level on, bound_split.cl checks that bounds still shrink (see there); the
# teapot at 4096x4096 needs 23 levels, so normal scenes never pay for the check.
STALL_LEVEL = 24

# The leaf list is sorted by screen tiles of this side (kernels/bound_split.cl: leaf_key); write_tiles
# needs a leaf's box, at most options.MAX_LEAF_SIZE + 1 = 17 samples a side, to fit in one.
SORT_TILE = 32

# With refine on, a sample is a hit where Newton's residual is at most this many samples.
REFINE_TOL = 1e-3

# The leaf test (kernels/bound_split.cl) and Newton (refine.h, write_leaves.cl), documented at their use.
FOLD_FLAT = 1e-5          # net_folds: a net triangle this flat (of its edges' product) has no side
PINCH = 1.0 / 64          # net_pinched: a boundary curve this short against the bound is pinched
EDGE_TOL = 1e-5           # a root this far (of the leaf) outside its rectangle is still its own
REFINE_ITERATIONS = 12    # refine8: most Newton steps
# write_leaf: the 8 starts (s, t) of Newton for a sample of a folding leaf (lane 0 keeps the linear start)
FOLD_STARTS = ((0.0, 0.5, 0.1, 0.9, 0.1, 0.9, 0.5, 0.5), (0.0, 0.5, 0.1, 0.1, 0.9, 0.9, 0.1, 0.9))


def bernstein(t):
    """The cubic Bernstein basis at t (N,): (N, 4)."""
    s = 1.0 - t
    return np.stack([s**3, 3 * t * s * s, 3 * t * t * s, t**3], -1)


def bernstein_d(t):
    """Its derivative d/dt at t (N,): (N, 4)."""
    s = 1.0 - t
    return np.stack([-3 * s * s, 3 * s * (s - 2 * t), 3 * t * (2 * s - t), 3 * t * t], -1)


def bernstein2(t):
    """The quadratic Bernstein basis at t (N,): (N, 3), for the difference nets' derivatives."""
    s = 1.0 - t
    return np.stack([s * s, 2 * t * s, t * t], -1)
