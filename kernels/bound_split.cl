/* Catmull's subdivision step (thesis chapters 2-4). bound_split, one pass over a chunk of the
   worklist, three levels deep: bound each subpatch, then cull it, append it to the leaf list (a
   leaf), or split it in two and take the halves the same way, and theirs, appending the last
   halves to the pool.
   Then the leaf list is bucketed by screen tile, front to back in each (leaf_key, bucket_*), and
   each leaf writes its samples into the z-buffer, skipping those outside its net's slabs or
   already behind a nearer key:
   write_tiles (OWNED_TILES) a band of tiles along a row a work-item, write_leaves a leaf a
   work-item.

   Compile-time constants (host/device.py: kernel_defines):
     MAX_LEVEL       uint  most halvings of the parameter range in u and in v (u0, v0 fit 32 bits)
     MAX_EYE_SPLITS  uint  most splits of a subpatch that straddles the near plane before it is
                           discarded (counted)
     STALL_LEVEL     uint  from this level (lu + lv) on, a subpatch about to split is checked
                           against the rectangle two levels up: a bound that no longer shrinks has
                           reached float32 rounding and the subpatch is discarded (counted)
     LEAF_SIZE       float the leaf test: a bound at most this many samples wide is a leaf
     LEAF_CATMULL    0|1   so is a bound holding one sample (Catmull's test; on where LEAF_SIZE >= 1)
     LEAF_SAMPLES    uint  most samples one leaf writes (host/device.py: leaf_samples)
     REFINE          0|1   1: each sample of a leaf is solved for by Newton (refine8), giving
                           its exact depth and (u, v), and is written only where the surface
                           reaches it; 0: every sample in the bound gets the leaf's centre
     REFINE_TOL      float REFINE: a Newton residual at most this many samples is a hit
     REFINE_ITERATIONS, EDGE_TOL, FOLD_FLAT, PINCH, FOLD_STARTS_S, FOLD_STARTS_T
                           Newton's most steps, how far outside its leaf a root still counts, the
                           fold and pinch tests' thresholds and a folding leaf's 8 starts
                           (host/bezier.py, shared with host/reference.py)
     SUBDIVISION     0|1|2 how a subpatch's control points are derived from its patch's:
                           0 restriction matrices (blossoms), O(1) per subpatch (the default);
                           1 de Casteljau halvings along the rectangle's integer path, O(level);
                           2 Catmull's adds and shifts along the same path, O(level).
                           docs/numerical-stability.md gives the float32 error of each.
     OWNED_TILES     0|1   1: write_tiles, one work-item per band of screen tiles along a row and
                           no atomics (CPUs, where a few work-items per core keep the cores busy,
                           host/subdivide.py: tile_band); 0: write_leaves, one
                           work-item per leaf with atomic z-buffer writes, and commit (GPUs)
     SORT_TILE       uint  the side of the screen tiles the leaf list is sorted by (leaf_key); at
                           least a leaf box's side, MAX_LEAF_SIZE + 1 samples (host/device.py)
     ZBUF_ATOMIC64   0|1   see zbuffer.h
     N_DISTANT, N_POINT, HAS_SPECULAR, SPECULAR_POWER, SPECULAR_CUTOFF, TWO_SIDED, AOV_NORMAL, AOV_UV
                           see shading.h (OWNED_TILES: write_tiles shades the samples it wins)

   The bound: with every control point in front of the near plane (w > near) the patch lies in the
   convex hull of its projected control points, so their box holds the subpatch's screen image.
   A subpatch straddling the near plane is bounded by the part of its hull in front of the plane.
   Samples sit at (i + 0.5, j + 0.5) in sample units. */
#include "target.h"
#include "records.h"
#include "bezier.h"
#include "zbuffer.h"
#if OWNED_TILES && SORT_TILE % ZBUF_MASK_RUN
#error "OWNED_TILES: SORT_TILE must be below 32 or a multiple of it (zbuffer.h: ZBUF_MASK)"
#endif
/* Newton, the normals and (write_tiles) shading run on 8 samples at once, a lane each (SIMD even
   where the compiler does not vectorise across work-items). */
typedef float8 lanes;
typedef int8 lane_mask;
#include "shading.h"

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

/* A power of two that brings a net's largest magnitude near 1: products of its coordinates then
   neither overflow nor underflow in float32 at any scene scale, and nothing rounds differently. */
inline float net_scale(const float X[16], const float Y[16], const float W[16])
{
    float m = max8(fmax(fmax(fmax(fabs(vload8(0, X)), fabs(vload8(1, X))), fmax(fabs(vload8(0, Y)), fabs(vload8(1, Y)))),
                        fmax(fabs(vload8(0, W)), fabs(vload8(1, W)))));
    return m > 0.0f ? ldexp(1.0f, -ilogb(m)) : 1.0f;
}

/* Whether the projected control net turns over: its triangles (two per cell of the net) have both
   orientations on screen, the sign of det[p, q - p, r - p] in raster-homogeneous (X, Y, W) where
   W > 0, on the net scaled by k2 (net_scale). A subpatch with a silhouette (a fold of its image)
   always does; where none does the image is one sheet, so Newton finds the only surface point
   behind each sample. */
/* FOLD_FLAT (a define, host/bezier.py): |det| below this fraction of the product of the edge
   lengths is flat. */

inline int net_folds(const float X[16], const float Y[16], const float W[16], float k2)
{
    /* A row i of cells at once, in float4 lanes j = 0..2 (lane 3 masked off): p = (i, j),
       q = (i + 1, j), r = (i, j + 1), o = (i + 1, j + 1); triangles (p, q, r) and (o, r, q).
       Triangles flat to rounding (a degenerate net, a patch seen edge-on) have no side:
       |d| <= FOLD_FLAT |p| |a| |b|, compared in squares. (In float4 lanes rather than a scalar
       loop over the 9 cells: faster.) */
    int4 pos = (int4)(0), neg = (int4)(0);
    const int4 valid = (int4)(-1, -1, -1, 0);
    for (int i = 0; i < 3; ++i) {
        float4 px = k2 * vload4(i, X), py = k2 * vload4(i, Y), pw = k2 * vload4(i, W);
        float4 qx = k2 * vload4(i + 1, X), qy = k2 * vload4(i + 1, Y), qw = k2 * vload4(i + 1, W);
        float4 rx = px.yzww, ry = py.yzww, rw = pw.yzww;
        float4 ox = qx.yzww, oy = qy.yzww, ow = qw.yzww;
        float4 a1x = qx - px, a1y = qy - py, a1w = qw - pw, b1x = rx - px, b1y = ry - py, b1w = rw - pw;
        float4 a2x = rx - ox, a2y = ry - oy, a2w = rw - ow, b2x = qx - ox, b2y = qy - oy, b2w = qw - ow;
        float4 d1 = px * (a1y * b1w - a1w * b1y) + py * (a1w * b1x - a1x * b1w) + pw * (a1x * b1y - a1y * b1x);
        float4 d2 = ox * (a2y * b2w - a2w * b2y) + oy * (a2w * b2x - a2x * b2w) + ow * (a2x * b2y - a2y * b2x);
        float4 e1 = (FOLD_FLAT * FOLD_FLAT) * (px * px + py * py + pw * pw) * (a1x * a1x + a1y * a1y + a1w * a1w)
                  * (b1x * b1x + b1y * b1y + b1w * b1w);
        float4 e2 = (FOLD_FLAT * FOLD_FLAT) * (ox * ox + oy * oy + ow * ow) * (a2x * a2x + a2y * a2y + a2w * a2w)
                  * (b2x * b2x + b2y * b2y + b2w * b2w);
        int4 side1 = isgreater(d1 * d1, e1) & valid, side2 = isgreater(d2 * d2, e2) & valid;
        pos |= (side1 & isgreater(d1, (float4)(0.0f))) | (side2 & isgreater(d2, (float4)(0.0f)));
        neg |= (side1 & isless(d1, (float4)(0.0f))) | (side2 & isless(d2, (float4)(0.0f)));
    }
    return any(pos) && any(neg);
}

/* Whether one of the net's four boundary curves is pinched: its control points' screen extent at
   most PINCH of the bound's size (x, y: the projected net). A collapsed edge (a pole: the teapot's
   lid and bottom) is the limit; near it the map from (s, t) to the screen is singular, so Newton
   from the centre's linearisation can miss samples the leaf does hold. Such a leaf is treated as a
   folding one: split to one sample, where 8 starts are tried. */

inline int net_pinched(const float x[16], const float y[16], float size)
{
    const int first[4] = {0, 12, 0, 3}, step[4] = {1, 1, 4, 4};  /* rows u = 0, 1; columns v = 0, 1 */
    for (int e = 0; e < 4; ++e) {
        int k0 = first[e];
        float extent = 0.0f;
        for (int m = 1; m < 4; ++m) {
            int k = k0 + m * step[e];
            extent = fmax(extent, fabs(x[k] - x[k0]) + fabs(y[k] - y[k0]));
        }
        if (extent <= PINCH * size) return 1;
    }
    return 0;
}

/* The samples a leaf's bound holds: columns [i0, i0 + ni), rows [j0, j0 + nj); folds: REFINE, the
   leaf (at most one sample wide) has a fold, so a sample may have two surface points in it; k2:
   REFINE, the leaf's net_scale. */
typedef struct { int i0, j0, ni, nj, folds; float k2; } sample_box;

inline int classify(__global const clip_patch* patch, work_item it, uint ws, uint hs, float near,
                    float X[16], float Y[16], float W[16], sample_box* box, int* along_u)
{
    uint lu = LEVEL_U(it.levels), lv = LEVEL_V(it.levels);
    subpatch(patch, it.u0, lu, it.v0, lv, X, Y, W);

    float8 W0 = vload8(0, W), W1 = vload8(1, W);
    float wmin = min8(fmin(W0, W1)), wmax = max8(fmax(W0, W1));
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
        float8 x0 = vload8(0, X) / W0, x1 = vload8(1, X) / W1, y0 = vload8(0, Y) / W0, y1 = vload8(1, Y) / W1;
        vstore8(x0, 0, x); vstore8(x1, 1, x); vstore8(y0, 0, y); vstore8(y1, 1, y);
        xmin = fmin(xmin, min8(fmin(x0, x1))); xmax = fmax(xmax, max8(fmax(x0, x1)));
        ymin = fmin(ymin, min8(fmin(y0, y1))); ymax = fmax(ymax, max8(fmax(y0, y1)));
    }
    if (xmax < 0.0f || ymax < 0.0f || xmin > (float)ws || ymin > (float)hs)
        return CLS_OFFSCREEN;
    int ni = samples_in(xmin, xmax, ws, &box->i0);
    int nj = samples_in(ymin, ymax, hs, &box->j0);
    box->ni = ni; box->nj = nj;
    if (ni == 0 || nj == 0)
        return CLS_EMPTY;
    float size = fmax(xmax - xmin, ymax - ymin);
    /* With refinement a bound wider than one sample must also hold one sheet of surface, Catmull's
       one-sample leaves included; one at most a sample wide may fold (a silhouette always does),
       and then Newton starts from several points (write_leaf). */
    int leaf = size <= LEAF_SIZE;
#if LEAF_CATMULL
    /* One sample of the whole (unclipped) grid: a box reaching past the frame's edge by half a
       sample or more holds grid points outside it too. */
    leaf |= ni == 1 && nj == 1 && xmin > -0.5f && xmax < (float)ws + 0.5f && ymin > -0.5f && ymax < (float)hs + 0.5f;
#endif
    box->folds = 0;
    if (leaf) {
#if REFINE
        box->k2 = net_scale(X, Y, W);
        box->folds = net_folds(X, Y, W, box->k2) || (!straddles && net_pinched(x, y, size));
        if (size <= 1.0f || !box->folds)
            return CLS_LEAF;
#else
        return CLS_LEAF;
#endif
    }
    if (straddles) {
        /* Its visible part holds several samples: split, alternately in u and v. */
        *along_u = lu <= lv ? lu < MAX_LEVEL : lv >= MAX_LEVEL;
        if (EYE_SPLITS(it.levels) >= MAX_EYE_SPLITS || (lu >= MAX_LEVEL && lv >= MAX_LEVEL))
            return CLS_EYE_DISCARD;
        return CLS_EYE_SPLIT;
    }
    if (lu + lv >= STALL_LEVEL && bound_stalled(patch, it, lu, lv, size, near))
        return CLS_PRECISION;
    int u = split_along_u(x, y);
    if (u ? lu >= MAX_LEVEL : lv >= MAX_LEVEL)
        u = !u;
    if (u ? lu >= MAX_LEVEL : lv >= MAX_LEVEL)
        return CLS_DEPTH_LIMIT;
    *along_u = u;
    return CLS_SPLIT;
}

#define REFINE_STOP (REFINE_TOL / 64.0f)  /* a residual this small (samples) needs no more steps */
#define HULL_MARGIN 0.01f  /* samples: beyond REFINE_TOL and the EDGE_TOL overhang (3e-5 of a leaf) */
/* EDGE_TOL (a define): a root this far (of the leaf) outside the leaf's rectangle is still its own,
   clamped onto it; one farther out belongs to the neighbouring leaf (or patch), whose bound holds
   the sample too and finds it there. */

/* A cubic's Bernstein coefficients b0..b3 as power-basis ones: sum_k c_k t^k. */
inline void power4(float b0, float b1, float b2, float b3, float* c0, float* c1, float* c2, float* c3)
{
    *c0 = b0; *c1 = 3.0f * (b1 - b0); *c2 = 3.0f * ((b0 - b1) - (b1 - b2)); *c3 = (b3 - b0) + 3.0f * (b1 - b2);
}

/* A net in the power basis: P[4 i + j] is the coefficient of s^i t^j (Newton evaluates it by
   Horner's rule, fewer operations than the Bernstein sums with their derivative weights). */
inline void power_net(const float C[16], float P[16])
{
    float T[16];
    for (int i = 0; i < 4; ++i)
        power4(C[4 * i], C[4 * i + 1], C[4 * i + 2], C[4 * i + 3], &T[4 * i], &T[4 * i + 1], &T[4 * i + 2], &T[4 * i + 3]);
    for (int j = 0; j < 4; ++j)
        power4(T[j], T[4 + j], T[8 + j], T[12 + j], &P[j], &P[4 + j], &P[8 + j], &P[12 + j]);
}

/* sum_ij p_ij s^i t^j and its partials (Horner's rule, the derivative alongside). */
inline void power_partials8(const float p[16], lanes s, lanes t, lanes* f, lanes* fs, lanes* ft)
{
    lanes r[4], rt[4];
    for (int i = 0; i < 4; ++i) {
        lanes v = p[4 * i + 3], d = v;
        v = v * t + p[4 * i + 2];
        d = d * t + v;
        v = v * t + p[4 * i + 1];
        d = d * t + v;
        r[i] = v * t + p[4 * i];
        rt[i] = d;
    }
    lanes v = r[3], d = v, w = rt[3];
    v = v * s + r[2]; d = d * s + v; w = w * s + rt[2];
    v = v * s + r[1]; d = d * s + v; w = w * s + rt[1];
    *f = v * s + r[0]; *fs = d; *ft = w * s + rt[0];
}

/* Newton on (s, t) in the leaf's rectangle for the surface points that project onto 8 samples at
   once (sx, sy: one lane each, so that the arithmetic is SIMD even where the compiler does not
   vectorise across work-items): the zeros of F = X - sx W, G = Y - sy W, bicubic in the leaf's own
   control points, from the start (a, b) of each lane (linear_start: one Newton step from the
   centre, from values the leaf computes once; or several starts for one sample). Each iteration
   evaluates X, Y, W and their partials at the lane's point (power_partials8 on the leaf's nets in
   the power basis) and forms F, G from them; a lane stops with a residual below REFINE_STOP, after a step below
   1e-4 of the leaf (the next one would be below float32 rounding), where the Jacobian vanishes,
   or from its fourth point on, 3/4 of the leaf outside its rectangle (a miss).
   Sets s, t, the depth W(s, t) and the residual in samples at the last point evaluated; returns
   the lanes (-1) that converged onto the part of the patch in front of the near plane. */
/* A component's value and partials at the parameter centre: (v, d/ds, d/dt). */
inline float3 centre_partials(const float c[16])
{
    const float B[4] = {0.125f, 0.375f, 0.375f, 0.125f}, D[4] = {-0.75f, -0.75f, 0.75f, 0.75f};
    return value_and_partials(c, B, D, B, D);
}

/* The start for each lane: its sample's solution of F, G linearised at the leaf's centre. */
inline void linear_start(float3 Xc, float3 Yc, float3 Wc, lanes sx, lanes sy, lanes* a, lanes* b)
{
    lanes f = Xc.x - sx * Wc.x, fs = Xc.y - sx * Wc.y, ft = Xc.z - sx * Wc.z;
    lanes g = Yc.x - sy * Wc.x, gs = Yc.y - sy * Wc.y, gt = Yc.z - sy * Wc.z;
    lanes det = fs * gt - ft * gs;
    lane_mask ok = isgreater(fabs(det), (lanes)0.0f);
    det = select((lanes)1.0f, det, ok);
    *a = select((lanes)0.5f, clamp(0.5f - (f * gt - g * ft) / det, -1.0f, 2.0f), ok);
    *b = select((lanes)0.5f, clamp(0.5f - (g * fs - f * gs) / det, -1.0f, 2.0f), ok);
}

inline lane_mask refine8(const float X[16], const float Y[16], const float W[16], lanes a, lanes b,
                         lanes sx, lanes sy, float near, lanes* s, lanes* t, lanes* depth, lanes* err)
{
    lanes f, fs, ft, g, gs, gt, det, wv, ws, wt;
    lane_mask live = (lane_mask)(-1), last = (lane_mask)(0);
    lanes e2 = 0.0f, w = 0.0f;  /* squared residual (times w^2) and depth at each lane's last point */
    for (int n = 0;; ++n) {
        power_partials8(X, a, b, &f, &fs, &ft);
        power_partials8(Y, a, b, &g, &gs, &gt);
        power_partials8(W, a, b, &wv, &ws, &wt);
        f -= sx * wv; fs -= sx * ws; ft -= sx * wt;
        g -= sy * wv; gs -= sy * ws; gt -= sy * wt;
        w = select(w, wv, live);
        e2 = select(e2, f * f + g * g, live);
        live &= ~last & isgreater(e2, (REFINE_STOP * REFINE_STOP) * (w * w));
        /* From the fourth point on, a lane 3/4 of the leaf outside its rectangle has missed the
           surface (hits stray less far outside, so none is lost; docs/architecture.md,
           "Refinement"). */
        if (n >= 3)
            live &= isless(fmax(fabs(a - 0.5f), fabs(b - 0.5f)), (lanes)1.25f);
        if (n == REFINE_ITERATIONS || !any(live)) break;
        det = fs * gt - ft * gs;
        live &= isgreater(fabs(det), (lanes)0.0f);
        lanes inv = 1.0f / select((lanes)1.0f, det, live);
        lanes da = (f * gt - g * ft) * inv, db = (g * fs - f * gs) * inv;
        a = select(a, clamp(a - da, -1.0f, 2.0f), live);
        b = select(b, clamp(b - db, -1.0f, 2.0f), live);
        last = live & isless(fabs(da) + fabs(db), (lanes)1e-4f);
    }
    *depth = w;
    *err = sqrt(e2) / w;
    *s = a; *t = b;
    return isgreater(*depth, (lanes)near) & islessequal(*err, (lanes)REFINE_TOL)
         & isgreaterequal(a, (lanes)-EDGE_TOL) & islessequal(a, (lanes)(1.0f + EDGE_TOL))
         & isgreaterequal(b, (lanes)-EDGE_TOL) & islessequal(b, (lanes)(1.0f + EDGE_TOL));
}

/* The unit normal normalize(dP/du x dP/dv) of the world patch at (u, v), one point per lane, from
   its difference nets du (3 x 4: rows i + 1 minus i) and dv (4 x 3) as in bezier.h: evaluate_jet
   and surface_normal (the same float32 precision as evaluating the patch in shading); 0 where the
   cross product vanishes against the tangents (a collapsed edge: shading takes the limit there).
   Returns the lanes (-1) where it does not vanish. */
inline lane_mask world_normal8(const float du[3][12], const float dv[3][12], lanes u, lanes v, lanes n[3])
{
    lanes su = 1.0f - u, sv = 1.0f - v;
    lanes Bu[4] = {su * su * su, 3.0f * u * su * su, 3.0f * u * u * su, u * u * u};
    lanes Bv[4] = {sv * sv * sv, 3.0f * v * sv * sv, 3.0f * v * v * sv, v * v * v};
    lanes Eu[3] = {su * su, 2.0f * u * su, u * u}, Ev[3] = {sv * sv, 2.0f * v * sv, v * v};
    lanes pu[3], pv[3];
    for (int c = 0; c < 3; ++c) {
        lanes a = 0.0f, b = 0.0f;
        for (int i = 0; i < 3; ++i)
            a += Eu[i] * (Bv[0] * du[c][4 * i] + Bv[1] * du[c][4 * i + 1] + Bv[2] * du[c][4 * i + 2] + Bv[3] * du[c][4 * i + 3]);
        for (int i = 0; i < 4; ++i)
            b += Bu[i] * (Ev[0] * dv[c][3 * i] + Ev[1] * dv[c][3 * i + 1] + Ev[2] * dv[c][3 * i + 2]);
        pu[c] = a; pv[c] = b;
    }
    /* each tangent scaled to about 1 (no underflow or overflow at any scene scale) */
    lanes ka = 1.0f / fmax(fmax(fabs(pu[0]), fabs(pu[1])), fmax(fabs(pu[2]), (lanes)FLT_MIN));
    lanes kb = 1.0f / fmax(fmax(fabs(pv[0]), fabs(pv[1])), fmax(fabs(pv[2]), (lanes)FLT_MIN));
    for (int c = 0; c < 3; ++c) { pu[c] *= ka; pv[c] *= kb; }
    n[0] = pu[1] * pv[2] - pu[2] * pv[1];
    n[1] = pu[2] * pv[0] - pu[0] * pv[2];
    n[2] = pu[0] * pv[1] - pu[1] * pv[0];
    lanes nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    lane_mask ok = isgreater(nn, 1e-12f * (pu[0] * pu[0] + pu[1] * pu[1] + pu[2] * pu[2])
                                         * (pv[0] * pv[0] + pv[1] * pv[1] + pv[2] * pv[2]));
    lanes k = select((lanes)0.0f, rsqrt(nn), ok);
    for (int c = 0; c < 3; ++c) n[c] *= k;
    return ok;
}

/* What the leaves of a work-item did, into the statistics at its end (ADD_LEAF_STATS). */
typedef struct {
    uint written, rejected, occluded;
    uint covered;    /* samples that were empty before: the covered pixels, each counted once */
    float max_err;
} leaf_counts;

/* Where write_leaf writes beside the keys: with OWNED_TILES the outputs of the samples it wins,
   shaded at once (no other work-item writes them meanwhile: no hit records, no deferred shading
   pass); else its slots, for commit. */
#if OWNED_TILES
typedef struct {
    shading sh;
    frame_outputs o;
    __global uint* mask;  /* the z-buffer's written mask (zbuffer.h: ZBUF_MASK) */
} frame_sink;
typedef const frame_sink* leaf_out;
#else
typedef __global leaf_slot* leaf_out;
#endif

/* No point of a leaf lies nearer than its control points' least depth, less rounding and the
   EDGE_TOL overhang (the W net's slope is at most 3 (wmax - wmin)); 0 where the leaf reaches behind
   the eye. Written samples have at least this depth, with refinement or without (the centre's). */
inline float leaf_nearest(const float W[16])
{
    float8 W0 = vload8(0, W), W1 = vload8(1, W);
    float wlo = min8(fmin(W0, W1)), whi = max8(fmax(W0, W1));
    return fmax(wlo - 1e-4f * (whi - wlo) - 1e-6f * fabs(wlo), 0.0f);
}

/* One sample's key (depth bits, payload) and, if it goes in, its pixel's outputs (OWNED_TILES:
   colour col, the normal and the hit's (u, v)) or its slot; n counts the slots. */
inline void write_sample(__global ulong* zbuf, leaf_out out, uint* n, leaf_counts* c, work_item it, item_rect rect,
                         uint payload, uint sample, uint depth_bits, float s, float t, float nx, float ny, float nz,
                         uint pixel, float cr, float cg, float cb)
{
    ++c->written;
#if OWNED_TILES
    ulong old = zbuffer_write_owned(zbuf, out->mask, sample, depth_bits, payload);
    c->covered += old == ZBUF_EMPTY;
    if (zkey(depth_bits, payload) < old) {
        hit_record h = hit_at(it, rect, s, t, nx, ny, nz);
        write_pixel(&out->o, pixel, (float3)(cr, cg, cb), as_float(depth_bits), (float3)(nx, ny, nz), it.patch,
                    clamp(h.u, 0.0f, 1.0f), clamp(h.v, 0.0f, 1.0f));
    }
#else
    int r = zbuffer_write(zbuf, sample, depth_bits, payload);
    c->covered += (r & ZBUF_WAS_EMPTY) != 0;
    if (r & ZBUF_MAY_WIN)
        out[(*n)++] = (leaf_slot){sample, depth_bits, s, t, {nx, ny, nz}, 0u};
#endif
}

#if OWNED_TILES
/* On x86, the key and output lines a leaf's box covers, prefetched for writing once it is known to
   write some: the clear's non-temporal stores leave no output line in the caches, the keys of the
   last frame are not in them either, and each leaf's first stores to a line had waited on it. */
inline void prefetch_outputs(const frame_outputs* o, __global ulong* zbuf, sample_box box, uint ws)
{
#if NONTEMPORAL_STORES  /* clang on x86 (shading.h) */
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE;
    for (int row = 0; row < box.nj; ++row) {
        uint j = (uint)(box.j0 + row), s0 = j * ws + (uint)box.i0, s1 = s0 + (uint)box.ni - 1u;
        for (int col = 0; col < box.ni + 7; col += 8)  /* the keys (each run of 8 in one line or two) */
            __builtin_prefetch(zbuf + ZBUF_INDEX((uint)(box.i0 + min(col, box.ni - 1)), j, tiles_x), 1);
        for (uint s = s0 & ~15u; s <= s1; s += 16u) {  /* 16 floats a 64-byte line */
            __builtin_prefetch(o->alpha + s, 1);
            __builtin_prefetch(o->depth + s, 1);
        }
        for (uint f = 3u * s0 & ~15u; f <= 3u * s1 + 2u; f += 16u) {
            __builtin_prefetch(o->color + f, 1);
#if AOV_NORMAL
            __builtin_prefetch(o->normal + f, 1);
#endif
#if AOV_UV
            __builtin_prefetch(o->patch_uv + f, 1);
#endif
        }
    }
#endif
}

/* The world patch's control points, eye at the origin, as float3. */
inline void world_points(__global const world_patch* p, float3 c[16])
{
    for (int k = 0; k < 16; ++k) c[k] = (float3)(p->x[k], p->y[k], p->z[k]);
}
#endif

/* Write a leaf's samples into the z-buffer, and those not already behind a nearer key into its
   out (leaf_out); counts the samples written, rejected and (REFINE) occluded. */
inline void write_leaf(__global const clip_patch* patch, sample_box box, work_item it, uint nearest,
                       __global const world_patch* world, uint ws, float near, __global ulong* zbuf,
                       leaf_out out, leaf_counts* c)
{
#if OWNED_TILES
    const material m = out->sh.materials[out->sh.patch_material[it.patch]];
#endif
    uint payload = item_hash(it.patch, it.u0, it.v0, it.levels);
    item_rect rect = rect_of(it);
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE;
    uint lu = LEVEL_U(it.levels), lv = LEVEL_V(it.levels);
    int count = min(box.ni * box.nj, (int)LEAF_SAMPLES);  /* the host sizes LEAF_SAMPLES to hold every leaf */
    uint n = 0u;
    /* Early z, before anything else: the samples of the box, in row order, that do not already
       hold a key nearer than any point of the leaf (`nearest`: leaf_nearest's bits; the leaves
       arrive front to back within a tile, so most hidden ones find theirs covered). A leaf with
       none is done without deriving its control points (common: surfaces hidden behind a
       front). Each is listed as its column and row in the box, a byte each: no integer divisions
       later (the vector lanes scalarise them). */
    ushort cand[LEAF_SAMPLES];
    int nc = 0;
#if OWNED_TILES
    /* Run by run of a row within one tile (consecutive keys, one mask word): a run none of whose
       samples is written yet is listed whole, without reading a key. */
    count = min(box.nj, (int)LEAF_SAMPLES / box.ni) * box.ni;  /* whole rows */
    for (int row = 0; row * box.ni < count; ++row) {
        uint j = (uint)(box.j0 + row);
        for (int col = 0; col < box.ni;) {
            uint i = (uint)(box.i0 + col), s = ZBUF_INDEX(i, j, tiles_x);
            int run = min(box.ni - col, (int)(ZBUF_MASK_RUN - i % ZBUF_MASK_RUN));
            uint bits = out->mask[s / ZBUF_MASK_RUN] >> (s % ZBUF_MASK_RUN);  /* s % ZBUF_MASK_RUN == i % ZBUF_MASK_RUN */
            bits &= run < 32 ? (1u << run) - 1u : 0xffffffffu;
            for (int q = 0; q < run; ++q) {
                cand[nc] = (ushort)((col + q) | row << 8);
                nc += !bits || !((bits >> q) & 1u) || (uint)(zbuf[s + q] >> 32) >= nearest;
            }
            col += run;
        }
    }
#else  /* sample by sample, without branches (the outcomes are unpredictable) */
    for (int k = 0, col = 0, row = 0; k < count; ++k, col = col + 1 < box.ni ? col + 1 : 0, row += !col) {
        int open = zbuffer_depth_bits(zbuf, ZBUF_INDEX((uint)(box.i0 + col), (uint)(box.j0 + row), tiles_x)) >= nearest;
        cand[nc] = (ushort)(col | row << 8);
        nc += open;
    }
#endif
    c->occluded += (uint)(count - nc);
    if (!nc) {
#if !OWNED_TILES
        out[0].sample = NO_SAMPLE;  /* no slots: commit reads up to the first NO_SAMPLE */
#endif
        return;
    }
#if OWNED_TILES
    prefetch_outputs(&out->o, zbuf, box, ws);
#endif
    float X[16], Y[16], W[16];
    subpatch(patch, it.u0, lu, it.v0, lv, X, Y, W);
#if REFINE
    /* Newton on the net scaled by a power of two (the same roots; no overflow at any scale), in
       screen coordinates from the box's first sample: sample offsets are small integers, so the
       residual X - sx W keeps float32's precision wherever the leaf lies on a large frame. */
    float k2 = box.k2, Xs[16], Ys[16], Ws[16];
    float x0 = (float)box.i0 + 0.5f, y0 = (float)box.j0 + 0.5f;
    for (int k = 0; k < 16; ++k) {
        Ws[k] = k2 * W[k];
        Xs[k] = k2 * X[k] - x0 * Ws[k];
        Ys[k] = k2 * Y[k] - y0 * Ws[k];
    }
    float3 Xc = centre_partials(Xs), Yc = centre_partials(Ys), Wc = centre_partials(Ws);
    float Xp[16], Yp[16], Wp[16];  /* for Newton, in the power basis */
    power_net(Xs, Xp); power_net(Ys, Yp); power_net(Ws, Wp);
    float wlo = W[0];
    for (int k = 1; k < 16; ++k) wlo = fmin(wlo, W[k]);
    /* The world patch's difference nets, for the normals. */
    float du[3][12], dv[3][12];
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
            float3 p = (float3)(world->x[4 * i + j], world->y[4 * i + j], world->z[4 * i + j]);
            if (i < 3) {
                float3 q = (float3)(world->x[4 * i + j + 4], world->y[4 * i + j + 4], world->z[4 * i + j + 4]);
                du[0][4 * i + j] = q.x - p.x; du[1][4 * i + j] = q.y - p.y; du[2][4 * i + j] = q.z - p.z;
            }
            if (j < 3) {
                float3 q = (float3)(world->x[4 * i + j + 1], world->y[4 * i + j + 1], world->z[4 * i + j + 1]);
                dv[0][3 * i + j] = q.x - p.x; dv[1][3 * i + j] = q.y - p.y; dv[2][3 * i + j] = q.z - p.z;
            }
        }
    /* Of those, the samples worth Newton: inside the two slabs that bound the projected control
       net across its u and v directions (the net's convex hull holds the surface's projection
       where every w > 0), widened by HULL_MARGIN so that no sample Newton would accept is left
       out. */
    float nu_x = 0.0f, nu_y = 0.0f, nv_x = 0.0f, nv_y = 0.0f, lo_u = -INFINITY, hi_u = INFINITY, lo_v = -INFINITY,
          hi_v = INFINITY;
    if (wlo > 0.0f) {
        float px[16], py[16];
        for (int k = 0; k < 16; ++k) {
            px[k] = X[k] / W[k] - x0;
            py[k] = Y[k] / W[k] - y0;
        }
        /* normals of the chords along u (rows i = 0 to 3) and along v */
        nu_y = (px[12] + px[15]) - (px[0] + px[3]); nu_x = -((py[12] + py[15]) - (py[0] + py[3]));
        nv_y = (px[3] + px[15]) - (px[0] + px[12]); nv_x = -((py[3] + py[15]) - (py[0] + py[12]));
        lo_u = hi_u = nu_x * px[0] + nu_y * py[0];
        lo_v = hi_v = nv_x * px[0] + nv_y * py[0];
        for (int k = 1; k < 16; ++k) {
            float a = nu_x * px[k] + nu_y * py[k], b = nv_x * px[k] + nv_y * py[k];
            lo_u = fmin(lo_u, a); hi_u = fmax(hi_u, a); lo_v = fmin(lo_v, b); hi_v = fmax(hi_v, b);
        }
        float mu = HULL_MARGIN * (fabs(nu_x) + fabs(nu_y)), mv = HULL_MARGIN * (fabs(nv_x) + fabs(nv_y));
        lo_u -= mu; hi_u += mu; lo_v -= mv; hi_v += mv;
        if (!isfinite(lo_u + hi_u + lo_v + hi_v + nu_x + nu_y + nv_x + nv_y)) {  /* w near 0: no test */
            nu_x = nu_y = nv_x = nv_y = 0.0f;
            lo_u = lo_v = -INFINITY; hi_u = hi_v = INFINITY;
        }
    }
    int listed = nc;
    nc = 0;
    for (int q = 0; q < listed; ++q) {
        int k = cand[q], col = k & 0xff, row = k >> 8;
        float a = nu_x * (float)col + nu_y * (float)row, b = nv_x * (float)col + nv_y * (float)row;
        cand[nc] = (ushort)k;
        nc += a >= lo_u && a <= hi_u && b >= lo_v && b <= hi_v;
    }
    c->rejected += (uint)(listed - nc);
    /* A folding leaf: each of its (at most 4) samples gets 8 starts spread over the rectangle and
       keeps the nearest root found; otherwise the samples go in groups of 8. */
    int groups = box.folds ? nc : (nc + 7) / 8;
    for (int q = 0; q < groups; ++q) {
        int k0 = box.folds ? q : 8 * q;
        int lanes_used = box.folds ? 1 : min(8, nc - k0);
        int K[8];
        for (int l = 0; l < 8; ++l)
            K[l] = cand[k0 + min(l, lanes_used - 1)];
        int8 k = vload8(0, K);
        int8 col = k & 0xff, row = k >> 8;
        uint I[8];
        vstore8(ZBUF_INDEX(convert_uint8(box.i0 + col), convert_uint8(box.j0 + row), tiles_x), 0, I);
        lanes sx = convert_float8(col), sy = convert_float8(row);
        lanes a, b, s, t, depth, err;
        linear_start(Xc, Yc, Wc, sx, sy, &a, &b);
        if (box.folds) {  /* lane 0 keeps the linear start, the others spread over the leaf */
            lane_mask first = (lane_mask)(-1, 0, 0, 0, 0, 0, 0, 0);
            a = select((lanes)(FOLD_STARTS_S), a, first);
            b = select((lanes)(FOLD_STARTS_T), b, first);
        }
        lane_mask hit = refine8(Xp, Yp, Wp, a, b, sx, sy, k2 * near, &s, &t, &depth, &err);
        depth /= k2;
        s = clamp(s, 0.0f, 1.0f);
        t = clamp(t, 0.0f, 1.0f);
        /* The hit's (u, v) on the patch, as commit records it, and the normal there. */
        lanes nw[3];
        lane_mask curved = world_normal8(du, dv, rect.u0 + s * rect.su, rect.v0 + t * rect.sv, nw);
        float S[8], T[8], D[8], E[8], NX[8], NY[8], NZ[8], CR[8] = {0}, CG[8] = {0}, CB[8] = {0};
        int H[8];
        vstore8(s, 0, S); vstore8(t, 0, T); vstore8(depth, 0, D); vstore8(err, 0, E); vstore8(hit, 0, H);
        vstore8(nw[0], 0, NX); vstore8(nw[1], 0, NY); vstore8(nw[2], 0, NZ);
        uint PX[8];
#if OWNED_TILES
        /* Shaded at once, in lanes (shading.h), where the normal vanishes (a collapsed edge) with
           the patch's limit normal there, as shade does (bezier.h: surface_normal). */
        if (any(hit & ~curved)) {
            float3 c[16];
            world_points(world, c);
            for (int l = 0; l < 8; ++l)
                if (H[l] && !(NX[l] != 0.0f || NY[l] != 0.0f || NZ[l] != 0.0f)) {
                    hit_record h = hit_at(it, rect, S[l], T[l], 0.0f, 0.0f, 0.0f);
                    float u = clamp(h.u, 0.0f, 1.0f), v = clamp(h.v, 0.0f, 1.0f);
                    float3 nl = surface_normal(evaluate_jet(c, u, v), u, v, c);
                    NX[l] = nl.x; NY[l] = nl.y; NZ[l] = nl.z;
                }
        }
        lanes px = convert_float8(box.i0 + col) + 0.5f, py = convert_float8(box.j0 + row) + 0.5f;
        lanes3 rgb = shade_points(&out->sh, &m, ray_point(&out->sh, px, py, depth),
                                  (lanes3){vload8(0, NX), vload8(0, NY), vload8(0, NZ)});
        vstore8(rgb.x, 0, CR); vstore8(rgb.y, 0, CG); vstore8(rgb.z, 0, CB);
        vstore8(convert_uint8((box.j0 + row) * (int)ws + box.i0 + col), 0, PX);
#endif
        if (box.folds) {
            /* the nearest hit among the starts goes to lane 0 */
            int best = -1;
            for (int l = 0; l < 8; ++l)
                if (H[l] && (best < 0 || D[l] < D[best])) best = l;
            H[0] = best >= 0;
            if (best > 0) {
                S[0] = S[best]; T[0] = T[best]; D[0] = D[best]; E[0] = E[best];
                NX[0] = NX[best]; NY[0] = NY[best]; NZ[0] = NZ[best];
                CR[0] = CR[best]; CG[0] = CG[best]; CB[0] = CB[best];
            }
        }
        for (int l = 0; l < lanes_used; ++l) {
            if (!H[l]) {
                ++c->rejected;
                continue;
            }
            c->max_err = fmax(c->max_err, E[l]);
            write_sample(zbuf, out, &n, c, it, rect, payload, I[l], as_uint(D[l]), S[l], T[l], NX[l], NY[l], NZ[l],
                         PX[l], CR[l], CG[l], CB[l]);
        }
    }
#else
    /* Every sample gets the leaf's parameter centre; one straddling the near plane a depth kept in
       front of it. */
    float wc = centre_value(W);
    uint depth_bits = as_uint(fmax(wc, nextafter(near, INFINITY)));
    float xc = centre_value(X) / wc, yc = centre_value(Y) / wc;
    float3 nrm = (float3)(0.0f), rgb = (float3)(0.0f);
#if OWNED_TILES
    {   /* one colour for the leaf: shade's, at the patch's point and normal at the leaf's centre */
        hit_record h = hit_at(it, rect, 0.5f, 0.5f, 0.0f, 0.0f, 0.0f);
        float u = clamp(h.u, 0.0f, 1.0f), v = clamp(h.v, 0.0f, 1.0f);
        float3 c[16];
        world_points(world, c);
        patch_jet j = evaluate_jet(c, u, v);
        nrm = surface_normal(j, u, v, c);
        lanes3 col = shade_points(&out->sh, &m, splat3(j.p), splat3(nrm));
        rgb = (float3)(col.x.s0, col.y.s0, col.z.s0);
    }
#endif
    for (int q = 0; q < nc; ++q) {
        int k = cand[q], a = k & 0xff, b = k >> 8;
        uint i = (uint)(box.i0 + a), j = (uint)(box.j0 + b);
        float sx = (float)i + 0.5f, sy = (float)j + 0.5f;
        c->max_err = fmax(c->max_err, wc > near ? hypot(xc - sx, yc - sy) : INFINITY);
        write_sample(zbuf, out, &n, c, it, rect, payload, ZBUF_INDEX(i, j, tiles_x), depth_bits, 0.5f, 0.5f,
                     nrm.x, nrm.y, nrm.z, j * ws + i, rgb.x, rgb.y, rgb.z);
    }
#endif
#if !OWNED_TILES
    if (n < LEAF_SAMPLES)
        out[n].sample = NO_SAMPLE;
#endif
}

/* The two children of a split item. */
inline void children(work_item it, int cls, int along_u, work_item* a, work_item* b)
{
    *a = it; *b = it;
    uint step = cls == CLS_EYE_SPLIT ? (1u << 16) : 0u;
    if (along_u) {
        a->u0 = 2u * it.u0; b->u0 = a->u0 + 1u;
        a->levels = b->levels = it.levels + 1u + step;
    } else {
        a->v0 = 2u * it.v0; b->v0 = a->v0 + 1u;
        a->levels = b->levels = it.levels + (1u << 8) + step;
    }
}

/* The leaf list's sort key: the SORT_TILE x SORT_TILE tile of the screen holding the leaf's first
   sample (row-major) in the high word, the float bits of its leaf_nearest in the low word. Front
   to back within a tile, so hidden leaves still find their samples covered (early z), and tile by
   tile, so that consecutive leaves touch the same z-buffer lines (32-sample tiles did best;
   docs/architecture.md, "Leaves, tile by tile, front to back"). */
inline ulong leaf_key(const float W[16], sample_box box, uint ws)
{
    uint tile = (uint)box.j0 / SORT_TILE * ((ws + SORT_TILE - 1u) / SORT_TILE) + (uint)box.i0 / SORT_TILE;
    return ((ulong)tile << 32) | as_uint(leaf_nearest(W));
}

/* Splits an item into a work-item's private list of pool children (children appended at *nc), or
   lists it as a leaf (leaf[*nl], key[*nl]); counts its class in lstats. */
inline int step(__global const clip_patch* patches, work_item it, uint ws, uint hs, float near,
                __local uint* lstats, work_item* kids, int* nc, leaf_record* leaf, ulong* key, int* nl)
{
    float X[16], Y[16], W[16];
    sample_box box;
    int along_u = 1;
    int cls = classify(patches + it.patch, it, ws, hs, near, X, Y, W, &box, &along_u);
    atomic_inc(&lstats[cls]);
    if (cls == CLS_LEAF) {
        leaf[*nl] = (leaf_record){it, box.i0, box.j0, box.ni, box.nj, box.folds, box.k2};
        key[(*nl)++] = leaf_key(W, box, ws);
    } else if (cls == CLS_SPLIT || cls == CLS_EYE_SPLIT) {
        children(it, cls, along_u, kids + *nc, kids + *nc + 1);
        *nc += 2;
    }
    return cls;
}

/* Three levels of subdivision per launch: each work-item classifies its item and, if it splits,
   both halves, and the halves of those, so that a frame takes a third as many launches and host
   round trips, each of which costs a host wake-up; the host counts the halves' and the quarters'
   levels from appended[2] and [3]. */
__kernel void bound_split(
    __global const clip_patch* patches,  /* in: every patch, raster-homogeneous */
    __global work_item* pool,            /* in: items [first, first + count); out: children from top */
    uint first, uint count,
    uint top,                            /* first free pool index: children are appended from here */
    __global uint* appended,             /* in/out: [0] pool items appended so far in the frame (a
                                            running count); [1] items in the leaf list; [2], [3] halves
                                            and quarters classified in the launch's second and third
                                            levels (running counts) */
    uint appended0,                      /* appended[0] before this launch */
    uint capacity,                       /* pool size in items (the host keeps the leaf list from
                                            overflowing: it holds at least 4 count more) */
    __global leaf_record* leaves,        /* out: the leaf list, appended at appended[1] */
    __global ulong* leaf_keys,           /* out: each leaf's leaf_key */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    float near)
{
    /* Counters, leaves and children gathered per work-group in local memory, then one global atomic
       each, so cores do not contend for the counters' cache lines. The frame is the same
       whatever order the children and leaves are appended in. */
    __local uint lstats[NCLASSES];
    __local uint lchildren, lleaves, lhalves, lquarters, lbase, lleaf_base;
    uint lid = get_local_id(0), i = get_global_id(0);
    if (lid == 0) {
        for (int k = 0; k < NCLASSES; ++k) lstats[k] = 0u;
        lchildren = lleaves = lhalves = lquarters = 0u;
    }
    barrier(CLK_LOCAL_MEM_FENCE);

    work_item halves[2], quarters[4], kids[8];
    leaf_record leaf[4];  /* at most 4 of the 7 subpatches classified are leaves */
    ulong key[4];
    int nh = 0, nq = 0, nc = 0, nl = 0;
    uint my_child = 0u, my_leaf = 0u;
    if (i < count) {
        step(patches, pool[first + i], ws, hs, near, lstats, halves, &nh, leaf, key, &nl);
        for (int h = 0; h < nh; ++h)
            step(patches, halves[h], ws, hs, near, lstats, quarters, &nq, leaf, key, &nl);
        for (int q = 0; q < nq; ++q)
            step(patches, quarters[q], ws, hs, near, lstats, kids, &nc, leaf, key, &nl);
        if (nh) atomic_add(&lhalves, (uint)nh);
        if (nq) atomic_add(&lquarters, (uint)nq);
        if (nc) my_child = atomic_add(&lchildren, (uint)nc);
        if (nl) my_leaf = atomic_add(&lleaves, (uint)nl);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        lbase = lchildren ? top + (atomic_add(appended, lchildren) - appended0) : 0u;
        if (lbase + lchildren > capacity) {
            lstats[CLS_OVERFLOW] += lchildren;
            lbase = capacity;  /* marks: write nothing */
        }
        lleaf_base = lleaves ? atomic_add(appended + 1, lleaves) : 0u;
        if (lhalves) atomic_add(appended + 2, lhalves);
        if (lquarters) atomic_add(appended + 3, lquarters);
        for (int k = 0; k < NCLASSES; ++k)
            if (lstats[k]) atomic_add(stats + k, lstats[k]);
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int k = 0; k < nl; ++k) {
        leaves[lleaf_base + my_leaf + k] = leaf[k];
        leaf_keys[lleaf_base + my_leaf + k] = key[k];
    }
    if (lbase < capacity)
        for (int k = 0; k < nc; ++k)
            pool[lbase + my_child + k] = kids[k];
}

/* The leaf list bucketed by screen tile on the device, with no host round trip: bucket_count
   counts the leaves of each tile (each leaf's rank among them on the way), bucket_scan turns the
   counts into each tile's ranges, bucket_scatter puts each leaf at its rank in its tile's range of
   tile_keys, and bucket_sort orders every range, nearest first. The leaves of tile t are then the
   low words of tile_keys[tile_start[t] .. tile_end[t]), their leaf_nearest bits the high words
   (no host round trip, so the device does not idle during a sort). */
__kernel void bucket_count(__global const ulong* leaf_keys, uint n, __global uint* tile_count, __global uint* rank)
{
    uint i = get_global_id(0);
    if (i < n) rank[i] = atomic_inc(tile_count + (uint)(leaf_keys[i] >> 32));
}

#define BUCKET_SCAN_GROUP 64  /* bucket_scan's work-group (the host reads it from the kernel) */

/* One work-group of BUCKET_SCAN_GROUP: tile_start the exclusive prefix sum of tile_count, tile_end
   the inclusive one; tile_count back to 0 for the next list. */
__kernel __attribute__((reqd_work_group_size(BUCKET_SCAN_GROUP, 1, 1))) void bucket_scan(
    __global uint* tile_count, uint n_tiles, __global uint* tile_start, __global uint* tile_end)
{
    __local uint sums[BUCKET_SCAN_GROUP];
    uint lid = get_local_id(0), per = (n_tiles + BUCKET_SCAN_GROUP - 1u) / BUCKET_SCAN_GROUP;
    uint lo = min(lid * per, n_tiles), hi = min(lo + per, n_tiles), sum = 0u;
    for (uint t = lo; t < hi; ++t) sum += tile_count[t];
    sums[lid] = sum;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0)
        for (uint k = 0, run = 0u; k < BUCKET_SCAN_GROUP; ++k) {
            uint v = sums[k];
            sums[k] = run;
            run += v;
        }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint t = lo, run = sums[lid]; t < hi; ++t) {
        tile_start[t] = run;
        run += tile_count[t];
        tile_end[t] = run;
        tile_count[t] = 0u;
    }
}

/* Each leaf at its rank in its tile's range of tile_keys, as (least depth bits << 32 | leaf index). */
__kernel void bucket_scatter(__global const ulong* leaf_keys, uint n, __global const uint* tile_start,
                             __global const uint* rank, __global ulong* tile_keys)
{
    uint i = get_global_id(0);
    if (i < n) {
        ulong key = leaf_keys[i];
        tile_keys[tile_start[(uint)(key >> 32)] + rank[i]] = key << 32 | i;
    }
}

/* One work-item per tile: its range of tile_keys sorted (Shell sort, gaps 3h + 1: depth, then leaf
   index, so the same order whatever ranks bucket_count's atomics gave).
   Shell sort in place since a tile holds tens to hundreds of leaves (docs/architecture.md). */
__kernel void bucket_sort(__global ulong* tile_keys, __global const uint* tile_start,
                          __global const uint* tile_end, uint n_tiles)
{
    uint t = get_global_id(0);
    if (t >= n_tiles) return;
    uint lo = tile_start[t], n = tile_end[t] - lo, h = 1u;
    __global ulong* a = tile_keys + lo;
    while (h < n / 3u) h = 3u * h + 1u;
    for (; h; h /= 3u)
        for (uint i = h; i < n; ++i) {
            ulong v = a[i];
            uint j = i;
            for (; j >= h && a[j - h] > v; j -= h) a[j] = a[j - h];
            a[j] = v;
        }
}

/* A listed leaf, whose leaf_nearest has the float bits `nearest` (its sort key's low word). */
inline void write_listed(__global const clip_patch* patches, leaf_record r, uint nearest,
                         __global const world_patch* world, uint ws, float near, __global ulong* zbuf,
                         leaf_out out, leaf_counts* c)
{
    work_item it = r.item;
    sample_box box = {r.i0, r.j0, r.ni, r.nj, r.folds, r.k2};
    write_leaf(patches + it.patch, box, it, nearest, world + it.patch, ws, near, zbuf, out, c);
}

/* A work-item's counts into the statistics (`counters`: global or local). */
#define ADD_LEAF_STATS(c)                                                                 \
    do {                                                                                  \
        if (c.written) atomic_add(counters + STAT_SAMPLES, c.written);                    \
        if (c.rejected) atomic_add(counters + STAT_REJECTED, c.rejected);                 \
        if (c.occluded) atomic_add(counters + STAT_OCCLUDED, c.occluded);                 \
        if (c.covered) atomic_add(counters + STAT_COVERED, c.covered);                    \
        if (c.written) atomic_max(counters + STAT_MAX_ERROR, as_uint(c.max_err));         \
    } while (0)

#if OWNED_TILES
/* One work-item per band of `band` tiles along a tile row, of one colour: bands b with b % 2 = cx
   in rows ty with ty % 2 = cy (a single band, whole rows: cx = 0 only), its tiles left to right.
   A leaf's box (at most MAX_LEAF_SIZE + 1 <= SORT_TILE samples a side) starts in its tile
   (leaf_key), so it reaches only into the tiles right of and below it, and no two work-items of a
   launch touch the same sample: the keys need no atomics, and each sample the leaf wins is shaded and written
   to the outputs at once (no slots, no commit, no hit records, no deferred shading). The host
   launches the four colours one after the other, after shade.cl: clear_frame. */
__kernel void write_tiles(
    __global const clip_patch* patches,  /* in: every patch, raster-homogeneous */
    __global const leaf_record* leaves,  /* in: the leaf list */
    __global const ulong* tile_keys,     /* in: the leaves by tile, nearest first in each (bucket_sort):
                                            leaf_nearest's bits << 32 | leaf index */
    __global const uint* tile_start,     /* in: tile t's are tile_keys[tile_start[t] .. tile_end[t]) */
    __global const uint* tile_end,
    uint cx, uint cy,                    /* this launch's colour */
    uint band,                           /* tiles a work-item takes along its row */
    __global ulong* zbuf,                /* in/out: the z-buffer, ws * hs keys and their mask (ZBUF_MASK) */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    float near,
    __global const world_patch* world,   /* in: every patch, world axes, eye at the origin (normals) */
    SHADING_ARGS,
    OUTPUT_ARGS)                         /* in/out: the frame's pixels (shading.h) */
{
    const frame_sink sink = {SHADING_FROM_ARGS(ws, hs), OUTPUTS_FROM_ARGS, ZBUF_MASK(zbuf, ws, hs)};
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE, tiles_y = (hs + SORT_TILE - 1u) / SORT_TILE;
    uint bands = (tiles_x + band - 1u) / band, half_b = (bands - cx + 1u) / 2u, i = get_global_id(0);
    uint b = cx + 2u * (i % half_b), ty = cy + 2u * (i / half_b);
    if (ty >= tiles_y) return;
    leaf_counts c = {0u, 0u, 0u, 0u, 0.0f};
    /* The band's leaves are consecutive in tile_keys. The list is in the order bound_split appended
       it, so each leaf's record is a cache miss: on x86 it is prefetched two leaves ahead. */
    uint k = tile_start[ty * tiles_x + b * band], end = tile_end[ty * tiles_x + min((b + 1u) * band, tiles_x) - 1u];
    for (; k < end; ++k) {
#if NONTEMPORAL_STORES  /* clang on x86 (shading.h) */
        if (k + 2u < end) {
            __global const leaf_record* ahead = leaves + (uint)tile_keys[k + 2u];
            __builtin_prefetch(ahead);
            __builtin_prefetch((__global const char*)(ahead + 1) - 1);
        }
#endif
        ulong key = tile_keys[k];
        write_listed(patches, leaves[(uint)key], (uint)(key >> 32), world, ws, near, zbuf, &sink, &c);
    }
    __global uint* counters = stats;
    ADD_LEAF_STATS(c);
}
#else
__kernel void write_leaves(
    __global const clip_patch* patches,  /* in: every patch, raster-homogeneous */
    __global const leaf_record* leaves,  /* in: the leaf list */
    __global const ulong* tile_keys,     /* in: the leaves by tile (bucket_sort): leaf first + i, i < count,
                                            is the low word of tile_keys[first + i] */
    uint first, uint count,
    __global leaf_slot* slots,           /* out: slots[LEAF_SAMPLES * i ...]: what leaf first + i wrote */
    __global ulong* zbuf,                /* in/out: the z-buffer, ws * hs keys */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    float near,
    __global const world_patch* world)   /* in: every patch, world axes, eye at the origin (normals) */
{
    uint i = get_global_id(0);
    __local uint lstats[NSTATS];  /* the counts of the work-group, then one global atomic each */
    uint lid = get_local_id(0);
    if (lid == 0)
        for (int k = STAT_SAMPLES; k < NSTATS; ++k) lstats[k] = 0u;
    barrier(CLK_LOCAL_MEM_FENCE);
    __local uint* counters = lstats;
    leaf_counts c = {0u, 0u, 0u, 0u, 0.0f};
    if (i < count) {
        ulong key = tile_keys[first + i];
        write_listed(patches, leaves[(uint)key], (uint)(key >> 32), world, ws, near, zbuf,
                     slots + (size_t)LEAF_SAMPLES * i, &c);
    }
    ADD_LEAF_STATS(c);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        for (int k = STAT_SAMPLES; k < STAT_MAX_ERROR; ++k)
            if (lstats[k]) atomic_add(stats + k, lstats[k]);
        atomic_max(stats + STAT_MAX_ERROR, lstats[STAT_MAX_ERROR]);
    }
}
#endif

#if TARGET_CLWB
#pragma clang attribute pop
#endif
