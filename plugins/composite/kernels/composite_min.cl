/* Fused warp and per-pixel minimum (compositor.min_opencl).
 *
 * Reproduces plugins/compositor.py:min_over_frames without storing warped frames: for every
 * reference pixel, min_update samples one frame through the inverse homography M (reference ->
 * frame) exactly as cv2.warpPerspective(INTER_LINEAR, BORDER_CONSTANT) does, and lowers the
 * running minimum where the frame fully covers the sample (the bilinear weights of the taps
 * inside the frame sum to 1, as geometry.warp_to_reference's `valid`). min_finish turns the
 * running buffer into the BGR float image (0 where no frame covered the pixel) and the mask.
 *
 * Frames are uploaded as stored (PIXEL = uchar, ushort or float, 3 interleaved channels) and
 * scaled to [0, 1] by SCALE here, so an 8-bit frame moves a quarter of the bytes of a float one.
 *
 * Each work item does 8 adjacent pixels of a row in float8 arithmetic. That is for CPU OpenCL:
 * PoCL cannot vectorise this kernel across work items (its SLP pass pairs the x and y
 * computations first, which blocks the loop vectoriser, and it does not inline clamp/floor/fmin,
 * hence the spelt-out selects), so the kernel is vectorised by hand: 2.4x faster than the
 * scalar form on PoCL, and a GPU runs it as well. The running buffer is laid out in blocks of
 * 8 pixels (8 B, 8 G, 8 R, 8 coverage floats), coverage 0 once a frame covered the pixel (it
 * starts at +inf), so the mask costs no extra buffer. Rows are padded to a multiple of 8.
 *
 * OpenCL C 1.2, float32, no extensions.
 */
#ifndef PIXEL
#define PIXEL uchar
#endif
#ifndef SCALE
#define SCALE (1.0f / 255.0f)
#endif

/* coverage below this counts as "touches the border", as in geometry.warp_to_reference */
#define FULL_COVERAGE (1.0f - 1e-4f)
#define LANES 8
#define CLAMP(v, lo, hi) ((v) < (lo) ? (lo) : ((v) > (hi) ? (hi) : (v)))
/* channel c of the pixels at interleaved offsets i (8 scalar loads) */
#define GATHER(f, i, c) (float8)((float)f[(i).s0 + c], (float)f[(i).s1 + c], \
    (float)f[(i).s2 + c], (float)f[(i).s3 + c], (float)f[(i).s4 + c], (float)f[(i).s5 + c], \
    (float)f[(i).s6 + c], (float)f[(i).s7 + c])

__kernel void min_update(__global const PIXEL *frame, const int fw, const int fh,
                         const float16 m, __global float *running, const int rw, const int rh)
{
    const int x = get_global_id(0) * LANES, y = get_global_id(1);
    if (x >= rw || y >= rh)
        return;
    const float8 px = (float8)((float)x) + (float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f,
                                                    7.0f);
    const float py = (float)y;
    const float8 X = m.s0 * px + (m.s1 * py + m.s2);
    const float8 Y = m.s3 * px + (m.s4 * py + m.s5);
    const float8 W = m.s6 * px + (m.s7 * py + m.s8);
    const float8 iw = W != 0.0f ? 1.0f / W : 0.0f;   /* OpenCV's convention for W == 0 */
    /* clamping keeps far-away (and NaN) samples finite; they fail the coverage test anyway */
    float8 sx = X * iw, sy = Y * iw;
    sx = !(sx >= -2.0f) ? -2.0f : (sx > (float)fw + 1.0f ? (float)fw + 1.0f : sx);
    sy = !(sy >= -2.0f) ? -2.0f : (sy > (float)fh + 1.0f ? (float)fh + 1.0f : sy);
    const int8 x0 = convert_int8(sx + 2.0f) - 2, y0 = convert_int8(sy + 2.0f) - 2;  /* floor */
    const float8 ax = sx - convert_float8(x0), ay = sy - convert_float8(y0);
    /* taps outside the frame weigh 0 (BORDER_CONSTANT with 0) */
    const float8 wx0 = x0 >= 0 && x0 < fw ? 1.0f - ax : 0.0f;
    const float8 wx1 = x0 + 1 >= 0 && x0 + 1 < fw ? ax : 0.0f;
    const float8 wy0 = y0 >= 0 && y0 < fh ? 1.0f - ay : 0.0f;
    const float8 wy1 = y0 + 1 >= 0 && y0 + 1 < fh ? ay : 0.0f;
    const int8 covered = (wx0 + wx1) * (wy0 + wy1) >= FULL_COVERAGE;
    /* clamped addressing: every tap reads inside the frame, no branch */
    const int8 xa = CLAMP(x0, 0, fw - 1), xb = CLAMP(x0 + 1, 0, fw - 1);
    const int8 ya = CLAMP(y0, 0, fh - 1), yb = CLAMP(y0 + 1, 0, fh - 1);
    const int8 i00 = 3 * (ya * fw + xa), i01 = 3 * (ya * fw + xb);
    const int8 i10 = 3 * (yb * fw + xa), i11 = 3 * (yb * fw + xb);
    const float8 w00 = wy0 * wx0 * SCALE, w01 = wy0 * wx1 * SCALE;
    const float8 w10 = wy1 * wx0 * SCALE, w11 = wy1 * wx1 * SCALE;
    __global float *block = running + 4 * (y * rw + x);
    for (int c = 0; c < 3; ++c) {
        const float8 v = w00 * GATHER(frame, i00, c) + w01 * GATHER(frame, i01, c)
                       + w10 * GATHER(frame, i10, c) + w11 * GATHER(frame, i11, c);
        const float8 r = vload8(c, block);
        vstore8(covered && v < r ? v : r, c, block);
    }
    const float8 seen = vload8(3, block);
    vstore8(covered ? 0.0f : seen, 3, block);
}

/* running (padded width rw) -> image (width width, BGR interleaved) and valid (0/1) */
__kernel void min_finish(__global const float *running, const int rw, const int width,
                         const int height, __global float *image, __global uchar *valid)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height)
        return;
    const int lane = x % LANES;
    __global const float *block = running + 4 * (y * rw + x - lane);
    const int covered = block[3 * LANES + lane] == 0.0f;
    const int o = y * width + x;
    image[3 * o] = covered ? block[lane] : 0.0f;
    image[3 * o + 1] = covered ? block[LANES + lane] : 0.0f;
    image[3 * o + 2] = covered ? block[2 * LANES + lane] : 0.0f;
    valid[o] = (uchar)covered;
}
