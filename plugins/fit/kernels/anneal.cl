/* Simulated annealing of projected rectangles (fitter.annealing_opencl).
 *
 * OpenCL C 1.2, float32, no extensions. The same parametrisation, moves, schedule and outline
 * test as the numpy reference (plugins/fitter.py), which documents them:
 *   state = (cx, cy, a, b, theta) on the plane; corners c -+ a u -+ b v;
 *   image = H (plane -> image, row-major 3x3), depth = third homogeneous coordinate;
 *   feasible = half sizes >= MIN_HALF, corners in front of the camera and inside
 *   [-0.5, W-0.5] x [-0.5, H-0.5], and every pixel an edge passes through (exact grid
 *   traversal) is material (mask != 0) or outside the image;
 *   objective = projected area in pixels (shoelace).
 * Random numbers: Philox4x32-10, counter (iteration, member, restart, 0), key (seed, 0x5eed):
 * a chain's stream does not depend on the population size, so more members never do worse.
 * One work-item runs one chain (anneal_chains), makes one start feasible (shrink_states) or runs
 * one polish (polish_state); evaluate_states evaluates one state per work-item.
 */

#define MIN_HALF 0.5f
#define EPS_INSIDE 1e-4f

typedef struct { float v[5]; } rect_t;

inline uint4 philox4x32_10(uint4 ctr, uint2 key)
{
    for (int i = 0; i < 10; ++i) {
        uint lo0 = ctr.x * 0xD2511F53u, hi0 = mul_hi(ctr.x, 0xD2511F53u);
        uint lo1 = ctr.z * 0xCD9E8D57u, hi1 = mul_hi(ctr.z, 0xCD9E8D57u);
        ctr = (uint4)(hi1 ^ ctr.y ^ key.x, lo1, hi0 ^ ctr.w ^ key.y, lo0);
        key.x += 0x9E3779B9u;
        key.y += 0xBB67AE85u;
    }
    return ctr;
}

/* uniform in (0, 1): 24 random bits, centred in their bin */
inline float unit_open(uint r) { return ((float)(r >> 8) + 0.5f) * (1.0f / 16777216.0f); }

/* material, or outside the image (which counts as material) */
inline int cell_ok(__global const uchar *mask, int width, int height, int ix, int iy)
{
    if (ix < 0 || iy < 0 || ix >= width || iy >= height) return 1;
    return mask[iy * width + ix] != 0;
}

/* every pixel whose square the segment (x0,y0)-(x1,y1) passes through is material: the grid
 * traversal of Amanatides and Woo; pixel i covers [i - 0.5, i + 0.5) */
inline int segment_ok(__global const uchar *mask, int width, int height,
                      float x0, float y0, float x1, float y1)
{
    float X = x0 + 0.5f, Y = y0 + 0.5f, dx = x1 - x0, dy = y1 - y0;
    int ix = (int)floor(X), iy = (int)floor(Y);
    int ex = (int)floor(x1 + 0.5f), ey = (int)floor(y1 + 0.5f);
    int sx = dx > 0.0f ? 1 : -1, sy = dy > 0.0f ? 1 : -1;
    float tdx = dx != 0.0f ? fabs(1.0f / dx) : INFINITY;
    float tdy = dy != 0.0f ? fabs(1.0f / dy) : INFINITY;
    float tx = dx > 0.0f ? ((float)(ix + 1) - X) * tdx : dx < 0.0f ? (X - (float)ix) * tdx
                                                                    : INFINITY;
    float ty = dy > 0.0f ? ((float)(iy + 1) - Y) * tdy : dy < 0.0f ? (Y - (float)iy) * tdy
                                                                    : INFINITY;
    int steps = abs(ex - ix) + abs(ey - iy);
    if (!cell_ok(mask, width, height, ix, iy)) return 0;
    for (int k = 0; k < steps; ++k) {
        if (tx < ty) {
            ix += sx;
            tx += tdx;
        } else {
            iy += sy;
            ty += tdy;
        }
        if (!cell_ok(mask, width, height, ix, iy)) return 0;
    }
    return 1;
}

/* projected area if feasible, else -1 */
inline float evaluate(__global const uchar *mask, int width, int height,
                      __constant float *H, rect_t s)
{
    float cx = s.v[0], cy = s.v[1], a = s.v[2], b = s.v[3];
    if (a < MIN_HALF || b < MIN_HALF) return -1.0f;
    float ct = cos(s.v[4]), st = sin(s.v[4]);
    float ux = a * ct, uy = a * st, vx = -b * st, vy = b * ct;
    float px[4], py[4];
    float lx[4] = {cx - ux - vx, cx + ux - vx, cx + ux + vx, cx - ux + vx};
    float ly[4] = {cy - uy - vy, cy + uy - vy, cy + uy + vy, cy - uy + vy};
    for (int k = 0; k < 4; ++k) {
        float w = H[6] * lx[k] + H[7] * ly[k] + H[8];
        if (!(w > 0.0f)) return -1.0f;
        px[k] = (H[0] * lx[k] + H[1] * ly[k] + H[2]) / w;
        py[k] = (H[3] * lx[k] + H[4] * ly[k] + H[5]) / w;
        if (!(px[k] >= -0.5f - EPS_INSIDE && px[k] <= width - 0.5f + EPS_INSIDE &&
              py[k] >= -0.5f - EPS_INSIDE && py[k] <= height - 0.5f + EPS_INSIDE))
            return -1.0f;
    }
    for (int k = 0; k < 4; ++k) {
        int k1 = (k + 1) & 3;
        if (!segment_ok(mask, width, height, px[k], py[k], px[k1], py[k1])) return -1.0f;
    }
    float area = 0.0f;
    for (int k = 0; k < 4; ++k) {
        int k1 = (k + 1) & 3;
        area += px[k] * py[k1] - px[k1] * py[k];
    }
    return 0.5f * fabs(area);
}

/* Helpers never assign to a by-value struct parameter: PoCL 3.0 (LLVM) miscompiles that (a
 * push_edges written that way never moved an edge), so each builds its result in a copy. */
inline rect_t move_edge(rect_t s, int edge, float delta)
{
    rect_t out = s;
    float ct = cos(s.v[4]), st = sin(s.v[4]);
    float ax = (edge < 2) ? ct : -st, ay = (edge < 2) ? st : ct;
    float sign = (edge == 0 || edge == 2) ? 1.0f : -1.0f;
    float hd = 0.5f * delta;
    int size_index = (edge < 2) ? 2 : 3;
    out.v[0] = s.v[0] + sign * hd * ax;
    out.v[1] = s.v[1] + sign * hd * ay;
    out.v[size_index] = s.v[size_index] + hd;
    return out;
}

inline rect_t rotate_inside(rect_t s, float delta)
{
    rect_t out = s;
    float a = s.v[2], b = s.v[3];
    float c = cos(delta), sn = fabs(sin(delta));
    float k = fmin(a / (a * c + b * sn), b / (a * sn + b * c));
    out.v[2] = a * k;
    out.v[3] = b * k;
    out.v[4] = s.v[4] + delta;
    return out;
}

inline rect_t load_rect(__global const float *p)
{
    rect_t s;
    for (int i = 0; i < 5; ++i) s.v[i] = p[i];
    return s;
}

inline void store_rect(__global float *p, rect_t s)
{
    for (int i = 0; i < 5; ++i) p[i] = s.v[i];
}

__kernel void evaluate_states(__global const uchar *mask, int width, int height,
                              __constant float *H, __global const float *states, int count,
                              __global float *areas)
{
    int g = get_global_id(0);
    if (g >= count) return;
    areas[g] = evaluate(mask, width, height, H, load_rect(states + 5 * g));
}

/* chain = restart * population + member; every member of a restart starts from its start */
__kernel void anneal_chains(__global const uchar *mask, int width, int height,
                            __constant float *H, __global const float *starts,
                            int restarts, int population, int iterations,
                            float amp0, float amp1, float temp0, float temp1,
                            float rotation_scale, uint seed,
                            __global float *best_states, __global float *best_areas,
                            __global uint *accepted_out)
{
    int chain = get_global_id(0);
    if (chain >= restarts * population) return;
    int restart = chain / population, member = chain % population;
    rect_t state = load_rect(starts + 5 * restart);
    float area = evaluate(mask, width, height, H, state);
    rect_t best = state;
    float best_area = area;
    uint accepted = 0;
    uint2 key = (uint2)(seed, 0x5eedu);
    float denom = (float)max(iterations - 1, 1);
    for (int it = 0; it < iterations && area > 0.0f; ++it) {
        float frac = (float)it / denom;
        float amp = amp0 * pow(amp1 / amp0, frac);
        float temp = temp0 * pow(temp1 / temp0, frac);
        uint4 r = philox4x32_10((uint4)((uint)it, (uint)member, (uint)restart, 0u), key);
        int move = (int)(r.x % 5u);
        /* Box-Muller: a standard normal step */
        float z = sqrt(-2.0f * log(unit_open(r.y))) * cos(6.2831853f * unit_open(r.z));
        float step = amp * z;
        rect_t cand = (move < 4) ? move_edge(state, move, step * (state.v[2] + state.v[3]))
                                 : rotate_inside(state, step * rotation_scale);
        float cand_area = evaluate(mask, width, height, H, cand);
        if (cand_area <= 0.0f) continue;
        if (cand_area >= area || unit_open(r.w) < exp((cand_area - area) / (temp * area))) {
            state = cand;
            area = cand_area;
            ++accepted;
            if (area > best_area) {
                best = state;
                best_area = area;
            }
        }
    }
    store_rect(best_states + 5 * chain, best);
    best_areas[chain] = best_area;
    accepted_out[chain] = accepted;
}

/* how far edge ``edge`` of s can be pushed out: doubling from 1 % of a + b, then bisection */
inline float push_distance(__global const uchar *mask, int width, int height,
                           __constant float *H, rect_t s, int edge, int bisections)
{
    float lo = 0.0f, hi = 0.01f * (s.v[2] + s.v[3]);
    int doublings = 0;
    while (doublings < 30 && evaluate(mask, width, height, H, move_edge(s, edge, hi)) > 0.0f) {
        lo = hi;
        hi = 2.0f * hi;
        ++doublings;
    }
    if (doublings == 30) return lo;
    for (int i = 0; i < bisections; ++i) {
        float mid = 0.5f * (lo + hi);
        if (evaluate(mask, width, height, H, move_edge(s, edge, mid)) > 0.0f)
            lo = mid;
        else
            hi = mid;
    }
    return lo;
}

inline rect_t push_edges(__global const uchar *mask, int width, int height,
                         __constant float *H, rect_t start, int passes, int bisections)
{
    rect_t s = start;
    for (int p = 0; p < passes; ++p)
        for (int edge = 0; edge < 4; ++edge)
            s = move_edge(s, edge, push_distance(mask, width, height, H, s, edge, bisections));
    return s;
}

/* make starting rectangles feasible, one per work-item (the reference's _shrink_to_fit, then
 * push_edges for those with push[g] != 0): a state that does not fit is scaled about its centre
 * by the largest feasible factor in (0, 1] (bisection); none fitting gives a = b = -1 */
__kernel void shrink_states(__global const uchar *mask, int width, int height,
                            __constant float *H, __global const float *states,
                            __global const int *push, int count, int bisections,
                            __global float *out)
{
    int g = get_global_id(0);
    if (g >= count) return;
    rect_t s = load_rect(states + 5 * g);
    if (!(evaluate(mask, width, height, H, s) > 0.0f)) {
        float lo = 0.0f, hi = 1.0f;
        for (int i = 0; i < bisections; ++i) {
            float mid = 0.5f * (lo + hi);
            rect_t trial = s;
            trial.v[2] = s.v[2] * mid;
            trial.v[3] = s.v[3] * mid;
            if (evaluate(mask, width, height, H, trial) > 0.0f)
                lo = mid;
            else
                hi = mid;
        }
        rect_t shrunk = s;
        shrunk.v[2] = lo > 0.0f ? s.v[2] * lo : -1.0f;
        shrunk.v[3] = lo > 0.0f ? s.v[3] * lo : -1.0f;
        s = shrunk;
    }
    if (s.v[2] > 0.0f && push[g] != 0) s = push_edges(mask, width, height, H, s, 1, 8);
    store_rect(out + 5 * g, s);
}

/* the reference's polish_state: push the edges out, then keep turns that gain area */
__kernel void polish_state(__global const uchar *mask, int width, int height,
                           __constant float *H, __global float *state_io,
                           __constant float *turns, int turn_count)
{
    if (get_global_id(0) != 0) return;
    rect_t s = push_edges(mask, width, height, H, load_rect(state_io), 2, 14);
    float area = evaluate(mask, width, height, H, s);
    for (int d = 0; d < turn_count; ++d) {
        for (int rep = 0; rep < 3; ++rep) {
            int improved = 0;
            for (int sg = 0; sg < 2; ++sg) {
                float delta = (sg == 0 ? 1.0f : -1.0f) * turns[d];
                rect_t cand = push_edges(mask, width, height, H, rotate_inside(s, delta), 2, 10);
                float cand_area = evaluate(mask, width, height, H, cand);
                if (cand_area > area * (1.0f + 1e-7f)) {
                    s = cand;
                    area = cand_area;
                    improved = 1;
                    break;
                }
            }
            if (!improved) break;
        }
    }
    store_rect(state_io, s);
}
