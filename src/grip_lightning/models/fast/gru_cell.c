/* Fused pointwise part of PyTorch's GRU step, forward and backward, float32.
 *
 * One pass over each row instead of the ~6 (forward) and ~11 (backward) separate tensor
 * ops of the eager version: on CPU a small GRU's step is bound by those passes over
 * memory, not by its matmuls. Loaded through ctypes by grip_lightning.models.native,
 * which compiles it on first use; the math is _gru_math's in grip_pp.py:
 *
 *   r, z = sigmoid(gi_rz + gh_rz);  ghn = gh_n + b_hn;  n = tanh(gi_n + r * ghn);
 *   h' = n + z * (h - n)
 *
 * Layout: S nets x M rows. gi, gh: rows of 3H (r | z | n), h: rows of H; each input has
 * its own stride between nets (ss_*), rows inside a net are contiguous. Outputs are
 * contiguous. b_hn: (S, H). b_i: (S, 3H) added to gi, or NULL when gi already holds it
 * (the decoder's per-step input matmul then needs no bias broadcast of its own).
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <string.h>

/* exp(x) for float32, inline so the loops below vectorise without calls into libm:
 * Cody-Waite range reduction x = n ln2 + r, |r| <= ln2 / 2, and Cephes' degree-6
 * polynomial for e^r (relative error ~2e-7 over the clamped range). */
static inline float exp_f(float x) {
    x = fminf(fmaxf(x, -87.0f), 88.0f);
    const float n = floorf(x * 1.44269504088896341f + 0.5f);
    const float r = x - n * 0.693359375f + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    const float e = p * r * r + r + 1.0f;
    const int32_t bits = ((int32_t)n + 127) << 23; /* 2^n, n in [-126, 127] */
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return e * scale;
}

static inline float sigmoidf(float x) { return 1.0f / (1.0f + exp_f(-x)); }

/* tanh via the sigmoid: absolute error ~1e-7, what float32 holds near +-1 anyway */
static inline float tanh_f(float x) { return 2.0f / (1.0f + exp_f(-2.0f * x)) - 1.0f; }

/* Rows are split over the OpenMP threads (torch's own pool: its libgomp is already loaded,
 * so torch.set_num_threads applies); each row is independent. */
void gru_forward(const float *gi, int64_t ss_gi, const float *gh, int64_t ss_gh,
                 const float *b_i, const float *b_hn, const float *h, int64_t ss_h,
                 float *h_new, float *rz, float *ghn, float *n, int64_t S, int64_t M,
                 int64_t H, const float *zeros) {
#pragma omp parallel for schedule(static) if (S * M * H > 16384)
    for (int64_t row = 0; row < S * M; ++row) {
        const int64_t s = row / M, m = row % M;
        const float *b = b_hn + s * H;
        const float *bi = b_i ? b_i + s * 3 * H : zeros;
        const float *gi_r = gi + s * ss_gi + m * 3 * H;
        const float *gh_r = gh + s * ss_gh + m * 3 * H;
        const float *h_r = h + s * ss_h + m * H;
        float *rz_r = rz + row * 2 * H, *ghn_r = ghn + row * H, *n_r = n + row * H;
        float *out = h_new + row * H;
#pragma omp simd
        for (int64_t j = 0; j < 2 * H; ++j) rz_r[j] = sigmoidf(gi_r[j] + bi[j] + gh_r[j]);
#pragma omp simd
        for (int64_t j = 0; j < H; ++j) {
            const float g = gh_r[2 * H + j] + b[j];
            const float nn = tanh_f(gi_r[2 * H + j] + bi[2 * H + j] + rz_r[j] * g);
            ghn_r[j] = g;
            n_r[j] = nn;
            out[j] = nn + rz_r[H + j] * (h_r[j] - nn);
        }
    }
}

/* g: dL/dh' (contiguous). Writes d_gi, d_gh (rows of 3H), d_bhn (S, H) and, if d_bi is
 * not NULL, d_bi (S, 3H), both summed over rows, and d_h = g * z (the gradient through
 * the update gate; the caller's recurrent matmul adds its own part).
 *
 * Each thread takes one contiguous range of the S x M rows and sums its bias gradients
 * into its own slot of `partial` (threads x (H + 3H) x S floats, from the caller); the
 * slots are then added in thread order, so the result is the same on every run with the
 * same thread count. (A parallel loop over the S = 3 nets would leave one of 2 threads
 * idle for a third of the pass.) */
void gru_backward(const float *g, const float *rz, const float *ghn, const float *n,
                  const float *h, int64_t ss_h, float *d_gi, float *d_gh, float *d_bi,
                  float *d_bhn, float *d_h, int64_t S, int64_t M, int64_t H,
                  float *partial, int64_t max_threads) {
    const int64_t rows = S * M, width = S * H + (d_bi ? S * 3 * H : 0);
    int64_t used = 1;
#pragma omp parallel num_threads(max_threads) if (rows * H > 16384)
    {
        const int64_t tid = omp_get_thread_num(), nt = omp_get_num_threads();
#pragma omp single
        used = nt;
        float *pb = partial + tid * width, *pbi = pb + S * H;
        for (int64_t j = 0; j < width; ++j) pb[j] = 0.0f;
        for (int64_t row = rows * tid / nt; row < rows * (tid + 1) / nt; ++row) {
            const int64_t s = row / M, m = row % M;
            const float *g_r = g + row * H, *rz_r = rz + row * 2 * H;
            const float *ghn_r = ghn + row * H, *n_r = n + row * H;
            const float *h_r = h + s * ss_h + m * H;
            float *dgi = d_gi + row * 3 * H, *dgh = d_gh + row * 3 * H, *dh = d_h + row * H;
            float *db = pb + s * H, *dbi = pbi + s * 3 * H;
#pragma omp simd
            for (int64_t j = 0; j < H; ++j) {
                const float r = rz_r[j], z = rz_r[H + j], nn = n_r[j], gg = g_r[j];
                const float gz = gg * z;
                const float d_an = (gg - gz) * (1.0f - nn * nn);
                const float d_az = gg * (h_r[j] - nn) * z * (1.0f - z);
                const float d_ar = d_an * ghn_r[j] * r * (1.0f - r);
                dgi[j] = d_ar;
                dgi[H + j] = d_az;
                dgi[2 * H + j] = d_an;
                dgh[j] = d_ar;
                dgh[H + j] = d_az;
                dgh[2 * H + j] = d_an * r;
                dh[j] = gz;
                db[j] += d_an * r;
            }
            if (d_bi) {
#pragma omp simd
                for (int64_t j = 0; j < 3 * H; ++j) dbi[j] += dgi[j];
            }
        }
    }
    for (int64_t j = 0; j < S * H; ++j) d_bhn[j] = 0.0f;
    if (d_bi)
        for (int64_t j = 0; j < S * 3 * H; ++j) d_bi[j] = 0.0f;
    for (int64_t t = 0; t < used; ++t) {
        const float *pb = partial + t * width;
        for (int64_t j = 0; j < S * H; ++j) d_bhn[j] += pb[j];
        if (d_bi)
            for (int64_t j = 0; j < S * 3 * H; ++j) d_bi[j] += pb[S * H + j];
    }
}
