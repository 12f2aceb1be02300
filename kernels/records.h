/* Records shared by every stage. Each struct has one numpy mirror in host/records.py; the host checks
   the two layouts against each other (kernel layout_check in layout.cl) before the first render. */
#ifndef PATCHCL_RECORDS_H
#define PATCHCL_RECORDS_H

/* A subpatch of patch `patch`: the parameter rectangle
   [u0, u0+1] * 2^-lu  x  [v0, v0+1] * 2^-lv, kept as integers so deep subdivision stays exact.
   levels packs lu (bits 0-7), lv (bits 8-15) and the number of eye splits so far (bits 16-23). */
typedef struct {
    uint patch;
    uint u0;
    uint v0;
    uint levels;
} work_item;

#define LEVEL_U(l)    ((l) & 0xffu)
#define LEVEL_V(l)    (((l) >> 8) & 0xffu)
#define EYE_SPLITS(l) (((l) >> 16) & 0xffu)

/* A patch in raster-homogeneous space: raster position (x/w, y/w) in sample units, depth w.
   Control point k = 4*i + j, i along u, j along v. */
typedef struct {
    float x[16];
    float y[16];
    float w[16];
} clip_patch;

/* A patch in world orientation, translated so that the eye is at the origin. */
typedef struct {
    float x[16];
    float y[16];
    float z[16];
} world_patch;

/* The z-buffer's record of a sample's winning leaf: the patch, the hit's (u, v) on it (the leaf's
   parameter centre, or with REFINE the Newton solution at the sample), the leaf's levels (its
   parameter rectangle is 2^-lu x 2^-lv: the texture filter footprint) and, with REFINE, the unit
   world normal at the hit (0 where shading must derive it from the patch: without REFINE, and
   where dP/du x dP/dv vanishes). */
typedef struct {
    uint patch;
    float u;
    float v;
    uint levels;
    float normal[3];
    uint pad;
} hit_record;

/* One sample written by a leaf: which, the key's depth, the hit's parameter (s, t) in the leaf's
   own rectangle ([0, 1]^2 is the leaf) and its normal as in hit_record. A chunk item has
   LEAF_SAMPLES slots; unused ones, after the last written, start with NO_SAMPLE. */
typedef struct {
    uint sample;
    uint depth_bits;
    float s;
    float t;
    float normal[3];
    uint pad;
} leaf_slot;

#define NO_SAMPLE 0xffffffffu

/* A listed leaf (bound_split -> write_leaves): the subpatch and what classify found of it (its
   sample box, whether it folds or is pinched, its net scale), so that it is not classified again. */
typedef struct {
    work_item item;
    int i0, j0, ni, nj;
    int folds;
    float k2;
} leaf_record;

/* Phong material (see host/scene.py for the meaning of each field). */
typedef struct {
    float color[3];
    float ka;
    float kd;
    float ks;
    float specular_color[3];
    float exponent;
} material;

/* What happened to each subpatch: one counter each in the statistics (host/records.py: STAT_NAMES). */
#define CLS_LEAF        0   /* bound holds one sample: written */
#define CLS_EMPTY       1   /* bound on screen but holds no sample point: dropped */
#define CLS_OFFSCREEN   2   /* bound misses the image */
#define CLS_BEHIND      3   /* wholly behind the near plane */
#define CLS_SPLIT       4   /* split in two along the larger screen extent */
#define CLS_EYE_SPLIT   5   /* straddles the near plane: split without a screen bound */
#define CLS_EYE_DISCARD 6   /* still straddles after MAX_EYE_SPLITS eye splits: discarded */
#define CLS_DEPTH_LIMIT 7   /* holds several samples at MAX_LEVEL in both directions: discarded */
#define CLS_PRECISION   8   /* holds several samples, but its bound stopped shrinking (float32): discarded */
#define CLS_OVERFLOW    9   /* children that did not fit the pool (the host prevents this) */
#define NCLASSES        10
#define STAT_SAMPLES    10  /* samples written (a leaf may write several, or with REFINE none) */
#define STAT_REJECTED   11  /* REFINE: samples in a leaf's bound that its surface does not reach
                               (outside its net's slabs, or no Newton root on the leaf) */
#define STAT_OCCLUDED   12  /* samples in a leaf's bound skipped because the z-buffer already held a
                               key nearer than any point of the leaf (early z, before the slabs) */
#define STAT_COVERED    13  /* samples that were empty when a leaf wrote them: the covered samples */
#define STAT_MAX_ERROR  14  /* float bits of the largest screen distance, in samples, between a written
                               sample and the projection of the surface point recorded for it */
#define NSTATS          15

#endif
