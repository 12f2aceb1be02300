/* Phong shading (thesis chapter 5) and the frame's outputs, shared by the two places that shade:
   shade.cl (deferred: a pixel a work-item reads its winning record; GPUs) and bound_split.cl
   (write_tiles, CPUs: the samples a leaf wins are shaded at once, 8 in lanes, with no hit records
   written and read back). The includer defines `lanes` (float, or float8) and `lane_mask` (int, or
   int8) first: every function here is written so that it means the same for one lane and for 8
   (comparisons through isgreater and select, no branches on lanes); on PoCL the two give the same
   bits (tests/test_render.py compares the CPU's and the GPU's paths).

   Compile-time constants (host/device.py: kernel_defines):
     N_DISTANT     int   distant lights; lights[] holds (colour * intensity, unit vector to light);
                         -1: the count is the argument n_distant (the everything-on build)
     N_POINT       int   point lights, after the distant ones: (colour * intensity, position - eye);
                         -1: the argument n_point
     HAS_SPECULAR  0|1   any material with ks > 0 lit by a distant or point light
     SPECULAR_POWER int  the Phong exponent of every material with ks > 0, an integer: rv^e by
                         repeated squaring, unrolled (0: exp2(e log2 rv) with each material's e)
     SPECULAR_CUTOFF float  2^(-100 / SPECULAR_POWER)
     TWO_SIDED     0|1   turn the normal towards the viewer before lighting
     AOV_NORMAL    0|1   write the unflipped world normal
     AOV_UV        0|1   write the piece index and the hit's (u, v) on it (the host maps them to
                         the patch and its (u, v) in float64: host/render.py)
     HIT_FOOTPRINT 0|1   fill each hit's footprint in (u, v) (hit_footprint); on only where
                         shading reads it (no shading does yet)
     NONTEMPORAL_STORES 0|1  the clear's background in non-temporal stores (STORE8; PoCL on x86)
     JITTER        0|1   stratified samples: sample (i, j) of the sample grid at (i + sample_jitter(i,
                         j, 0), j + sample_jitter(i, j, 1)), else at (i + 0.5, j + 0.5)
     TEXTURE, TEXTURE_AREA, TEXTURE_MIP  0|1  textures, their summed-area tables and their
                         pyramids (texture.h), each where a material the scene uses needs it
     N_SPOT        int   spot lights (spots[]: host/shadow.py, spot_records); -1: the argument n_spot
     SHADOWS       0|1   some spot light has a shadow map (shadow_maps[]): percentage-closer lookups */
#ifndef PATCHCL_SHADING_H
#define PATCHCL_SHADING_H

#if N_DISTANT < 0
#define LIGHTS_DISTANT (sh->n_distant)
#else
#define LIGHTS_DISTANT N_DISTANT
#endif
#if N_POINT < 0
#define LIGHTS_POINT (sh->n_point)
#else
#define LIGHTS_POINT N_POINT
#endif
#if N_SPOT < 0
#define LIGHTS_SPOT (sh->n_spot)
#else
#define LIGHTS_SPOT N_SPOT
#endif

/* What shading reads, the same for every pixel of the frame (kernel arguments SHADING_ARGS). */
#define SHADING_ARGS                                                                                  \
    __global const uint* patch_material,     /* in: material index per patch (piece) */              \
    __global const material* materials,      /* in */                                                 \
    __global const float* lights,            /* in: distant then point lights, 6 floats each */      \
    int n_distant, int n_point,              /* light counts, read where N_DISTANT/N_POINT are -1 */ \
    float4 ambient,                          /* sum of the ambient lights (colour * intensity) */    \
    float focal,                             /* focal length in pixels */                             \
    float4 right, float4 up, float4 back     /* camera axes in world space (camera_from_world rows) */ \
    TEXTURE_ARGS SPOT_ARGS
#define SHADING_FROM_ARGS(width, height)                                                              \
    {patch_material, materials, lights, n_distant, n_point, ambient, focal, 0.5f * (float)(width),    \
     0.5f * (float)(height), right, up, back TEXTURE_FROM_ARGS SPOT_FROM_ARGS}
#if N_SPOT != 0  /* spot lights, and their shadow maps */
#define SPOT_ARGS                                                                                     \
    , __global const float* spots,           /* in: SPOT_FLOATS a spot light (host/shadow.py) */       \
    int n_spot,                              /* spot lights, read where N_SPOT is -1 */               \
    __global const float* shadow_maps        /* in: every map's depths, row by row */
#define SPOT_FROM_ARGS , spots, n_spot, shadow_maps
#else
#define SPOT_ARGS
#define SPOT_FROM_ARGS
#endif
#if TEXTURE  /* texture.h */
#define TEXTURE_ARGS                                                                                  \
    , __global const uint* tex_info,         /* in: 8 a material (host/texture.py: DeviceTextures) */  \
    __global const float4* texels,           /* in: every texture's texels, row by row */             \
    __global const float4* tex_tables,       /* in: the summed-area tables (filter area) */           \
    __global const float4* tex_means,        /* in: each material's texture's mean */                 \
    __global const float* piece_st           /* in: 8 a piece: (s, t) at its corners */
#define TEXTURE_FROM_ARGS , tex_info, texels, tex_tables, tex_means, piece_st
#else
#define TEXTURE_ARGS
#define TEXTURE_FROM_ARGS
#endif

typedef struct {
    __global const uint* patch_material;
    __global const material* materials;
    __global const float* lights;
    int n_distant, n_point;
    float4 ambient;
    float focal, half_w, half_h;
    float4 right, up, back;
#if TEXTURE
    __global const uint* tex_info;
    __global const float4* texels;
    __global const float4* tables;
    __global const float4* means;
    __global const float* piece_st;
#endif
#if N_SPOT != 0
    __global const float* spots;
    int n_spot;
    __global const float* shadow_maps;
#endif
} shading;

#define LANE_COUNT ((int)(sizeof(lanes) / sizeof(float)))
typedef union { lanes v; float f[LANE_COUNT]; } lane_floats;  /* a lane's value each (gathers) */
typedef union { lane_mask v; int i[LANE_COUNT]; } lane_ints;

/* The outputs, [row][column] arrays (kernel arguments OUTPUT_ARGS; host/shade.py allocates only
   those asked for). */
#if AOV_NORMAL
#define OUTPUT_ARG_NORMAL , __global float* normal  /* out: 3 floats per pixel, 0 where empty */
#define OUTPUT_NORMAL , normal
#else
#define OUTPUT_ARG_NORMAL
#define OUTPUT_NORMAL
#endif
#if AOV_UV
#define OUTPUT_ARG_UV , __global float* patch_uv  /* out: piece, u, v per pixel; -1, 0, 0 where empty */
#define OUTPUT_UV , patch_uv
#else
#define OUTPUT_ARG_UV
#define OUTPUT_UV
#endif
#define OUTPUT_ARGS                                                                                   \
    __global float* color,                   /* out: linear colour, 3 floats per pixel */             \
    __global float* alpha,                   /* out: coverage, 1 or 0 */                              \
    __global float* depth                    /* out: Z, +inf where empty */                           \
    OUTPUT_ARG_NORMAL OUTPUT_ARG_UV
#define OUTPUTS_FROM_ARGS {color, alpha, depth OUTPUT_NORMAL OUTPUT_UV}

typedef struct {
    __global float* color;
    __global float* alpha;
    __global float* depth;
#if AOV_NORMAL
    __global float* normal;
#endif
#if AOV_UV
    __global float* patch_uv;
#endif
} frame_outputs;

/* Pixel s's depth Z, unflipped unit normal n and the hit's piece and (u, v), its colour and alpha
   left as they are (area.h). */
inline void write_hit(const frame_outputs* o, uint s, float z, float3 n, uint piece, float u, float v)
{
    o->depth[s] = z;
#if AOV_NORMAL
    vstore3(n, s, o->normal);
#endif
#if AOV_UV
    vstore3((float3)((float)piece, u, v), s, o->patch_uv);
#endif
}

/* Pixel s hit: its colour, and as write_hit. */
inline void write_pixel(const frame_outputs* o, uint s, float3 col, float z, float3 n, uint piece, float u, float v)
{
    vstore3(col, s, o->color);
    o->alpha[s] = 1.0f;
    write_hit(o, s, z, n, piece, u, v);
}

inline void write_background(const frame_outputs* o, uint s, float3 background)
{
    vstore3(background, s, o->color);
    o->alpha[s] = 0.0f;
    o->depth[s] = INFINITY;
#if AOV_NORMAL
    vstore3((float3)(0.0f), s, o->normal);
#endif
#if AOV_UV
    vstore3((float3)(-1.0f, 0.0f, 0.0f), s, o->patch_uv);
#endif
}

/* 8 floats at p, p 32-byte aligned when `aligned`: a non-temporal store where NONTEMPORAL_STORES
   (clang on x86-64 only, host/device.py: device_traits; no read for ownership of the line, and no
   cache pollution; weakly ordered: the writer fences after them, frame.cl: clear_frame), else
   vstore8. */
#if NONTEMPORAL_STORES
#define STORE8(v, p, aligned)                                                                          \
    do {                                                                                               \
        if (aligned) __builtin_nontemporal_store((v), (__global float8*)(p));                          \
        else vstore8((v), 0, (p));                                                                     \
    } while (0)
#else
#define STORE8(v, p, aligned) vstore8((v), 0, (p))
#endif

/* Pixels s .. s + 7 background: vector stores (not write_background per pixel). */
inline void write_background8(const frame_outputs* o, uint s, float3 bg)
{
    int al = (s & 7u) == 0u;  /* the planes start on pages */
    float8 c0 = (float8)(bg.x, bg.y, bg.z, bg.x, bg.y, bg.z, bg.x, bg.y);
    STORE8(c0, o->color + 3 * s, al);
    STORE8(c0.s23456723, o->color + 3 * s + 8, al);
    STORE8(c0.s12345612, o->color + 3 * s + 16, al);
    STORE8((float8)(0.0f), o->alpha + s, al);
    STORE8((float8)(INFINITY), o->depth + s, al);
#if AOV_NORMAL
    for (int k = 0; k < 3; ++k) STORE8((float8)(0.0f), o->normal + 3 * s + 8 * k, al);
#endif
#if AOV_UV
    float8 q0 = (float8)(-1.0f, 0.0f, 0.0f, -1.0f, 0.0f, 0.0f, -1.0f, 0.0f);
    STORE8(q0, o->patch_uv + 3 * s, al);
    STORE8(q0.s23456723, o->patch_uv + 3 * s + 8, al);
    STORE8(q0.s12345612, o->patch_uv + 3 * s + 16, al);
#endif
}

typedef struct { lanes x, y, z; } lanes3;

/* A float3 in every lane (explicit: no implicit scalar-to-vector widening in initialisers). */
inline lanes3 splat3(float3 v)
{
    lanes3 r = {(lanes)(v.x), (lanes)(v.y), (lanes)(v.z)};
    return r;
}

inline lanes dot3(lanes3 a, lanes3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/* a / |a|, scaled first so that the square neither overflows nor underflows; 0 for 0. */
inline lanes3 normalize3(lanes3 a)
{
    lanes m = fmax(fmax(fabs(a.x), fabs(a.y)), fmax(fabs(a.z), (lanes)FLT_MIN));
    lanes k = 1.0f / m;
    a.x *= k; a.y *= k; a.z *= k;
    lanes d = dot3(a, a);
    lanes r = select((lanes)0.0f, rsqrt(d), isgreater(d, (lanes)0.0f));
    a.x *= r; a.y *= r; a.z *= r;
    return a;
}

/* The world patch's control points, eye at the origin, as float3. */
inline void world_points(__global const world_patch* p, float3 c[16])
{
    for (int k = 0; k < 16; ++k) c[k] = (float3)(p->x[k], p->y[k], p->z[k]);
}

/* The patch's unit normal at (u, v), its limit where dP/du x dP/dv vanishes (a collapsed edge:
   bezier.h: surface_normal), and the point there: the one normal fallback of both shading paths
   (write_leaves.cl's write_tiles where the leaf's normal vanished or without refinement, shade.cl
   where the record holds none). */
inline float3 patch_normal(const float3 c[16], float u, float v, float3* point)
{
    patch_jet j = evaluate_jet(c, u, v);
    *point = j.p;
    return surface_normal(j, u, v, c);
}

/* The point at depth z on the ray through pixel position (px, py) (x + 0.5, y + 0.5), in world
   axes with the eye at the origin: the hit lies on that ray to the Newton tolerance. */
inline lanes3 ray_point(const shading* sh, lanes px, lanes py, lanes z)
{
    lanes a = (px - sh->half_w) / sh->focal, b = (py - sh->half_h) / sh->focal;
    lanes3 p;
    p.x = z * (a * sh->right.x - b * sh->up.x - sh->back.x);
    p.y = z * (a * sh->right.y - b * sh->up.y - sh->back.y);
    p.z = z * (a * sh->right.z - b * sh->up.z - sh->back.z);
    return p;
}

/* rv^e for rv in (0, 1]. With SPECULAR_POWER, by squaring (cheaper than exp2/log2; a few
   products, relative error below 1.2e-7 (log2 e + 1)), 0 where rv^e would be below 2^-100 (rv at
   most SPECULAR_CUTOFF, so that no product is a denormal); else exp2(e log2 rv) (cheaper than
   powr on PoCL; relative error below 1e-7 e). */
inline lanes specular_power(lanes rv, float e)
{
#if SPECULAR_POWER
    lane_mask keep = isgreater(rv, (lanes)SPECULAR_CUTOFF);
    lanes x = select((lanes)1.0f, rv, keep), r = 1.0f;
    for (int k = SPECULAR_POWER;;) {
        if (k & 1) r *= x;
        if (!(k >>= 1)) break;
        x *= x;
    }
    return select((lanes)0.0f, r, keep);
#else
    return exp2(e * log2(rv));
#endif
}

#if N_SPOT != 0
#define SPOT_FLOATS 32  /* host/shadow.py: spot_records */
/* RenderMan's spotlight at cos(angle from the axis) c: c^beamdistribution, faded from the cone's
   edge inwards by smoothstep(cos(coneangle), cos(coneangle - conedeltaangle), c); 0 outside. */
inline lanes spot_falloff(__global const float* r, lanes c)
{
    lane_mask inside = isgreater(c, (lanes)r[7]);
    lanes cc = select((lanes)1.0f, c, inside);
    lanes fade = r[11] > r[7] ? smoothstep((lanes)r[7], (lanes)r[11], cc) : (lanes)1.0f;
    return select((lanes)0.0f, exp2(r[3] * log2(cc)) * fade, inside);
}

#if SHADOWS
/* The fraction of a spot's light that reaches points P (eye-relative world) through its shadow map
   (percentage-closer filtering): k x k points over a square of 1 + blur texels around each point's
   place in the map, each lit where the map's depth there is at least the point's less the bias (or
   it falls outside the map); 1 where the spot has no map, or in the lanes not `live`. */
inline lanes shadow_lit(__global const float* maps, __global const float* r, lanes3 P, lane_mask live)
{
    uint n = as_uint(r[13]);
    if (n == 0u) return (lanes)1.0f;
    __global const float* m = r + 16;
    lanes x = m[0] * P.x + m[1] * P.y + m[2] * P.z + m[3];
    lanes y = m[4] * P.x + m[5] * P.y + m[6] * P.z + m[7];
    lanes w = m[8] * P.x + m[9] * P.y + m[10] * P.z + m[11];
    lane_floats X = {x / w}, Y = {y / w}, D = {w - r[14]}, LIT;
    lane_ints LIVE = {live & isgreater(w, (lanes)0.0f)};
    __global const float* z = maps + as_uint(r[12]);
    int k = (int)as_uint(r[28]);
    float side = 1.0f + r[15], step = side / (float)k, fn = (float)n;
    for (int l = 0; l < LANE_COUNT; ++l) {
        if (!LIVE.i[l] || !isfinite(X.f[l] + Y.f[l])) {
            LIT.f[l] = 1.0f;
            continue;
        }
        int lit = 0;
        for (int b = 0; b < k; ++b)
            for (int a = 0; a < k; ++a) {
                float px = X.f[l] + ((float)a + 0.5f) * step - 0.5f * side, py = Y.f[l] + ((float)b + 0.5f) * step - 0.5f * side;
                bool inside = px >= 0.0f && py >= 0.0f && px < fn && py < fn;
                lit += !inside || z[(uint)py * n + (uint)px] >= D.f[l];
            }
        LIT.f[l] = (float)lit / (float)(k * k);
    }
    return LIT.v;
}
#endif
#endif

/* One light's diffuse and specular terms, L the unit vector to the light, radiance its colour
   times intensity (over d^2 for a point light). */
#if TEXTURE
#define BASE3 lanes3  /* the base colour: the material's times the texture's, a lane each */
#else
#define BASE3 float3
#endif
inline lanes3 phong(lanes3 n, lanes3 V, lanes3 L, lanes3 radiance, const material* m, BASE3 base,
                    float3 spec_color)
{
    lanes nl = dot3(n, L);
    lane_mask lit = isgreater(nl, (lanes)0.0f);
    lanes kd = m->kd * nl;
    lanes3 c = {kd * base.x, kd * base.y, kd * base.z};
#if HAS_SPECULAR
    lanes3 R = {2.0f * nl * n.x - L.x, 2.0f * nl * n.y - L.y, 2.0f * nl * n.z - L.z};
    lanes rv = dot3(R, V);
    lane_mask shiny = lit & isgreater(rv, (lanes)0.0f);
    lanes ks = select((lanes)0.0f, m->ks * specular_power(select((lanes)1.0f, rv, shiny), m->exponent), shiny);
    c.x += ks * spec_color.x; c.y += ks * spec_color.y; c.z += ks * spec_color.z;
#endif
    c.x = select((lanes)0.0f, c.x * radiance.x, lit);
    c.y = select((lanes)0.0f, c.y * radiance.y, lit);
    c.z = select((lanes)0.0f, c.z * radiance.z, lit);
    return c;
}

/* The colour of surface points P (eye at the origin) with unit normal n (unflipped) of material m:
   ka color ambient + sum over lights of kd color (N.L) + ks specular_color (R.V)^exponent, color
   times the texture's factor tex where TEXTURE; spot lights as RenderMan's spotlight, through
   their shadow maps in the `live` lanes. */
inline lanes3 shade_points(const shading* sh, const material* m, lanes3 P, lanes3 n, lanes3 tex, lane_mask live)
{
    lanes3 V = normalize3((lanes3){-P.x, -P.y, -P.z});
#if TWO_SIDED
    lane_mask back = isless(dot3(n, V), (lanes)0.0f);
    n.x = select(n.x, -n.x, back); n.y = select(n.y, -n.y, back); n.z = select(n.z, -n.z, back);
#endif
    float3 color = vload3(0, m->color), spec_color = vload3(0, m->specular_color);
#if TEXTURE
    lanes3 base = {tex.x * color.x, tex.y * color.y, tex.z * color.z};
    lanes3 col = {m->ka * base.x * sh->ambient.x, m->ka * base.y * sh->ambient.y, m->ka * base.z * sh->ambient.z};
#else
    float3 base = color;
    lanes3 col = splat3((m->ka * base) * sh->ambient.xyz);
#endif
    for (int k = 0; k < LIGHTS_DISTANT; ++k) {
        float3 radiance = vload3(2 * k, sh->lights), L = vload3(2 * k + 1, sh->lights);
        lanes3 c = phong(n, V, splat3(L), splat3(radiance), m, base, spec_color);
        col.x += c.x; col.y += c.y; col.z += c.z;
    }
    for (int k = LIGHTS_DISTANT; k < LIGHTS_DISTANT + LIGHTS_POINT; ++k) {
        float3 radiance = vload3(2 * k, sh->lights), q = vload3(2 * k + 1, sh->lights);
        lanes3 d = {q.x - P.x, q.y - P.y, q.z - P.z};
        lanes d2 = dot3(d, d), r = rsqrt(d2);
        lanes3 c = phong(n, V, (lanes3){d.x * r, d.y * r, d.z * r},
                         (lanes3){radiance.x / d2, radiance.y / d2, radiance.z / d2}, m, base, spec_color);
        col.x += c.x; col.y += c.y; col.z += c.z;
    }
#if N_SPOT != 0
    for (int k = 0; k < LIGHTS_SPOT; ++k) {
        __global const float* r = sh->spots + SPOT_FLOATS * k;
        float3 radiance = vload3(0, r), q = vload3(0, r + 4), axis = vload3(0, r + 8);
        lanes3 d = {q.x - P.x, q.y - P.y, q.z - P.z};
        lanes d2 = dot3(d, d), rl = rsqrt(d2);
        lanes3 L = {d.x * rl, d.y * rl, d.z * rl};
        lanes atten = spot_falloff(r, -(L.x * axis.x + L.y * axis.y + L.z * axis.z)) / d2;
#if SHADOWS
        atten *= shadow_lit(sh->shadow_maps, r, P, live & isgreater(atten, (lanes)0.0f));
#endif
        lanes3 c = phong(n, V, L, (lanes3){radiance.x * atten, radiance.y * atten, radiance.z * atten}, m, base,
                         spec_color);
        col.x += c.x; col.y += c.y; col.z += c.z;
    }
#endif
    return col;
}

/* The sample's footprint in (u, v) on its piece: the inverse of the Jacobian d(x, y)/d(u, v) of the
   piece's projection at the hit (the Jacobian Newton solves with), so that (dudx, dvdx) is the step
   in (u, v) of one sample to the right and (dudy, dvdy) of one sample down; not finite where the
   surface is seen edge on. Both paths evaluate it here, on the piece's net at the hit's (u, v), so
   that their frames stay identical (a leaf's own net rounds otherwise). */
typedef struct { lanes dudx, dvdx, dudy, dvdy; } uv_footprint;

/* Where sample (i, j) of the sample grid sits in its cell, along axis 0 (x) or 1 (y): with JITTER a
   fixed hash of (i, j, axis) in [0, 1), 24 bits (host/filters.py: sample_jitter, its twin), so that
   frames are the same run to run and on every device; else the cell's centre. */
inline float sample_jitter(uint i, uint j, uint axis)
{
#if JITTER
    uint h = i * 0x9E3779B1u + j * 0x85EBCA77u + axis * 0xC2B2AE3Du + 0x27D4EB2Fu;
    h ^= h >> 16; h *= 0x85EBCA6Bu; h ^= h >> 13; h *= 0xC2B2AE35u; h ^= h >> 16;
    return (float)(h >> 8) * 0x1p-24f;
#else
    return 0.5f;
#endif
}

/* A cubic's Bernstein basis B and its derivative D at t, in lanes. */
inline void cubic_basis(lanes t, lanes B[4], lanes D[4])
{
    lanes s = 1.0f - t;
    B[0] = s * s * s; B[1] = 3.0f * t * s * s; B[2] = 3.0f * t * t * s; B[3] = t * t * t;
    D[0] = -3.0f * s * s; D[1] = 3.0f * s * (s - 2.0f * t); D[2] = 3.0f * t * (2.0f * s - t); D[3] = 3.0f * t * t;
}

/* A component's (value, d/du, d/dv) at the point whose bases are (Bu, Du) x (Bv, Dv). */
inline lanes3 component_partials(__global const float c[16], const lanes Bu[4], const lanes Du[4], const lanes Bv[4],
                                 const lanes Dv[4])
{
    lanes3 r = {(lanes)0.0f, (lanes)0.0f, (lanes)0.0f};
    for (int i = 0; i < 4; ++i) {
        lanes a = Bv[0] * c[4 * i] + Bv[1] * c[4 * i + 1] + Bv[2] * c[4 * i + 2] + Bv[3] * c[4 * i + 3];
        lanes b = Dv[0] * c[4 * i] + Dv[1] * c[4 * i + 1] + Dv[2] * c[4 * i + 2] + Dv[3] * c[4 * i + 3];
        r.x += Bu[i] * a; r.y += Du[i] * a; r.z += Bu[i] * b;
    }
    return r;
}

inline uv_footprint hit_footprint(__global const clip_patch* p, lanes u, lanes v)
{
    lanes Bu[4], Du[4], Bv[4], Dv[4];
    cubic_basis(u, Bu, Du); cubic_basis(v, Bv, Dv);
    lanes3 X = component_partials(p->x, Bu, Du, Bv, Dv), Y = component_partials(p->y, Bu, Du, Bv, Dv),
           W = component_partials(p->w, Bu, Du, Bv, Dv);
    lanes x = X.x / W.x, y = Y.x / W.x;
    lanes xu = (X.y - x * W.y) / W.x, xv = (X.z - x * W.z) / W.x, yu = (Y.y - y * W.y) / W.x, yv = (Y.z - y * W.z) / W.x;
    lanes inv = 1.0f / (xu * yv - xv * yu);
    uv_footprint f = {yv * inv, -yu * inv, -xv * inv, xu * inv};
    return f;
}

/* The footprint where HIT_FOOTPRINT is on (a feature reads it), else 0: left out of the kernels. */
#if HIT_FOOTPRINT
#define FOOTPRINT_AT(p, u, v) hit_footprint((p), (u), (v))
#else
#define FOOTPRINT_AT(p, u, v) ((uv_footprint){(lanes)0.0f, (lanes)0.0f, (lanes)0.0f, (lanes)0.0f})
#endif

#if TEXTURE
#include "texture.h"
#endif

/* A hit, as a leaf write makes it and a hit record keeps it: the seam between the leaf writes and
   shading. write_tiles (write_leaves.cl) shades its hits as it writes them, 8 in lanes; shade.cl
   the winning record's, one a pixel. A texture reads (u, v) and the footprint here. */
typedef struct {
    lanes3 P;      /* the surface point, eye at the origin, world axes */
    lanes3 n;      /* its unit normal, unflipped (patch_normal's limit at a collapsed edge) */
    lanes u, v;    /* the hit's (u, v) on its piece */
    uv_footprint du;  /* the sample's footprint in (u, v) (FOOTPRINT_AT) */
    uint piece;    /* its piece (every lane's) */
    lane_mask live;  /* the lanes that are hits (-1): the others' colour is not read, nor looked up */
} shading_hit;

/* The colour of a hit of material m: the one place either path shades. */
inline lanes3 shade_hit(const shading* sh, const material* m, shading_hit h)
{
#if TEXTURE
    lanes3 tex = texture_factor(sh->patch_material, sh->tex_info, sh->texels, sh->tables, sh->means, sh->piece_st,
                                h.piece, h.u, h.v, h.du, h.live);
#else
    lanes3 tex = {(lanes)1.0f, (lanes)1.0f, (lanes)1.0f};
#endif
    return shade_points(sh, m, h.P, h.n, tex, h.live);
}

#endif
