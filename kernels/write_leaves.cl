/* The leaf writes, the third stage (thesis chapter 5): each leaf writes the samples its bound
   holds into the z-buffer, skipping those outside its net's slabs or already behind a nearer key
   (early z), with Newton's refinement at each sample (refine.h) where REFINE is on. Two device
   paths, chosen by OWNED_TILES (RenderOptions.leaf_writes):
     write_tiles   (OWNED_TILES 1, CPUs' default) a band of tiles along a row a work-item, plain
                   z-buffer writes, each sample the leaf wins shaded at once (shading.h), so no
                   hit records and no shading pass;
     write_leaves  (OWNED_TILES 0, GPUs' default) a leaf a work-item, atomic z-buffer writes, the
                   hits into leaf slots for commit.cl, then shade.cl.
   In: the patches (clip and world), the leaf list and its tile order (leaf_sort.cl). Out: the
   z-buffer and either the frame's outputs (write_tiles) or the leaf slots (write_leaves).

   Compile-time constants (host/device.py: kernel_defines):
     LEAF_SAMPLES    uint  most samples one leaf writes (host/device.py: leaf_samples)
     REFINE          0|1   1: each sample of a leaf is solved for by Newton (refine.h: refine8),
                           giving its exact depth and (u, v), and is written only where the surface
                           reaches it; 0: every sample in the bound gets the leaf's centre
     REFINE_TOL, REFINE_ITERATIONS, EDGE_TOL  see refine.h
     FOLD_STARTS_S, FOLD_STARTS_T  a folding leaf's 8 Newton starts (host/bezier.py)
     SUBDIVISION     see bound_split.cl (subpatch.h)
     OWNED_TILES     0|1   the path, above
     SORT_TILE       uint  the side of the screen tiles (leaf_key); at least a leaf box's side,
                           MAX_LEAF_SIZE + 1 samples (host/device.py)
     ZBUF_ATOMIC64, ZBUF_RELAXED_LOAD  see zbuffer.h
     N_DISTANT, N_POINT, HAS_SPECULAR, SPECULAR_POWER, SPECULAR_CUTOFF, TWO_SIDED, AOV_NORMAL, AOV_UV,
     HIT_FOOTPRINT         see shading.h (write_tiles shades the samples it wins)
     JITTER          0|1   stratified samples (shading.h: sample_jitter); only with REFINE
     RATIONAL        0|1   some pieces are rational (piece_w: their Bezier weights): clip and world
                           patches hold the weighted points, W = depth * H; Newton's root's depth is
                           W / H (H from the weights at its (u, v)), the near plane exact there and
                           NEAR_LO (near * WEIGHT_MIN) before; the normal rational_normal8's
     WEIGHT_MIN, WEIGHT_MAX  float  the least and largest weight (bound_split.cl too)
     CULL            0|1   some pieces show one side only (Scene.patch_cull, piece_cull): a sample is
                           kept where cull * det < 0, det the Jacobian's determinant of the piece's
                           projection (refine.h: refine8; without REFINE and in area averaging the
                           leaf centre's), i.e. where the normal dP/du x dP/dv faces the viewer for
                           cull +1 and faces away for -1
     PREFETCH        0|1   write_tiles prefetches each leaf's record and the lines its box writes
                           (PoCL on x86: __builtin_prefetch)
     TARGET_ARCH     see target.h */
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
#include "subpatch.h"
#include "refine.h"
#include "area.h"
#if AA_AREA && !OWNED_TILES
#error "AA_AREA: the leaves of a pixel are taken in order by the work-item owning it (OWNED_TILES)"
#endif

#if CULL  /* the argument of both kernels, and a piece's sign */
#define CULL_ARG , __global const char* piece_cull  /* in: per piece 0 (both sides), +1 or -1 (Scene.patch_cull) */
#define CULL_OF(piece) ((int)piece_cull[piece])
#define CULL_PASS , piece_cull
#else
#define CULL_ARG
#define CULL_OF(piece) 0
#define CULL_PASS
#endif

#if RATIONAL  /* the argument of both kernels, and a piece's weights */
#define WEIGHTS_ARG , __global const float* piece_w  /* in: per piece its 16 Bezier weights (Scene.patch_weights) */
#define WEIGHTS_OF(piece) (piece_w + 16u * (piece))
#define WEIGHTS_PASS , piece_w
#define NEAR_LO(near) ((near) * WEIGHT_MIN)
#else
#define WEIGHTS_ARG
#define WEIGHTS_OF(piece) ((__global const float*)0)
#define WEIGHTS_PASS
#define NEAR_LO(near) (near)
#endif

/* Whether the leaf's parameter centre lies on the side `cull` keeps (cull 0: every side). */
inline bool centre_kept(const float X[16], const float Y[16], const float W[16], int cull)
{
    if (!cull) return true;
    float3 xc = centre_partials(X), yc = centre_partials(Y), wc = centre_partials(W);
    float x = xc.x / wc.x, y = yc.x / wc.x;
    float det = (xc.y - x * wc.y) * (yc.z - y * wc.z) - (xc.z - x * wc.z) * (yc.y - y * wc.y);
    return (float)cull * det < 0.0f;
}

#define HULL_MARGIN 0.01f  /* samples: beyond REFINE_TOL and the EDGE_TOL overhang (3e-5 of a leaf) */

/* normalize(pu x pv) in lanes, each tangent scaled to about 1 first (no underflow or overflow at any
   scene scale); 0 where the cross product vanishes against the tangents. Returns the lanes (-1)
   where it does not. */
inline lane_mask unit_normal8(lanes pu[3], lanes pv[3], lanes n[3])
{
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
    return unit_normal8(pu, pv, n);
}

#if RATIONAL
/* The unit normal of a rational patch at (u, v) in lanes: Q = sum B B w (P - eye) (the world
   patch, homogeneous) and H = sum B B w (its weights), P - eye = Q / H, so that the tangents are
   (Q_u H - Q H_u) / H^2 and (Q_v H - Q H_v) / H^2; as world_normal8 otherwise. */
inline lane_mask rational_normal8(__global const world_patch* world, __global const float* wts, lanes u, lanes v,
                                  lanes n[3])
{
    lanes Bu[4], Du[4], Bv[4], Dv[4];
    cubic_basis(u, Bu, Du); cubic_basis(v, Bv, Dv);
    lanes3 h = component_partials(wts, Bu, Du, Bv, Dv);
    lanes3 q[3] = {component_partials(world->x, Bu, Du, Bv, Dv), component_partials(world->y, Bu, Du, Bv, Dv),
                   component_partials(world->z, Bu, Du, Bv, Dv)};
    lanes pu[3], pv[3];
    for (int c = 0; c < 3; ++c) {
        pu[c] = q[c].y * h.x - q[c].x * h.y;
        pv[c] = q[c].z * h.x - q[c].x * h.z;
    }
    return unit_normal8(pu, pv, n);
}
#endif

/* Sample (box.i0 + col, box.j0 + row)'s position along axis 0 (x) or 1 (y) relative to the box's
   first sample cell's centre (i0 + 0.5, j0 + 0.5): col (row) on the grid, plus its jitter's offset
   from the cell's centre with JITTER (shading.h: sample_jitter). */
inline float sample_offset(sample_box box, int col, int row, uint axis)
{
#if JITTER
    return (float)(axis ? row : col) + sample_jitter((uint)(box.i0 + col), (uint)(box.j0 + row), axis) - 0.5f;
#else
    return (float)(axis ? row : col);
#endif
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
#if AA_AREA
    area_state area;
#endif
} frame_sink;
typedef const frame_sink* leaf_out;
#else
typedef __global leaf_slot* leaf_out;
#endif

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
/* Where PREFETCH (PoCL on x86), the key and output lines a leaf's box covers, prefetched for writing
   once it is known to write some: the clear's non-temporal stores leave no output line in the
   caches, the keys of the last frame are not in them either, and each leaf's first stores to a line
   had waited on it. */
inline void prefetch_outputs(const frame_outputs* o, __global ulong* zbuf, sample_box box, int r_lo, int r_hi,
                             uint ws, uint row0)
{
#if PREFETCH
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE;
    for (int row = r_lo; row < r_hi; ++row) {
        uint j = (uint)(box.j0 + row) - row0, s0 = j * ws + (uint)box.i0, s1 = s0 + (uint)box.ni - 1u;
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
#endif

#if OWNED_TILES
/* A leaf's one colour without refinement, and with Catmull's area averaging: shade's, at the
   patch's point and normal at the leaf's parameter centre; that normal and clamped (u, v) too. */
inline float3 shade_centre(__global const clip_patch* patch, __global const world_patch* world, work_item it,
                           item_rect rect, leaf_out out, const material* m, float3* nrm, float* u, float* v)
{
    hit_record h = hit_at(it, rect, 0.5f, 0.5f, 0.0f, 0.0f, 0.0f);
    *u = clamp(h.u, 0.0f, 1.0f);
    *v = clamp(h.v, 0.0f, 1.0f);
    float3 c[16], p;
    world_points(world, c);
    *nrm = patch_normal(c, *u, *v, &p);
    lanes3 col = shade_hit(&out->sh, m, (shading_hit){splat3(p), splat3(*nrm), (lanes)h.u, (lanes)h.v,
                                                      FOOTPRINT_AT(patch, (lanes)h.u, (lanes)h.v), it.patch,
                                                      (lane_mask)(-1)});
    return (float3)(col.x.s0, col.y.s0, col.z.s0);
}
#endif

#if AA_AREA
/* Catmull's area averaging (area.h): the leaf shaded once at its centre, its corners' quadrilateral
   clipped to each pixel of its box in the band, its colour added there by area; the z-buffer keeps
   the nearest leaf centre among those overlapping a pixel, for its depth, normal and (u, v). */
inline void area_leaf(__global const clip_patch* patch, sample_box box, work_item it,
                      __global const world_patch* world, uint ws, uint row0, uint rows, float near,
                      __global ulong* zbuf, leaf_out out, leaf_counts* c, int cull)
{
    float X[16], Y[16], W[16];
    subpatch(patch, it.u0, LEVEL_U(it.levels), it.v0, LEVEL_V(it.levels), X, Y, W);
    if (!centre_kept(X, Y, W, cull)) {  /* the side this piece does not show */
        ++c->rejected;
        return;
    }
    const int corner[4] = {0, 12, 15, 3};  /* (u, v) = (0, 0), (1, 0), (1, 1), (0, 1) */
    float2 q[4];
    for (int k = 0; k < 4; ++k) {
        float w = W[corner[k]];
        if (!(w > near)) {  /* a leaf reaching behind the near plane: too small to see */
            ++c->rejected;
            return;
        }
        q[k] = (float2)(X[corner[k]] / w, Y[corner[k]] / w);
    }
    const material m = out->sh.materials[out->sh.patch_material[it.patch]];
    float3 nrm;
    float u, v;
    float3 rgb = shade_centre(patch, world, it, rect_of(it), out, &m, &nrm, &u, &v);
    uint depth_bits = as_uint(fmax(centre_value(W), nextafter(near, INFINITY)));
    uint payload = item_hash(it.patch, it.u0, it.v0, it.levels), surface = out->area.surface[it.patch] << 1;
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE;
    int r_lo = max((int)row0 - box.j0, 0), r_hi = min(box.nj, (int)(row0 + rows) - box.j0);
    for (int row = r_lo; row < r_hi; ++row)
        for (int col = 0; col < box.ni; ++col) {
            uint i = (uint)(box.i0 + col), j = (uint)(box.j0 + row);
            float2 rel[4];
            for (int k = 0; k < 4; ++k) rel[k] = q[k] - (float2)((float)i, (float)j);
            float a = clipped_area(rel);
            if (a == 0.0f) continue;
            uint px = (j - row0) * ws + i;
            area_add(&out->area, out->o.color, out->o.alpha, px, rgb, fabs(a), surface | (a > 0.0f), it.patch);
            ++c->written;
            ulong old = zbuffer_write_owned(zbuf, out->mask, ZBUF_INDEX(i, j - row0, tiles_x), depth_bits, payload);
            c->covered += old == ZBUF_EMPTY;
            if (zkey(depth_bits, payload) < old)
                write_hit(&out->o, px, as_float(depth_bits), nrm, it.patch, u, v);
        }
}
#endif

/* Write a leaf's samples in the band (sample rows row0 .. row0 + rows - 1, which the z-buffer and
   the outputs hold) into the z-buffer, and those not already behind a nearer key into its out
   (leaf_out); counts the samples written, rejected and (REFINE) occluded. The box is the whole
   frame's: its origin (Newton's) is the same whatever the band. */
inline void write_leaf(__global const clip_patch* patch, sample_box box, work_item it, uint nearest,
                       __global const world_patch* world, uint ws, uint row0, uint rows, float near,
                       __global ulong* zbuf, leaf_out out, leaf_counts* c, int cull, __global const float* wts)
{
#if AA_AREA
    area_leaf(patch, box, it, world, ws, row0, rows, near, zbuf, out, c, cull);
    return;
#endif
#if OWNED_TILES
    const material m = out->sh.materials[out->sh.patch_material[it.patch]];
#endif
    uint payload = item_hash(it.patch, it.u0, it.v0, it.levels);
    item_rect rect = rect_of(it);
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE;
    uint lu = LEVEL_U(it.levels), lv = LEVEL_V(it.levels);
    /* the box's rows in the band; the host sizes LEAF_SAMPLES to hold every leaf */
    int r_lo = max((int)row0 - box.j0, 0);
    int r_hi = min(min(box.nj, (int)(row0 + rows) - box.j0), r_lo + (int)LEAF_SAMPLES / box.ni);
    int count = (r_hi - r_lo) * box.ni;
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
    for (int row = r_lo; row < r_hi; ++row) {
        uint j = (uint)(box.j0 + row) - row0;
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
    for (int k = 0, col = 0, row = r_lo; k < count; ++k, col = col + 1 < box.ni ? col + 1 : 0, row += !col) {
        int open = zbuffer_depth_bits(zbuf, ZBUF_INDEX((uint)(box.i0 + col), (uint)(box.j0 + row) - row0, tiles_x)) >= nearest;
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
    prefetch_outputs(&out->o, zbuf, box, r_lo, r_hi, ws, row0);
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
        float fx = sample_offset(box, col, row, 0u), fy = sample_offset(box, col, row, 1u);
        float a = nu_x * fx + nu_y * fy, b = nv_x * fx + nv_y * fy;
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
        vstore8(ZBUF_INDEX(convert_uint8(box.i0 + col), convert_uint8(box.j0 + row) - row0, tiles_x), 0, I);
#if JITTER
        float JX[8], JY[8];
        for (int l = 0; l < 8; ++l) {
            JX[l] = sample_jitter((uint)(box.i0 + (K[l] & 0xff)), (uint)(box.j0 + (K[l] >> 8)), 0u);
            JY[l] = sample_jitter((uint)(box.i0 + (K[l] & 0xff)), (uint)(box.j0 + (K[l] >> 8)), 1u);
        }
        lanes jx = vload8(0, JX), jy = vload8(0, JY);
        lanes sx = convert_float8(col) + jx - 0.5f, sy = convert_float8(row) + jy - 0.5f;
#else
        lanes sx = convert_float8(col), sy = convert_float8(row);
#endif
        lanes a, b, s, t, depth, err;
        linear_start(Xc, Yc, Wc, sx, sy, &a, &b);
        if (box.folds) {  /* lane 0 keeps the linear start, the others spread over the leaf */
            lane_mask first = (lane_mask)(-1, 0, 0, 0, 0, 0, 0, 0);
            a = select((lanes)(FOLD_STARTS_S), a, first);
            b = select((lanes)(FOLD_STARTS_T), b, first);
        }
        lanes jac;
        lane_mask hit = refine8(Xp, Yp, Wp, a, b, sx, sy, k2 * NEAR_LO(near), &s, &t, &depth, &err, &jac);
        if (!box.folds)  /* the lanes past the group's samples repeat its last one */
            hit &= (int8)(0, 1, 2, 3, 4, 5, 6, 7) < lanes_used;
        if (cull)  /* the side this piece shows (CULL) */
            hit &= isless((float)cull * jac, (lanes)0.0f);
        if (!any(hit)) {  /* nothing to shade or write */
            c->rejected += (uint)(box.folds ? 1 : lanes_used);
            continue;
        }
        depth /= k2;
        s = clamp(s, 0.0f, 1.0f);
        t = clamp(t, 0.0f, 1.0f);
        /* The hit's (u, v) on the patch, as commit records it, and the normal there. */
        lanes nw[3];
#if RATIONAL  /* the depth is W / H; the exact near plane */
        {
            lanes Bu[4], Du[4], Bv[4], Dv[4];
            cubic_basis(rect.u0 + s * rect.su, Bu, Du); cubic_basis(rect.v0 + t * rect.sv, Bv, Dv);
            depth /= component_partials(wts, Bu, Du, Bv, Dv).x;
            hit &= isgreater(depth, (lanes)near);
            if (!any(hit)) {
                c->rejected += (uint)(box.folds ? 1 : lanes_used);
                continue;
            }
        }
        lane_mask curved = rational_normal8(world, wts, rect.u0 + s * rect.su, rect.v0 + t * rect.sv, nw);
#else
        lane_mask curved = world_normal8(du, dv, rect.u0 + s * rect.su, rect.v0 + t * rect.sv, nw);
#endif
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
                    float3 p, nl = patch_normal(c, u, v, &p);
                    NX[l] = nl.x; NY[l] = nl.y; NZ[l] = nl.z;
                }
        }
#if JITTER  /* as shade.cl: sample (i, j) at (i + jitter, j + jitter) */
        lanes px = convert_float8(box.i0 + col) + jx, py = convert_float8(box.j0 + row) + jy;
#else
        lanes px = convert_float8(box.i0 + col) + 0.5f, py = convert_float8(box.j0 + row) + 0.5f;
#endif
        lanes hu = rect.u0 + s * rect.su, hv = rect.v0 + t * rect.sv;
        shading_hit sample_hit = {ray_point(&out->sh, px, py, depth), (lanes3){vload8(0, NX), vload8(0, NY), vload8(0, NZ)},
                                  hu, hv, FOOTPRINT_AT(patch, hu, hv), it.patch, hit};
        lanes3 rgb = shade_hit(&out->sh, &m, sample_hit);
        vstore8(rgb.x, 0, CR); vstore8(rgb.y, 0, CG); vstore8(rgb.z, 0, CB);
        vstore8(convert_uint8((box.j0 + row - (int)row0) * (int)ws + box.i0 + col), 0, PX);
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
    if (!centre_kept(X, Y, W, cull)) {  /* the side this piece does not show */
        c->rejected += (uint)nc;
        return;
    }
    float wc = centre_value(W);
    uint depth_bits = as_uint(fmax(wc, nextafter(near, INFINITY)));
    float xc = centre_value(X) / wc, yc = centre_value(Y) / wc;
    float3 nrm = (float3)(0.0f), rgb = (float3)(0.0f);
#if OWNED_TILES
    {
        float u, v;
        rgb = shade_centre(patch, world, it, rect, out, &m, &nrm, &u, &v);
    }
#endif
    for (int q = 0; q < nc; ++q) {
        int k = cand[q], a = k & 0xff, b = k >> 8;
        uint i = (uint)(box.i0 + a), j = (uint)(box.j0 + b);
        float sx = (float)i + 0.5f, sy = (float)j + 0.5f;
        c->max_err = fmax(c->max_err, wc > near ? hypot(xc - sx, yc - sy) : INFINITY);
        write_sample(zbuf, out, &n, c, it, rect, payload, ZBUF_INDEX(i, j - row0, tiles_x), depth_bits, 0.5f, 0.5f,
                     nrm.x, nrm.y, nrm.z, (j - row0) * ws + i, rgb.x, rgb.y, rgb.z);
    }
#endif
#if !OWNED_TILES
    if (n < LEAF_SAMPLES)
        out[n].sample = NO_SAMPLE;
#endif
}

/* A listed leaf, whose leaf_nearest has the float bits `nearest` (its sort key's low word). */
inline void write_listed(__global const clip_patch* patches, leaf_record r, uint nearest,
                         __global const world_patch* world, uint ws, uint row0, uint rows, float near,
                         __global ulong* zbuf, leaf_out out, leaf_counts* c CULL_ARG WEIGHTS_ARG)
{
    work_item it = r.item;
    sample_box box = {r.i0, r.j0, r.ni, r.nj, r.folds, r.k2};
    write_leaf(patches + it.patch, box, it, nearest, world + it.patch, ws, row0, rows, near, zbuf, out, c,
               CULL_OF(it.patch), WEIGHTS_OF(it.patch));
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
    __global ulong* zbuf,                /* in/out: the z-buffer, ws * rows keys and their mask (ZBUF_MASK) */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    uint row0, uint rows,                /* the band of sample rows the z-buffer and outputs hold */
    float near,
    __global const world_patch* world    /* in: every patch, world axes, eye at the origin (normals) */
    CULL_ARG WEIGHTS_ARG,
    SHADING_ARGS,
    OUTPUT_ARGS                          /* in/out: the frame's pixels (shading.h) */
    AREA_ARGS)                           /* in/out: the pixels' runs (area.h), where AA_AREA */
{
    const frame_sink sink = {SHADING_FROM_ARGS(ws, hs), OUTPUTS_FROM_ARGS, ZBUF_MASK(zbuf, ws, rows) AREA_FROM_ARGS};
    uint tiles_x = (ws + SORT_TILE - 1u) / SORT_TILE, tiles_y = (rows + SORT_TILE - 1u) / SORT_TILE;
    uint bands = (tiles_x + band - 1u) / band, half_b = (bands - cx + 1u) / 2u, i = get_global_id(0);
    uint b = cx + 2u * (i % half_b), ty = cy + 2u * (i / half_b);
    if (ty >= tiles_y) return;
    leaf_counts c = {0u, 0u, 0u, 0u, 0.0f};
    /* The band's leaves are consecutive in tile_keys. The list is in the order bound_split appended
       it, so each leaf's record is a cache miss: where PREFETCH it is prefetched two leaves ahead. */
    uint k = tile_start[ty * tiles_x + b * band], end = tile_end[ty * tiles_x + min((b + 1u) * band, tiles_x) - 1u];
    for (; k < end; ++k) {
#if PREFETCH
        if (k + 2u < end) {
            __global const leaf_record* ahead = leaves + (uint)tile_keys[k + 2u];
            __builtin_prefetch(ahead);
            __builtin_prefetch((__global const char*)(ahead + 1) - 1);
        }
#endif
        ulong key = tile_keys[k];
        write_listed(patches, leaves[(uint)key], (uint)(key >> 32), world, ws, row0, rows, near, zbuf, &sink, &c
                     CULL_PASS WEIGHTS_PASS);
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
    __global ulong* zbuf,                /* in/out: the z-buffer, ws * rows keys */
    __global uint* stats,                /* in/out: NSTATS counters */
    uint ws, uint hs,                    /* sample grid */
    uint row0, uint rows,                /* the band of sample rows the z-buffer holds */
    float near,
    __global const world_patch* world    /* in: every patch, world axes, eye at the origin (normals) */
    CULL_ARG WEIGHTS_ARG)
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
        write_listed(patches, leaves[(uint)key], (uint)(key >> 32), world, ws, row0, rows, near, zbuf,
                     slots + (size_t)LEAF_SAMPLES * i, &c CULL_PASS WEIGHTS_PASS);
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

#ifdef TARGET_ARCH
#pragma clang attribute pop
#endif
