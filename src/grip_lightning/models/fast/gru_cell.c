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

/* ---- the whole eval-mode Seq2Seq ensemble of the one-scene path, in one call ------------
 *
 * LeanGripPP's encoder and decoder loops made ~80 small torch calls a forecast (a bmm and
 * a GRU step per layer and step), each costing more in dispatch than its arithmetic for a
 * scene of a dozen agents. Here they are one C call: the products through the BLAS sgemm
 * that torch itself links (its address comes from Python; Fortran interface, column
 * major, so a row-major C = A B is called as C^T = B^T A^T), the gates as gru_forward's.
 * threads_local: MKL's MKL_Set_Num_Threads_Local, or NULL (a BLAS without one).
 *
 * GRU rows never mix, so the S nets x M rows, read as one range (net, row), are cut into
 * `chunks` equal parts, each running its rows (one run per net it spans) through every
 * encoder step, layer and decoder step with no barrier in between (a nested BLAS call
 * runs on its own thread). Parts as many as threads keep each thread's load equal: 3 nets
 * on 2 threads are one and a half nets each, not two and one.
 *
 * x: (M, T, C) the block output, rows (agent, step); start: (M, 2) the decoder's first
 * input; w: the packed weights, seq2seq_weights_size's layout: per encoder layer, then per
 * decoder layer: W_ih^T (S, In, 3H) (In = C for the encoder's first layer, 2 for the
 * decoder's, else H), W_hh^T (S, H, 3H), b_i (S, 3H) (b_ih + b_hh's r, z parts), b_hn
 * (S, H); then the head's W^T (S, H, 2) and b (S, 2). preds: (S, F, M, 2) each net's
 * decoder outputs; out: (F, M, 2) their mean over the nets. work: seq2seq_work_size. */
typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *,
                         const float *, const float *, const int *, const float *,
                         const int *, const float *, float *, const int *);

/* row-major C (m x n) = beta C + op(A) op(B), op(A) m x k (A stored k x m if ta), op(B)
 * k x n (B stored n x k if tb); lda, ldb, ldc the stored rows' strides */
static void gemm_t(sgemm_fn g, int ta, int tb, int64_t m, int64_t n, int64_t k,
                   const float *a, int64_t lda, const float *b, int64_t ldb, float beta,
                   float *c, int64_t ldc) {
    if (m <= 0 || n <= 0 || (k <= 0 && beta == 1.0f))
        return; /* nothing to add (k = 0 and beta 0: the BLAS zeroes C) */
    const int mi = (int)m, ni = (int)n, ki = (int)k, la = (int)lda, lb = (int)ldb,
              lc = (int)ldc;
    const float one = 1.0f;
    g(tb ? "T" : "N", ta ? "T" : "N", &ni, &mi, &ki, &one, b, &lb, a, &la, &beta, c, &lc);
}

/* row-major C (m x n) = A (m x k) B (k x n), leading dimensions lda, ldb, ldc */
static void gemm_rm(sgemm_fn g, int64_t m, int64_t n, int64_t k, const float *a, int64_t lda,
                    const float *b, int64_t ldb, float *c, int64_t ldc) {
    gemm_t(g, 0, 0, m, n, k, a, lda, b, ldb, 0.0f, c, ldc);
}

/* one GRU step on R rows: gi rows sgi apart, gh rows contiguous (3H), h_in rows shin apart
 * (0: one shared zero state), h_out rows shout apart (may be h_in: read before written) */
static void gru_rows(const float *gi, int64_t sgi, const float *gh, const float *bi,
                     const float *b_hn, const float *h_in, int64_t shin, float *h_out,
                     int64_t shout, float *rz, int64_t R, int64_t H) {
    for (int64_t r = 0; r < R; ++r) {
        const float *gi_r = gi + r * sgi, *gh_r = gh + r * 3 * H, *h_r = h_in + r * shin;
        float *o = h_out + r * shout;
#pragma omp simd
        for (int64_t j = 0; j < 2 * H; ++j) rz[j] = sigmoidf(gi_r[j] + bi[j] + gh_r[j]);
#pragma omp simd
        for (int64_t j = 0; j < H; ++j) {
            const float nn = tanh_f(gi_r[2 * H + j] + bi[2 * H + j] +
                                    rz[j] * (gh_r[2 * H + j] + b_hn[j]));
            o[j] = nn + rz[H + j] * (h_r[j] - nn);
        }
    }
}

static int64_t layer_size(int64_t S, int64_t in, int64_t H) {
    return S * (in * 3 * H + H * 3 * H + 3 * H + H);
}

int64_t seq2seq_weights_size(int64_t S, int64_t C, int64_t H, int64_t L) {
    return layer_size(S, C, H) + layer_size(S, 2, H) + 2 * (L - 1) * layer_size(S, H, H) +
           S * H * 2 + S * 2;
}

/* floats per task (a run of at most R rows of one net) */
static int64_t task_size(int64_t R, int64_t T, int64_t H, int64_t L) {
    return R * T * 3 * H + R * T * H + L * R * H + 2 * R * 3 * H + 3 * H + R * 2;
}

/* the rows [r0, r1) of net s inside the part [lo, hi) of the (net, row) range */
static void net_rows_of_part(int64_t lo, int64_t hi, int64_t s, int64_t M, int64_t *r0,
                             int64_t *r1) {
    *r0 = lo > s * M ? lo - s * M : 0;
    *r1 = hi < (s + 1) * M ? hi - s * M : M;
}

/* the most rows of one net a part holds */
static int64_t part_rows(int64_t M, int64_t S, int64_t chunks) {
    const int64_t most = (S * M + chunks - 1) / chunks;
    return most < M ? most : M;
}

int64_t seq2seq_work_size(int64_t M, int64_t T, int64_t H, int64_t L, int64_t S,
                          int64_t chunks) {
    return chunks * task_size(part_rows(M, S, chunks), T, H, L);
}

/* one layer's weights: pointers into the packed block at w, which it advances */
typedef struct { const float *w_ih, *w_hh, *b_i, *b_hn; } gru_w;

static gru_w layer_at(const float **w, int64_t S, int64_t s, int64_t in, int64_t H) {
    const float *p = *w;
    gru_w g = {p + s * in * 3 * H, p + S * in * 3 * H + s * H * 3 * H,
               p + S * (in + H) * 3 * H + s * 3 * H,
               p + S * (in + H) * 3 * H + S * 3 * H + s * H};
    *w = p + layer_size(S, in, H);
    return g;
}

static void seq2seq_task(sgemm_fn g, const float *x, const float *start, const float *w,
                         float *preds, float *work, int64_t s, int64_t r0, int64_t R,
                         int64_t M, int64_t T, int64_t C, int64_t H, int64_t L, int64_t S,
                         int64_t F, int64_t residual, int64_t Rmax) {
    float *GI = work, *outs = GI + Rmax * T * 3 * H, *states = outs + Rmax * T * H;
    float *gi = states + L * Rmax * H, *gh = gi + Rmax * 3 * H, *rz = gh + Rmax * 3 * H;
    float *zeros = rz + 2 * H, *prev = zeros + H;
    for (int64_t j = 0; j < H; ++j) zeros[j] = 0.0f;
    const float *p = w;
    /* the encoder: layer by layer, its input product over all T steps one GEMM */
    for (int64_t l = 0; l < L; ++l) {
        const int64_t in = l ? H : C;
        const gru_w lw = layer_at(&p, S, s, in, H);
        if (l == 0)
            gemm_rm(g, R * T, 3 * H, C, x + r0 * T * C, C, lw.w_ih, 3 * H, GI, 3 * H);
        else
            gemm_rm(g, R * T, 3 * H, H, outs, H, lw.w_ih, 3 * H, GI, 3 * H);
        for (int64_t t = 0; t < T; ++t) {
            const float *h_in = zeros;
            int64_t shin = 0;
            if (t == 0) {
                for (int64_t j = 0; j < R * 3 * H; ++j) gh[j] = 0.0f;
            } else {
                h_in = outs + (t - 1) * H, shin = T * H;
                gemm_rm(g, R, 3 * H, H, h_in, T * H, lw.w_hh, 3 * H, gh, 3 * H);
            }
            gru_rows(GI + t * 3 * H, T * 3 * H, gh, lw.b_i, lw.b_hn, h_in, shin,
                     outs + t * H, T * H, rz, R, H);
        }
        for (int64_t r = 0; r < R; ++r)
            memcpy(states + (l * Rmax + r) * H, outs + (r * T + T - 1) * H, H * sizeof(float));
    }
    /* the decoder, step by step from the encoder's last states */
    gru_w dw[L];
    for (int64_t l = 0; l < L; ++l) dw[l] = layer_at(&p, S, s, l ? H : 2, H);
    const float *head_w = p + s * H * 2, *head_b = p + S * H * 2 + s * 2;
    for (int64_t r = 0; r < R; ++r)
        prev[2 * r] = start[2 * (r0 + r)], prev[2 * r + 1] = start[2 * (r0 + r) + 1];
    for (int64_t f = 0; f < F; ++f) {
        float *h0 = states;
        for (int64_t r = 0; r < R; ++r) { /* two input channels: no GEMM pays */
            const float a = prev[2 * r], b = prev[2 * r + 1];
#pragma omp simd
            for (int64_t j = 0; j < 3 * H; ++j)
                gi[r * 3 * H + j] = a * dw[0].w_ih[j] + b * dw[0].w_ih[3 * H + j];
        }
        gemm_rm(g, R, 3 * H, H, h0, H, dw[0].w_hh, 3 * H, gh, 3 * H);
        gru_rows(gi, 3 * H, gh, dw[0].b_i, dw[0].b_hn, h0, H, h0, H, rz, R, H);
        for (int64_t l = 1; l < L; ++l) {
            float *below = states + (l - 1) * Rmax * H, *mine = states + l * Rmax * H;
            gemm_rm(g, R, 3 * H, H, below, H, dw[l].w_ih, 3 * H, gi, 3 * H);
            gemm_rm(g, R, 3 * H, H, mine, H, dw[l].w_hh, 3 * H, gh, 3 * H);
            gru_rows(gi, 3 * H, gh, dw[l].b_i, dw[l].b_hn, mine, H, mine, H, rz, R, H);
        }
        const float *top = states + (L - 1) * Rmax * H;
        float *dst = preds + ((s * F + f) * M + r0) * 2;
        for (int64_t r = 0; r < R; ++r) {
            float o0 = head_b[0], o1 = head_b[1];
            for (int64_t j = 0; j < H; ++j) {
                o0 += top[r * H + j] * head_w[2 * j];
                o1 += top[r * H + j] * head_w[2 * j + 1];
            }
            prev[2 * r] = residual ? prev[2 * r] + o0 : o0;
            prev[2 * r + 1] = residual ? prev[2 * r + 1] + o1 : o1;
            dst[2 * r] = prev[2 * r], dst[2 * r + 1] = prev[2 * r + 1];
        }
    }
}

typedef int (*threads_local_fn)(int);

void seq2seq_forward(const void *sgemm, const void *threads_local, const float *x,
                     const float *start, const float *w, float *preds, float *out,
                     float *work, int64_t M, int64_t T, int64_t C, int64_t H, int64_t L,
                     int64_t S, int64_t F, int64_t residual, int64_t chunks,
                     int64_t threads) {
    sgemm_fn g = (sgemm_fn)sgemm;
    threads_local_fn local = (threads_local_fn)threads_local;
    const int64_t Rmax = part_rows(M, S, chunks), per = task_size(Rmax, T, H, L);
#pragma omp parallel num_threads(threads) if (threads > 1)
    {
        /* the parts are the parallelism: the BLAS runs on one thread inside each (with
         * MKL's own threading there the call took 0.556 ms against 0.367, 2 threads, 12
         * agents, 2026-12-24) */
        const int before = local ? local(1) : 0;
#pragma omp for schedule(static)
        for (int64_t part = 0; part < chunks; ++part) {
            const int64_t lo = S * M * part / chunks, hi = S * M * (part + 1) / chunks;
            for (int64_t s = lo / M; s < S && s * M < hi; ++s) { /* the nets it spans */
                int64_t r0, r1;
                net_rows_of_part(lo, hi, s, M, &r0, &r1);
                if (r1 > r0)
                    seq2seq_task(g, x, start, w, preds, work + part * per, s, r0, r1 - r0, M,
                                 T, C, H, L, S, F, residual, Rmax);
            }
        }
        if (local) local(before);
    }
    for (int64_t i = 0; i < F * M * 2; ++i) {
        float acc = 0.0f;
        for (int64_t s = 0; s < S; ++s) acc += preds[s * F * M * 2 + i];
        out[i] = acc / (float)S;
    }
}

/* ---- one eval-mode graph-conv block of the one-scene path, in one call -------------------
 *
 * LeanGripPP's block was ~8 torch and kernel calls (the graph conv's 1x1 product, a
 * permute, the graph product, BatchNorm + the temporal conv's shifted copies, its product,
 * BatchNorm + residual + ReLU) on a few hundred rows: mostly dispatch. Here: the three
 * products through sgemm, the two pointwise passes gcn_block.c's kernels.
 *
 * h: (n * r * T, Cin) rows (agent, turn, step); w: (K * C, Cin) and b: (K * C) the 1x1
 * conv (rows of its output (k, c)); gt: (n, n * K) the scene's graph, row w reading
 * column v * K + k; s1, t1: BatchNorm after the graph op as scale / shift; tw: (C, kt * C)
 * the temporal conv on the shifted copies, tb: (C); s2, t2: its BatchNorm; res: h itself
 * (Cin = C) or NULL. out: (out_agents * r * T, C), the rows of the first out_agents agents.
 * work: block_work_size floats. threads > 1: the agents split over that many threads,
 * threads_local (MKL_Set_Num_Threads_Local, or NULL) keeping the BLAS on one thread in
 * each; 1: one thread, the BLAS threading as it is. */
void norm_drop_shift(const float *y, const float *scale, const float *shift,
                     const uint8_t *bits, float *cols, int64_t R, int64_t T, int64_t C,
                     int64_t K);
void norm_add_relu(const float *u, const float *scale, const float *shift, const float *res,
                   float *out, int64_t R, int64_t C);

/* row-major C (m x n) = A (m x k) B^T, B (n x k) row-major, plus bias (n) on every row */
static void gemm_rm_bt_bias(sgemm_fn g, int64_t m, int64_t n, int64_t k, const float *a,
                            const float *b, const float *bias, float *c) {
    for (int64_t i = 0; i < m; ++i) memcpy(c + i * n, bias, n * sizeof(float));
    gemm_t(g, 0, 1, m, n, k, a, k, b, k, 1.0f, c, n);
}

int64_t block_work_size(int64_t n, int64_t r, int64_t T, int64_t C, int64_t K, int64_t kt) {
    const int64_t rows = n * r * T;
    return 2 * rows * K * C + rows * C * (2 + kt);
}

/* a block's buffers in its work block (block_work_size's layout) */
typedef struct { float *y, *yp, *z, *cols, *u; } block_bufs;

static block_bufs block_at(float *work, int64_t rows, int64_t C, int64_t K, int64_t kt) {
    block_bufs w = {work, work + rows * K * C, work + 2 * rows * K * C, 0, 0};
    w.cols = w.z + rows * C;
    w.u = w.cols + rows * kt * C;
    return w;
}

/* agents [v0, v1): the 1x1 conv, rows (v, turn, t) x (k, c), then permuted to rows
 * (v, k) x (turn, t, c), what the graph product reads */
static void block_conv_part(sgemm_fn g, int64_t v0, int64_t v1, const float *h,
                            const float *w, const float *b, block_bufs bf, int64_t rt,
                            int64_t Cin, int64_t C, int64_t K) {
    const int64_t a = v0 * rt, m = (v1 - v0) * rt;
    if (m <= 0)
        return;
    gemm_rm_bt_bias(g, m, K * C, Cin, h + a * Cin, w, b, bf.y + a * K * C);
    for (int64_t v = v0; v < v1; ++v)
        for (int64_t q = 0; q < rt; ++q)
            for (int64_t k = 0; k < K; ++k)
                memcpy(bf.yp + ((v * K + k) * rt + q) * C, bf.y + ((v * rt + q) * K + k) * C,
                       C * sizeof(float));
}

/* decoded agents [v0, v1): the graph product (it reads every agent's conv output), then
 * BatchNorm, the temporal conv and BatchNorm + residual + ReLU on their own rows (w, turn,
 * t), from an agent's first: each T-row group is one (agent, turn) */
static void block_graph_part(sgemm_fn g, int64_t v0, int64_t v1, const float *gt,
                             const float *s1, const float *t1, const float *tw,
                             const float *tb, const float *s2, const float *t2,
                             const float *res, float *out, block_bufs bf, int64_t n,
                             int64_t rt, int64_t T, int64_t C, int64_t K, int64_t kt) {
    const int64_t a = v0 * rt, m = (v1 - v0) * rt;
    if (m <= 0)
        return;
    gemm_rm(g, v1 - v0, rt * C, n * K, gt + v0 * n * K, n * K, bf.yp, rt * C, bf.z + a * C,
            rt * C);
    norm_drop_shift(bf.z + a * C, s1, t1, NULL, bf.cols + a * kt * C, m, T, C, kt);
    gemm_rm_bt_bias(g, m, C, kt * C, bf.cols + a * kt * C, tw, tb, bf.u + a * C);
    norm_add_relu(bf.u + a * C, s2, t2, res ? res + a * C : NULL, out + a * C, m, C);
}

void block_forward(const void *sgemm, const void *threads_local, const float *h,
                   const float *w, const float *b, const float *gt, const float *s1,
                   const float *t1, const float *tw, const float *tb, const float *s2,
                   const float *t2, const float *res, float *out, float *work, int64_t n,
                   int64_t r, int64_t T, int64_t Cin, int64_t C, int64_t K, int64_t kt,
                   int64_t out_agents, int64_t threads) {
    sgemm_fn g = (sgemm_fn)sgemm;
    threads_local_fn local = (threads_local_fn)threads_local;
    const int64_t rt = r * T;
    const block_bufs bf = block_at(work, n * rt, C, K, kt);
    if (threads <= 1) {
        block_conv_part(g, 0, n, h, w, b, bf, rt, Cin, C, K);
        block_graph_part(g, 0, out_agents, gt, s1, t1, tw, tb, s2, t2, res, out, bf, n, rt, T,
                         C, K, kt);
        return;
    }
    /* agents split over the threads, the BLAS on one thread in each (as seq2seq_forward);
     * one barrier: the graph product reads every agent's 1x1 conv output. The pointwise
     * kernels run on the calling thread inside (a nested region is one thread). */
#pragma omp parallel num_threads(threads)
    {
        const int before = local ? local(1) : 0;
        const int64_t id = omp_get_thread_num(), nt = omp_get_num_threads();
        block_conv_part(g, n * id / nt, n * (id + 1) / nt, h, w, b, bf, rt, Cin, C, K);
#pragma omp barrier
        block_graph_part(g, out_agents * id / nt, out_agents * (id + 1) / nt, gt, s1, t1, tw,
                         tb, s2, t2, res, out, bf, n, rt, T, C, K, kt);
        if (local) local(before);
    }
}

/* ---- the training-mode Seq2Seq ensemble (GRU), forward and backward, one call each -------
 *
 * In a training step the stacked ensemble's encoder and decoder loops were ~500 of the
 * step's ~1000 forward torch calls and about as many in the backward (a bmm, a GRU step,
 * slices and views per layer and step), each a few microseconds of dispatch and autograd
 * bookkeeping. Here the whole ensemble is one call each way: the products through sgemm
 * (the BLAS on one thread inside each part, as seq2seq_forward), the gates as gru_forward
 * and gru_backward's math, every state the backward needs kept in `saved`.
 *
 * w: each net's parameters in nn.Module order, flat: per encoder layer, then per decoder
 * layer, weight_ih (3H, In), weight_hh (3H, H), bias_ih (3H), bias_hh (3H) (In = C for the
 * encoder's first layer, 2 for the decoder's, else H); then the head's weight (2, H) and
 * bias (2); net after net (s2s_net_size floats each). d_w has the same layout.
 * x: (M, T, C); start: (M, 2); rows: (F) the rows decoded at each step, non-increasing (the
 * rows are sorted by horizon, so each step runs on a prefix). out: (M, F, 2) the nets' mean,
 * 0 past a row's horizon. */
static int64_t nn_layer_size(int64_t in, int64_t H) { return 3 * H * (in + H) + 6 * H; }

int64_t s2s_net_size(int64_t C, int64_t H, int64_t L) {
    return nn_layer_size(C, H) + nn_layer_size(2, H) + 2 * (L - 1) * nn_layer_size(H, H) +
           2 * H + 2;
}

/* offset of layer l of the encoder (dec = 0) or decoder (dec = 1) inside one net */
static int64_t nn_layer_offset(int64_t dec, int64_t l, int64_t C, int64_t H, int64_t L) {
    int64_t off = 0;
    if (dec)
        off = nn_layer_size(C, H) + (L - 1) * nn_layer_size(H, H);
    if (l > 0)
        off += nn_layer_size(dec ? 2 : C, H) + (l - 1) * nn_layer_size(H, H);
    return off;
}

typedef struct { float *w_ih, *w_hh, *b_ih, *b_hh; int64_t in; } nn_gru;

static nn_gru nn_layer(float *net, int64_t dec, int64_t l, int64_t C, int64_t H, int64_t L) {
    const int64_t in = l ? H : (dec ? 2 : C);
    float *p = net + nn_layer_offset(dec, l, C, H, L);
    nn_gru r = {p, p + 3 * H * in, p + 3 * H * (in + H), p + 3 * H * (in + H) + 3 * H, in};
    return r;
}

/* the saved states: where each array of (net s, layer l) starts */
typedef struct { float *eh, *erz, *eghn, *en, *dh, *drz, *dghn, *dn, *p; } s2s_saved;

static s2s_saved saved_at(float *sv, int64_t M, int64_t T, int64_t H, int64_t L, int64_t S,
                          int64_t F) {
    const int64_t e = S * L * M * T * H, d = S * L * F * M * H;
    s2s_saved a;
    a.eh = sv, a.erz = a.eh + e, a.eghn = a.erz + 2 * e, a.en = a.eghn + e;
    a.dh = a.en + e, a.drz = a.dh + S * L * (F + 1) * M * H;
    a.dghn = a.drz + 2 * d, a.dn = a.dghn + d, a.p = a.dn + d;
    return a;
}

int64_t s2s_saved_size(int64_t M, int64_t T, int64_t H, int64_t L, int64_t S, int64_t F) {
    return S * L * M * H * (5 * T + (F + 1) + 4 * F) + S * (F + 1) * M * 2;
}

/* floats of one part's scratch (a run of at most R rows of one net); the backward's, the
 * larger of the two */
static int64_t s2s_task_size(int64_t R, int64_t T, int64_t H, int64_t L) {
    return 2 * R * T * 3 * H + R * T * H + L * R * H + R * H + 6 * R + 3 * H;
}

/* products' FLOPs of one row: the encoder's, and the decoder's for one step it runs */
static double row_encoder_cost(int64_t T, int64_t C, int64_t H, int64_t L) {
    return (double)T * (3 * H * (C + H) + (L - 1) * 3 * H * 2 * H);
}

static double row_decoder_cost(int64_t H, int64_t L) {
    return 3.0 * H * (2 + H) + (L - 1) * 3.0 * H * 2 * H + 2.0 * H;
}

/* The most rows of one net a part holds. s2s_parts cuts at equal work, so a part of cheap
 * rows holds more than S M / chunks of them, but at most the ratio of the dearest row's
 * cost (every decoder step) to the cheapest's (none) times that, plus one row. */
static int64_t s2s_rmax(int64_t M, int64_t T, int64_t C, int64_t H, int64_t L, int64_t S,
                        int64_t F, int64_t chunks) {
    const double enc = row_encoder_cost(T, C, H, L), dec = row_decoder_cost(H, L);
    const double most = (enc + (double)F * dec) / enc * ((double)(S * M) / (double)chunks + 1.0);
    return most >= (double)M ? M : (int64_t)most + 1;
}

int64_t s2s_work_size(int64_t M, int64_t T, int64_t C, int64_t H, int64_t L, int64_t S,
                      int64_t F, int64_t chunks) {
    return chunks * (s2s_task_size(s2s_rmax(M, T, C, H, L, S, F, chunks), T, H, L) +
                     S * s2s_net_size(C, H, L)) +
           S * M * 2 + S * M * T * C;
}

/* Where the parts cut the S x M (net, row) range: at equal shares of the work, counted in
 * products' FLOPs a row (the encoder's, and the decoder's for each step the row runs).
 * The rows are sorted by horizon, so the last rows of a net run the fewest decoder steps:
 * cut by rows, the part holding them would idle while the other decodes (the default
 * net's one net on 2 threads). bounds: chunks + 1 indices. */
/* the decoder steps row m runs */
static int64_t steps_run(const int64_t *rows, int64_t F, int64_t m) {
    int64_t n = 0;
    for (int64_t f = 0; f < F; ++f) n += m < rows[f];
    return n;
}

static void s2s_parts(const int64_t *rows, int64_t M, int64_t T, int64_t C, int64_t H,
                      int64_t L, int64_t S, int64_t F, int64_t chunks, int64_t *bounds) {
    const double enc = row_encoder_cost(T, C, H, L), dec = row_decoder_cost(H, L);
    double total = 0.0;
    for (int64_t m = 0; m < M; ++m) total += enc + dec * (double)steps_run(rows, F, m);
    total *= (double)S;
    bounds[0] = 0;
    double cum = 0.0;
    int64_t part = 1;
    for (int64_t i = 0; i < S * M && part < chunks; ++i) {
        cum += enc + dec * (double)steps_run(rows, F, i % M);
        while (part < chunks && cum >= total * (double)part / (double)chunks)
            bounds[part++] = i + 1;
    }
    while (part <= chunks) bounds[part++] = S * M;
    /* the work buffer holds s2s_rmax rows of a net a part: should rounding ever put more
     * in one, the cut by rows (never more) */
    const int64_t rmax = s2s_rmax(M, T, C, H, L, S, F, chunks);
    for (int64_t p = 0; p < chunks; ++p)
        for (int64_t s = bounds[p] / M; s < S && s * M < bounds[p + 1]; ++s) {
            int64_t r0, r1;
            net_rows_of_part(bounds[p], bounds[p + 1], s, M, &r0, &r1);
            if (r1 - r0 > rmax) {
                for (int64_t q = 0; q <= chunks; ++q) bounds[q] = S * M * q / chunks;
                return;
            }
        }
}

/* one GRU step on R rows, nn.GRU's biases apart, keeping (rz, ghn, n); gh rows sgh apart
 * (0: the zero state's shared row) */
static void gru_rows_keep(const float *gi, int64_t sgi, const float *gh, int64_t sgh,
                          const float *b_ih, const float *b_hh, const float *h_in,
                          int64_t shin, float *h_out, int64_t shout, float *rz, int64_t srz,
                          float *ghn, int64_t sghn, float *n, int64_t sn, int64_t R,
                          int64_t H) {
    for (int64_t r = 0; r < R; ++r) {
        const float *gi_r = gi + r * sgi, *gh_r = gh + r * sgh, *h_r = h_in + r * shin;
        float *o = h_out + r * shout, *rz_r = rz + r * srz, *g_r = ghn + r * sghn,
              *n_r = n + r * sn;
#pragma omp simd
        for (int64_t j = 0; j < 2 * H; ++j)
            rz_r[j] = sigmoidf(gi_r[j] + b_ih[j] + gh_r[j] + b_hh[j]);
#pragma omp simd
        for (int64_t j = 0; j < H; ++j) {
            const float gg = gh_r[2 * H + j] + b_hh[2 * H + j];
            const float nn = tanh_f(gi_r[2 * H + j] + b_ih[2 * H + j] + rz_r[j] * gg);
            g_r[j] = gg;
            n_r[j] = nn;
            o[j] = nn + rz_r[H + j] * (h_r[j] - nn);
        }
    }
}

/* the step's backward on R rows: g = g1 + g2 (g2 NULL: none) at h'; writes d_gi and d_gh
 * (rows sdgi, sdgh apart), g * z into gz (may be g1: read first), and adds the bias
 * gradients to db_ih, db_hh */
static void gru_rows_grad(const float *g1, const float *g2, int64_t sg2, const float *rz,
                          int64_t srz, const float *ghn, int64_t sghn, const float *n,
                          int64_t sn, const float *h, int64_t sh, float *dgi, int64_t sdgi,
                          float *dgh, int64_t sdgh, float *gz, float *db_ih, float *db_hh,
                          int64_t R, int64_t H) {
    for (int64_t r = 0; r < R; ++r) {
        const float *g1_r = g1 + r * H, *g2_r = g2 ? g2 + r * sg2 : NULL;
        const float *rz_r = rz + r * srz, *gn_r = ghn + r * sghn, *n_r = n + r * sn,
                    *h_r = h + r * sh;
        float *di = dgi + r * sdgi, *dh = dgh + r * sdgh, *gz_r = gz + r * H;
#pragma omp simd
        for (int64_t j = 0; j < H; ++j) {
            const float gg = g1_r[j] + (g2_r ? g2_r[j] : 0.0f);
            const float rr = rz_r[j], z = rz_r[H + j], nn = n_r[j];
            const float gzj = gg * z;
            const float d_an = (gg - gzj) * (1.0f - nn * nn);
            const float d_az = gg * (h_r[j] - nn) * z * (1.0f - z);
            const float d_ar = d_an * gn_r[j] * rr * (1.0f - rr);
            di[j] = d_ar, di[H + j] = d_az, di[2 * H + j] = d_an;
            dh[j] = d_ar, dh[H + j] = d_az, dh[2 * H + j] = d_an * rr;
            gz_r[j] = gzj;
            db_ih[j] += d_ar, db_ih[H + j] += d_az, db_ih[2 * H + j] += d_an;
            db_hh[j] += d_ar, db_hh[H + j] += d_az, db_hh[2 * H + j] += d_an * rr;
        }
    }
}

typedef struct { int64_t M, T, C, H, L, S, F, residual; } s2s_dims;

#define EH(s, l, m, t) (sv.eh + ((((s) * d.L + (l)) * d.M + (m)) * d.T + (t)) * d.H)
#define ERZ(s, l, m, t) (sv.erz + ((((s) * d.L + (l)) * d.M + (m)) * d.T + (t)) * 2 * d.H)
#define EGHN(s, l, m, t) (sv.eghn + ((((s) * d.L + (l)) * d.M + (m)) * d.T + (t)) * d.H)
#define EN(s, l, m, t) (sv.en + ((((s) * d.L + (l)) * d.M + (m)) * d.T + (t)) * d.H)
#define DH(s, l, f, m) (sv.dh + ((((s) * d.L + (l)) * (d.F + 1) + (f)) * d.M + (m)) * d.H)
#define DRZ(s, l, f, m) (sv.drz + ((((s) * d.L + (l)) * d.F + (f)) * d.M + (m)) * 2 * d.H)
#define DGHN(s, l, f, m) (sv.dghn + ((((s) * d.L + (l)) * d.F + (f)) * d.M + (m)) * d.H)
#define DN(s, l, f, m) (sv.dn + ((((s) * d.L + (l)) * d.F + (f)) * d.M + (m)) * d.H)
#define PP(s, f, m) (sv.p + (((s) * (d.F + 1) + (f)) * d.M + (m)) * 2)

/* the rows of [r0, r0 + R) that decoder step f runs */
static int64_t step_rows(const int64_t *rows, int64_t f, int64_t r0, int64_t R) {
    const int64_t k = rows[f] - r0;
    return k < 0 ? 0 : (k > R ? R : k);
}

static void s2s_train_task(sgemm_fn g, const float *x, const float *start, float *w,
                           const int64_t *rows, s2s_saved sv, float *work, int64_t s,
                           int64_t r0, int64_t R, s2s_dims d, int64_t Rmax) {
    const int64_t T = d.T, C = d.C, H = d.H, L = d.L;
    float *GI = work, *gh = GI + Rmax * T * 3 * H, *gi = gh + Rmax * 3 * H;
    float *zeros = gi + Rmax * 3 * H;
    for (int64_t j = 0; j < 3 * H; ++j) zeros[j] = 0.0f;
    float *net = w + s * s2s_net_size(C, H, L);
    for (int64_t l = 0; l < L; ++l) { /* the encoder, its input product over all T steps */
        const nn_gru lw = nn_layer(net, 0, l, C, H, L);
        const float *X = l ? EH(s, l - 1, r0, 0) : x + r0 * T * C;
        gemm_t(g, 0, 1, R * T, 3 * H, lw.in, X, lw.in, lw.w_ih, lw.in, 0.0f, GI, 3 * H);
        for (int64_t t = 0; t < T; ++t) {
            const float *h_in = zeros, *ghp = zeros;
            int64_t shin = 0, sgh = 0;
            if (t > 0) {
                h_in = EH(s, l, r0, t - 1), shin = T * H, ghp = gh, sgh = 3 * H;
                gemm_t(g, 0, 1, R, 3 * H, H, h_in, T * H, lw.w_hh, H, 0.0f, gh, 3 * H);
            }
            gru_rows_keep(GI + t * 3 * H, T * 3 * H, ghp, sgh, lw.b_ih, lw.b_hh, h_in, shin,
                          EH(s, l, r0, t), T * H, ERZ(s, l, r0, t), T * 2 * H,
                          EGHN(s, l, r0, t), T * H, EN(s, l, r0, t), T * H, R, H);
        }
        for (int64_t r = 0; r < R; ++r)
            memcpy(DH(s, l, 0, r0 + r), EH(s, l, r0 + r, T - 1), H * sizeof(float));
    }
    memcpy(PP(s, 0, r0), start + r0 * 2, R * 2 * sizeof(float));
    const float *head_w = net + s2s_net_size(C, H, L) - 2 * H - 2, *head_b = head_w + 2 * H;
    for (int64_t f = 0; f < d.F; ++f) { /* the decoder, each output its next input */
        const int64_t Rf = step_rows(rows, f, r0, R);
        if (Rf == 0)
            break;
        for (int64_t l = 0; l < L; ++l) {
            const nn_gru lw = nn_layer(net, 1, l, C, H, L);
            const float *X = l ? DH(s, l - 1, f + 1, r0) : PP(s, f, r0);
            gemm_t(g, 0, 1, Rf, 3 * H, lw.in, X, lw.in, lw.w_ih, lw.in, 0.0f, gi, 3 * H);
            gemm_t(g, 0, 1, Rf, 3 * H, H, DH(s, l, f, r0), H, lw.w_hh, H, 0.0f, gh, 3 * H);
            gru_rows_keep(gi, 3 * H, gh, 3 * H, lw.b_ih, lw.b_hh, DH(s, l, f, r0), H,
                          DH(s, l, f + 1, r0), H, DRZ(s, l, f, r0), 2 * H, DGHN(s, l, f, r0),
                          H, DN(s, l, f, r0), H, Rf, H);
        }
        const float *top = DH(s, L - 1, f + 1, r0), *prev = PP(s, f, r0);
        float *o = PP(s, f + 1, r0);
        for (int64_t r = 0; r < Rf; ++r) {
            float o0 = head_b[0], o1 = head_b[1];
            for (int64_t j = 0; j < H; ++j) {
                o0 += top[r * H + j] * head_w[j];
                o1 += top[r * H + j] * head_w[H + j];
            }
            o[2 * r] = d.residual ? prev[2 * r] + o0 : o0;
            o[2 * r + 1] = d.residual ? prev[2 * r + 1] + o1 : o1;
        }
    }
}

void s2s_train_forward(const void *sgemm, const void *threads_local, const float *x,
                       const float *start, const float *w, const int64_t *rows, float *out,
                       float *saved, float *work, int64_t M, int64_t T, int64_t C, int64_t H,
                       int64_t L, int64_t S, int64_t F, int64_t residual, int64_t chunks,
                       int64_t threads) {
    sgemm_fn g = (sgemm_fn)sgemm;
    threads_local_fn local = (threads_local_fn)threads_local;
    const s2s_dims d = {M, T, C, H, L, S, F, residual};
    const s2s_saved sv = saved_at(saved, M, T, H, L, S, F);
    const int64_t Rmax = s2s_rmax(M, T, C, H, L, S, F, chunks);
    const int64_t per = s2s_task_size(Rmax, T, H, L);
    int64_t bounds[chunks + 1];
    s2s_parts(rows, M, T, C, H, L, S, F, chunks, bounds);
#pragma omp parallel num_threads(threads) if (threads > 1)
    {
        const int before = local ? local(1) : 0;
#pragma omp for schedule(static)
        for (int64_t part = 0; part < chunks; ++part) {
            const int64_t lo = bounds[part], hi = bounds[part + 1];
            for (int64_t s = lo / M; s < S && s * M < hi; ++s) {
                int64_t r0, r1;
                net_rows_of_part(lo, hi, s, M, &r0, &r1);
                if (r1 > r0)
                    s2s_train_task(g, x, start, (float *)w, rows, sv, work + part * per, s, r0,
                                   r1 - r0, d, Rmax);
            }
        }
        if (local) local(before);
#pragma omp for schedule(static)
        for (int64_t m = 0; m < M; ++m)
            for (int64_t f = 0; f < F; ++f) {
                float a0 = 0.0f, a1 = 0.0f;
                if (m < rows[f])
                    for (int64_t s = 0; s < S; ++s) a0 += PP(s, f + 1, m)[0], a1 += PP(s, f + 1, m)[1];
                out[(m * F + f) * 2] = a0 / (float)S;
                out[(m * F + f) * 2 + 1] = a1 / (float)S;
            }
    }
}

static void s2s_backward_task(sgemm_fn g, const float *x, const float *w, const int64_t *rows,
                              const float *d_out, s2s_saved sv, float *work, float *d_w,
                              float *d_feat, float *d_start, int64_t s, int64_t r0, int64_t R,
                              s2s_dims d, int64_t Rmax) {
    const int64_t T = d.T, C = d.C, H = d.H, L = d.L, F = d.F;
    float *DGI = work, *dgh = DGI + Rmax * T * 3 * H, *dX = dgh + Rmax * T * 3 * H;
    float *carry = dX + Rmax * T * H, *dxd = carry + L * Rmax * H, *g_o = dxd + Rmax * H;
    float *g_p = g_o + 2 * Rmax, *g_next = g_p + 2 * Rmax, *zeros = g_next + 2 * Rmax;
    for (int64_t j = 0; j < 3 * H; ++j) zeros[j] = 0.0f;
    memset(carry, 0, L * Rmax * H * sizeof(float));
    memset(g_next, 0, 2 * Rmax * sizeof(float));
    const int64_t size = s2s_net_size(C, H, L);
    float *net = (float *)w + s * size, *dnet = d_w + s * size;
    const float *head_w = net + size - 2 * H - 2;
    float *d_head_w = dnet + size - 2 * H - 2, *d_head_b = d_head_w + 2 * H;
    const float inv_s = 1.0f / (float)d.S;
    for (int64_t f = F - 1; f >= 0; --f) { /* the decoder, last step first */
        const int64_t Rf = step_rows(rows, f, r0, R);
        if (Rf == 0)
            continue;
        const float *top = DH(s, L - 1, f + 1, r0);
        for (int64_t r = 0; r < Rf; ++r)
            for (int64_t c = 0; c < 2; ++c) {
                const float gg = d_out[((r0 + r) * F + f) * 2 + c] * inv_s + g_next[2 * r + c];
                g_o[2 * r + c] = gg;
                g_p[2 * r + c] = d.residual ? gg : 0.0f;
                d_head_b[c] += gg;
            }
        gemm_t(g, 1, 0, 2, H, Rf, g_o, 2, top, H, 1.0f, d_head_w, H);
        gemm_t(g, 0, 0, Rf, H, 2, g_o, 2, head_w, H, 0.0f, dxd, H);
        for (int64_t l = L - 1; l >= 0; --l) {
            const nn_gru lw = nn_layer(net, 1, l, C, H, L), dl = nn_layer(dnet, 1, l, C, H, L);
            float *cl = carry + l * Rmax * H;
            const float *h_prev = DH(s, l, f, r0);
            gru_rows_grad(cl, dxd, H, DRZ(s, l, f, r0), 2 * H, DGHN(s, l, f, r0), H,
                          DN(s, l, f, r0), H, h_prev, H, DGI, 3 * H, dgh, 3 * H, cl, dl.b_ih,
                          dl.b_hh, Rf, H);
            gemm_t(g, 0, 0, Rf, H, 3 * H, dgh, 3 * H, lw.w_hh, H, 1.0f, cl, H);
            gemm_t(g, 1, 0, 3 * H, H, Rf, dgh, 3 * H, h_prev, H, 1.0f, dl.w_hh, H);
            const float *X = l ? DH(s, l - 1, f + 1, r0) : PP(s, f, r0);
            gemm_t(g, 1, 0, 3 * H, lw.in, Rf, DGI, 3 * H, X, lw.in, 1.0f, dl.w_ih, lw.in);
            if (l)
                gemm_t(g, 0, 0, Rf, H, 3 * H, DGI, 3 * H, lw.w_ih, H, 0.0f, dxd, H);
            else
                gemm_t(g, 0, 0, Rf, 2, 3 * H, DGI, 3 * H, lw.w_ih, 2, 1.0f, g_p, 2);
        }
        memcpy(g_next, g_p, 2 * Rf * sizeof(float));
    }
    memcpy(d_start + (s * d.M + r0) * 2, g_next, 2 * R * sizeof(float));
    for (int64_t l = L - 1; l >= 0; --l) { /* the encoder, top layer first, last step first */
        const nn_gru lw = nn_layer(net, 0, l, C, H, L), dl = nn_layer(dnet, 0, l, C, H, L);
        float *cl = carry + l * Rmax * H;
        /* d_gh of every step in DGH (R, T, 3H); step 0's zeroed once its bias sums are
         * in (its state was 0), so W_hh's gradient is one product: rows (r, t) of DGH
         * from the second on against rows (r, t - 1) of the outputs, a row (r + 1, 0)
         * meeting (r, T - 1) adding 0 */
        float *DGH = dgh;
        for (int64_t t = T - 1; t >= 0; --t) {
            const float *h_prev = t ? EH(s, l, r0, t - 1) : zeros;
            gru_rows_grad(cl, l < L - 1 ? dX + t * H : NULL, T * H, ERZ(s, l, r0, t), T * 2 * H,
                          EGHN(s, l, r0, t), T * H, EN(s, l, r0, t), T * H, h_prev,
                          t ? T * H : 0, DGI + t * 3 * H, T * 3 * H, DGH + t * 3 * H, T * 3 * H,
                          cl, dl.b_ih, dl.b_hh, R, H);
            if (t > 0)
                gemm_t(g, 0, 0, R, H, 3 * H, DGH + t * 3 * H, T * 3 * H, lw.w_hh, H, 1.0f, cl,
                       H);
        }
        for (int64_t r = 0; r < R; ++r) memset(DGH + r * T * 3 * H, 0, 3 * H * sizeof(float));
        gemm_t(g, 1, 0, 3 * H, H, R * T - 1, DGH + 3 * H, 3 * H, EH(s, l, r0, 0), H, 1.0f,
               dl.w_hh, H);
        const float *X = l ? EH(s, l - 1, r0, 0) : x + r0 * T * C;
        gemm_t(g, 1, 0, 3 * H, lw.in, R * T, DGI, 3 * H, X, lw.in, 1.0f, dl.w_ih, lw.in);
        float *dst = l ? dX : d_feat + (s * d.M + r0) * T * C;
        gemm_t(g, 0, 0, R * T, lw.in, 3 * H, DGI, 3 * H, lw.w_ih, lw.in, 0.0f, dst, lw.in);
    }
}

void s2s_train_backward(const void *sgemm, const void *threads_local, const float *d_out,
                        const float *x, const float *w, const int64_t *rows, float *saved,
                        float *d_x, float *d_start, float *d_w, float *work, int64_t M,
                        int64_t T, int64_t C, int64_t H, int64_t L, int64_t S, int64_t F,
                        int64_t residual, int64_t chunks, int64_t threads) {
    sgemm_fn g = (sgemm_fn)sgemm;
    threads_local_fn local = (threads_local_fn)threads_local;
    const s2s_dims d = {M, T, C, H, L, S, F, residual};
    const s2s_saved sv = saved_at(saved, M, T, H, L, S, F);
    const int64_t Rmax = s2s_rmax(M, T, C, H, L, S, F, chunks);
    const int64_t per = s2s_task_size(Rmax, T, H, L);
    const int64_t size = s2s_net_size(C, H, L);
    float *partial = work + chunks * per, *ds = partial + chunks * S * size;
    float *df = ds + S * M * 2;
    int64_t bounds[chunks + 1];
    s2s_parts(rows, M, T, C, H, L, S, F, chunks, bounds);
#pragma omp parallel num_threads(threads) if (threads > 1)
    {
        const int before = local ? local(1) : 0;
#pragma omp for schedule(static)
        for (int64_t part = 0; part < chunks; ++part) {
            const int64_t lo = bounds[part], hi = bounds[part + 1];
            float *mine = partial + part * S * size;
            for (int64_t s = lo / M; s < S && s * M < hi; ++s) {
                int64_t r0, r1;
                net_rows_of_part(lo, hi, s, M, &r0, &r1);
                memset(mine + s * size, 0, size * sizeof(float));
                if (r1 > r0)
                    s2s_backward_task(g, x, w, rows, d_out, sv, work + part * per, mine, df, ds,
                                      s, r0, r1 - r0, d, Rmax);
            }
        }
        if (local) local(before);
        /* the parts' sums, in part order (the same result on every run) */
#pragma omp for schedule(static)
        for (int64_t i = 0; i < S * size; ++i) {
            const int64_t s = i / size;
            float acc = 0.0f;
            for (int64_t part = 0; part < chunks; ++part) {
                const int64_t lo = bounds[part], hi = bounds[part + 1];
                if (hi > lo && lo / M <= s && s <= (hi - 1) / M)
                    acc += partial[part * S * size + i];
            }
            d_w[i] = acc;
        }
#pragma omp for schedule(static)
        for (int64_t i = 0; i < M * T * C; ++i) {
            float acc = 0.0f;
            for (int64_t s = 0; s < S; ++s) acc += df[s * M * T * C + i];
            d_x[i] = acc;
        }
#pragma omp for schedule(static)
        for (int64_t i = 0; i < M * 2; ++i) {
            float acc = 0.0f;
            for (int64_t s = 0; s < S; ++s) acc += ds[s * M * 2 + i];
            d_start[i] = acc;
        }
    }
}
#undef EH
#undef ERZ
#undef EGHN
#undef EN
#undef DH
#undef DRZ
#undef DGHN
#undef DN
#undef PP
