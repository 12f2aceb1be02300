/* Catmull's subdivision step (thesis chapters 2-4), one pass over a chunk of the worklist:
   bound each subpatch, then cull it, make it a leaf that writes its sample into the z-buffer, or
   split it in two and append the halves to the pool.

   Compile-time constants (host/device.py: kernel_defines):
     MAX_LEVEL       uint  most halvings of the parameter range in u and in v (u0, v0 fit 32 bits)
     MAX_EYE_SPLITS  uint  most splits of a subpatch that straddles the near plane before it is
                           discarded (counted)
     STALL_LEVEL     uint  from this level (lu + lv) on, a subpatch about to split is checked
                           against the rectangle two levels up: a bound that no longer shrinks has
                           reached float32 rounding and the subpatch is discarded (counted)
     ZBUF_ATOMIC64   0|1   see zbuffer.h

   The bound: with every control point in front of the near plane (w > near) the patch lies in the
   convex hull of its projected control points, so their box holds the subpatch's screen image.
   A subpatch straddling the near plane is bounded by the part of its hull in front of the plane.
   Samples sit at (i + 0.5, j + 0.5) in sample units; a box that holds one sample point makes a leaf. */
#include "records.h"
#include "bezier.h"
#include "zbuffer.h"

/* Screen extent along u and along v: the longest row of the projected control net in each direction. */
inline int split_along_u(const float x[16], const float y[16])
{
    float eu = 0.0f, ev = 0.0f;
    for (int a = 0; a < 4; ++a) {
        float su = 0.0f, sv = 0.0f;
        for (int b = 0; b < 3; ++b) {
            su += fabs(x[4 * (b + 1) + a] - x[4 * b + a]) + fabs(y[4 * (b + 1) + a] - y[4 * b + a]);
            sv += fabs(x[4 * a + b + 1] - x[4 * a + b]) + fabs(y[4 * a + b + 1] - y[4 * a + b]);
        }
        eu = fmax(eu, su);
        ev = fmax(ev, sv);
    }
    return eu >= ev;
}

/* The sample columns (or rows) in [lo, hi] clipped to [0, n): first index and count. */
inline int samples_in(float lo, float hi, uint n, int* first)
{
    float a = ceil(fmax(lo - 0.5f, -1.0f));
    float b = floor(fmin(hi - 0.5f, (float)n));
    int i0 = max((int)a, 0), i1 = min((int)b, (int)n - 1);
    *first = i0;
    return max(i1 - i0 + 1, 0);
}

/* Control points of the subpatch [u0, u0+1] 2^-lu x [v0, v0+1] 2^-lv, from the patch's own. */
inline void subpatch(__global const clip_patch* patch, uint u0, uint lu, uint v0, uint lv,
                     float X[16], float Y[16], float W[16])
{
    float Su[16], Sv[16];
    restriction_matrix(ldexp((float)u0, -(int)lu), ldexp((float)(u0 + 1u), -(int)lu), Su);
    restriction_matrix(ldexp((float)v0, -(int)lv), ldexp((float)(v0 + 1u), -(int)lv), Sv);
    restrict_component(patch->x, Su, Sv, X);
    restrict_component(patch->y, Su, Sv, Y);
    restrict_component(patch->w, Su, Sv, W);
}

/* The larger side of the projected box of a subpatch; infinite where it reaches behind the near plane. */
inline float box_size(__global const clip_patch* patch, uint u0, uint lu, uint v0, uint lv, float near)
{
    float X[16], Y[16], W[16];
    subpatch(patch, u0, lu, v0, lv, X, Y, W);
    float xmin = INFINITY, xmax = -INFINITY, ymin = INFINITY, ymax = -INFINITY;
    for (int k = 0; k < 16; ++k) {
        if (!(W[k] > near)) return INFINITY;
        float x = X[k] / W[k], y = Y[k] / W[k];
        xmin = fmin(xmin, x); xmax = fmax(xmax, x);
        ymin = fmin(ymin, y); ymax = fmax(ymax, y);
    }
    return fmax(xmax - xmin, ymax - ymin);
}

/* The rectangle two halvings up (one in each direction, or two in the only split one) holds this
   one and four times its parameter area: a bound that still shrinks is at most about half its
   size. One above 0.9 of it has reached float32 rounding. */
inline int bound_stalled(__global const clip_patch* patch, work_item it, uint lu, uint lv, float size,
                         float near)
{
    uint du = lv == 0u ? 2u : min(lu, 1u), dv = 2u - du;
    float up = box_size(patch, it.u0 >> du, lu - du, it.v0 >> dv, lv - dv, near);
    return !(size <= 0.9f * up);
}

inline int classify(__global const clip_patch* patch, work_item it, uint ws, uint hs, float near,
                    leaf_slot* slot, int* along_u)
{
    uint lu = LEVEL_U(it.levels), lv = LEVEL_V(it.levels);
    float X[16], Y[16], W[16];
    subpatch(patch, it.u0, lu, it.v0, lv, X, Y, W);

    float wmin = W[0], wmax = W[0];
    for (int k = 1; k < 16; ++k) { wmin = fmin(wmin, W[k]); wmax = fmax(wmax, W[k]); }
    if (!(wmax > near))
        return CLS_BEHIND;
    int straddles = !(wmin > near);
    float x[16], y[16];
    float xmin = INFINITY, xmax = -INFINITY, ymin = INFINITY, ymax = -INFINITY;
    if (straddles) {
        /* Straddles the near plane (chapter 4's eye split): bound only the part in front of it,
           the convex hull cut by W = near, whose corners are the control points in front and the
           crossings of the near plane by the segments between points on either side. */
        for (int k = 0; k < 16; ++k) {
            if (!(W[k] > near)) continue;
            xmin = fmin(xmin, X[k] / W[k]); xmax = fmax(xmax, X[k] / W[k]);
            ymin = fmin(ymin, Y[k] / W[k]); ymax = fmax(ymax, Y[k] / W[k]);
            for (int l = 0; l < 16; ++l) {
                if (W[l] > near) continue;
                float t = (W[k] - near) / (W[k] - W[l]);
                float xc = (X[k] + t * (X[l] - X[k])) / near, yc = (Y[k] + t * (Y[l] - Y[k])) / near;
                xmin = fmin(xmin, xc); xmax = fmax(xmax, xc);
                ymin = fmin(ymin, yc); ymax = fmax(ymax, yc);
            }
        }
    } else {
        for (int k = 0; k < 16; ++k) {
            x[k] = X[k] / W[k];
            y[k] = Y[k] / W[k];
            xmin = fmin(xmin, x[k]); xmax = fmax(xmax, x[k]);
            ymin = fmin(ymin, y[k]); ymax = fmax(ymax, y[k]);
        }
    }
    if (xmax < 0.0f || ymax < 0.0f || xmin > (float)ws || ymin > (float)hs)
        return CLS_OFFSCREEN;
    int i0, j0;
    int ni = samples_in(xmin, xmax, ws, &i0);
    int nj = samples_in(ymin, ymax, hs, &j0);
    if (ni == 0 || nj == 0)
        return CLS_EMPTY;
    if (ni == 1 && nj == 1) {
        /* A leaf; one straddling the near plane writes a depth kept in front of it. */
        slot->sample = (uint)j0 * ws + (uint)i0;
        slot->depth_bits = as_uint(fmax(centre_value(W), nextafter(near, INFINITY)));
        return CLS_LEAF;
    }
    if (straddles) {
        /* Its visible part holds several samples: split, alternately in u and v. */
        *along_u = lu <= lv ? lu < MAX_LEVEL : lv >= MAX_LEVEL;
        if (EYE_SPLITS(it.levels) >= MAX_EYE_SPLITS || (lu >= MAX_LEVEL && lv >= MAX_LEVEL))
            return CLS_EYE_DISCARD;
        return CLS_EYE_SPLIT;
    }
    if (lu + lv >= STALL_LEVEL && bound_stalled(patch, it, lu, lv, fmax(xmax - xmin, ymax - ymin), near))
        return CLS_PRECISION;
    int u = split_along_u(x, y);
    if (u ? lu >= MAX_LEVEL : lv >= MAX_LEVEL)
        u = !u;
    if (u ? lu >= MAX_LEVEL : lv >= MAX_LEVEL)
        return CLS_DEPTH_LIMIT;
    *along_u = u;
    return CLS_SPLIT;
}

__kernel void bound_split(
    __global const clip_patch* patches,  /* in: every patch, raster-homogeneous */
    __global work_item* pool,            /* in: items [first, first + count); out: children at *top */
    uint first, uint count,
    __global uint* top,                  /* in/out: first free pool index (children are appended) */
    uint capacity,                       /* pool size in items */
    __global leaf_slot* slots,           /* out: slots[i] = what item first + i wrote */
    __global ulong* zbuf,                /* in/out: the z-buffer, ws * hs keys */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    float near)
{
    __local uint lstats[NSTATS];
    __local uint lchildren, lbase;
    uint lid = get_local_id(0), i = get_global_id(0);
    if (lid == 0) {
        for (int k = 0; k < NSTATS; ++k) lstats[k] = 0u;
        lchildren = 0u;
    }
    barrier(CLK_LOCAL_MEM_FENCE);

    work_item it;
    int cls = -1, along_u = 1;
    uint my = 0u;
    if (i < count) {
        it = pool[first + i];
        leaf_slot slot = {NO_SAMPLE, 0u};
        cls = classify(patches + it.patch, it, ws, hs, near, &slot, &along_u);
        if (cls == CLS_LEAF)
            zbuffer_write(zbuf, slot.sample, slot.depth_bits, item_hash(it.patch, it.u0, it.v0, it.levels));
        slots[i] = slot;
        atomic_inc(&lstats[cls]);
        if (cls == CLS_SPLIT || cls == CLS_EYE_SPLIT)
            my = atomic_add(&lchildren, 2u);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        lbase = lchildren ? atomic_add(top, lchildren) : 0u;
        if (lbase + lchildren > capacity) {
            lstats[CLS_OVERFLOW] += lchildren;
            lbase = capacity;  /* marks: write nothing */
        }
        for (int k = 0; k < NSTATS; ++k)
            if (lstats[k]) atomic_add(stats + k, lstats[k]);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if ((cls == CLS_SPLIT || cls == CLS_EYE_SPLIT) && lbase < capacity) {
        work_item a = it, b = it;
        uint step = cls == CLS_EYE_SPLIT ? (1u << 16) : 0u;
        if (along_u) {
            a.u0 = 2u * it.u0; b.u0 = a.u0 + 1u;
            a.levels = b.levels = it.levels + 1u + step;
        } else {
            a.v0 = 2u * it.v0; b.v0 = a.v0 + 1u;
            a.levels = b.levels = it.levels + (1u << 8) + step;
        }
        pool[lbase + my] = a;
        pool[lbase + my + 1u] = b;
    }
}
