/* Fused pointwise parts of a GRIP++ graph-conv block in training mode, float32.
 *
 * The block is  y = graph(x);  a = BN1(y);  d = dropout(a);  u = temporal_conv(d);
 * v = BN2(u);  out = relu(v + x).  Between its GEMMs, eager torch makes ~12 passes over
 * (R = M*T, C) tensors forward and ~14 backward (BatchNorm statistics and apply, the
 * dropout mask and its scaling, the shifted copies of the conv input, residual, ReLU);
 * these kernels do the same in 2 + 2 forward and 2 + 2 backward. Loaded through ctypes by
 * grip_lightning.models.native; the math is checked against the torch ops in the tests.
 *
 * Layout: rows are (agent, step) pairs, R = M*T, contiguous rows of C channels. The conv
 * input `cols` has rows of K*C: block j holds d at step t + j - K/2 (0 outside 0..T-1).
 * Dropout (p = 1/2) keeps element i where bit i of `bits` is set, bits in numpy's
 * unpackbits order (bytes in memory order, most significant bit first); `bits` NULL
 * means no dropout.
 *
 * Reductions over rows use one contiguous row range per thread, summed in double into the
 * thread's own slot, then added in thread order: the same result on every run with the
 * same thread count. Compiled with -fno-finite-math-only (native.py): a NaN or inf must
 * reach the loss, where training stops on it, as it would through the torch ops.
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>

static inline float keep2(const uint8_t *bits, int64_t i) {
    return bits ? (float)((bits[i >> 3] >> (7 - (i & 7))) & 1) * 2.0f : 1.0f;
}

/* The dropout factors (0 or 2) of 8 consecutive elements from one byte of bits; filled
 * when the library is loaded, before any caller thread can read it. */
static float byte_factors[256][8];

__attribute__((constructor)) static void init_byte_factors(void) {
    for (int b = 0; b < 256; ++b)
        for (int k = 0; k < 8; ++k) byte_factors[b][k] = (float)((b >> (7 - k)) & 1) * 2.0f;
}

/* out[c] = x[c] * f[c] for the C elements of row `row` (out may be x), f the dropout factors (all 1 when bits is NULL). Byte-wise table lookups when
 * rows start on whole bytes (C % 8 == 0), so the loop vectorises; bit by bit otherwise. */
static inline void times_keep(const float *x, const uint8_t *bits, int64_t row, int64_t C,
                              float *out) {
    if (!bits) {
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) out[c] = x[c];
    } else if ((C & 7) == 0) {
        const uint8_t *b = bits + ((row * C) >> 3);
        for (int64_t c8 = 0; c8 < C; c8 += 8) {
            const float *f = byte_factors[b[c8 >> 3]];
#pragma omp simd
            for (int64_t k = 0; k < 8; ++k) out[c8 + k] = x[c8 + k] * f[k];
        }
    } else {
        for (int64_t c = 0; c < C; ++c) out[c] = x[c] * keep2(bits, row * C + c);
    }
}

/* Inside a parallel region: this thread's share [*lo, *hi) of the R rows, and its slot of
 * `partial` (sums s, then q, C doubles each), zeroed. */
static inline double *thread_rows(double *partial, int64_t R, int64_t C, int64_t *lo,
                                  int64_t *hi) {
    const int64_t tid = omp_get_thread_num(), nt = omp_get_num_threads();
    double *s = partial + tid * 2 * C;
    for (int64_t c = 0; c < 2 * C; ++c) s[c] = 0.0;
    *lo = R * tid / nt;
    *hi = R * (tid + 1) / nt;
    return s;
}

/* The per-thread sums added in thread order (deterministic): s_out, q_out per channel. */
static void sum_slots(const double *partial, int64_t used, int64_t C, double *s_out,
                      double *q_out) {
    for (int64_t c = 0; c < C; ++c) {
        double s = 0.0, q = 0.0;
        for (int64_t t = 0; t < used; ++t) {
            s += partial[t * 2 * C + c];
            q += partial[t * 2 * C + C + c];
        }
        s_out[c] = s;
        q_out[c] = q;
    }
}

/* Per-channel sums of x and x*x over rows (each thread into its own slot of partial,
 * threads x 2C doubles); writes mean and rstd = 1/sqrt(var + eps) (biased
 * variance, as BatchNorm normalises) and var (biased). */
void bn_stats(const float *x, int64_t R, int64_t C, double eps, double *partial,
              int64_t max_threads, float *mean, float *var, float *rstd) {
    int64_t used = 1;
#pragma omp parallel num_threads(max_threads) if (R * C > 16384)
    {
#pragma omp single
        used = omp_get_num_threads();
        int64_t lo, hi;
        double *s = thread_rows(partial, R, C, &lo, &hi), *q = s + C;
        for (int64_t r = lo; r < hi; ++r) {
            const float *row = x + r * C;
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) {
                s[c] += row[c];
                q[c] += (double)row[c] * row[c];
            }
        }
    }
    double sums[C], sq[C];
    sum_slots(partial, used, C, sums, sq);
    for (int64_t c = 0; c < C; ++c) {
        const double m = sums[c] / (double)R, d = sq[c] / (double)R - m * m;
        const double v = d < 0.0 ? 0.0 : d; /* rounding can make it < 0; NaN stays NaN */
        mean[c] = (float)m;
        var[c] = (float)v;
        rstd[c] = (float)(1.0 / sqrt(v + eps));
    }
}

/* cols[r, j*C + c] = dropout(BN1(y))[row r + j - K/2] (0 where that step is outside the
 * agent's T steps). scale = rstd * gamma, shift = beta - mean * scale (per channel). */
void norm_drop_shift(const float *y, const float *scale, const float *shift,
                     const uint8_t *bits, float *cols, int64_t R, int64_t T, int64_t C,
                     int64_t K) {
    const int64_t p = K / 2;
#pragma omp parallel for schedule(static) if (R * C * K > 16384)
    for (int64_t r = 0; r < R; ++r) {
        const int64_t t = r % T;
        for (int64_t j = 0; j < K; ++j) {
            const int64_t src_t = t + j - p;
            float *out = cols + r * K * C + j * C;
            if (src_t < 0 || src_t >= T) {
#pragma omp simd
                for (int64_t c = 0; c < C; ++c) out[c] = 0.0f;
                continue;
            }
            const int64_t src = r + j - p;
            const float *in = y + src * C;
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) out[c] = in[c] * scale[c] + shift[c];
            times_keep(out, bits, src, C, out);
        }
    }
}

/* Backward of norm_drop_shift + BN1, pass 1: g_a = dropout'(sum over the K blocks of
 * d_cols that read each row), written to g_y; per-thread sums of g_a and g_a * ahat
 * (ahat = (y - mean) * rstd) in partial (threads x 2C doubles). */
void norm_drop_shift_backward1(const float *d_cols, const float *y, const float *mean,
                               const float *rstd, const uint8_t *bits, float *g_y,
                               int64_t R, int64_t T, int64_t C, int64_t K,
                               double *partial, int64_t max_threads, int64_t *used_out) {
    const int64_t p = K / 2;
    int64_t used = 1;
#pragma omp parallel num_threads(max_threads) if (R * C * K > 16384)
    {
#pragma omp single
        used = omp_get_num_threads();
        int64_t lo, hi;
        double *s = thread_rows(partial, R, C, &lo, &hi), *q = s + C;
        for (int64_t r = lo; r < hi; ++r) {
            const int64_t t = r % T;
            float *g = g_y + r * C;
            for (int64_t c = 0; c < C; ++c) g[c] = 0.0f;
            for (int64_t j = 0; j < K; ++j) {
                const int64_t dst_t = t - j + p; /* the row whose block j read row r */
                if (dst_t < 0 || dst_t >= T) continue;
                const float *dc = d_cols + (r - j + p) * K * C + j * C;
#pragma omp simd
                for (int64_t c = 0; c < C; ++c) g[c] += dc[c];
            }
            times_keep(g, bits, r, C, g);
            const float *yr = y + r * C;
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) {
                s[c] += g[c];
                q[c] += (double)g[c] * ((yr[c] - mean[c]) * rstd[c]);
            }
        }
    }
    *used_out = used;
}

/* Per-channel totals of the per-thread sums (in thread order); writes sum_g and sum_gh. */
void reduce_partials(const double *partial, int64_t used, int64_t C, float *sum_g,
                     float *sum_gh) {
    double s[C], q[C];
    sum_slots(partial, used, C, s, q);
    for (int64_t c = 0; c < C; ++c) {
        sum_g[c] = (float)s[c];
        sum_gh[c] = (float)q[c];
    }
}

/* BatchNorm backward, pass 2, in place: g <- gamma * rstd * (g - mean(g) - xhat *
 * mean(g * xhat)), xhat = (x - mean) * rstd, the means over the R rows. */
void bn_backward_apply(float *g, const float *x, const float *mean, const float *rstd,
                       const float *gamma, const float *sum_g, const float *sum_gh,
                       int64_t R, int64_t C) {
    const float inv_r = 1.0f / (float)R;
#pragma omp parallel for schedule(static) if (R * C > 16384)
    for (int64_t r = 0; r < R; ++r) {
        float *gr = g + r * C;
        const float *xr = x + r * C;
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {
            const float xhat = (xr[c] - mean[c]) * rstd[c];
            gr[c] = gamma[c] * rstd[c] *
                    (gr[c] - sum_g[c] * inv_r - xhat * sum_gh[c] * inv_r);
        }
    }
}

/* out = relu(u * scale + shift + res); res may be NULL (no skip connection). */
void norm_add_relu(const float *u, const float *scale, const float *shift, const float *res,
                   float *out, int64_t R, int64_t C) {
#pragma omp parallel for schedule(static) if (R * C > 16384)
    for (int64_t r = 0; r < R; ++r) {
        const float *ur = u + r * C, *xr = res ? res + r * C : 0;
        float *o = out + r * C;
#pragma omp simd
        for (int64_t c = 0; c < C; ++c) {
            const float v = ur[c] * scale[c] + shift[c] + (xr ? xr[c] : 0.0f);
            o[c] = v < 0.0f ? 0.0f : v; /* as torch.relu: NaN stays NaN */
        }
    }
}

/* Backward of norm_add_relu, pass 1: g_v = g_out where out > 0 (else 0), written to g_u
 * (and to g_res if not NULL: the skip's gradient); per-thread sums of g_v and
 * g_v * uhat in partial. */
void norm_add_relu_backward1(const float *g_out, const float *out, const float *u,
                             const float *mean, const float *rstd, float *g_u, float *g_res,
                             int64_t R, int64_t C, double *partial, int64_t max_threads,
                             int64_t *used_out) {
    int64_t used = 1;
#pragma omp parallel num_threads(max_threads) if (R * C > 16384)
    {
#pragma omp single
        used = omp_get_num_threads();
        int64_t lo, hi;
        double *s = thread_rows(partial, R, C, &lo, &hi), *q = s + C;
        for (int64_t r = lo; r < hi; ++r) {
            const float *go = g_out + r * C, *o = out + r * C, *ur = u + r * C;
            float *gu = g_u + r * C, *gr = g_res ? g_res + r * C : 0;
#pragma omp simd
            for (int64_t c = 0; c < C; ++c) {
                const float gv = o[c] > 0.0f ? go[c] : 0.0f;
                gu[c] = gv;
                if (gr) gr[c] = gv;
                s[c] += gv;
                q[c] += (double)gv * ((ur[c] - mean[c]) * rstd[c]);
            }
        }
    }
    *used_out = used;
}
