/* The maximum-likelihood diffuse value under additive exponential glare: the same model and
 * damped Newton iterations as the numpy reference
 * difftex.plugins.composite.emg.emg_envelope (see it for the model).
 *
 * Each work item handles VEC consecutive (pixel, channel) elements as one OpenCL vector:
 * PoCL vectorises a work group only over loop-free kernel bodies, and this one loops over
 * iterations and samples, so the vector types are what makes the math (exp, log, erfc:
 * SLEEF vector routines) run on SIMD lanes. The double kernel takes log Phi and phi / Phi
 * from W. J. Cody's erfc / erfcx rationals instead of SLEEF's erfc (half its time) and its
 * iterations need no log (normal_cdf_scaled): 2.4x faster than with erfc, same results.
 *
 * Build options: -DUSE_DOUBLE (double, needs cl_khr_fp64; else float); -DVEC=n (4, 8 or 16
 * lanes; default 4 for double, 8 for float).
 * Layout (row-major, C channels): stack, sigma (N, h, w, C) float (sigma (h, w, C) when
 * sigma_per_sample == 0: one map shared by every sample); valid (N, h, w) uchar;
 * weights (N, h, w) float, read only when has_weights != 0; glare, start, out (h, w, C) float.
 */
#ifdef USE_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define REAL double
#ifndef VEC
#define VEC 4
#endif
#else
#define REAL float
#define ASYMPTOTIC_BELOW (-8.0f)
#ifndef VEC
#define VEC 8
#endif
#endif

#define CAT(a, b) a##b
#define XCAT(a, b) CAT(a, b)
typedef REAL real;
typedef XCAT(REAL, VEC) realv;
#define VLOAD XCAT(vload, VEC)
#define VSTORE XCAT(vstore, VEC)
#define TO_REALV XCAT(convert_, XCAT(REAL, VEC))
#define TO_FLOATV XCAT(convert_float, VEC)

/* (realv)(F(0), ..., F(VEC - 1)): one lane at a time (a partial vector, a gather) */
#if VEC == 4
#define LANES(F) ((realv)(F(0), F(1), F(2), F(3)))
#elif VEC == 8
#define LANES(F) ((realv)(F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7)))
#elif VEC == 16
#define LANES(F) ((realv)(F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7), F(8), F(9), \
                          F(10), F(11), F(12), F(13), F(14), F(15)))
#else
#error "VEC must be 4, 8 or 16"
#endif

#define SQRT1_2 ((real)0.70710678118654752440)
#define LOG_SQRT_2PI ((real)0.91893853320467274178)
/* the reference's truncated log(sqrt(2 pi)) in phi / Phi */
#define REF_LOG_SQRT_2PI ((real)0.9189385)
#define MIN_SIGMA ((real)1e-7)
/* glare below sigma / MAX_NOISE_TO_GLARE is treated as that (MAX_NOISE_TO_GLARE in plugins/composite/emg.py) */
#define MAX_NOISE_TO_GLARE ((real)20.0)
/* Newton iterations stop once every lane's step is below this fraction of its noise sd */
#ifndef STEP_TOL
#define STEP_TOL 1e-4
#endif

#ifdef USE_DOUBLE
/* W. J. Cody's rational Chebyshev approximations for erf, erfc and erfcx(t) = exp(t^2) erfc(t)
 * ("Rational Chebyshev approximations for the error function", Math. Comp. 23 (1969)
 * 631-638), coefficients exactly as in his SPECFUN routine CALERF (netlib specfun/erf,
 * latest modification March 19, 1990), same three intervals: for 0 <= t <= 0.46875
 * erfc = 1 - t A(t^2) / B(t^2); for 0.46875 < t <= 4 erfcx = C(t) / D(t); for t > 4
 * erfcx = (1/sqrt(pi) - s P(s) / Q(s)) / t with s = 1/t^2. */
#define CODY_THRESH ((real)0.46875)
#define CODY_SQRPI ((real)5.6418958354775628695E-1)
#define A0 ((real)3.16112374387056560E00)
#define A1 ((real)1.13864154151050156E02)
#define A2 ((real)3.77485237685302021E02)
#define A3 ((real)3.20937758913846947E03)
#define A4 ((real)1.85777706184603153E-1)
#define B0 ((real)2.36012909523441209E01)
#define B1 ((real)2.44024637934444173E02)
#define B2 ((real)1.28261652607737228E03)
#define B3 ((real)2.84423683343917062E03)
#define C0 ((real)5.64188496988670089E-1)
#define C1 ((real)8.88314979438837594E0)
#define C2 ((real)6.61191906371416295E01)
#define C3 ((real)2.98635138197400131E02)
#define C4 ((real)8.81952221241769090E02)
#define C5 ((real)1.71204761263407058E03)
#define C6 ((real)2.05107837782607147E03)
#define C7 ((real)1.23033935479799725E03)
#define C8 ((real)2.15311535474403846E-8)
#define D0 ((real)1.57449261107098347E01)
#define D1 ((real)1.17693950891312499E02)
#define D2 ((real)5.37181101862009858E02)
#define D3 ((real)1.62138957456669019E03)
#define D4 ((real)3.29079923573345963E03)
#define D5 ((real)4.36261909014324716E03)
#define D6 ((real)3.43936767414372164E03)
#define D7 ((real)1.23033935480374942E03)
#define P0 ((real)3.05326634961232344E-1)
#define P1 ((real)3.60344899949804439E-1)
#define P2 ((real)1.25781726111229246E-1)
#define P3 ((real)1.60837851487422766E-2)
#define P4 ((real)6.58749161529837803E-4)
#define P5 ((real)1.63153871373020978E-2)
#define Q0 ((real)2.56852019228982242E00)
#define Q1 ((real)1.87295284992346047E00)
#define Q2 ((real)5.27905102951428412E-1)
#define Q3 ((real)6.05183413124413191E-2)
#define Q4 ((real)2.33520497626869185E-3)
/* exp(-REF_LOG_SQRT_2PI): the reference's phi / Phi constant */
#define REF_INV_SQRT_2PI ((real)0.39894229364818073)
#define EXP_MINUS_50 ((real)1.9287498479639178e-22)
#define EXP_50 ((real)5.184705528587072e+21)
typedef XCAT(long, VEC) maskv;                      /* a double vector comparison */

/* Phi(z) = cdf exp(-shift) and phi(z) / Phi(z) = density / cdf (phi / Phi as the reference
 * computes it, exp(-z^2/2 - REF_LOG_SQRT_2PI - log Phi(z))), from one Cody rational of
 * t = |z| / sqrt 2 and one exp(-z^2/2), branch-free (each lane takes its interval's
 * rational; two divisions). Where the rational is erfcx and z < 0 (t > 0.46875), Phi =
 * erfcx(t) exp(-t^2) / 2 is kept as cdf = erfcx(t) / 2 and shift = t^2, so nothing underflows
 * however negative z is, and density = 1 / sqrt(2 pi); elsewhere shift = 0, cdf = erfc(t) / 2
 * (z < 0) or 1 - erfc(t) / 2, density = phi(z). Replaces SLEEF's erfc, log and an exp. */
inline void normal_cdf_scaled(realv z, realv *cdf, realv *shift, realv *density)
{
    const realv t = fabs(z) * SQRT1_2;
    const realv half_zz = (real)0.5 * z * z;                     /* t^2 */
    const realv ysq = t * t;
    const realv num1 = (((A4 * ysq + A0) * ysq + A1) * ysq + A2) * ysq + A3;
    const realv den1 = (((ysq + B0) * ysq + B1) * ysq + B2) * ysq + B3;
    const realv num2 = (((((((C8 * t + C0) * t + C1) * t + C2) * t + C3) * t + C4) * t + C5)
                        * t + C6) * t + C7;
    const realv den2 = (((((((t + D0) * t + D1) * t + D2) * t + D3) * t + D4) * t + D5) * t
                        + D6) * t + D7;
    const realv inv = (real)1.0 / t;
    const realv s = inv * inv;
    const realv num3 = ((((P5 * s + P0) * s + P1) * s + P2) * s + P3) * s + P4;
    const realv den3 = ((((s + Q0) * s + Q1) * s + Q2) * s + Q3) * s + Q4;
    const maskv small = t <= CODY_THRESH;
    const maskv mid = t <= (real)4.0;
    /* erfc(t) (small t), erfcx(t) (else) = num / den */
    const realv num = select(select((CODY_SQRPI * den3 - s * num3) * inv, num2, mid),
                             den1 - t * num1, small);
    const realv den = select(select(den3, den2, mid), den1, small);
    const realv q = num / den;
    const realv gauss = exp(-half_zz);                           /* exp(-t^2) */
    const realv erfc_t = select(q * gauss, q, small);
    const maskv neg = z < (real)0.0;
    const maskv scaled = neg & (t > CODY_THRESH);
    *cdf = select((real)1.0 - (real)0.5 * erfc_t, (real)0.5 * q, neg);
    *shift = select((realv)0.0, half_zz, scaled);
    *density = REF_INV_SQRT_2PI * select(gauss, (realv)1.0, scaled);
}

/* log Phi(z), as scipy.special.log_ndtr, and phi(z) / Phi(z) */
inline void log_ndtr_and_ratio(realv z, realv *log_cdf, realv *ratio)
{
    realv cdf, shift, density;
    normal_cdf_scaled(z, &cdf, &shift, &density);
    *log_cdf = log(cdf) - shift;
    *ratio = density / cdf;
}

inline realv log_ndtr(realv z)
{
    realv log_cdf, ratio;
    log_ndtr_and_ratio(z, &log_cdf, &ratio);
    return log_cdf;
}
#else
/* float: log of the standard normal CDF, as scipy.special.log_ndtr: from erfc where Phi(z)
 * keeps its digits (for z >= 0, log(1 - erfc(z / sqrt 2) / 2): off log1p's answer by at most
 * an ulp of 1, in absolute terms), and below ASYMPTOTIC_BELOW, where erfc would lose digits,
 * from the asymptotic series Phi(z) = phi(z) / -z * (1 - 1/z^2 + 3/z^4 - 15/z^6 + ...) to
 * the 1/z^16 term: truncation below 2e-9 at z = -8. Branch-free (a vector's lanes take
 * either side): one erfc and one log. */
inline realv log_ndtr(realv z)
{
    const realv zz = fmin(z, (realv)ASYMPTOTIC_BELOW);
    const realv q = (real)1.0 / (zz * zz);
    const realv series = (real)1.0 - q * ((real)1.0 - (real)3.0 * q * ((real)1.0 - (real)5.0 * q
                         * ((real)1.0 - (real)7.0 * q * ((real)1.0 - (real)9.0 * q
                         * ((real)1.0 - (real)11.0 * q * ((real)1.0 - (real)13.0 * q
                         * ((real)1.0 - (real)15.0 * q)))))));
    const realv half_tail = (real)0.5 * erfc(fabs(z) * SQRT1_2);
    const realv cdf = select(half_tail, (real)1.0 - half_tail, z >= (real)0.0);
    return log(select(cdf, series / -zz, z < ASYMPTOTIC_BELOW))
        + select((realv)0.0, (real)-0.5 * zz * zz - LOG_SQRT_2PI, z < ASYMPTOTIC_BELOW);
}


/* log Phi(z) and phi(z) / Phi(z) (as the reference computes it) */
inline void log_ndtr_and_ratio(realv z, realv *log_cdf, realv *ratio)
{
    *log_cdf = log_ndtr(z);
    *ratio = exp((real)-0.5 * z * z - REF_LOG_SQRT_2PI - *log_cdf);
}
#endif

/* the lanes of p[base], ..., p[base + VEC - 1]; past last (a partial vector) they repeat
 * p[last] */
inline realv load_lanes(__global const float *p, size_t base, size_t last, int full)
{
    if (full)
        return TO_REALV(VLOAD(0, p + base));
#define LANE(j) ((real)p[min(base + (j), last)])
    return LANES(LANE);
#undef LANE
}

/* One work item per VEC consecutive (pixel, channel) elements. ``floor_cache`` is local
 * memory of n x (work-group size) vectors: the outlier floor's log Phi of each sample, which
 * does not change over the iterations (computed once, not once per iteration). */
__kernel void emg_envelope(__global const float *stack, __global const uchar *valid,
                           __global const float *sigma, __global const float *glare,
                           __global const float *start, __global const float *weights,
                           const int has_weights, const int sigma_per_sample,
                           const int n, const int pixels,
                           const int channels, const float outlier_sigma,
                           const int iterations, __global float *out,
                           __local realv *floor_cache)
{
    const size_t total = (size_t)pixels * (size_t)channels;
    const size_t base = get_global_id(0) * VEC;
    if (base >= total)
        return;
    const size_t lid = get_local_id(0), group = get_local_size(0);
    const size_t last = total - 1;
    /* sigma holds one (h, w, C) map per sample, or one shared by all of them */
    const size_t sigma_step = sigma_per_sample ? total : 0;
    const int full = base + VEC <= total;
    size_t pix[VEC];                    /* the pixel of each lane, for valid and weights */
    for (int j = 0; j < VEC; ++j)
        pix[j] = min(base + j, last) / (size_t)channels;

    const realv g = load_lanes(glare, base, last, full);
    const realv below = (realv)(-(real)outlier_sigma);
    realv max_sig = (realv)0.0;
    for (int k = 0; k < n; ++k) {
        const realv sig = fmax(load_lanes(sigma + (size_t)k * sigma_step, base, last, full),
                               (realv)MIN_SIGMA);
        max_sig = fmax(max_sig, sig);
        const realv a = sig / fmax(g, sig / MAX_NOISE_TO_GLARE);
        floor_cache[k * group + lid] = log_ndtr((below * sig) / sig - a);
    }
    const realv max_step = (real)2.0 * max_sig;
    realv D = load_lanes(start, base, last, full);
    for (int it = 0; it < iterations; ++it) {
        realv grad = (realv)0.0, curv = (realv)0.0;
        for (int k = 0; k < n; ++k) {
            __global const uchar *vk = valid + (size_t)k * (size_t)pixels;
            __global const float *wk = weights + (size_t)k * (size_t)pixels;
#define WEIGHT(j) (vk[pix[j]] ? (has_weights ? (real)wk[pix[j]] : (real)1.0) : (real)0.0)
            const realv w = LANES(WEIGHT);
#undef WEIGHT
            if (all(w == (real)0.0))
                continue;
            const realv sig = fmax(load_lanes(sigma + (size_t)k * sigma_step, base, last, full),
                                   (realv)MIN_SIGMA);
            const realv x = select((realv)0.0, load_lanes(stack + (size_t)k * total, base,
                                                          last, full), w != (real)0.0);
            const realv lam = (real)1.0 / fmax(g, sig / MAX_NOISE_TO_GLARE);
            const realv a = sig * lam;
            const realv r = x - D;
            const realv z = r / sig - a;
#ifdef USE_DOUBLE
            /* the reference's terms without a log: log Phi(z) = log(cdf) - shift */
            realv cdf, shift, density;
            normal_cdf_scaled(z, &cdf, &shift, &density);
            const realv inv_cdf = (real)1.0 / cdf;
            const realv h = density * inv_cdf;                              /* phi / Phi */
            /* floor density / sample density, clamped to exp(+-50); the EMG's normalisation
             * cancels */
            const realv over_floor = clamp(exp(lam * (r - below * sig)
                                               + floor_cache[k * group + lid] + shift)
                                           * inv_cdf, EXP_MINUS_50, EXP_50);
            const realv rho = (real)1.0 / ((real)1.0 + over_floor);
#else
            realv lnd, h;                                                   /* h: phi / Phi */
            log_ndtr_and_ratio(z, &lnd, &h);
            /* log(floor density / sample density); the EMG's normalisation cancels */
            const realv over_floor = lam * (r - below * sig) + (floor_cache[k * group + lid]
                                                                 - lnd);
            const realv rho = (real)1.0 / ((real)1.0 + exp(clamp(over_floor, (real)-50.0,
                                                                 (real)50.0)));
#endif
            grad += w * rho * (lam - h / sig);
            curv += w * rho * (-h * (z + h)) / (sig * sig);
        }
        const realv step = -grad / fmin(curv, (realv)-1e-30);
        const realv next = D + clamp(step, -max_step, max_step);
        /* every lane at a fixed point: the next iterations would repeat this one exactly */
        if (all(next == D))
            break;
        /* every lane moved by less than STEP_TOL of its largest noise sd: converged (the
         * remaining steps would change the value by about a ten-thousandth of a level) */
        if (all(fabs(next - D) <= (real)STEP_TOL * max_sig)) {
            D = next;
            break;
        }
        D = next;
    }
    if (full) {
        VSTORE(TO_FLOATV(D), 0, out + base);
    } else {
        float lanes[VEC];
        VSTORE(TO_FLOATV(D), 0, lanes);
        for (size_t j = 0; base + j < total; ++j)
            out[base + j] = lanes[j];
    }
}

/* log Phi and phi / Phi of z[i] (VEC per work item, n a multiple of VEC): the kernel's
 * arithmetic, for tests against scipy */
__kernel void log_ndtr_ratio(__global const real *z, __global real *log_cdf,
                             __global real *ratio)
{
    const size_t i = get_global_id(0);
    realv lnd, h;
    log_ndtr_and_ratio(VLOAD(i, z), &lnd, &h);
    VSTORE(lnd, i, log_cdf);
    VSTORE(h, i, ratio);
}
