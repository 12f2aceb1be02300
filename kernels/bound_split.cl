/* Catmull's subdivision step (thesis chapters 2-4), the first stage: bound_split, one pass over a
   chunk of the worklist, three levels deep: bound each subpatch, then cull it, append it to the
   leaf list (a leaf), or split it in two and take the halves the same way, and theirs, appending
   the last halves to the pool. Every device path (CPUs and GPUs) runs it.
   In: the patches (raster-homogeneous, clip_patch) and the pool's items. Out: the pool's children,
   the leaf list (leaf_record) with each leaf's sort key (leaf_key), the class counts.
   Next: leaf_sort.cl buckets the leaf list by screen tile; write_leaves.cl writes the leaves.

   Compile-time constants (host/device.py: kernel_defines):
     RATIONAL, WEIGHT_MIN, WEIGHT_MAX  rational pieces (write_leaves.cl): the near plane is taken at
                     near * WEIGHT_MIN (W = depth * H), a leaf's least depth as its least W / WEIGHT_MAX
     MAX_LEVEL       uint  most halvings of the parameter range in u and in v (u0, v0 fit 32 bits)
     MAX_EYE_SPLITS  uint  most splits of a subpatch that straddles the near plane before it is
                           discarded (counted)
     STALL_LEVEL     uint  from this level (lu + lv) on, a subpatch about to split is checked
                           against the rectangle two levels up: a bound that no longer shrinks has
                           reached float32 rounding and the subpatch is discarded (counted)
     LEAF_SIZE       float the leaf test: a bound at most this many samples wide is a leaf
     LEAF_CATMULL    0|1   so is a bound holding one sample (Catmull's test; on where LEAF_SIZE >= 1)
     REFINE          0|1   the leaves will be refined (write_leaves.cl): a leaf must then also hold
                           one sheet of surface (net_folds, net_pinched) unless at most a sample wide
     FOLD_FLAT, PINCH      the fold and pinch tests' thresholds (host/bezier.py)
     SUBDIVISION     0|1|2 how a subpatch's control points are derived from its patch's:
                           0 restriction matrices (blossoms), O(1) per subpatch (the default);
                           1 de Casteljau halvings along the rectangle's integer path, O(level);
                           2 Catmull's adds and shifts along the same path, O(level).
                           docs/numerical-stability.md gives the float32 error of each.
     SORT_TILE       uint  the side of the screen tiles the leaf list is sorted by (leaf_key)
     JITTER          0|1   stratified samples (shading.h: sample_jitter): a bound holds the samples
                           of the cells it touches
     AA_AREA         0|1   Catmull's area averaging (area.h): the box holds the pixels the bound
                           touches, and leaves sort far to near
     TARGET_ARCH     see target.h

   The bound: with every control point in front of the near plane (w > near) the patch lies in the
   convex hull of its projected control points, so their box holds the subpatch's screen image.
   A subpatch straddling the near plane is bounded by the part of its hull in front of the plane.
   Samples sit at (i + 0.5, j + 0.5) in sample units. */
#include "target.h"
#include "records.h"
#include "bezier.h"
#include "subpatch.h"

#if AA_AREA
#define LEAF_COPIES 4  /* records a leaf is listed as: one per tile its box reaches (step) */
#else
#define LEAF_COPIES 1
#endif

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
#if JITTER || AA_AREA  /* the cells [i, i + 1) the bound touches: each cell's sample lies anywhere in it
                           (AA_AREA: the pixels its area may overlap) */
    float a = floor(fmax(lo, -1.0f));
    float b = floor(fmin(hi, (float)n));
#else
    float a = ceil(fmax(lo - 0.5f, -1.0f));
    float b = floor(fmin(hi - 0.5f, (float)n));
#endif
    int i0 = max((int)a, 0), i1 = min((int)b, (int)n - 1);
    *first = i0;
    return max(i1 - i0 + 1, 0);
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

inline int classify(__global const clip_patch* patch, work_item it, uint ws, uint hs, uint row0, uint rows,
                    float near, float X[16], float Y[16], float W[16], sample_box* box, int* along_u)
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
    /* Off screen, or off the band (rows row0 .. row0 + rows - 1) by more than a sample: a
       descendant's bound lies inside its ancestor's up to rounding, far below a sample. */
    if (xmax < 0.0f || ymax < 0.0f || xmin > (float)ws || ymin > (float)hs
        || ymax < (float)row0 - 1.0f || ymin > (float)(row0 + rows) + 1.0f)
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
#if JITTER
    leaf |= ni == 1 && nj == 1 && xmin >= 0.0f && xmax < (float)ws && ymin >= 0.0f && ymax < (float)hs;
#else
    leaf |= ni == 1 && nj == 1 && xmin > -0.5f && xmax < (float)ws + 0.5f && ymin > -0.5f && ymax < (float)hs + 0.5f;
#endif
#endif
    box->folds = 0;
    /* The box and the leaf test stay the whole frame's (the box's origin is Newton's), so a band
       lists exactly those of the whole frame's leaves that reach its rows. */
    int off_band = box->j0 + box->nj <= (int)row0 || box->j0 >= (int)(row0 + rows);
    if (leaf) {
#if REFINE
        box->k2 = net_scale(X, Y, W);
        box->folds = net_folds(X, Y, W, box->k2) || (!straddles && net_pinched(x, y, size));
        if (size <= 1.0f || !box->folds)
            return off_band ? CLS_OFFSCREEN : CLS_LEAF;
#else
        return off_band ? CLS_OFFSCREEN : CLS_LEAF;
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

/* The leaf list's sort key: the SORT_TILE x SORT_TILE tile of the band (from row row0) holding the
   leaf's first sample there (row-major) in the high word, the float bits of its leaf_nearest in the low word. Front
   to back within a tile, so hidden leaves still find their samples covered (early z), and tile by
   tile, so that consecutive leaves touch the same z-buffer lines (32-sample tiles did best;
   docs/architecture.md, "Leaves, tile by tile, front to back"). */
#if RATIONAL  /* depth = W / H >= W / WEIGHT_MAX: the least W so scaled bounds the leaf's depth */
#define NEAREST_SCALE * (1.0f / WEIGHT_MAX)
#else
#define NEAREST_SCALE
#endif
inline ulong leaf_key(const float W[16], sample_box box, uint ws, uint row0)
{
    uint tile = ((uint)max(box.j0, (int)row0) - row0) / SORT_TILE * ((ws + SORT_TILE - 1u) / SORT_TILE)
              + (uint)box.i0 / SORT_TILE;
#if AA_AREA  /* far to near, for Catmull's area averaging (area.h) */
    return ((ulong)tile << 32) | ~as_uint(leaf_nearest(W) NEAREST_SCALE);
#else
    return ((ulong)tile << 32) | as_uint(leaf_nearest(W) NEAREST_SCALE);
#endif
}

/* Splits an item into a work-item's private list of pool children (children appended at *nc), or
   lists it as a leaf (leaf[*nl], key[*nl]); counts its class in lstats. */
inline int step(__global const clip_patch* patches, work_item it, uint ws, uint hs, uint row0, uint rows, float near,
                __local uint* lstats, work_item* kids, int* nc, leaf_record* leaf, ulong* key, int* nl)
{
    float X[16], Y[16], W[16];
    sample_box box;
    int along_u = 1;
    int cls = classify(patches + it.patch, it, ws, hs, row0, rows, near, X, Y, W, &box, &along_u);
    atomic_inc(&lstats[cls]);
    if (cls == CLS_LEAF) {
#if AA_AREA
        /* A copy for each tile the box reaches (at most 2 x 2), its box cut to that tile: the
           work-item owning a tile then sees every leaf of its pixels, in one far-to-near order. */
        int top = max(box.j0, (int)row0), bottom = min(box.j0 + box.nj, (int)(row0 + rows));
        for (int y = top; y < bottom; y = (y - (int)row0) / SORT_TILE * SORT_TILE + SORT_TILE + (int)row0)
            for (int x = box.i0; x < box.i0 + box.ni; x = x / SORT_TILE * SORT_TILE + SORT_TILE) {
                int y1 = min(bottom, (y - (int)row0) / SORT_TILE * SORT_TILE + SORT_TILE + (int)row0);
                int x1 = min(box.i0 + box.ni, x / SORT_TILE * SORT_TILE + SORT_TILE);
                sample_box cut = {x, y, x1 - x, y1 - y, 0, 1.0f};
                leaf[*nl] = (leaf_record){it, cut.i0, cut.j0, cut.ni, cut.nj, 0, 1.0f};
                key[(*nl)++] = leaf_key(W, cut, ws, row0);
            }
#else
        leaf[*nl] = (leaf_record){it, box.i0, box.j0, box.ni, box.nj, box.folds, box.k2};
        key[(*nl)++] = leaf_key(W, box, ws, row0);
#endif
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
    uint row0, uint rows,                /* the band of sample rows the frame's buffers hold */
    float near)
{
#if RATIONAL  /* W is the depth times the weight: the plane W = near WEIGHT_MIN holds every point in front */
    near *= WEIGHT_MIN;
#endif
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
    leaf_record leaf[4 * LEAF_COPIES];  /* at most 4 of the 7 subpatches classified are leaves */
    ulong key[4 * LEAF_COPIES];
    int nh = 0, nq = 0, nc = 0, nl = 0;
    uint my_child = 0u, my_leaf = 0u;
    if (i < count) {
        step(patches, pool[first + i], ws, hs, row0, rows, near, lstats, halves, &nh, leaf, key, &nl);
        for (int h = 0; h < nh; ++h)
            step(patches, halves[h], ws, hs, row0, rows, near, lstats, quarters, &nq, leaf, key, &nl);
        for (int q = 0; q < nq; ++q)
            step(patches, quarters[q], ws, hs, row0, rows, near, lstats, kids, &nc, leaf, key, &nl);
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

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
