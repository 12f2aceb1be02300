/* Newton's refinement at a leaf's samples (the surface point that projects exactly onto each
   sample): the leaf's nets in the power basis, the start linearised at its centre, and refine8, 8
   samples at once in lanes. Pure functions, no globals; used by write_leaves.cl (write_leaf).
   The includer defines `lanes` (float8) and `lane_mask` (int8) first.

   Compile-time constants (host/device.py: kernel_defines, from host/bezier.py; host/reference.py
   holds the float64 twin, refine_samples): REFINE_TOL, REFINE_ITERATIONS, EDGE_TOL. */
#ifndef PATCHCL_REFINE_H
#define PATCHCL_REFINE_H

#define REFINE_STOP (REFINE_TOL / 64.0f)  /* a residual this small (samples) needs no more steps */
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
   Sets s, t, the depth W(s, t), the residual in samples and the Jacobian's determinant
   det d(F, G)/d(s, t) (W^2 times the projection's: negative where the surface faces the viewer,
   its normal dP/du x dP/dv towards the eye, the raster's y running down) at the last point
   evaluated; returns the lanes (-1) that converged onto the part of the patch in front of the near
   plane. */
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
                         lanes sx, lanes sy, float near, lanes* s, lanes* t, lanes* depth, lanes* err, lanes* jac)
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
    *jac = fs * gt - ft * gs;
    *s = a; *t = b;
    return isgreater(*depth, (lanes)near) & islessequal(*err, (lanes)REFINE_TOL)
         & isgreaterequal(a, (lanes)-EDGE_TOL) & islessequal(a, (lanes)(1.0f + EDGE_TOL))
         & isgreaterequal(b, (lanes)-EDGE_TOL) & islessequal(b, (lanes)(1.0f + EDGE_TOL));
}
#endif
