/* Subpatches (thesis chapter 2), shared by classify (bound_split.cl) and the leaf writes
   (write_leaves.cl): a subpatch's raster-homogeneous control points from its patch's (SUBDIVISION:
   restriction matrices, or halvings along its path), the samples a leaf's bound holds, and the
   least depth any of its points can have. Pure functions, no globals.

   Compile-time constants: SUBDIVISION (bound_split.cl's head). */
#ifndef PATCHCL_SUBPATCH_H
#define PATCHCL_SUBPATCH_H

/* Control points of the subpatch [u0, u0+1] 2^-lu x [v0, v0+1] 2^-lv, from the patch's own. */
inline void halve_path(float c[16], uint u0, uint lu, uint v0, uint lv)
{
#if SUBDIVISION == 2
    catmull_from_bezier(c, 1); catmull_from_bezier(c, 0);
#endif
    for (uint k = lu; k-- > 0u;)
#if SUBDIVISION == 2
        halve_catmull(c, 1, (u0 >> k) & 1u);
#else
        halve_casteljau(c, 1, (u0 >> k) & 1u);
#endif
    for (uint k = lv; k-- > 0u;)
#if SUBDIVISION == 2
        halve_catmull(c, 0, (v0 >> k) & 1u);
#else
        halve_casteljau(c, 0, (v0 >> k) & 1u);
#endif
#if SUBDIVISION == 2
    bezier_from_catmull(c, 1); bezier_from_catmull(c, 0);
#endif
}

/* The least and the greatest of 8 values, NaNs ignored (fmin, fmax), by halves: a chain of 3, not
   7 (classify's hot path, over the 16 points of a net). 16 values
   go in as two float8 halves: 512-bit vectors would slow the core's clock on some x86 CPUs. */
inline float min8(float8 a)
{
    float4 b = fmin(a.lo, a.hi);
    float2 c = fmin(b.lo, b.hi);
    return fmin(c.x, c.y);
}

inline float max8(float8 a)
{
    float4 b = fmax(a.lo, a.hi);
    float2 c = fmax(b.lo, b.hi);
    return fmax(c.x, c.y);
}

inline void subpatch(__global const clip_patch* patch, uint u0, uint lu, uint v0, uint lv,
                     float X[16], float Y[16], float W[16])
{
#if SUBDIVISION
    for (int k = 0; k < 16; ++k) { X[k] = patch->x[k]; Y[k] = patch->y[k]; W[k] = patch->w[k]; }
    halve_path(X, u0, lu, v0, lv);
    halve_path(Y, u0, lu, v0, lv);
    halve_path(W, u0, lu, v0, lv);
    return;
#endif
    mat4 Su = restriction_rows(ldexp((float)u0, -(int)lu), ldexp((float)(u0 + 1u), -(int)lu));
    mat4 SvT = transposed(restriction_rows(ldexp((float)v0, -(int)lv), ldexp((float)(v0 + 1u), -(int)lv)));
    restrict_component(patch->x, Su, SvT, X);
    restrict_component(patch->y, Su, SvT, Y);
    restrict_component(patch->w, Su, SvT, W);
}

/* The samples a leaf's bound holds: columns [i0, i0 + ni), rows [j0, j0 + nj); folds: REFINE, the
   leaf (at most one sample wide) has a fold, so a sample may have two surface points in it; k2:
   REFINE, the leaf's net_scale. */
typedef struct { int i0, j0, ni, nj, folds; float k2; } sample_box;

/* No point of a leaf lies nearer than its control points' least depth, less rounding and the
   EDGE_TOL overhang (the W net's slope is at most 3 (wmax - wmin)); 0 where the leaf reaches behind
   the eye. Written samples have at least this depth, with refinement or without (the centre's). */
inline float leaf_nearest(const float W[16])
{
    float8 W0 = vload8(0, W), W1 = vload8(1, W);
    float wlo = min8(fmin(W0, W1)), whi = max8(fmax(W0, W1));
    return fmax(wlo - 1e-4f * (whi - wlo) - 1e-6f * fabs(wlo), 0.0f);
}
#endif
