/* The maximum-likelihood diffuse value under additive exponential glare: the same model and
 * damped Newton iterations as the numpy reference
 * difftex.plugins.robust_compositor.emg_envelope (see it for the model).
 *
 * Each work item handles VEC consecutive (pixel, channel) elements as one OpenCL vector:
 * PoCL vectorises a work group only over loop-free kernel bodies, and this one loops over
 * iterations and samples, so the vector types are what makes the math (erfc, exp, log: SLEEF
 * vector routines) run on SIMD lanes.
 *
 * Build options: -DUSE_DOUBLE (double, needs cl_khr_fp64; else float); -DVEC=n (4, 8 or 16
 * lanes; default 4 for double, 8 for float).
 * Layout (row-major, C channels): stack, sigma (N, h, w, C) float; valid (N, h, w) uchar;
 * weights (N, h, w) float, read only when has_weights != 0; glare, start, out (h, w, C) float.
 */
#ifdef USE_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define REAL double
#define ASYMPTOTIC_BELOW (-20.0)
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
/* glare below sigma / MAX_NOISE_TO_GLARE is treated as that (robust_compositor) */
#define MAX_NOISE_TO_GLARE ((real)20.0)

/* log of the standard normal CDF, as scipy.special.log_ndtr: from erfc where Phi(z) is a
 * normal number (for z >= 0, log(1 - erfc(z / sqrt 2) / 2): off log1p's answer by at most
 * an ulp of 1, in absolute terms), and below ASYMPTOTIC_BELOW, where erfc would underflow
 * (double) or lose digits (float), from the asymptotic series
 * Phi(z) = phi(z) / -z * (1 - 1/z^2 + 3/z^4 - 15/z^6 + ...) to the 1/z^16 term: truncation
 * below 2e-16 at z = -20 (double) and 2e-9 at z = -8 (float). Branch-free (a vector's lanes
 * take either side): one erfc and one log. */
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
                           const int has_weights, const int n, const int pixels,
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
    const int full = base + VEC <= total;
    size_t pix[VEC];                    /* the pixel of each lane, for valid and weights */
    for (int j = 0; j < VEC; ++j)
        pix[j] = min(base + j, last) / (size_t)channels;

    const realv g = load_lanes(glare, base, last, full);
    const realv below = (realv)(-(real)outlier_sigma);
    realv max_sig = (realv)0.0;
    for (int k = 0; k < n; ++k) {
        const realv sig = fmax(load_lanes(sigma + (size_t)k * total, base, last, full),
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
            const realv sig = fmax(load_lanes(sigma + (size_t)k * total, base, last, full),
                                   (realv)MIN_SIGMA);
            const realv x = select((realv)0.0, load_lanes(stack + (size_t)k * total, base,
                                                          last, full), w != (real)0.0);
            const realv lam = (real)1.0 / fmax(g, sig / MAX_NOISE_TO_GLARE);
            const realv a = sig * lam;
            const realv r = x - D;
            const realv z = r / sig - a;
            const realv lnd = log_ndtr(z);
            const realv h = exp((real)-0.5 * z * z - REF_LOG_SQRT_2PI - lnd);   /* phi / Phi */
            /* log(floor density / sample density); the EMG's normalisation cancels */
            const realv over_floor = lam * (r - below * sig) + (floor_cache[k * group + lid]
                                                                 - lnd);
            const realv rho = (real)1.0 / ((real)1.0 + exp(clamp(over_floor, (real)-50.0,
                                                                 (real)50.0)));
            grad += w * rho * (lam - h / sig);
            curv += w * rho * (-h * (z + h)) / (sig * sig);
        }
        const realv step = -grad / fmin(curv, (realv)-1e-30);
        D += clamp(step, -max_step, max_step);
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
