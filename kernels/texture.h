/* Texture mapping (thesis chapter 6), where TEXTURE: a material's image multiplies its colour at
   the hit's (s, t), bilinear between its piece's corners' (s, t) (host/texture.py: piece_st; (0, 0)
   the image's top-left corner, s along its columns, t down its rows). Filters (per material):
     nearest  the texel holding (s, t);
     trilinear  a MIP pyramid (host/texture.py: pyramid, 2 x 2 box averages): bilinear between
              texel centres in the two levels around the footprint's level,
              n_levels - 1 + log2(max(|ds/dx|, |dt/dx|, |ds/dy|, |dt/dy|)) (pbrt-v4 takes twice
              that width, which over-blurs: docs/error-vs-time.md), blended by its fraction;
              compiled in only where TEXTURE_MIP;
     ewa      pbrt-v4's elliptical weighted average over the same pyramid: the ellipse of the
              footprint's two vectors (the minor axis lengthened to at least 1/EWA_MAX_ANISOTROPY
              of the major), at the level of the minor axis, a Gaussian over the texels inside it,
              two levels blended; for anisotropic footprints (TEXTURE_MIP too);
     area     Catmull's "areas onto areas": the exact box average of the texels over the bounding
              rectangle of the sample's footprint in (s, t), at least a texel wide (the hit's
              footprint in (u, v), shading.h: hit_footprint, through the (s, t) map's Jacobian), from the summed-area
              table of the texels less their mean (four bilinear reads of the table: exact for
              texels constant over their squares); compiled in only where TEXTURE_AREA.
   Wrap modes: periodic, clamp (nearest: the edge texel; area: the part inside the image), black.
   Included by shading.h; the includer defines `lanes` first. */
#ifndef PATCHCL_TEXTURE_H
#define PATCHCL_TEXTURE_H

#define WRAP_PERIODIC 0u  /* host/texture.py: WRAP_MODES */
#define WRAP_CLAMP 1u
#define WRAP_BLACK 2u
#define FILTER_AREA 0u    /* host/texture.py: TEXTURE_FILTERS */
#define FILTER_TRILINEAR 2u
#define FILTER_EWA 3u
#define EWA_MAX_ANISOTROPY 8.0f  /* pbrt-v4's default */

#define TEXTURE_LANES LANE_COUNT  /* shading.h: lane_floats, lane_ints */

/* The texel at integer (i, j) of a w x h image at `texels`, by the wrap mode; 0 outside (black). */
inline float3 texel_at(__global const float4* texels, int w, int h, int i, int j, uint wrap)
{
    if (wrap == WRAP_PERIODIC) {
        i %= w; i += i < 0 ? w : 0;
        j %= h; j += j < 0 ? h : 0;
    } else if (wrap == WRAP_CLAMP) {
        i = clamp(i, 0, w - 1); j = clamp(j, 0, h - 1);
    } else if (i < 0 || j < 0 || i >= w || j >= h) {
        return (float3)(0.0f);
    }
    return texels[j * w + i].xyz;
}

#if TEXTURE_MIP
/* Bilinear between the texel centres of level `level` of the pyramid at `texels` (level 0 w x h,
   each next one half as large, rounded up), at (s, t) in [0, 1] units. */
inline float3 bilinear_level(__global const float4* texels, int w, int h, int level, float s, float t, uint wrap)
{
    for (int l = 0; l < level; ++l) {
        texels += w * h;
        w = (w + 1) / 2; h = (h + 1) / 2;
    }
    float x = s * (float)w - 0.5f, y = t * (float)h - 0.5f;
    if (wrap == WRAP_PERIODIC) {  /* within int range: a period's offset */
        x -= floor(x / (float)w) * (float)w;
        y -= floor(y / (float)h) * (float)h;
    } else {
        x = clamp(x, -1.0f, (float)w); y = clamp(y, -1.0f, (float)h);
    }
    float fx = floor(x), fy = floor(y);
    int i = (int)fx, j = (int)fy;
    fx = x - fx; fy = y - fy;
    float3 a = texel_at(texels, w, h, i, j, wrap), b = texel_at(texels, w, h, i + 1, j, wrap);
    float3 c = texel_at(texels, w, h, i, j + 1, wrap), d = texel_at(texels, w, h, i + 1, j + 1, wrap);
    return mix(mix(a, b, fx), mix(c, d, fx), fy);
}

/* pbrt-v4's EWA at one level of the pyramid: the texels inside the ellipse of (ds0, dt0), (ds1,
   dt1) (in [0, 1] units) around (s, t), each weighted by exp(-2 r^2) - exp(-2) (pbrt's Gaussian,
   evaluated rather than tabled); the texel at (s, t) where the ellipse holds none. */
inline float3 ewa_level(__global const float4* texels, int w, int h, int level, float s, float t, float ds0,
                        float dt0, float ds1, float dt1, uint wrap)
{
    __global const float4* base = texels;
    int lw = w, lh = h;
    for (int l = 0; l < level; ++l) {
        base += lw * lh;
        lw = (lw + 1) / 2; lh = (lh + 1) / 2;
    }
    float x = s * (float)lw - 0.5f, y = t * (float)lh - 0.5f;
    if (wrap == WRAP_PERIODIC) {
        x -= floor(x / (float)lw) * (float)lw;
        y -= floor(y / (float)lh) * (float)lh;
    }
    ds0 *= (float)lw; ds1 *= (float)lw; dt0 *= (float)lh; dt1 *= (float)lh;
    float A = dt0 * dt0 + dt1 * dt1 + 1.0f, B = -2.0f * (ds0 * dt0 + ds1 * dt1), C = ds0 * ds0 + ds1 * ds1 + 1.0f;
    float F = A * C - 0.25f * B * B;
    A /= F; B /= F; C /= F;
    float det = 4.0f * A * C - B * B, inv = 1.0f / det;
    float ru = 2.0f * inv * sqrt(det * C), rv = 2.0f * inv * sqrt(A * det);
    if (wrap != WRAP_PERIODIC) {  /* within int range: past the edge, every texel reads alike */
        x = clamp(x, -ru - 1.0f, (float)lw + ru + 1.0f);
        y = clamp(y, -rv - 1.0f, (float)lh + rv + 1.0f);
    }
    int i0 = (int)ceil(x - ru), i1 = (int)floor(x + ru), j0 = (int)ceil(y - rv), j1 = (int)floor(y + rv);
    float3 sum = (float3)(0.0f);
    float wsum = 0.0f;
    for (int j = j0; j <= j1; ++j)
        for (int i = i0; i <= i1; ++i) {
            float ss = (float)i - x, tt = (float)j - y, r2 = A * ss * ss + B * ss * tt + C * tt * tt;
            if (r2 < 1.0f) {
                float wgt = exp(-2.0f * r2) - 0.135335283f;
                sum += wgt * texel_at(base, lw, lh, i, j, wrap);
                wsum += wgt;
            }
        }
    return wsum > 0.0f ? sum / wsum : texel_at(base, lw, lh, (int)floor(x + 0.5f), (int)floor(y + 0.5f), wrap);
}

/* pbrt-v4's EWA lookup: the major axis first, the minor lengthened to 1/EWA_MAX_ANISOTROPY of it,
   the levels around the minor axis's blended. */
inline float3 ewa(__global const float4* texels, int w, int h, int n_levels, float s, float t, float ds0, float dt0,
                  float ds1, float dt1, uint wrap)
{
    if (ds0 * ds0 + dt0 * dt0 < ds1 * ds1 + dt1 * dt1) {
        float a = ds0, b = dt0;
        ds0 = ds1; dt0 = dt1; ds1 = a; dt1 = b;
    }
    float longer = hypot(ds0, dt0), shorter = hypot(ds1, dt1);
    if (shorter * EWA_MAX_ANISOTROPY < longer && shorter > 0.0f) {
        float k = longer / (shorter * EWA_MAX_ANISOTROPY);
        ds1 *= k; dt1 *= k; shorter *= k;
    }
    if (!(shorter > 0.0f))
        return bilinear_level(texels, w, h, 0, s, t, wrap);
    float lod = fmax(0.0f, (float)(n_levels - 1) + log2(shorter));
    if (!(lod < (float)(n_levels - 1)))
        return bilinear_level(texels, w, h, n_levels - 1, s, t, wrap);
    int l = (int)lod;
    return mix(ewa_level(texels, w, h, l, s, t, ds0, dt0, ds1, dt1, wrap),
               ewa_level(texels, w, h, l + 1, s, t, ds0, dt0, ds1, dt1, wrap), lod - (float)l);
}

/* Trilinear: the two levels around the footprint's, blended (width in [0, 1] units). */
inline float3 trilinear(__global const float4* texels, int w, int h, int n_levels, float s, float t, float width,
                        uint wrap)
{
    float level = (float)(n_levels - 1) + log2(fmax(width, 1e-8f));
    if (!(level < (float)(n_levels - 1)))  /* the coarsest level's one texel (or a footprint not finite) */
        return bilinear_level(texels, w, h, n_levels - 1, s, t, wrap);
    if (level < 0.0f)
        return bilinear_level(texels, w, h, 0, s, t, wrap);
    int l = (int)level;
    float f = level - (float)l;
    return mix(bilinear_level(texels, w, h, l, s, t, wrap), bilinear_level(texels, w, h, l + 1, s, t, wrap), f);
}
#endif

#if TEXTURE_AREA
/* The summed-area table's value at real (x, y) in [0, w] x [0, h]: bilinear between its corners
   (the integral of texels constant over their squares is bilinear inside each square). */
inline float3 table_at(__global const float4* tab, int w, int h, float x, float y)
{
    int i = min((int)x, w - 1), j = min((int)y, h - 1);
    float fx = x - (float)i, fy = y - (float)j;
    __global const float4* r0 = tab + j * (w + 1) + i;
    __global const float4* r1 = r0 + (w + 1);
    return mix(mix(r0[0], r0[1], fx), mix(r1[0], r1[1], fx), fy).xyz;
}

/* The table extended over the plane: periodically (F(x + w, y) = F(x, y) + F(w, y), the same in y),
   else clamped to the image (texels outside count as the mean's complement: the caller adds the
   mean over the part inside). x, y >= 0 where periodic (the caller shifts the rectangle). */
inline float3 table_ext(__global const float4* tab, int w, int h, float x, float y, uint wrap)
{
    float W = (float)w, H = (float)h;
    if (wrap != WRAP_PERIODIC)
        return table_at(tab, w, h, clamp(x, 0.0f, W), clamp(y, 0.0f, H));
    float kx = floor(x / W), ky = floor(y / H);
    float fx = clamp(x - kx * W, 0.0f, W), fy = clamp(y - ky * H, 0.0f, H);
    return kx * ky * table_at(tab, w, h, W, H) + kx * table_at(tab, w, h, W, fy) + ky * table_at(tab, w, h, fx, H)
         + table_at(tab, w, h, fx, fy);
}

/* The box average over [x0, x1] x [y0, y1] (texels) of the image whose table (of texels less
   `mean`) is at tab. */
inline float3 box_average(__global const float4* tab, float3 mean, int w, int h, float x0, float x1, float y0,
                          float y1, uint wrap)
{
    if (wrap == WRAP_PERIODIC) {  /* shifted by whole periods to x0, y0 in [0, w) x [0, h) */
        float sx = floor(x0 / (float)w) * (float)w, sy = floor(y0 / (float)h) * (float)h;
        x0 -= sx; x1 -= sx; y0 -= sy; y1 -= sy;
    }
    float3 sum = table_ext(tab, w, h, x1, y1, wrap) - table_ext(tab, w, h, x0, y1, wrap)
               - table_ext(tab, w, h, x1, y0, wrap) + table_ext(tab, w, h, x0, y0, wrap);
    float area = (x1 - x0) * (y1 - y0);
    if (wrap == WRAP_PERIODIC)
        return mean + sum / area;
    float inside = (clamp(x1, 0.0f, (float)w) - clamp(x0, 0.0f, (float)w))
                 * (clamp(y1, 0.0f, (float)h) - clamp(y0, 0.0f, (float)h));
    if (!(inside > 0.0f))  /* wholly outside (black; clamp's rectangles are moved to overlap the image) */
        return (float3)(0.0f);
    return (sum + mean * inside) / (wrap == WRAP_BLACK ? area : inside);
}
#endif

/* One lane's lookup of the texture described by info (8 words, host/texture.py: DeviceTextures)
   at (x, y) in texels, with the area filter's half rectangle (hx, hy) in texels, the trilinear
   width in hx, and ewa's footprint vectors (ds0, dt0), (ds1, dt1) in [0, 1] units; black where
   (x, y) is not finite. */
inline float3 texel_lookup(__global const uint* info, __global const float4* texels, __global const float4* tables,
                           float3 mean, float x, float y, float hx, float hy, float ds0, float dt0, float ds1, float dt1)
{
    if (!isfinite(x + y)) return (float3)(0.0f);
    int w = (int)info[2], h = (int)info[3];
    uint wrap = info[4], filter = info[5];
    float W = (float)w, H = (float)h;
    texels += info[0];
#if TEXTURE_MIP
    if (filter == FILTER_EWA)
        return isfinite(ds0 + dt0 + ds1 + dt1) ? ewa(texels, w, h, (int)info[6], x / W, y / H, ds0, dt0, ds1, dt1, wrap)
                                               : bilinear_level(texels, w, h, (int)info[6] - 1, x / W, y / H, wrap);
    if (filter == FILTER_TRILINEAR)
        return trilinear(texels, w, h, (int)info[6], x / W, y / H, hx, wrap);
#endif
#if TEXTURE_AREA
    if (filter == FILTER_AREA) {
        if (wrap == WRAP_CLAMP) {  /* the rectangle moved to overlap the image by half a texel at least */
            x = clamp(x, 0.5f - hx, W + hx - 0.5f);
            y = clamp(y, 0.5f - hy, H + hy - 0.5f);
        } else if (wrap == WRAP_BLACK) {  /* within float range, and still wholly outside where it was */
            x = clamp(x, -hx - 1.0f, W + hx + 1.0f);
            y = clamp(y, -hy - 1.0f, H + hy + 1.0f);
        }
        return box_average(tables + info[1], mean, w, h, x - hx, x + hx, y - hy, y + hy, wrap);
    }
#endif
    /* nearest, within int range: a period's offset, or just outside the image */
    x = wrap == WRAP_PERIODIC ? x - floor(x / W) * W : clamp(x, -1.0f, W);
    y = wrap == WRAP_PERIODIC ? y - floor(y / H) * H : clamp(y, -1.0f, H);
    return texel_at(texels, w, h, (int)floor(x), (int)floor(y), wrap);
}

/* The texture factor of a material at a hit of piece `piece` at (u, v) on it with footprint fp in
   (u, v) (one sample to the right, one down), in lanes: 1 where the material has no texture, 0 in
   the lanes not `live` (no lookup there). */
inline lanes3 texture_factor(__global const uint* patch_material, __global const uint* tex_info,
                             __global const float4* texels, __global const float4* tables,
                             __global const float4* means, __global const float* piece_st, uint piece, lanes u,
                             lanes v, uv_footprint fp, lane_mask live)
{
    uint mat = patch_material[piece];
    __global const uint* info = tex_info + 8u * mat;
    int w = (int)info[2], h = (int)info[3];
    if (w == 0) return splat3((float3)(1.0f));
    __global const float* c = piece_st + 8u * piece;  /* (s, t) at (u, v) = 00, 10, 01, 11 */
    lanes su = 1.0f - u, sv = 1.0f - v;
    lanes s = su * sv * c[0] + u * sv * c[2] + su * v * c[4] + u * v * c[6];
    lanes t = su * sv * c[1] + u * sv * c[3] + su * v * c[5] + u * v * c[7];
    lanes x = s * (float)w, y = t * (float)h, hx = 0.0f, hy = 0.0f;
    uint filter = info[5];
#if TEXTURE_AREA || TEXTURE_MIP
    /* the footprint in (s, t): the (s, t) map's Jacobian times the footprint in (u, v) */
    lanes dsdu = sv * (c[2] - c[0]) + v * (c[6] - c[4]), dsdv = su * (c[4] - c[0]) + u * (c[6] - c[2]);
    lanes dtdu = sv * (c[3] - c[1]) + v * (c[7] - c[5]), dtdv = su * (c[5] - c[1]) + u * (c[7] - c[3]);
    lanes dsdx = dsdu * fp.dudx + dsdv * fp.dvdx, dsdy = dsdu * fp.dudy + dsdv * fp.dvdy;
    lanes dtdx = dtdu * fp.dudx + dtdv * fp.dvdx, dtdy = dtdu * fp.dudy + dtdv * fp.dvdy;
#endif
#if TEXTURE_MIP
    if (filter == FILTER_TRILINEAR)  /* the footprint's width, in hx: one sample's step (not pbrt-v4's twice it) */
        hx = fmax(fmax(fabs(dsdx), fabs(dtdx)), fmax(fabs(dsdy), fabs(dtdy)));
#endif
#if TEXTURE_AREA
    if (filter == FILTER_AREA) {
        /* half the footprint's bounding rectangle in texels: at least half a texel (magnified: a
           texel-wide box, which is bilinear interpolation between the texels' centres; and the
           table's rounding, float32's of its entries, is divided by an area of a texel at least),
           at most the image (edge on, or not finite: the whole image) */
        hx = 0.5f * (fabs(dsdx) + fabs(dsdy)) * (float)w;
        hy = 0.5f * (fabs(dtdx) + fabs(dtdy)) * (float)h;
        hx = select((lanes)(0.5f * (float)w), fmax(hx, (lanes)0.5f), isless(hx, (lanes)(0.5f * (float)w)));
        hy = select((lanes)(0.5f * (float)h), fmax(hy, (lanes)0.5f), isless(hy, (lanes)(0.5f * (float)h)));
    }
#endif
    /* a lane at a time (the lookups gather), through unions: the vector's alignment is kept */
    lane_floats X = {x}, Y = {y}, HX = {hx}, HY = {hy}, R, G, B;
    lane_ints LIVE = {live};
#if TEXTURE_MIP
    lane_floats DS0 = {dsdx}, DT0 = {dtdx}, DS1 = {dsdy}, DT1 = {dtdy};
#endif
    for (int l = 0; l < TEXTURE_LANES; ++l) {
        if (!LIVE.i[l]) {
            R.f[l] = G.f[l] = B.f[l] = 0.0f;
            continue;
        }
#if TEXTURE_MIP
        float3 f = texel_lookup(info, texels, tables, means[mat].xyz, X.f[l], Y.f[l], HX.f[l], HY.f[l], DS0.f[l],
                                DT0.f[l], DS1.f[l], DT1.f[l]);
#else
        float3 f = texel_lookup(info, texels, tables, means[mat].xyz, X.f[l], Y.f[l], HX.f[l], HY.f[l], 0.0f, 0.0f,
                                0.0f, 0.0f);
#endif
        R.f[l] = f.x; G.f[l] = f.y; B.f[l] = f.z;
    }
    lanes3 out = {R.v, G.v, B.v};
    return out;
}

#endif
