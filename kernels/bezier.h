/* Bicubic Bezier math shared by every stage (thesis chapters 2-3). Pure functions, no globals.
   A patch component is 16 floats, control point k = 4*i + j with i along u and j along v:
   P(u, v) = sum_i sum_j B_i(u) B_j(v) C[4*i + j]. */
#ifndef PATCHCL_BEZIER_H
#define PATCHCL_BEZIER_H

/* The 4x4 matrix that maps the control points of a cubic on [0, 1] to those of its restriction to
   [a, b]: its rows are the blossoms at (a,a,a), (a,a,b), (a,b,b), (b,b,b). Kept as values (rows r,
   columns c, both float4), so that it stays in registers: written to a private array and read
   back in wider loads, it stalled on store forwarding. */
typedef struct { float4 r0, r1, r2, r3; } mat4;

inline mat4 restriction_rows(float a, float b)
{
    float sa = 1.0f - a, sb = 1.0f - b;
    mat4 S;
    S.r0 = (float4)(sa * sa * sa, 3.0f * a * sa * sa, 3.0f * a * a * sa, a * a * a);
    S.r1 = (float4)(sa * sa * sb, sa * sa * b + 2.0f * a * sa * sb, a * a * sb + 2.0f * a * sa * b, a * a * b);
    S.r2 = (float4)(sa * sb * sb, a * sb * sb + 2.0f * sa * sb * b, sa * b * b + 2.0f * a * sb * b, a * b * b);
    S.r3 = (float4)(sb * sb * sb, 3.0f * b * sb * sb, 3.0f * b * b * sb, b * b * b);
    return S;
}

inline mat4 transposed(mat4 S)
{
    mat4 T;
    T.r0 = (float4)(S.r0.x, S.r1.x, S.r2.x, S.r3.x);
    T.r1 = (float4)(S.r0.y, S.r1.y, S.r2.y, S.r3.y);
    T.r2 = (float4)(S.r0.z, S.r1.z, S.r2.z, S.r3.z);
    T.r3 = (float4)(S.r0.w, S.r1.w, S.r2.w, S.r3.w);
    return T;
}

/* out = Su . C . Sv^T: the control points of one component of the subpatch (SvT = Sv transposed);
   the same sums, in the same order, as one scalar at a time. */
inline void restrict_component(__global const float* c, mat4 Su, mat4 SvT, float out[16])
{
    float4 c0 = vload4(0, c), c1 = vload4(1, c), c2 = vload4(2, c), c3 = vload4(3, c);
    float4 t[4] = {Su.r0.x * c0 + Su.r0.y * c1 + Su.r0.z * c2 + Su.r0.w * c3,
                   Su.r1.x * c0 + Su.r1.y * c1 + Su.r1.z * c2 + Su.r1.w * c3,
                   Su.r2.x * c0 + Su.r2.y * c1 + Su.r2.z * c2 + Su.r2.w * c3,
                   Su.r3.x * c0 + Su.r3.y * c1 + Su.r3.z * c2 + Su.r3.w * c3};
    for (int p = 0; p < 4; ++p)
        vstore4(t[p].x * SvT.r0 + t[p].y * SvT.r1 + t[p].z * SvT.r2 + t[p].w * SvT.r3, p, out);
}

/* Halving one component of a net, in place, along u (rows i) or v (columns j), keeping the lower or
   upper half: de Casteljau's midpoint rule on each of the 4 curves. */
inline void halve_casteljau(float c[16], int along_u, int upper)
{
    int step = along_u ? 4 : 1, stride = along_u ? 1 : 4;
    for (int r = 0; r < 4; ++r) {
        int k = r * stride;
        float b0 = c[k], b1 = c[k + step], b2 = c[k + 2 * step], b3 = c[k + 3 * step];
        float a01 = 0.5f * (b0 + b1), a12 = 0.5f * (b1 + b2), a23 = 0.5f * (b2 + b3);
        float m0 = 0.5f * (a01 + a12), m1 = 0.5f * (a12 + a23), m = 0.5f * (m0 + m1);
        if (upper) { c[k] = m; c[k + step] = m1; c[k + 2 * step] = a23; }
        else { c[k + step] = a01; c[k + 2 * step] = m0; c[k + 3 * step] = m; }
    }
}

/* Catmull's form (thesis chapters 3-4): a cubic as its end values P0, P1 and end second derivatives
   D0, D1, stored at indices 0, 1, 2, 3. Halving: M = (P0 + P1)/2 - (D0 + D1)/16, and each half's
   second derivatives are a quarter of the parent's: (P0, M, D0/4, (D0 + D1)/8) and
   (M, P1, (D0 + D1)/8, D1/4): adds and shifts only. A patch's state is S = T C T^T (value and second
   derivative at both ends, along u then v); tools/subdiv_error.py derives and checks it. */
inline void halve_catmull(float c[16], int along_u, int upper)
{
    int step = along_u ? 4 : 1, stride = along_u ? 1 : 4;
    for (int r = 0; r < 4; ++r) {
        int k = r * stride;
        float p0 = c[k], p1 = c[k + step], d0 = c[k + 2 * step], d1 = c[k + 3 * step];
        float m = 0.5f * (p0 + p1) - 0.0625f * (d0 + d1), dm = 0.125f * (d0 + d1);
        if (upper) { c[k] = m; c[k + 2 * step] = dm; c[k + 3 * step] = 0.25f * d1; }
        else { c[k + step] = m; c[k + 2 * step] = 0.25f * d0; c[k + 3 * step] = dm; }
    }
}

/* Bezier net <-> Catmull state, one direction at a time (T and its inverse on each curve). */
inline void catmull_from_bezier(float c[16], int along_u)
{
    int step = along_u ? 4 : 1, stride = along_u ? 1 : 4;
    for (int r = 0; r < 4; ++r) {
        int k = r * stride;
        float b0 = c[k], b1 = c[k + step], b2 = c[k + 2 * step], b3 = c[k + 3 * step];
        c[k] = b0; c[k + step] = b3;
        c[k + 2 * step] = 6.0f * (b0 - 2.0f * b1 + b2);
        c[k + 3 * step] = 6.0f * (b1 - 2.0f * b2 + b3);
    }
}

inline void bezier_from_catmull(float c[16], int along_u)
{
    int step = along_u ? 4 : 1, stride = along_u ? 1 : 4;
    for (int r = 0; r < 4; ++r) {
        int k = r * stride;
        float p0 = c[k], p1 = c[k + step], d0 = c[k + 2 * step] * (1.0f / 6.0f), d1 = c[k + 3 * step] * (1.0f / 6.0f);
        c[k] = p0; c[k + 3 * step] = p1;
        c[k + step] = (2.0f * p0 + p1 - 2.0f * d0 - d1) * (1.0f / 3.0f);
        c[k + 2 * step] = (p0 + 2.0f * p1 - d0 - 2.0f * d1) * (1.0f / 3.0f);
    }
}

/* The value at the parameter centre (1/2, 1/2): weights (1, 3, 3, 1)/8 in each direction. */
inline float centre_value(const float c[16])
{
    const float b[4] = {1.0f, 3.0f, 3.0f, 1.0f};
    float s = 0.0f;
    for (int i = 0; i < 4; ++i)
        s += b[i] * (c[4 * i] + 3.0f * c[4 * i + 1] + 3.0f * c[4 * i + 2] + c[4 * i + 3]);
    return s * (1.0f / 64.0f);
}

inline void bernstein3(float t, float B[4])
{
    float s = 1.0f - t;
    B[0] = s * s * s; B[1] = 3.0f * t * s * s; B[2] = 3.0f * t * t * s; B[3] = t * t * t;
}

/* The cubic Bernstein basis and its derivative at t. */
inline void bernstein3_d(float t, float B[4], float D[4])
{
    float s = 1.0f - t;
    B[0] = s * s * s; B[1] = 3.0f * t * s * s; B[2] = 3.0f * t * t * s; B[3] = t * t * t;
    D[0] = -3.0f * s * s; D[1] = 3.0f * s * (s - 2.0f * t); D[2] = 3.0f * t * (2.0f * s - t); D[3] = 3.0f * t * t;
}

/* A component's value and its partial derivatives at the point whose bases are (Bs, Ds) x (Bt, Dt). */
inline float3 value_and_partials(const float c[16], const float Bs[4], const float Ds[4],
                                 const float Bt[4], const float Dt[4])
{
    float3 r = (float3)(0.0f);
    for (int i = 0; i < 4; ++i) {
        float a = Bt[0] * c[4 * i] + Bt[1] * c[4 * i + 1] + Bt[2] * c[4 * i + 2] + Bt[3] * c[4 * i + 3];
        float b = Dt[0] * c[4 * i] + Dt[1] * c[4 * i + 1] + Dt[2] * c[4 * i + 2] + Dt[3] * c[4 * i + 3];
        r += (float3)(Bs[i] * a, Ds[i] * a, Bs[i] * b);
    }
    return r;
}

inline void bernstein2(float t, float B[3])
{
    float s = 1.0f - t;
    B[0] = s * s; B[1] = 2.0f * t * s; B[2] = t * t;
}

/* Position, first and second derivatives of a patch at (u, v). Derivatives come from the difference
   nets (hodographs), so a collapsed edge (equal control points) gives an exactly zero derivative. */
typedef struct {
    float3 p, pu, pv, puu, puv, pvv;
} patch_jet;

/* Position and first derivatives; the second ones (second_derivatives) only where needed. */
inline patch_jet evaluate_jet(const float3 c[16], float u, float v)
{
    float Bu[4], Bv[4], Du[3], Dv[3];
    bernstein3(u, Bu); bernstein3(v, Bv);
    bernstein2(u, Du); bernstein2(v, Dv);
    patch_jet r;
    r.p = r.pu = r.pv = r.puu = r.puv = r.pvv = (float3)(0.0f);
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j)
            r.p += (Bu[i] * Bv[j]) * c[4 * i + j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j)
            r.pu += (Du[i] * Bv[j]) * (c[4 * (i + 1) + j] - c[4 * i + j]);
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 3; ++j)
            r.pv += (Bu[i] * Dv[j]) * (c[4 * i + j + 1] - c[4 * i + j]);
    r.pu *= 3.0f; r.pv *= 3.0f;
    return r;
}

inline void second_derivatives(const float3 c[16], float u, float v, patch_jet* r)
{
    float Bu[4], Bv[4], Du[3], Dv[3];
    bernstein3(u, Bu); bernstein3(v, Bv);
    bernstein2(u, Du); bernstein2(v, Dv);
    float Eu[2] = {1.0f - u, u}, Ev[2] = {1.0f - v, v};
    r->puu = r->puv = r->pvv = (float3)(0.0f);
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 4; ++j)
            r->puu += (Eu[i] * Bv[j]) * (c[4 * (i + 2) + j] - 2.0f * c[4 * (i + 1) + j] + c[4 * i + j]);
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 2; ++j)
            r->pvv += (Bu[i] * Ev[j]) * (c[4 * i + j + 2] - 2.0f * c[4 * i + j + 1] + c[4 * i + j]);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            r->puv += (Du[i] * Dv[j]) * (c[4 * (i + 1) + j + 1] - c[4 * (i + 1) + j] - c[4 * i + j + 1] + c[4 * i + j]);
    r->puu *= 6.0f; r->pvv *= 6.0f; r->puv *= 9.0f;
}

/* normalize(dP/du x dP/dv). Where it vanishes (a collapsed edge: the teapot's lid and bottom poles)
   the normal is its limit from inside the patch: the first-order term of the cross product's
   expansion, stepping from (u, v) towards the parameter centre. */
inline float3 surface_normal(patch_jet j, float u, float v, const float3 c[16])
{
    /* Scaled by a power of two first, so that products neither overflow nor underflow at any scene
       scale (the direction is unchanged). */
    float m = fmax(fmax(fabs(j.pu.x), fmax(fabs(j.pu.y), fabs(j.pu.z))),
                   fmax(fabs(j.pv.x), fmax(fabs(j.pv.y), fabs(j.pv.z))));
    float k = m > 0.0f ? ldexp(1.0f, -ilogb(m)) : 1.0f;
    j.pu *= k; j.pv *= k;
    float3 n = cross(j.pu, j.pv);
    float scale = dot(j.pu, j.pu) * dot(j.pv, j.pv);
    if (!(dot(n, n) > 1e-12f * scale) || scale == 0.0f) {
        second_derivatives(c, u, v, &j);
        float m2 = fmax(fmax(fmax(fabs(j.puu.x), fabs(j.puu.y)), fmax(fabs(j.puu.z), fabs(j.puv.x))),
                        fmax(fmax(fabs(j.puv.y), fabs(j.puv.z)), fmax(fabs(j.pvv.x), fmax(fabs(j.pvv.y), fabs(j.pvv.z)))));
        float k2 = m2 > 0.0f ? ldexp(1.0f, -ilogb(m2)) : 1.0f;
        j.puu *= k2; j.puv *= k2; j.pvv *= k2;
        float su = u < 0.5f ? 1.0f : -1.0f, sv = v < 0.5f ? 1.0f : -1.0f;
        n = su * (cross(j.puu, j.pv) + cross(j.pu, j.puv)) + sv * (cross(j.puv, j.pv) + cross(j.pu, j.pvv));
    }
    if (!(dot(n, n) > 0.0f)) {  /* a point-like patch: the normal of its corner diagonals, else +z */
        float3 d1 = c[15] - c[0], d2 = c[12] - c[3];
        float md = fmax(fmax(fabs(d1.x), fmax(fabs(d1.y), fabs(d1.z))), fmax(fabs(d2.x), fmax(fabs(d2.y), fabs(d2.z))));
        float kd = md > 0.0f ? ldexp(1.0f, -ilogb(md)) : 1.0f;
        n = cross(kd * d1, kd * d2);
    }
    if (!(dot(n, n) > 0.0f))
        n = (float3)(0.0f, 0.0f, 1.0f);
    return normalize(n);
}

#endif
