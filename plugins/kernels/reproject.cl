/* Perspective-correct reprojection of the fitted quad into the texture (reprojector.opencl).
 *
 * Texel (i, j) is the mean of a grid of samples at texture points
 * (i + (a + 0.5) / nu - 0.5, j + (b + 0.5) / nv - 0.5), a < nu, b < nv, each mapped through the
 * homography M (texture pixel -> image pixel) exactly and interpolated in the image as
 * cv2.warpPerspective does (INTERP: 0 bilinear, 1 bicubic A = -0.75, 2 Lanczos-4 with OpenCV's
 * 1/32-pixel coefficient table), with BORDER_REPLICATE. That is a box (area) filter over the
 * texel's footprint. With `grid` > 0 every texel uses nu = nv = grid: exactly what
 * plugins/reprojector.py computes by rendering at grid x the size and reducing with INTER_AREA,
 * without the big intermediate. With `grid` == 0 each texel takes its own grid from the
 * Jacobian of M at its centre: ceil(image pixels it spans) along each texture axis, at most
 * `max_grid`; so a texel that magnifies is one sample and a texel squeezed along one axis is
 * not blurred along the other. Results are clipped to [lo, hi] (the image's range, against
 * bicubic/Lanczos overshoot). `valid` is 1 where the texel centre maps inside the image.
 *
 * Lanczos with a texture-wide grid reproduces OpenCV's sample points exactly: OpenCV maps the
 * supersampled texture's integer pixels through its homography in double and rounds them to
 * the nearest 1/32 pixel (ties to even); in float32 a point near a rounding boundary (about
 * 0.1 % of them) lands on the other side, a 1/32 px shift that moves a sharp edge's value by
 * more than a level. So that path maps the supersampled pixels through the supersampled
 * homography (`ms`, each entry as a float32 pair hi + lo) in float-float arithmetic (error-free
 * products by fma, two-sums; about 44 bits), which rounds as double does except within ~1e-13
 * px of a boundary.
 *
 * The image is float32 BGR or BGRA (CHANNELS), the texture BGR. Each work item does 8
 * adjacent texels of a row, coordinates and weights in float8 arithmetic: PoCL (CPU OpenCL)
 * does not vectorise such a kernel across work items (see composite_min.cl), and does not
 * inline floor/clamp, hence the spelt-out selects. OpenCL C 1.2, float32, no extensions.
 */
#ifndef INTERP
#define INTERP 0
#endif
#if INTERP == 0
#define TAPS 2
#define BEFORE 0
#elif INTERP == 1
#define TAPS 4
#define BEFORE 1
#else
#define TAPS 8
#define BEFORE 3
#endif
#define LANES 8
/* CHANNELS 4: the host padded the image to BGRA, a tap is one aligned float4 load (worth the
 * copy for the 16 and 64 taps of bicubic and Lanczos); CHANNELS 3: the image as given, a tap is
 * 3 loads (cheaper for bilinear's 4 taps than padding the image) */
#ifndef CHANNELS
#define CHANNELS 3
#endif
#if CHANNELS == 4
#define IMAGE_T float4
#define LOAD(image, i) (image)[i]
#else
#define IMAGE_T float
#define LOAD(image, i) (float4)((image)[3 * (i)], (image)[3 * (i) + 1], (image)[3 * (i) + 2], 0.0f)
#endif
#define CUBIC_A (-0.75f)
#define CLAMP(v, lo, hi) ((v) < (lo) ? (lo) : ((v) > (hi) ? (hi) : (v)))
/* floor of v for v > -offset (coordinates are clamped first, so the offset is known) */
#define FLOOR_INT(v, offset) (convert_int8((v) + (float)(offset)) - (offset))

#pragma OPENCL FP_CONTRACT OFF

/* float-float arithmetic: a value is hi + lo with |lo| <= ulp(hi) / 2 */
inline float8 two_sum(const float8 a, const float8 b, float8 *err)
{
    const float8 s = a + b, bb = s - a;
    *err = (a - (s - bb)) + (b - bb);
    return s;
}

/* (hi, lo) of m * X + n * Y + k for float-float m, n, k and integers X, Y below 2^24 */
inline float8 ff_affine(const float mh, const float ml, const float nh, const float nl,
                        const float kh, const float kl, const float8 X, const float8 Y,
                        float8 *lo)
{
    const float8 p = mh * X, q = nh * Y;
    const float8 pe = fma((float8)(mh), X, -p) + ml * X;
    const float8 qe = fma((float8)(nh), Y, -q) + nl * Y;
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
inline int8 ff_fixed32(const float8 nh, const float8 nl, const float8 dh, const float8 dl,
                       const float low, const float high)
{
    const float8 q1 = nh / dh;
    const float8 r = fma(-q1, dh, nh) + (nl - q1 * dl);
    const float8 q2 = r / dh;
    const float8 th = 32.0f * q1, tl = 32.0f * q2;
    const float8 n = floor(th);
    const float8 d = (th - n) + tl;
    const float8 even = fmod(n, 2.0f) == 0.0f ? 0.0f : 1.0f;
    float8 v = d > 0.5f ? n + 1.0f : (d < 0.5f ? n : n + even);
    v = d < -0.5f ? n - 1.0f : v;
    v = dh != 0.0f ? v : 0.0f;               /* OpenCV's convention for W == 0 */
    v = !(v >= 32.0f * low) ? 32.0f * low : (v > 32.0f * high ? 32.0f * high : v);
    return convert_int8(v);
}

/* interpolation weights of the TAPS taps starting BEFORE pixels left of floor(coordinate) */
inline void tap_weights(const float8 f, const int8 q, __constant const float *table,
                        float8 *w)
{
#if INTERP == 0
    w[0] = 1.0f - f;
    w[1] = f;
#elif INTERP == 1
    /* OpenCV's interpolateCubic */
    const float8 x0 = f + 1.0f, x1 = f, x2 = 1.0f - f;
    w[0] = ((CUBIC_A * x0 - 5.0f * CUBIC_A) * x0 + 8.0f * CUBIC_A) * x0 - 4.0f * CUBIC_A;
    w[1] = ((CUBIC_A + 2.0f) * x1 - (CUBIC_A + 3.0f)) * x1 * x1 + 1.0f;
    w[2] = ((CUBIC_A + 2.0f) * x2 - (CUBIC_A + 3.0f)) * x2 * x2 + 1.0f;
    w[3] = 1.0f - w[0] - w[1] - w[2];
#else
    /* OpenCV's Lanczos-4 table at the fraction q / 32 */
    for (int t = 0; t < TAPS; ++t)
        w[t] = (float8)(table[8 * q.s0 + t], table[8 * q.s1 + t], table[8 * q.s2 + t],
                        table[8 * q.s3 + t], table[8 * q.s4 + t], table[8 * q.s5 + t],
                        table[8 * q.s6 + t], table[8 * q.s7 + t]);
#endif
}

/* add weight * (interpolated image, border replicated) to acc[lane] at the pixel (x0, y0) plus
 * the fraction (fx, fy) (bilinear, bicubic) or (qx, qy) / 32 (Lanczos) */
inline void accumulate_at(__global const IMAGE_T *image, const int iw, const int ih,
                          __constant const float *table, const int8 x0, const int8 y0,
                          const float8 fx, const float8 fy, const int8 qx, const int8 qy,
                          const float8 weight, float4 *acc)
{
    float8 wx[TAPS], wy[TAPS];
    tap_weights(fx, qx, table, wx);
    tap_weights(fy, qy, table, wy);
    int8 cols[TAPS];
    for (int tx = 0; tx < TAPS; ++tx)
        cols[tx] = CLAMP(x0 - BEFORE + tx, 0, iw - 1);
    for (int ty = 0; ty < TAPS; ++ty) {
        const int8 row = iw * CLAMP(y0 - BEFORE + ty, 0, ih - 1);
        const float8 wrow = wy[ty] * weight;
        for (int tx = 0; tx < TAPS; ++tx) {
            const int8 i = row + cols[tx];
            const float8 w = wrow * wx[tx];
            acc[0] += w.s0 * LOAD(image, i.s0);
            acc[1] += w.s1 * LOAD(image, i.s1);
            acc[2] += w.s2 * LOAD(image, i.s2);
            acc[3] += w.s3 * LOAD(image, i.s3);
            acc[4] += w.s4 * LOAD(image, i.s4);
            acc[5] += w.s5 * LOAD(image, i.s5);
            acc[6] += w.s6 * LOAD(image, i.s6);
            acc[7] += w.s7 * LOAD(image, i.s7);
        }
    }
}

/* add weight * (interpolated image at (sx, sy), border replicated) to acc[lane] */
inline void accumulate(__global const IMAGE_T *image, const int iw, const int ih,
                       __constant const float *table, float8 sx, float8 sy,
                       const float8 weight, float4 *acc)
{
    sx = !(sx >= -8.0f) ? -8.0f : (sx > (float)iw + 8.0f ? (float)iw + 8.0f : sx);
    sy = !(sy >= -8.0f) ? -8.0f : (sy > (float)ih + 8.0f ? (float)ih + 8.0f : sy);
#if INTERP == 2
    /* OpenCV rounds Lanczos sample points to the nearest 1/32 pixel, ties to even */
    const float8 tx = sx * 32.0f, ty = sy * 32.0f;
    int8 X = FLOOR_INT(tx + 0.5f, 512), Y = FLOOR_INT(ty + 0.5f, 512);
    X -= convert_float8(X) - tx == 0.5f && (X & 1) ? 1 : 0;
    Y -= convert_float8(Y) - ty == 0.5f && (Y & 1) ? 1 : 0;
    accumulate_at(image, iw, ih, table, X >> 5, Y >> 5, 0.0f, 0.0f, X & 31, Y & 31, weight,
                  acc);
#else
    const int8 x0 = FLOOR_INT(sx, 16), y0 = FLOOR_INT(sy, 16);
    accumulate_at(image, iw, ih, table, x0, y0, sx - convert_float8(x0),
                  sy - convert_float8(y0), 0, 0, weight, acc);
#endif
}

#if INTERP == 2
/* add weight * (Lanczos image at the float-float point (xh + xl, yh + yl) / (wh + wl), as
 * OpenCV's double-precision fixed-point mapping puts it) to acc[lane] */
inline void accumulate_exact(__global const IMAGE_T *image, const int iw, const int ih,
                             __constant const float *table, const float8 xh, const float8 xl,
                             const float8 yh, const float8 yl, const float8 wh,
                             const float8 wl, const float8 weight, float4 *acc)
{
    const int8 FX = ff_fixed32(xh, xl, wh, wl, -8.0f, (float)iw + 8.0f);
    const int8 FY = ff_fixed32(yh, yl, wh, wl, -8.0f, (float)ih + 8.0f);
    accumulate_at(image, iw, ih, table, FX >> 5, FY >> 5, 0.0f, 0.0f, FX & 31, FY & 31, weight,
                  acc);
}
#endif

/* grid size along one axis for a texel spanning `span` image pixels */
inline int8 grid_for(const float8 span, const int max_grid)
{
    const float8 s = span - 1e-3f;   /* a 1:1 mapping (span 1 up to rounding) stays at 1 */
    const int8 whole = convert_int8(CLAMP(s, 0.0f, (float)max_grid));
    const int8 n = whole + (convert_float8(whole) < s ? 1 : 0);
    return CLAMP(n, 1, max_grid);
}

inline int lane_max(const int8 v)
{
    const int4 a = v.lo > v.hi ? v.lo : v.hi;
    const int2 b = a.lo > a.hi ? a.lo : a.hi;
    return b.x > b.y ? b.x : b.y;
}

__kernel void reproject(__global const IMAGE_T *image, const int iw, const int ih,
                        const float16 m, const float16 ms_hi, const float16 ms_lo,
                        __constant const float *table, const int grid,
                        const int max_grid, const float lo, const float hi,
                        __global float *texture, __global uchar *valid, const int tw,
                        const int th)
{
    const int x = get_global_id(0) * LANES, y = get_global_id(1);
    if (x >= tw || y >= th)
        return;
    const float8 u = (float8)((float)x) + (float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f,
                                                   7.0f);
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
    float4 acc[LANES];
    for (int k = 0; k < LANES; ++k)
        acc[k] = 0.0f;
#if INTERP == 2
    if (grid > 0) {
        const float8 lane = (float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f);
        const float weight = 1.0f / (float)(grid * grid);
        const float16 h = ms_hi, l = ms_lo;
        for (int j = 0; j < grid; ++j) {
            const float8 Y = (float8)((float)(grid * y + j));
            for (int i = 0; i < grid; ++i) {
                const float8 X = (float)grid * ((float)x + lane) + (float)i;
                float8 xl, yl, wl;
                const float8 xh = ff_affine(h.s0, l.s0, h.s1, l.s1, h.s2, l.s2, X, Y, &xl);
                const float8 yh = ff_affine(h.s3, l.s3, h.s4, l.s4, h.s5, l.s5, X, Y, &yl);
                const float8 wh = ff_affine(h.s6, l.s6, h.s7, l.s7, h.s8, l.s8, X, Y, &wl);
                accumulate_exact(image, iw, ih, table, xh, xl, yh, yl, wh, wl,
                                 (float8)(weight), acc);
            }
        }
    } else
#endif
    if (mu == 1 && mv == 1) {
        accumulate(image, iw, ih, table, sx, sy, (float8)(1.0f), acc);
    } else {
        const float8 fu = convert_float8(nu), fv = convert_float8(nv);
        const float8 weight = 1.0f / (fu * fv);
        for (int j = 0; j < mv; ++j) {
            const float8 vv = v + ((float)j + 0.5f) / fv - 0.5f;
            for (int i = 0; i < mu; ++i) {
                const float8 uu = u + ((float)i + 0.5f) / fu - 0.5f;
                const float8 Wp = m.s6 * uu + (m.s7 * vv + m.s8);
                const float8 iwp = Wp != 0.0f ? 1.0f / Wp : 0.0f;
                /* lanes with a smaller grid than the largest sit these samples out */
                const float8 active = (i < nu && j < nv) ? weight : 0.0f;
                accumulate(image, iw, ih, table, (m.s0 * uu + (m.s1 * vv + m.s2)) * iwp,
                           (m.s3 * uu + (m.s4 * vv + m.s5)) * iwp, active, acc);
            }
        }
    }
    const int8 inside = sx >= -0.5f && sx <= (float)iw - 0.5f && sy >= -0.5f
                        && sy <= (float)ih - 0.5f;
    const int in[LANES] = {inside.s0, inside.s1, inside.s2, inside.s3, inside.s4, inside.s5,
                           inside.s6, inside.s7};
    const int lanes = tw - x < LANES ? tw - x : LANES;
    const int o = y * tw + x;
    for (int k = 0; k < lanes; ++k) {
        const float4 value = CLAMP(acc[k], lo, hi);
        texture[3 * (o + k)] = value.x;
        texture[3 * (o + k) + 1] = value.y;
        texture[3 * (o + k) + 2] = value.z;
        valid[o + k] = (uchar)(in[k] != 0);
    }
}
