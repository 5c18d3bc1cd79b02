/* Attention within groups of scenes, forward and backward, float32 (grip::attend).
 *
 * AgentAttention attends, at every observed step t and in every head h, from each agent i
 * of a scene to the agents j observed at t (and to itself), with a learned bias per pair:
 *   l_ij = scale q_i . k_j + bias_ij   over the allowed j,   p_i = softmax(l_i),
 *   o_i = sum_j p_ij v_j;
 * backward: dp_ij = g_i . v_j, ds_ij = p_ij (dp_ij - sum_k p_ik dp_ik), dbias_ij = ds_ij
 * summed over the steps, dq_i = scale sum_j ds_ij k_j, dk_j = scale sum_i ds_ij q_i,
 * dv_j = sum_i p_ij g_i (ops.attend_math is the same in torch ops). In torch ops this is a
 * dozen calls, as many passes over (g, T, H, S, S) tensors and copies of q, k, v and o
 * between the rows' layout and the products'; here the rows' layout is read as it is.
 *
 * Layout: qkv (G, S, T, 3C) the gathered rows (scene slot, step), q | k | v along the last
 * dim, head h at columns h*16 .. h*16+15 of each (C = 16 H: heads of 16 channels, one
 * 16-float vector); bias (G, S, S, H): [g, i, j, h]; keys (G, T, S): 1 where slot j is a key
 * at step t (the diagonal is always allowed, so no row attends to nobody); out (G, S, T, C);
 * probs (G, H, T, S, S), kept for the backward. Backward: d_qkv (G, S, T, 3C), d_bias
 * (G, S, S, H).
 *
 * One task per (scene group g, head h): it owns its head's columns of q, k, v, o at every
 * step and its bias column, so tasks never write the same element and the result does not
 * depend on the thread count. Query rows go 4 at a time (four independent running sums per
 * pass: one alone waits on each multiply-add), keys 16 at a time from a transposed,
 * zero-padded copy. Compiled with -fno-finite-math-only (native.py): a NaN reaches the
 * loss; no infinity is used (masked keys get probability 0 by a 0 / 1 factor).
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <string.h>

#define D 16
#define RB 4
typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));

/* e^x for x <= 0 (softmax's shifted logits), to about 2e-7 relative, in a form the
 * compiler vectorises (no libm call): x = n ln 2 + r, |r| <= ln 2 / 2, e^r by its Taylor
 * series to r^7, times 2^n built in the exponent bits. Below -87 it returns e^-87 (1.6e-38,
 * where float's normal range ends) instead of less; a NaN stays NaN. */
static inline float exp_nonpositive(float x) {
    x = x < -87.0f ? -87.0f : x;
    const int32_t n = (int32_t)(x * 1.44269504f - 0.5f);  /* round to nearest, x <= 0 */
    const float r = (x - (float)n * 0.693145752f) - (float)n * 1.42860677e-6f;
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int32_t bits = (n + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

static inline v16 ld(const float *p) { return *(const v16u *)p; }
static inline void st(float *p, v16 v) { *(v16u *)p = v; }
static inline v16 bc(float x) { return (v16){x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; }

/* column block `col` (16 wide) of rows (g, 0..S-1, t), transposed into dst (16, SP), zero
 * padded to SP */
static void transposed(const float *qkv, int64_t g, int64_t t, int64_t col, int64_t S,
                       int64_t SP, int64_t T, int64_t C3, float *dst) {
    for (int64_t j = 0; j < S; ++j) {
        const float *r = qkv + ((g * S + j) * T + t) * C3 + col;
        for (int64_t d = 0; d < D; ++d) dst[d * SP + j] = r[d];
    }
    for (int64_t d = 0; d < D; ++d)
        for (int64_t j = S; j < SP; ++j) dst[d * SP + j] = 0.0f;
}

/* r_b[j] = sum_d x_b[d] m[d][j] for nb <= RB rows x_b, j < SP (SP a multiple of 16) */
static inline void rows_times_t(const float *const *x, int64_t nb, const float *m, int64_t SP,
                                float *r) {
    for (int64_t jb = 0; jb < SP; jb += 16) {
        v16 a0 = bc(0), a1 = bc(0), a2 = bc(0), a3 = bc(0);
        for (int64_t d = 0; d < D; ++d) {
            const v16 k = ld(m + d * SP + jb);
            a0 += bc(x[0][d]) * k;
            if (nb > 1) a1 += bc(x[1][d]) * k;
            if (nb > 2) a2 += bc(x[2][d]) * k;
            if (nb > 3) a3 += bc(x[3][d]) * k;
        }
        st(r + jb, a0);
        if (nb > 1) st(r + SP + jb, a1);
        if (nb > 2) st(r + 2 * SP + jb, a2);
        if (nb > 3) st(r + 3 * SP + jb, a3);
    }
}

/* o_b = sum_j w_b[j] rows_j for nb rows of weights (rows SP apart), rows_j stride apart */
static inline void weights_times_rows(const float *w, int64_t nb, int64_t SP, const float *rows,
                                      int64_t stride, int64_t S, float *const *o) {
    v16 a0 = bc(0), a1 = bc(0), a2 = bc(0), a3 = bc(0);
    for (int64_t j = 0; j < S; ++j) {
        const v16 v = ld(rows + j * stride);
        a0 += bc(w[j]) * v;
        if (nb > 1) a1 += bc(w[SP + j]) * v;
        if (nb > 2) a2 += bc(w[2 * SP + j]) * v;
        if (nb > 3) a3 += bc(w[3 * SP + j]) * v;
    }
    st(o[0], a0);
    if (nb > 1) st(o[1], a1);
    if (nb > 2) st(o[2], a2);
    if (nb > 3) st(o[3], a3);
}

/* slots padded to whole vectors of keys */
static inline int64_t padded(int64_t S) { return (S + 15) / 16 * 16; }

/* threads only where there is work for them (one scene of a dozen agents has none) */
#define WORTH_THREADS (threads > 1 && G * H > 1 && G * T * S * S > 2048)

/* work: threads x (21 x padded(S)) floats, each thread's scratch (attend_work_size) */
void attend_forward(const float *qkv, const float *bias, const uint8_t *keys, float *out,
                    float *probs, float *work, int64_t G, int64_t S, int64_t T, int64_t H,
                    double scale_d, int64_t threads) {
    const int64_t C = H * D, C3 = 3 * C, SP = padded(S);
    const float scale = (float)scale_d;
#pragma omp parallel num_threads(threads) if (WORTH_THREADS)
    {
        float *kt = work + omp_get_thread_num() * (D + RB + 1) * SP;
        float *l = kt + D * SP, *mk = l + RB * SP;
#pragma omp for schedule(static)
        for (int64_t task = 0; task < G * H; ++task) {
            const int64_t g = task / H, h = task % H;
            for (int64_t t = 0; t < T; ++t) {
                transposed(qkv, g, t, C + h * D, S, SP, T, C3, kt);
                const uint8_t *kr = keys + (g * T + t) * S;
                for (int64_t j = 0; j < S; ++j) mk[j] = (float)kr[j];
                for (int64_t j = S; j < SP; ++j) mk[j] = 0.0f;
                for (int64_t i0 = 0; i0 < S; i0 += RB) {
                    const int64_t nb = S - i0 < RB ? S - i0 : RB;
                    const float *q[RB];
                    float *o[RB];
                    for (int64_t b = 0; b < nb; ++b) {
                        q[b] = qkv + ((g * S + i0 + b) * T + t) * C3 + h * D;
                        o[b] = out + ((g * S + i0 + b) * T + t) * C + h * D;
                    }
                    rows_times_t(q, nb, kt, SP, l);
                    for (int64_t b = 0; b < nb; ++b) {
                        const int64_t i = i0 + b;
                        float *lb = l + b * SP;
                        const float *bi = bias + (g * S + i) * S * H + h;
                        const float keep_i = mk[i];
                        mk[i] = 1.0f;  /* the diagonal always */
                        float m = scale * lb[i] + bi[i * H];
                        for (int64_t j = 0; j < S; ++j) {
                            const float x = scale * lb[j] + bi[j * H];
                            lb[j] = x;
                            if (mk[j] > 0.0f && x > m) m = x;
                        }
                        float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
                        for (int64_t j = 0; j < SP; ++j) {
                            const float e = mk[j] * exp_nonpositive(mk[j] > 0.0f ? lb[j] - m : 0.0f);
                            lb[j] = e;
                            sum += e;
                        }
                        mk[i] = keep_i;
                        const float inv = 1.0f / sum;
                        float *p = probs + (((g * H + h) * T + t) * S + i) * S;
#pragma omp simd
                        for (int64_t j = 0; j < SP; ++j) lb[j] *= inv;
                        memcpy(p, lb, sizeof(float) * (size_t)S);
                    }
                    weights_times_rows(l, nb, SP, qkv + (g * S * T + t) * C3 + 2 * C + h * D,
                                       T * C3, S, o);
                }
            }
        }
    }
}

/* work: threads x (24 x padded(S)) floats */
void attend_backward(const float *g_out, const float *qkv, const float *probs, float *d_qkv,
                     float *d_bias, float *work, int64_t G, int64_t S, int64_t T, int64_t H,
                     double scale_d, int64_t threads) {
    const int64_t C = H * D, C3 = 3 * C, SP = padded(S);
    const float scale = (float)scale_d;
#pragma omp parallel num_threads(threads) if (WORTH_THREADS)
    {
        float *vt = work + omp_get_thread_num() * (D + 2 * RB) * SP;
        float *ds = vt + D * SP, *pp = ds + RB * SP;
#pragma omp for schedule(static)
        for (int64_t task = 0; task < G * H; ++task) {
            const int64_t g = task / H, h = task % H;
            for (int64_t i = 0; i < S; ++i) {  /* this task's elements, zeroed first */
                float *db = d_bias + (g * S + i) * S * H + h;
                for (int64_t j = 0; j < S; ++j) db[j * H] = 0.0f;
                for (int64_t t = 0; t < T; ++t) {
                    float *r = d_qkv + ((g * S + i) * T + t) * C3 + h * D;
                    st(r + C, bc(0));
                    st(r + 2 * C, bc(0));
                }
            }
            for (int64_t t = 0; t < T; ++t) {
                transposed(qkv, g, t, 2 * C + h * D, S, SP, T, C3, vt);
                for (int64_t i0 = 0; i0 < S; i0 += RB) {
                    const int64_t nb = S - i0 < RB ? S - i0 : RB;
                    const float *go[RB], *q[RB];
                    float *dq[RB];
                    for (int64_t b = 0; b < nb; ++b) {
                        go[b] = g_out + ((g * S + i0 + b) * T + t) * C + h * D;
                        q[b] = qkv + ((g * S + i0 + b) * T + t) * C3 + h * D;
                        dq[b] = d_qkv + ((g * S + i0 + b) * T + t) * C3 + h * D;
                        const float *p = probs + (((g * H + h) * T + t) * S + i0 + b) * S;
                        memcpy(pp + b * SP, p, sizeof(float) * (size_t)S);
                        for (int64_t j = S; j < SP; ++j) pp[b * SP + j] = 0.0f;
                    }
                    rows_times_t(go, nb, vt, SP, ds);  /* dp_j = go . v_j */
                    for (int64_t b = 0; b < nb; ++b) {
                        float *dsb = ds + b * SP;
                        const float *p = pp + b * SP;
                        float s = 0.0f;
#pragma omp simd reduction(+ : s)
                        for (int64_t j = 0; j < SP; ++j) s += p[j] * dsb[j];
#pragma omp simd
                        for (int64_t j = 0; j < SP; ++j) dsb[j] = p[j] * (dsb[j] - s);
                        float *db = d_bias + (g * S + i0 + b) * S * H + h;
                        for (int64_t j = 0; j < S; ++j) db[j * H] += dsb[j];
#pragma omp simd
                        for (int64_t j = 0; j < SP; ++j) dsb[j] *= scale;
                    }
                    /* dq_b = sum_j ds_b[j] k_j */
                    weights_times_rows(ds, nb, SP, qkv + (g * S * T + t) * C3 + C + h * D,
                                       T * C3, S, dq);
                    /* dk_j += sum_b ds_b[j] q_b, dv_j += sum_b p_b[j] go_b */
                    v16 qv[RB], gv[RB];
                    for (int64_t b = 0; b < nb; ++b) qv[b] = ld(q[b]), gv[b] = ld(go[b]);
                    for (int64_t j = 0; j < S; ++j) {
                        float *dk = d_qkv + ((g * S + j) * T + t) * C3 + C + h * D;
                        v16 ak = ld(dk), av = ld(dk + C);
                        for (int64_t b = 0; b < nb; ++b) {
                            ak += bc(ds[b * SP + j]) * qv[b];
                            av += bc(pp[b * SP + j]) * gv[b];
                        }
                        st(dk, ak);
                        st(dk + C, av);
                    }
                }
            }
        }
    }
}
