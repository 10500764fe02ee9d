/* Perspective-correct reprojection of the fitted quad into the texture (reprojector.opencl).
 *
 * Texel (i, j) is the mean of a grid of samples at texture points
 * (i + (a + 0.5) / nu - 0.5, j + (b + 0.5) / nv - 0.5), a < nu, b < nv, each mapped through the
 * homography M (texture pixel -> image pixel) exactly and interpolated in the image as
 * cv2.warpPerspective does (INTERP: 0 bilinear, 1 bicubic A = -0.75, both at the exact
 * coordinate as OpenCV 5 does them; 2 Lanczos-4 with OpenCV's 1/32-pixel coefficient table),
 * with BORDER_REPLICATE. That is a box (area) filter over the texel's footprint. With `grid` > 0
 * every texel uses nu = nv = grid: exactly what plugins/reprojector.py computes by rendering at
 * grid x the size and reducing with INTER_AREA, without the big intermediate. With `grid` == 0
 * each texel takes its own grid from the Jacobian of M at its centre: ceil(image pixels it
 * spans) along each texture axis, at most `max_grid`; so a texel that magnifies is one sample and
 * a texel squeezed along one axis is not blurred along the other. Results are clipped to
 * [lo, hi] (the image's range, against bicubic/Lanczos overshoot). `valid` is 1 where the texel
 * centre maps inside the image.
 *
 * Lanczos with a texture-wide grid reproduces OpenCV's sample points exactly: OpenCV maps the
 * supersampled texture's integer pixels through its homography in double and rounds them to
 * the nearest 1/32 pixel (ties to even); in float32 a point near a rounding boundary (about
 * 0.1 % of them) lands on the other side, a 1/32 px shift that moves a sharp edge's value by
 * more than a level. So that path maps the supersampled pixels through the supersampled
 * homography (`ms`, each entry as a float32 pair hi + lo) in float-float arithmetic (error-free
 * products by fma, two-sums; about 44 bits), which rounds as double does except within ~1e-13
 * px of a boundary. Bilinear and bicubic need no such care: OpenCV 5 does not round their
 * coordinates, and a float32 coordinate error (~1e-4 px) moves a value by far less than a level.
 *
 * Layout, for PoCL (CPU OpenCL, which does not vectorise such a kernel across work items and
 * does not inline floor/clamp, hence the spelt-out selects): each work item does LANES adjacent
 * texels of a row. For each sample of their grids, coordinates, float-float arithmetic, the
 * fast-path test, the first tap's offset and the row weights are float8 vectors over those
 * texels (`plan_t`); then the texels' taps are summed one texel at a time, a row of taps as
 * CHUNKS contiguous float8 loads of the BGR image as it is (no padding to BGRA: a row of TAPS
 * pixels is 3 * TAPS contiguous floats) times the row's scalar weight, and the column sums
 * once times the x weights spread to the same BGR layout (`x_weights`). The sums stay in that
 * layout until the texel is done; only then are the TAPS pixels' B, G and R added up. A sample
 * whose taps (plus the last chunk's over-read, which only meets zero weights) leave the image
 * takes the slow path with clamped per-tap reads (border replication). Loops over lanes, taps
 * and chunks are unrolled: PoCL keeps a private array that a loop indexes in memory replicated
 * for every work item of the group (about a fifth of bilinear's time went to that).
 * OpenCL C 1.2, float32, no extensions (clang's __builtin_fmaf where the compiler has it).
 */
#ifndef INTERP
#define INTERP 0
#endif
#if INTERP == 0
#define TAPS 2
#define BEFORE 0
#define CHUNKS 1
#elif INTERP == 1
#define TAPS 4
#define BEFORE 1
#define CHUNKS 2
#else
#define TAPS 8
#define BEFORE 3
#define CHUNKS 3
#endif
#define LANES 8
/* floats in one row of taps as read (3 * TAPS rounded up to whole float8 chunks), and the
 * pixels such a read touches */
#define ROW (8 * CHUNKS)
#define READ_PIXELS ((ROW + 2) / 3)
#define CUBIC_A (-0.75f)
#define CLAMP(v, lo, hi) ((v) < (lo) ? (lo) : ((v) > (hi) ? (hi) : (v)))
/* floor of v for v > -offset (coordinates are clamped first, so the offset is known) */
#define FLOOR_INT(v, offset) (convert_int8((v) + (float)(offset)) - (offset))

/* PoCL calls builtins and larger helpers instead of inlining them (vload8, fma, sqrt, ... are
 * function calls there), so the hot path spells out loads and multiply-adds and forces its
 * helpers inline */
#define INLINE inline __attribute__((always_inline))
#define LOAD8(p) (float8)((p)[0], (p)[1], (p)[2], (p)[3], (p)[4], (p)[5], (p)[6], (p)[7])
/* per-lane views of vectors (private arrays a loop over the lanes can index) */
typedef union { int8 v; int s[LANES]; } int_lanes;
typedef union { float8 v; float s[LANES]; } float_lanes;
typedef union { float8 v[CHUNKS]; float s[ROW]; } tap_floats;

/* fma of float8, exact (the float-float arithmetic relies on it): PoCL calls its fma() for every
 * use, clang's scalar builtin becomes one vector instruction */
#if defined(__has_builtin)
#if __has_builtin(__builtin_fmaf)
#define SCALAR_FMA 1
#endif
#endif
INLINE float8 fma8(const float8 a, const float8 b, const float8 c)
{
#ifdef SCALAR_FMA
    return (float8)(__builtin_fmaf(a.s0, b.s0, c.s0), __builtin_fmaf(a.s1, b.s1, c.s1),
                    __builtin_fmaf(a.s2, b.s2, c.s2), __builtin_fmaf(a.s3, b.s3, c.s3),
                    __builtin_fmaf(a.s4, b.s4, c.s4), __builtin_fmaf(a.s5, b.s5, c.s5),
                    __builtin_fmaf(a.s6, b.s6, c.s6), __builtin_fmaf(a.s7, b.s7, c.s7));
#else
    return fma(a, b, c);
#endif
}

/* float-float arithmetic needs every product and sum rounded on its own */
#pragma OPENCL FP_CONTRACT OFF

/* float-float arithmetic: a value is hi + lo with |lo| <= ulp(hi) / 2 */
INLINE float8 two_sum(const float8 a, const float8 b, float8 *err)
{
    const float8 s = a + b, bb = s - a;
    *err = (a - (s - bb)) + (b - bb);
    return s;
}

/* (hi, lo) of m * X + n * Y + k for float-float m, n, k and integers X, Y below 2^24 */
INLINE float8 ff_affine(const float mh, const float ml, const float nh, const float nl,
                        const float kh, const float kl, const float8 X, const float8 Y,
                        float8 *lo)
{
    const float8 p = mh * X, q = nh * Y;
    const float8 pe = fma8((float8)(mh), X, -p) + ml * X;
    const float8 qe = fma8((float8)(nh), Y, -q) + nl * Y;
    float8 e1, e2;
    const float8 s1 = two_sum(p, q, &e1);
    const float8 s2 = two_sum(s1, (float8)(kh), &e2);
    const float8 tail = e1 + e2 + pe + qe + kl;
    const float8 hi = s2 + tail;
    *lo = tail - (hi - s2);
    return hi;
}

/* round(32 * (nh + nl) / (dh + dl)) to the nearest integer, ties to even, clamped to
 * [32 * low, 32 * high]: OpenCV's fixed-point sample coordinate, as its double gives it */
INLINE int8 ff_fixed32(const float8 nh, const float8 nl, const float8 dh, const float8 dl,
                       const float low, const float high)
{
    const float8 q1 = nh / dh;
    const float8 r = fma8(-q1, dh, nh) + (nl - q1 * dl);
    const float8 q2 = r / dh;
    float8 th = 32.0f * q1;
    const float8 tl = 32.0f * q2;
    /* far outside (or W == 0) the clamp below decides; nearer, floor by conversion */
    th = !(th >= 32.0f * low - 2.0f) ? 32.0f * low - 2.0f
         : (th > 32.0f * high + 2.0f ? 32.0f * high + 2.0f : th);
    const int8 ni = FLOOR_INT(th, 1024);
    const float8 n = convert_float8(ni);
    const float8 d = (th - n) + tl;
    float8 v = d > 0.5f ? n + 1.0f : (d < 0.5f ? n : n + convert_float8(ni & 1));
    v = d < -0.5f ? n - 1.0f : v;
    v = dh != 0.0f ? v : 0.0f;               /* OpenCV's convention for W == 0 */
    v = !(v >= 32.0f * low) ? 32.0f * low : (v > 32.0f * high ? 32.0f * high : v);
    return convert_int8(v);
}

/* the sampling code below may fuse multiplies and adds (one rounding instead of two: far below
 * a level, and the reference's own sums are ordered differently anyway) */
#pragma OPENCL FP_CONTRACT ON

#define SLOW (-1)
#define SKIP (-2)

/* one sample per lane, planned with vector arithmetic so that the per-lane loop only loads:
 * `code` the offset of its first tap in the image (fast path), SLOW where the taps or the last
 * chunk's over-read leave the image, SKIP for lanes outside their own grid; the first tap
 * (x0, y0); the x fraction (bilinear, bicubic) or the spread-table offsets of the x and y
 * fractions (Lanczos); the TAPS row weights (bilinear, bicubic) */
typedef struct {
    int_lanes code, x0, y0;
#if INTERP == 2
    int_lanes qx, qy;
#else
    float_lanes fx, wy[TAPS];
#endif
} plan_t;

/* bicubic weights at the fraction f: OpenCV's interpolateCubic expanded in f,
 * w0 = A f^3 - 2A f^2 + A f, w1 = (A+2) f^3 - (A+3) f^2 + 1,
 * w2 = -(A+2) f^3 + (2A+3) f^2 - A f, w3 = -A f^3 + A f^2 */
#define CUBIC_C3(t) ((t) == 0 ? CUBIC_A : (t) == 1 ? CUBIC_A + 2.0f \
                     : (t) == 2 ? -(CUBIC_A + 2.0f) : -CUBIC_A)
#define CUBIC_C2(t) ((t) == 0 ? -2.0f * CUBIC_A : (t) == 1 ? -(CUBIC_A + 3.0f) \
                     : (t) == 2 ? 2.0f * CUBIC_A + 3.0f : CUBIC_A)
#define CUBIC_C1(t) ((t) == 0 ? CUBIC_A : (t) == 2 ? -CUBIC_A : 0.0f)
#define CUBIC_C0(t) ((t) == 1 ? 1.0f : 0.0f)

INLINE void plan_lanes(const int8 X0, const int8 Y0, const int8 active, const int iw,
                       const int ih, plan_t *plan)
{
    const int8 fast = X0 >= 0 && X0 + READ_PIXELS <= iw && Y0 >= 0 && Y0 + TAPS <= ih;
    plan->code.v = active ? (fast ? 3 * (Y0 * iw + X0) : SLOW) : SKIP;
    plan->x0.v = X0;
    plan->y0.v = Y0;
}

/* plan the samples at image points (sx, sy) (clamped first: far outside, all taps replicate
 * the border anyway) */
INLINE void plan_points(float8 sx, float8 sy, const int8 active, const int iw, const int ih,
                        plan_t *plan)
{
    sx = !(sx >= -8.0f) ? -8.0f : (sx > (float)iw + 8.0f ? (float)iw + 8.0f : sx);
    sy = !(sy >= -8.0f) ? -8.0f : (sy > (float)ih + 8.0f ? (float)ih + 8.0f : sy);
#if INTERP == 2
    /* OpenCV rounds Lanczos sample points to the nearest 1/32 pixel, ties to even */
    const float8 tx = sx * 32.0f, ty = sy * 32.0f;
    int8 X = FLOOR_INT(tx + 0.5f, 512), Y = FLOOR_INT(ty + 0.5f, 512);
    X -= convert_float8(X) - tx == 0.5f && (X & 1) ? 1 : 0;
    Y -= convert_float8(Y) - ty == 0.5f && (Y & 1) ? 1 : 0;
    plan_lanes((X >> 5) - BEFORE, (Y >> 5) - BEFORE, active, iw, ih, plan);
    plan->qx.v = (X & 31) * ROW;
    plan->qy.v = (Y & 31) * ROW;
#else
    const int8 X = FLOOR_INT(sx, 16), Y = FLOOR_INT(sy, 16);
    plan_lanes(X - BEFORE, Y - BEFORE, active, iw, ih, plan);
    plan->fx.v = sx - convert_float8(X);
    const float8 f = sy - convert_float8(Y);
#if INTERP == 0
    plan->wy[0].v = 1.0f - f;
    plan->wy[1].v = f;
#else
    #pragma unroll
    for (int t = 0; t < TAPS; ++t)
        plan->wy[t].v = ((CUBIC_C3(t) * f + CUBIC_C2(t)) * f + CUBIC_C1(t)) * f + CUBIC_C0(t);
#endif
#endif
}

/* the x weights of lane k spread to a row's BGR layout (tap t on floats 3t .. 3t + 2, zero
 * beyond 3 * TAPS): bilinear and bicubic as polynomials in the fraction whose coefficients are
 * per float, Lanczos from the spread table (OpenCV's coefficients at the fraction q / 32) */
INLINE void x_weights(const plan_t *plan, const int k, __constant const float *table,
                      float8 *w)
{
#if INTERP == 0
    w[0] = (float8)(plan->fx.s[k]) * (float8)(-1.0f, -1.0f, -1.0f, 1.0f, 1.0f, 1.0f, 0.0f, 0.0f)
           + (float8)(1.0f, 1.0f, 1.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
#elif INTERP == 1
#define SPREAD(c, t0, t1, t2) (float8)(c(t0), c(t0), c(t0), c(t1), c(t1), c(t1), c(t2), c(t2))
#define SPREAD_B(c) (float8)(c(2), c(3), c(3), c(3), 0.0f, 0.0f, 0.0f, 0.0f)
    const float8 F = (float8)(plan->fx.s[k]);
    w[0] = ((SPREAD(CUBIC_C3, 0, 1, 2) * F + SPREAD(CUBIC_C2, 0, 1, 2)) * F
            + SPREAD(CUBIC_C1, 0, 1, 2)) * F + SPREAD(CUBIC_C0, 0, 1, 2);
    w[1] = ((SPREAD_B(CUBIC_C3) * F + SPREAD_B(CUBIC_C2)) * F + SPREAD_B(CUBIC_C1)) * F
           + SPREAD_B(CUBIC_C0);
#else
    #pragma unroll
    for (int c = 0; c < CHUNKS; ++c)
        w[c] = LOAD8(table + plan->qx.s[k] + 8 * c);
#endif
}

INLINE float y_weight(const plan_t *plan, const int k, const int t,
                      __constant const float *table)
{
#if INTERP == 2
    return table[plan->qy.s[k] + 3 * t];
#else
    return plan->wy[t].s[k];
#endif
}

/* add lane k's planned sample: in the tap layout to sum[] (a row of taps is CHUNKS float8 loads
 * of contiguous BGR, weighed by the row's weight; the column sums once by the spread x
 * weights), or border replicated to *edge */
INLINE void add_sample(__global const float *image, const int iw, const int ih,
                       __constant const float *table, const plan_t *plan, const int k,
                       float8 *sum, float4 *edge)
{
    const int code = plan->code.s[k];
    if (code == SKIP)
        return;
    tap_floats wx;
    x_weights(plan, k, table, wx.v);
    if (code >= 0) {
        __global const float *p = image + code;
        float8 col[CHUNKS];
        #pragma unroll
        for (int c = 0; c < CHUNKS; ++c)
            col[c] = y_weight(plan, k, 0, table) * LOAD8(p + 8 * c);
        #pragma unroll
        for (int ty = 1; ty < TAPS; ++ty) {
            p += 3 * iw;
            const float w = y_weight(plan, k, ty, table);
            #pragma unroll
            for (int c = 0; c < CHUNKS; ++c)
                col[c] += w * LOAD8(p + 8 * c);
        }
        #pragma unroll
        for (int c = 0; c < CHUNKS; ++c)
            sum[c] += col[c] * wx.v[c];
    } else {
        const int x0 = plan->x0.s[k], y0 = plan->y0.s[k];
        float4 e = 0.0f;
        #pragma unroll
        for (int ty = 0; ty < TAPS; ++ty) {
            const int row = iw * CLAMP(y0 + ty, 0, ih - 1);
            const float w = y_weight(plan, k, ty, table);
            #pragma unroll
            for (int tx = 0; tx < TAPS; ++tx) {
                __global const float *q = image + 3 * (row + CLAMP(x0 + tx, 0, iw - 1));
                e += (w * wx.s[3 * tx]) * (float4)(q[0], q[1], q[2], 0.0f);
            }
        }
        *edge += e;
    }
}

/* grid size along one axis for a texel spanning `span` image pixels */
INLINE int8 grid_for(const float8 span, const int max_grid)
{
    const float8 s = span - 1e-3f;   /* a 1:1 mapping (span 1 up to rounding) stays at 1 */
    const int8 whole = convert_int8(CLAMP(s, 0.0f, (float)max_grid));
    const int8 n = whole + (convert_float8(whole) < s ? 1 : 0);
    return CLAMP(n, 1, max_grid);
}

INLINE int lane_max(const int8 v)
{
    const int4 a = v.lo > v.hi ? v.lo : v.hi;
    const int2 b = a.lo > a.hi ? a.lo : a.hi;
    return b.x > b.y ? b.x : b.y;
}

__kernel void reproject(__global const float *image, const int iw, const int ih,
                        const float16 m, const float16 ms_hi, const float16 ms_lo,
                        __constant const float *table, const int grid,
                        const int max_grid, const float lo, const float hi,
                        __global float *texture, __global uchar *valid, const int tw,
                        const int th)
{
    const int x = get_global_id(0) * LANES, y = get_global_id(1);
    if (x >= tw || y >= th)
        return;
    const float8 lane = (float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f);
    const float8 u = (float8)((float)x) + lane;
    const float v = (float)y;
    const float8 W = m.s6 * u + (m.s7 * v + m.s8);
    const float8 iwt = W != 0.0f ? 1.0f / W : 0.0f;   /* OpenCV's convention for W == 0 */
    const float8 sx = (m.s0 * u + (m.s1 * v + m.s2)) * iwt;
    const float8 sy = (m.s3 * u + (m.s4 * v + m.s5)) * iwt;
    int8 nu = (int8)(grid), nv = (int8)(grid);
    if (grid == 0) {
        /* Jacobian at the texel centre: image pixels per texel along u and along v */
        const float8 dux = (m.s0 - sx * m.s6) * iwt, duy = (m.s3 - sy * m.s6) * iwt;
        const float8 dvx = (m.s1 - sx * m.s7) * iwt, dvy = (m.s4 - sy * m.s7) * iwt;
        nu = grid_for(sqrt(dux * dux + duy * duy), max_grid);
        nv = grid_for(sqrt(dvx * dvx + dvy * dvy), max_grid);
    }
    const int mu = lane_max(nu), mv = lane_max(nv);
    const int lanes = tw - x < LANES ? tw - x : LANES;
    /* lanes past the texture's right edge plan nothing */
    const int8 in_texture = convert_int8(lane) < lanes;
    tap_floats sums[LANES];
    float4 edges[LANES];
    #pragma unroll
    for (int k = 0; k < LANES; ++k) {
        #pragma unroll
        for (int c = 0; c < CHUNKS; ++c)
            sums[k].v[c] = 0.0f;
        edges[k] = 0.0f;
    }
    /* sample spacing in texels along u and v */
    const float8 du = 1.0f / convert_float8(nu), dv = 1.0f / convert_float8(nv);
    for (int j = 0; j < mv; ++j) {
        const float8 vv = v + ((float)j + 0.5f) * dv - 0.5f;
        for (int i = 0; i < mu; ++i) {
            /* lanes with a smaller grid than the largest sit these samples out */
            const int8 active = in_texture && i < nu && j < nv;
            plan_t plan;
#if INTERP == 2
            if (grid > 0) {
                const float8 X = (float)grid * u + (float)i;
                const float8 Y = (float8)((float)(grid * y + j));
                const float16 h = ms_hi, l = ms_lo;
                float8 xl, yl, wl;
                const float8 xh = ff_affine(h.s0, l.s0, h.s1, l.s1, h.s2, l.s2, X, Y, &xl);
                const float8 yh = ff_affine(h.s3, l.s3, h.s4, l.s4, h.s5, l.s5, X, Y, &yl);
                const float8 wh = ff_affine(h.s6, l.s6, h.s7, l.s7, h.s8, l.s8, X, Y, &wl);
                const int8 FX = ff_fixed32(xh, xl, wh, wl, -8.0f, (float)iw + 8.0f);
                const int8 FY = ff_fixed32(yh, yl, wh, wl, -8.0f, (float)ih + 8.0f);
                plan_lanes((FX >> 5) - BEFORE, (FY >> 5) - BEFORE, active, iw, ih, &plan);
                plan.qx.v = (FX & 31) * ROW;
                plan.qy.v = (FY & 31) * ROW;
            } else
#endif
            {
                const float8 uu = u + ((float)i + 0.5f) * du - 0.5f;
                const float8 Wp = m.s6 * uu + (m.s7 * vv + m.s8);
                const float8 iwp = Wp != 0.0f ? 1.0f / Wp : 0.0f;
                plan_points((m.s0 * uu + (m.s1 * vv + m.s2)) * iwp,
                            (m.s3 * uu + (m.s4 * vv + m.s5)) * iwp, active, iw, ih, &plan);
            }
            for (int k = 0; k < lanes; ++k)
                add_sample(image, iw, ih, table, &plan, k, sums[k].v, &edges[k]);
        }
    }
    int_lanes inside;
    float_lanes scale;   /* 1 / samples, the factor INTER_AREA applies to an s x s block */
    inside.v = sx >= -0.5f && sx <= (float)iw - 0.5f && sy >= -0.5f && sy <= (float)ih - 0.5f;
    scale.v = 1.0f / convert_float8(nu * nv);
    const int o = y * tw + x;
    for (int k = 0; k < lanes; ++k) {
        float4 total = edges[k];
        #pragma unroll
        for (int t = 0; t < TAPS; ++t)
            total += (float4)(sums[k].s[3 * t], sums[k].s[3 * t + 1], sums[k].s[3 * t + 2], 0.0f);
        const float4 value = CLAMP(total * scale.s[k], lo, hi);
        __global float *out = texture + 3 * (o + k);
        out[0] = value.x;
        out[1] = value.y;
        out[2] = value.z;
        valid[o + k] = (uchar)(inside.s[k] != 0);
    }
}
