/* Fused Q-contraction kernels for dynamics_models.moment_match (see _fused.py for the Python side).
 *
 * For each output pair k (one of B*P, pairs p < nd are "diagonal" and carry a weight matrix Wc):
 *
 *     X_ij = left_i . right_j                  (m x m, left/right: m x K rows)
 *     H_ij = expm1(min(X_ij, cap)) [* Wc_ij]
 *     hr_i = sum_j H_ij wr_j,  hl_j = sum_i wl_i H_ij,  val = sum_i wl_i hr_i          (forward)
 *
 *     A_ij = [X_ij <= cap] exp(X_ij) [* Wc_ij]                                          (backward)
 *     dleft_i  = g wl_i sum_j A_ij wr_j right_j,  dright_j = g wr_j sum_i A_ij wl_i left_i
 *
 * qc_forward can also return, in the same pass, yl_i = sum_j A_ij wr_j right_j (m x K) and
 * ca_j = sum_i wl_i A_ij (m): the pieces of the gradient that do not depend on g. A caller whose operands
 * depend on few parameters (the dynamics GP during policy search: only the input distribution) forms its
 * gradient from them and needs no backward pass over the m x m matrices (moment_match._PairContract).
 *
 * The m x m matrices are never stored: each block of RB rows is formed in a small L1-resident buffer by a
 * register-blocked micro-kernel, transformed and contracted at once. Plain C with GCC vector extensions
 * (compiled for the host CPU: AVX-512, AVX2 or NEON; the width and the register tiles follow it); pairs
 * are shared among OpenMP threads.
 * expm1/exp: Cody-Waite reduction by ln 2 and a degree-13
 * Taylor polynomial on |r| <= ln2/2 (a few ulp; checked against torch.expm1 in the tests).
 *
 * po_forward / po_backward (at the end) form left and right themselves from the per-output scaled centres
 * and each pair's D x D matrix, and give their gradients, one pass each (moment_match._PairOperands).
 */
#include <stdint.h>
#include <stdlib.h>
#include <math.h>
#include <string.h>

/* The vector width follows the host: 8 doubles with AVX-512, 4 with AVX/AVX2, 2 otherwise (SSE2, NEON);
 * -DQC_VW=N overrides it (the tests build the narrower widths on any x86 host). Register tiles are sized
 * for the register file of each: 32 zmm with AVX-512, 16 ymm with AVX2. Every sum runs in the same order
 * at every width except the lane reductions (hsum), so results agree to round-off across widths. */
#ifndef QC_VW
#if defined(__AVX512F__)
#define QC_VW 8
#elif defined(__AVX__)
#define QC_VW 4
#else
#define QC_VW 2
#endif
#endif
#if QC_VW != 2 && QC_VW != 4 && QC_VW != 8
#error "QC_VW must be 2, 4 or 8 (doubles per vector)"
#endif
#define VW QC_VW  /* doubles per vector */
typedef double vd __attribute__((vector_size(8 * VW), aligned(8)));
typedef int64_t vdi __attribute__((vector_size(8 * VW), aligned(8)));

#define RB 8      /* rows per block (the unit of the expm1 tier choice) */
#define CW (2 * VW) /* columns per micro tile: two vectors */
#define MP_ALIGN (CW > RB ? CW : RB) /* padded length: a multiple of both (powers of two) */
#if VW >= 8
#define FB_MR 8   /* rows of form_block's register tile (x two vectors) */
#define CL_MR 8   /* rows x vectors of contract_l's register tile */
#define CL_NV 4
#define CB_NV 4   /* vectors of the backward's second contraction per column chunk (x RB rows held) */
#else
#define FB_MR 4
#define CL_MR 4
#define CL_NV 3
#define CB_NV 1
#endif
#define K_MAX 32  /* contracted columns at most (the Python side's MAX_K) */
#define EXP_MIN (-700.0)
#define PARALLEL_ENTRIES 65536 /* fewer m x m entries in a call: one thread (forking costs more) */

/* The vector width this library was compiled with (doubles), read by Kernel.vector_width. */
const int qc_vector_width = VW;

/* Threads of the kernel's parallel regions: qc_threads when set (> 0), else the caller's OpenMP default
 * (torch.set_num_threads). Set from Python with Kernel.set_threads. */
int qc_threads = 0;
#ifdef _OPENMP
#include <omp.h>
static inline int team(void) { return qc_threads > 0 ? qc_threads : omp_get_max_threads(); }
#else
static inline int team(void) { return 1; }
#endif

static inline vd bc(double x) {
    vd v;
    for (int q = 0; q < VW; q++) v[q] = x;
    return v;
}
static inline vdi bc_i(int64_t x) {
    vdi v;
    for (int q = 0; q < VW; q++) v[q] = x;
    return v;
}
static inline vd ld(const double *p) { return *(const vd *)p; }
static inline void st(double *p, vd v) { *(vd *)p = v; }
static inline double hsum(vd v) {
#if VW == 8
    return ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7]));
#elif VW == 4
    return (v[0] + v[2]) + (v[1] + v[3]);
#else
    return v[0] + v[1];
#endif
}
static inline vd sel(vdi mask, vd a, vd b) { return (vd)(((vdi)a & mask) | ((vdi)b & ~mask)); }
static inline vd vmin(vd a, vd b) { return sel(a < b, a, b); }
static inline vd vmax(vd a, vd b) { return sel(a > b, a, b); }

/* x = k ln2 + r, |r| <= ln2/2; returns r, sets *s = 2^k (x must lie in [EXP_MIN, 710]). */
static inline vd reduce(vd x, vd *s) {
    const vd shifter = bc(6755399441055744.0); /* 1.5 * 2^52: adding it rounds to an integer */
    vd kf = x * bc(1.4426950408889634074) + shifter;
    kf = kf - shifter;
    vd r = x - kf * bc(6.93147180369123816490e-01);
    r = r - kf * bc(1.90821492927058770002e-10);
    vdi ki = __builtin_convertvector(kf, vdi);
    *s = (vd)((ki + 1023) << 52);
    return r;
}

/* 1 / k! for k = 0 .. 13: the Taylor coefficients of expm1. */
static const double INV_FACTORIAL[14] = {
    1.0, 1.0, 0.5, 1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0, 1.0 / 720.0, 1.0 / 5040.0, 1.0 / 40320.0,
    1.0 / 362880.0, 1.0 / 3628800.0, 1.0 / 39916800.0, 1.0 / 479001600.0, 1.0 / 6227020800.0};

/* expm1(r) by its Taylor polynomial of the given degree (at most 13), in Horner form. */
static inline __attribute__((always_inline)) vd expm1_taylor(vd r, int degree) {
    vd p = bc(INV_FACTORIAL[degree]);
#pragma GCC unroll 16
    for (int k = degree - 1; k >= 1; k--) p = p * r + bc(INV_FACTORIAL[k]);
    return p * r;
}

/* expm1(r) for |r| <= ln2/2: degree 13 (truncation < 1e-17 relative). */
static inline vd expm1_small(vd r) { return expm1_taylor(r, 13); }

/* expm1(r) for |r| <= 1/16: degree 9 (truncation < 5e-18 relative). */
static inline vd expm1_tiny(vd r) { return expm1_taylor(r, 9); }

/* The exponents of a block are mostly tiny (a narrow input distribution against the lengthscales: |X| of
 * order 1e-3 to 0.5 along a swimmer rollout), so each block picks the cheapest evaluation that covers its
 * largest |X|: tier 0 (|X| <= 1/16) the degree-9 polynomial, tier 1 (|X| <= ln2 / 2) the degree-13 one
 * without range reduction (bit-identical to tier 2 there: the reduction is the identity), tier 2 the
 * reduced evaluation with the clamp and the cap. */
#define TINY_X 0.0625
#define HALF_LN2 0.34657359027997264
static inline int exp_tier(double amax, double cap) {
    return amax <= TINY_X && cap >= TINY_X ? 0 : (amax <= HALF_LN2 && cap >= HALF_LN2 ? 1 : 2);
}
static inline vd vabs(vd x) { return (vd)((vdi)x & bc_i(INT64_MAX)); }

/* h = expm1(min(x, cap)) and *ex = [x <= cap] exp(x), for |x| within the tier's range. */
static inline __attribute__((always_inline)) vd expm1_exp(vd x, int tier, vd vcap, vd *ex) {
    if (tier == 0) {
        vd h = expm1_tiny(x);
        *ex = h + bc(1.0);
        return h;
    }
    if (tier == 1) {
        vd h = expm1_small(x);
        *ex = h + bc(1.0);
        return h;
    }
    vd s;
    vd e = expm1_small(reduce(vmax(vmin(x, vcap), bc(EXP_MIN)), &s)) * s;
    *ex = (vd)((vdi)(e + s) & (x <= vcap)); /* exp, zero slope where capped */
    return e + (s - bc(1.0));
}

/* Exported for the accuracy test: y[i] = expm1(clamp(x[i])) (which = 0) or exp (which = 1), each vector of
 * VW through the tier its largest |x| selects (as the kernels' blocks do). */
void qc_vec_fn(int64_t n, const double *x, double *y, int64_t which) {
    double buf[VW];
    const vd vcap = bc(700.0);
    for (int64_t i = 0; i < n; i += VW) {
        int64_t w = n - i < VW ? n - i : VW;
        memset(buf, 0, sizeof buf);
        memcpy(buf, x + i, (size_t)w * sizeof(double));
        vd v = vmax(vmin(ld(buf), vcap), bc(EXP_MIN)), ex, h;
        vd a = vabs(v);
        double amax = 0.0;
        for (int q = 0; q < VW; q++) amax = a[q] > amax ? a[q] : amax;
        switch (exp_tier(amax, 700.0)) {
            case 0: h = expm1_exp(v, 0, vcap, &ex); break;
            case 1: h = expm1_exp(v, 1, vcap, &ex); break;
            default: h = expm1_exp(v, 2, vcap, &ex); break;
        }
        st(buf, which ? ex : h);
        memcpy(y + i, buf, (size_t)w * sizeof(double));
    }
}

/* Xt (RB x mp) = Lp[i0 : i0 + RB] (RB x K) @ RT (K x mp); returns the largest |Xt| (padding included:
 * zero). Register tiles of FB_MR rows x two vectors (each entry summed over c in order). */
static inline double form_block(const double *Lp, const double *RT, double *Xt, int64_t i0, int64_t K,
                                int64_t mp) {
    vd amax = bc(0.0);
    for (int r0 = 0; r0 < RB; r0 += FB_MR) {
        const double *Lr = Lp + (i0 + r0) * K;
        double *Xr = Xt + r0 * mp;
        for (int64_t j = 0; j < mp; j += CW) {
            vd acc[FB_MR][2];
#pragma GCC unroll 8
            for (int r = 0; r < FB_MR; r++) acc[r][0] = acc[r][1] = bc(0.0);
            for (int64_t c = 0; c < K; c++) {
                vd b0 = ld(RT + c * mp + j), b1 = ld(RT + c * mp + j + VW);
#pragma GCC unroll 8
                for (int r = 0; r < FB_MR; r++) {
                    vd a = bc(Lr[r * K + c]);
                    acc[r][0] += a * b0;
                    acc[r][1] += a * b1;
                }
            }
#pragma GCC unroll 8
            for (int r = 0; r < FB_MR; r++) {
                st(Xr + r * mp + j, acc[r][0]);
                st(Xr + r * mp + j + VW, acc[r][1]);
                amax = vmax(amax, vmax(vabs(acc[r][0]), vabs(acc[r][1])));
            }
        }
    }
    double a = 0.0;
    for (int q = 0; q < VW; q++) a = amax[q] > a ? amax[q] : a;
    return a; /* a NaN is skipped: it stays NaN through any tier */
}

/* Loads VW entries of Wc's row i at column j (row length m); zeros past the row's end. */
static inline vd ld_wc(const double *wc, int64_t i, int64_t j, int64_t m) {
    if (j + VW <= m) return ld(wc + i * m + j);
    double buf[VW] = {0};
    if (j < m) memcpy(buf, wc + i * m + j, (size_t)(m - j) * sizeof(double));
    return ld(buf);
}

typedef struct {
    int64_t m, mp, K, Kp;
    double *Lp, *RT, *Xt, *wlp, *wrp, *hl, *bR, *aL, *yr, *ca, *b2;
} work_t;

static int work_alloc(work_t *w, int64_t m, int64_t K, int backward) {
    memset(w, 0, sizeof *w);
    w->m = m;
    w->K = K;
    w->mp = (m + MP_ALIGN - 1) / MP_ALIGN * MP_ALIGN; /* whole tiles and whole row blocks */
    w->Kp = (K + VW - 1) / VW * VW;
    int64_t mp = w->mp;
    size_t sz[11] = {mp * K, K * mp, RB * mp, mp, mp, mp, backward ? mp * w->Kp : 0,
                     backward ? mp * w->Kp : 0, backward ? mp * w->Kp : 0, backward ? mp : 0,
                     backward ? 2 * mp : 0};
    double **ptr[11] = {&w->Lp, &w->RT, &w->Xt, &w->wlp, &w->wrp, &w->hl, &w->bR, &w->aL, &w->yr, &w->ca,
                        &w->b2};
    for (int q = 0; q < 11; q++) {
        size_t bytes = (sz[q] * sizeof(double) + 63) / 64 * 64;
        if (bytes == 0) continue;
        *ptr[q] = aligned_alloc(64, bytes);
        if (!*ptr[q]) return -1;
        memset(*ptr[q], 0, bytes);
    }
    return 0;
}

static void work_free(work_t *w) {
    double *ptr[11] = {w->Lp, w->RT, w->Xt, w->wlp, w->wrp, w->hl, w->bR, w->aL, w->yr, w->ca, w->b2};
    for (int q = 0; q < 11; q++) free(ptr[q]);
}

/* Copies pair k's left (zero-padded rows), right transposed (zero-padded columns), wl, wr. */
static void load_pair(work_t *w, const double *left, const double *right, const double *wl,
                      const double *wr) {
    int64_t m = w->m, K = w->K, mp = w->mp;
    memcpy(w->Lp, left, (size_t)(m * K) * sizeof(double));
    for (int64_t j = 0; j < m; j++)
        for (int64_t c = 0; c < K; c++) w->RT[c * mp + j] = right[j * K + c];
    memcpy(w->wlp, wl, (size_t)m * sizeof(double));
    memcpy(w->wrp, wr, (size_t)m * sizeof(double));
}

/* One register tile of contract_l: CL_MR rows (from Xr, row stride mp) x NV vectors (from bR's column
 * offset, row stride Kp): ylr[r][v] = sum_j Xr[r][j] bR[j][v], j in order. */
#define DEFINE_CL_TILE(NV)                                                                               \
    static inline void cl_tile_##NV(const double *Xr, const double *bR, double *ylr, int64_t Kp,        \
                                    int64_t mp) {                                                        \
        vd acc[CL_MR][NV];                                                                               \
        _Pragma("GCC unroll 8") for (int r = 0; r < CL_MR; r++) for (int v = 0; v < NV; v++) acc[r][v] = \
            bc(0.0);                                                                                     \
        for (int64_t j = 0; j < mp; j++) {                                                               \
            vd bj[NV];                                                                                   \
            for (int v = 0; v < NV; v++) bj[v] = ld(bR + j * Kp + v * VW);                               \
            _Pragma("GCC unroll 8") for (int r = 0; r < CL_MR; r++) {                                    \
                vd a = bc(Xr[r * mp + j]);                                                               \
                for (int v = 0; v < NV; v++) acc[r][v] += a * bj[v];                                     \
            }                                                                                            \
        }                                                                                                \
        for (int r = 0; r < CL_MR; r++)                                                                  \
            for (int v = 0; v < NV; v++) st(ylr + r * Kp + v * VW, acc[r][v]);                           \
    }
/* One column chunk of the backward's yr (mp x Kp) += A_block' @ aL_block (RB x Kp): NV vectors, the RB rows
 * of aL held in registers; each yr entry adds its RB terms in row order. */
#define DEFINE_CB_TILE(NV)                                                                               \
    static inline void cb_tile_##NV(const double *Xt, const double *aL, double *yr, int64_t Kp,         \
                                    int64_t mp) {                                                        \
        vd al[RB][NV];                                                                                   \
        _Pragma("GCC unroll 8") for (int r = 0; r < RB; r++) for (int v = 0; v < NV; v++) al[r][v] =     \
            ld(aL + r * Kp + v * VW);                                                                    \
        for (int64_t j = 0; j < mp; j++) {                                                               \
            vd y[NV];                                                                                    \
            for (int v = 0; v < NV; v++) y[v] = ld(yr + j * Kp + v * VW);                                \
            _Pragma("GCC unroll 8") for (int r = 0; r < RB; r++) {                                       \
                vd a = bc(Xt[r * mp + j]);                                                               \
                for (int v = 0; v < NV; v++) y[v] += a * al[r][v];                                       \
            }                                                                                            \
            for (int v = 0; v < NV; v++) st(yr + j * Kp + v * VW, y[v]);                                 \
        }                                                                                                \
    }
DEFINE_CL_TILE(1)
DEFINE_CL_TILE(2)
DEFINE_CL_TILE(3)
DEFINE_CL_TILE(4)
DEFINE_CB_TILE(1)
DEFINE_CB_TILE(2)
DEFINE_CB_TILE(3)
DEFINE_CB_TILE(4)

/* yl (RB x KV*VW) = A_block (RB x mp) @ bR (mp x KV*VW), in register tiles of CL_MR rows x CL_NV vectors. */
static void contract_l(int64_t KV, const double *Xt, const double *bR, double *yl, int64_t mp) {
    const int64_t Kp = KV * VW;
    for (int r0 = 0; r0 < RB; r0 += CL_MR)
        for (int64_t v0 = 0; v0 < KV; v0 += CL_NV) {
            const double *Xr = Xt + r0 * mp, *b = bR + v0 * VW;
            double *y = yl + r0 * Kp + v0 * VW;
            switch (KV - v0 < CL_NV ? KV - v0 : CL_NV) {
                case 1: cl_tile_1(Xr, b, y, Kp, mp); break;
                case 2: cl_tile_2(Xr, b, y, Kp, mp); break;
                case 3: cl_tile_3(Xr, b, y, Kp, mp); break;
                default: cl_tile_4(Xr, b, y, Kp, mp); break;
            }
        }
}

/* contract_l, and yr (mp x KV*VW) += A_block' @ aL_block (RB x KV*VW), in column chunks of CB_NV vectors. */
static void contract(int64_t KV, const double *Xt, const double *bR, const double *aL, double *yr,
                     double *yl, int64_t mp) {
    const int64_t Kp = KV * VW;
    contract_l(KV, Xt, bR, yl, mp);
    for (int64_t v0 = 0; v0 < KV; v0 += CB_NV) {
        const double *a = aL + v0 * VW;
        double *y = yr + v0 * VW;
        switch (KV - v0 < CB_NV ? KV - v0 : CB_NV) {
            case 1: cb_tile_1(Xt, a, y, Kp, mp); break;
            case 2: cb_tile_2(Xt, a, y, Kp, mp); break;
            case 3: cb_tile_3(Xt, a, y, Kp, mp); break;
            default: cb_tile_4(Xt, a, y, Kp, mp); break;
        }
    }
}

/* bR (mp x Kp) = wr_j right_j, zero-padded (rows past m, columns past K stay as allocated: zero). */
static void load_bR(work_t *w, const double *Rk) {
    for (int64_t j = 0; j < w->m; j++)
        for (int64_t c = 0; c < w->K; c++) w->bR[j * w->Kp + c] = w->wrp[j] * Rk[j * w->K + c];
}

/* For the forward's gradient parts: bR (mp x Kcp) = wr_j right_j[:Kc] (the columns contracted block by
 * block), b2 (2 x mp) = wr_j right_j[Kc:] (the last nt <= 2 columns, summed in the exp pass). The buffers
 * hold zeros past what is written (as allocated, and Kc, Kcp fixed for the call). */
static void load_bR_split(work_t *w, const double *Rk, int64_t Kc, int64_t Kcp) {
    const int64_t K = w->K, mp = w->mp;
    for (int64_t j = 0; j < w->m; j++) {
        for (int64_t c = 0; c < Kc; c++) w->bR[j * Kcp + c] = w->wrp[j] * Rk[j * K + c];
        for (int64_t c = Kc; c < K; c++) w->b2[(c - Kc) * mp + j] = w->wrp[j] * Rk[j * K + c];
    }
}

/* One row of a forward block (row i of the pair, weight a = wl_i): hr_i, and hl += a h; with grad also
 * ca += a A and, for the nt in-pass columns, y2[t] = sum_j A_ij b2[t][j]; with grad the row's A is left in
 * x for the block's contraction. */
static inline __attribute__((always_inline)) double fwd_row(double *x, const work_t *w, const double *W,
                                                           int64_t i, int tier, int grad, int nt, vd vcap,
                                                           double *y2) {
    const int64_t m = w->m, mp = w->mp;
    vd acc = bc(0.0), a = bc(w->wlp[i]), s0 = bc(0.0), s1 = bc(0.0);
    for (int64_t j = 0; j < mp; j += VW) {
        vd xv = ld(x + j), ex;
        vd h = expm1_exp(xv, tier, vcap, &ex);
        if (W) h *= ld_wc(W, i, j, m);
        acc += h * ld(w->wrp + j);
        st(w->hl + j, ld(w->hl + j) + a * h);
        if (grad) {
            if (W) ex *= ld_wc(W, i, j, m);
            st(w->ca + j, ld(w->ca + j) + a * ex);
            if (nt > 0) s0 += ex * ld(w->b2 + j);
            if (nt > 1) s1 += ex * ld(w->b2 + mp + j);
            st(x + j, ex);
        }
    }
    if (grad) {
        y2[0] = hsum(s0);
        y2[1] = hsum(s1);
    }
    return hsum(acc);
}

/* Forward for all n_pairs pairs of B*P: val[k], hr[k] (m), hl[k] (m). Wc of pair k = b*P + p (p < nd) is
 * wc + b*wc_bstride + p*m*m. With yl and ca not NULL also yl[k] (m x K) and ca[k] (m), see the top of the
 * file: the last min(K, 2) columns of yl are summed in the exp pass and the first K - 2 (at most 32)
 * contracted block by block (for the pair operands, K = D + 2: the centres' D columns contracted, the
 * constant and quadratic columns summed). Pairs are shared among the OpenMP threads (torch's own runtime
 * when loaded into a torch process: the same libgomp.so.1). Returns 0, -1 when memory ran out, -2 for
 * K > 34 with yl. */
int qc_forward(int64_t n_pairs, int64_t P, int64_t nd, int64_t m, int64_t K, const double *left,
               const double *right, const double *wl, const double *wr, const double *wc,
               int64_t wc_bstride, double cap, double *val, double *hr, double *hl, double *yl,
               double *ca) {
    const int grad = yl != NULL && ca != NULL;
    const int nt = K < 2 ? (int)K : 2;
    const int64_t Kc = K - nt, KV = (Kc + VW - 1) / VW, Kcp = KV * VW;
    if (grad && Kcp > K_MAX) return -2;
    int failed = 0;
#pragma omp parallel num_threads(team()) if (n_pairs * m * m >= PARALLEL_ENTRIES && n_pairs > 1) reduction(| : failed)
    {
    work_t w;
    int ok = work_alloc(&w, m, K, grad) == 0;
    failed |= !ok;
    int64_t mp = w.mp;
    const vd vcap = bc(cap);
    double ylb[RB * K_MAX] __attribute__((aligned(64)));
    double y2[RB][2];
#pragma omp for schedule(dynamic, 1) /* diagonal pairs (with Wc) cost more */
    for (int64_t k = 0; k < n_pairs; k++) {
        if (!ok) continue;
        int64_t b = k / P, p = k % P;
        const double *W = (wc && p < nd) ? wc + b * wc_bstride + p * m * m : NULL;
        load_pair(&w, left + k * m * K, right + k * m * K, wl + k * m, wr + k * m);
        memset(w.hl, 0, (size_t)mp * sizeof(double));
        if (grad) {
            load_bR_split(&w, right + k * m * K, Kc, Kcp);
            memset(w.ca, 0, (size_t)mp * sizeof(double));
        }
        double total = 0.0;
        for (int64_t i0 = 0; i0 < m; i0 += RB) {
            int tier = exp_tier(form_block(w.Lp, w.RT, w.Xt, i0, K, mp), cap);
            int rows = m - i0 < RB ? (int)(m - i0) : RB;
            for (int r = 0; r < rows; r++) {
                int64_t i = i0 + r;
                double *x = w.Xt + r * mp, hri;
                switch (tier) {
                    case 0: hri = fwd_row(x, &w, W, i, 0, grad, nt, vcap, y2[r]); break;
                    case 1: hri = fwd_row(x, &w, W, i, 1, grad, nt, vcap, y2[r]); break;
                    default: hri = fwd_row(x, &w, W, i, 2, grad, nt, vcap, y2[r]); break;
                }
                hr[k * m + i] = hri;
                total += w.wlp[i] * hri;
            }
            if (grad) {
                if (KV > 0) contract_l(KV, w.Xt, w.bR, ylb, mp);
                for (int r = 0; r < rows; r++) {
                    double *yo = yl + k * m * K + (i0 + r) * K;
                    for (int64_t c = 0; c < Kc; c++) yo[c] = ylb[r * Kcp + c];
                    for (int t = 0; t < nt; t++) yo[Kc + t] = y2[r][t];
                }
            }
        }
        memcpy(hl + k * m, w.hl, (size_t)m * sizeof(double));
        if (grad) memcpy(ca + k * m, w.ca, (size_t)m * sizeof(double));
        val[k] = total;
    }
    work_free(&w);
    }
    return failed ? -1 : 0;
}

/* Row i of a backward block: x <- [x <= cap] exp(x) [* Wc_i] (rows past m: zero). */
static inline __attribute__((always_inline)) void bwd_row(double *x, const double *W, int64_t i, int64_t m,
                                                          int64_t mp, int tier, vd vcap) {
    for (int64_t j = 0; j < mp; j += VW) {
        vd e;
        expm1_exp(ld(x + j), tier, vcap, &e);
        if (W) e *= (i < m) ? ld_wc(W, i, j, m) : bc(0.0);
        st(x + j, e);
    }
}

/* Backward for all n_pairs pairs: dleft[k], dright[k] (m x K each) for the incoming gradients g[k].
 * K must be at most 32. Returns 0, -1 when memory ran out, -2 for K > 32. */
int qc_backward(int64_t n_pairs, int64_t P, int64_t nd, int64_t m, int64_t K, const double *left,
                const double *right, const double *wl, const double *wr, const double *wc,
                int64_t wc_bstride, double cap, const double *g, double *dleft, double *dright) {
    if (K > K_MAX) return -2;
    int failed = 0;
#pragma omp parallel num_threads(team()) if (n_pairs * m * m >= PARALLEL_ENTRIES && n_pairs > 1) reduction(| : failed)
    {
    work_t w;
    int ok = work_alloc(&w, m, K, 1) == 0;
    failed |= !ok;
    int64_t mp = w.mp, Kp = w.Kp, KV = Kp / VW;
    const vd vcap = bc(cap);
    double yl[RB * K_MAX] __attribute__((aligned(64)));
#pragma omp for schedule(dynamic, 1) /* diagonal pairs (with Wc) cost more */
    for (int64_t k = 0; k < n_pairs; k++) {
        if (!ok) continue;
        double gk = g[k];
        if (gk == 0.0) {
            memset(dleft + k * m * K, 0, (size_t)(m * K) * sizeof(double));
            memset(dright + k * m * K, 0, (size_t)(m * K) * sizeof(double));
            continue;
        }
        int64_t b = k / P, p = k % P;
        const double *W = (wc && p < nd) ? wc + b * wc_bstride + p * m * m : NULL;
        const double *Lk = left + k * m * K, *Rk = right + k * m * K;
        load_pair(&w, Lk, Rk, wl + k * m, wr + k * m);
        load_bR(&w, Rk);
        for (int64_t j = 0; j < m; j++)
            for (int64_t c = 0; c < K; c++) w.aL[j * Kp + c] = w.wlp[j] * Lk[j * K + c];
        memset(w.yr, 0, (size_t)(mp * Kp) * sizeof(double));
        for (int64_t i0 = 0; i0 < m; i0 += RB) {
            int tier = exp_tier(form_block(w.Lp, w.RT, w.Xt, i0, K, mp), cap);
            for (int r = 0; r < RB; r++) {
                double *x = w.Xt + r * mp;
                int64_t i = i0 + r;
                switch (tier) {
                    case 0: bwd_row(x, W, i, m, mp, 0, vcap); break;
                    case 1: bwd_row(x, W, i, m, mp, 1, vcap); break;
                    default: bwd_row(x, W, i, m, mp, 2, vcap); break;
                }
            }
            const double *aLb = w.aL + i0 * Kp;
            contract(KV, w.Xt, w.bR, aLb, w.yr, yl, mp);
            int rows = m - i0 < RB ? (int)(m - i0) : RB;
            for (int r = 0; r < rows; r++) {
                double s = gk * w.wlp[i0 + r];
                for (int64_t c = 0; c < K; c++) dleft[k * m * K + (i0 + r) * K + c] = s * yl[r * Kp + c];
            }
        }
        for (int64_t j = 0; j < m; j++) {
            double s = gk * w.wrp[j];
            for (int64_t c = 0; c < K; c++) dright[k * m * K + j * K + c] = s * w.yr[j * Kp + c];
        }
    }
    work_free(&w);
    }
    return failed ? -1 : 0;
}

/* ---- pair operands (moment_match._PairOperands) ------------------------------------------------------
 * For each of N*P pairs k = (n, p) with outputs a = ia[p], b = ib[p] and rows i < m:
 *
 *     left_i  = [ua_i' T_k,  ea_i,  1],   ea_i = ua_i' T_k ua_i / 2 - g[n,a,i] + cst[k]
 *     right_i = [ub_i,       1,  eb_i],   eb_i = ub_i' T_k ub_i / 2 - g[n,b,i]
 *
 * with ua_i = u[n,a,i,:], ub_i = u[n,b,i,:] (D entries), T_k D x D, so that left_i . right_j is the
 * exponent ea_i + eb_j + ua_i' T_k ub_j. Shapes (contiguous, row-major): u N x E x m x D, T N x P x D x D,
 * g N x E x m, cst N x P, left/right N x P x m x (D + 2). */
#define PO_ROWS 4  /* rows per register block of the D x D products */
#define PO_CW (3 * VW) /* columns per pass: three vectors */
#define PO_DMAX 64 /* largest D (the Python side checks) */
#define PO_DQ 72   /* PO_DMAX rounded up to a multiple of PO_CW (6, 12 or 24) */

/* S (PO_ROWS x Dq) = X (PO_ROWS x D, row stride D) @ Tq (D x Dq), Dq a multiple of PO_CW: each column pass
 * keeps PO_ROWS x 3 accumulators in registers (the sum over c in order, as a scalar loop would). */
static inline void rows_times(const double *X, const double *Tq, int64_t D, int64_t Dq, double *S) {
    for (int64_t j0 = 0; j0 < Dq; j0 += PO_CW) {
        vd acc[PO_ROWS][3];
        for (int r = 0; r < PO_ROWS; r++) acc[r][0] = acc[r][1] = acc[r][2] = bc(0.0);
        for (int64_t c = 0; c < D; c++) {
            const double *t = Tq + c * Dq + j0;
            vd t0 = ld(t), t1 = ld(t + VW), t2 = ld(t + 2 * VW);
#pragma GCC unroll 4
            for (int r = 0; r < PO_ROWS; r++) {
                vd x = bc(X[r * D + c]);
                acc[r][0] += x * t0;
                acc[r][1] += x * t1;
                acc[r][2] += x * t2;
            }
        }
        for (int r = 0; r < PO_ROWS; r++)
            for (int v = 0; v < 3; v++) st(S + r * Dq + j0 + v * VW, acc[r][v]);
    }
}

/* Rows i0 .. i0 + rows of X (m x D) into Xb (PO_ROWS x D), zero past the rows. */
static inline void load_rows(const double *X, int64_t i0, int rows, int64_t D, double *Xb) {
    memcpy(Xb, X + i0 * D, (size_t)(rows * D) * sizeof(double));
    if (rows < PO_ROWS) memset(Xb + rows * D, 0, (size_t)((PO_ROWS - rows) * D) * sizeof(double));
}

void po_forward(int64_t N, int64_t E, int64_t P, int64_t m, int64_t D, const double *u, const double *T,
                const double *g, const double *cst, const int64_t *ia, const int64_t *ib, double *left,
                double *right) {
    const int64_t K = D + 2, Dq = (D + PO_CW - 1) / PO_CW * PO_CW;
#pragma omp parallel for num_threads(team()) schedule(static) if (N * P * m * D * D >= PARALLEL_ENTRIES * 8)
    for (int64_t k = 0; k < N * P; k++) {
        int64_t n = k / P, p = k % P;
        const double *Tk = T + k * D * D;
        const double *ua = u + (n * E + ia[p]) * m * D, *ub = u + (n * E + ib[p]) * m * D;
        const double *ga = g + (n * E + ia[p]) * m, *gb = g + (n * E + ib[p]) * m;
        double *L = left + k * m * K, *R = right + k * m * K;
        double Tq[PO_DMAX * PO_DQ], Xb[PO_ROWS * PO_DMAX], Sb[PO_ROWS * PO_DQ];
        for (int64_t c = 0; c < D; c++) {
            memcpy(Tq + c * Dq, Tk + c * D, (size_t)D * sizeof(double));
            memset(Tq + c * Dq + D, 0, (size_t)(Dq - D) * sizeof(double));
        }
        for (int64_t i0 = 0; i0 < m; i0 += PO_ROWS) {
            int rows = m - i0 < PO_ROWS ? (int)(m - i0) : PO_ROWS;
            load_rows(ua, i0, rows, D, Xb);
            rows_times(Xb, Tq, D, Dq, Sb);
            for (int r = 0; r < rows; r++) {
                int64_t i = i0 + r;
                const double *x = ua + i * D, *sr = Sb + r * Dq;
                double *l = L + i * K, e = 0.0;
                for (int64_t j = 0; j < D; j++) { l[j] = sr[j]; e += sr[j] * x[j]; }
                l[D] = 0.5 * e - ga[i] + cst[k];
                l[D + 1] = 1.0;
            }
            load_rows(ub, i0, rows, D, Xb);
            rows_times(Xb, Tq, D, Dq, Sb);
            for (int r = 0; r < rows; r++) {
                int64_t i = i0 + r;
                const double *y = ub + i * D, *sr = Sb + r * Dq;
                double *rr = R + i * K, e = 0.0;
                for (int64_t j = 0; j < D; j++) { rr[j] = y[j]; e += sr[j] * y[j]; }
                rr[D] = 1.0;
                rr[D + 1] = 0.5 * e - gb[i];
            }
        }
    }
}

/* Backward of po_forward for incoming dL, dR (N x P x m x K). ``left`` is po_forward's output (its first D
 * columns are ua_i' T_k). Writes dT (N x P x D x D), dcst (N x P), du (N x E x m x D), dg (N x E x m); the
 * pairs are shared among threads for dT / dcst, and the outputs for du / dg (no two threads write one
 * entry). The gradient rows of one pair side:
 *     left  (a):  t_i = dL_i[:D] + ea'_i ua_i / 2;   du_a,i += ea'_i (ua_i' T) / 2 + T t_i;   dT += ua_i t_i'
 *     right (b):  t_i = eb'_i ub_i / 2;   du_b,i += dR_i[:D] + eb'_i (ub_i' T) / 2 + T t_i;  dT += ub_i t_i'
 * with ea'_i = dL_i[D], eb'_i = dR_i[D + 1]; dg_a,i -= ea'_i, dg_b,i -= eb'_i, dcst += sum_i ea'_i. */
void po_backward(int64_t N, int64_t E, int64_t P, int64_t m, int64_t D, const double *u, const double *T,
                 const int64_t *ia, const int64_t *ib, const double *left, const double *dL, const double *dR,
                 double *du, double *dT, double *dg, double *dcst) {
    const int64_t K = D + 2;
    const int par = N * P * m * D * D >= PARALLEL_ENTRIES * 8;
#pragma omp parallel for num_threads(team()) schedule(static) if (par)
    for (int64_t k = 0; k < N * P; k++) {
        int64_t n = k / P, p = k % P;
        const double *ua = u + (n * E + ia[p]) * m * D, *ub = u + (n * E + ib[p]) * m * D;
        const double *dLk = dL + k * m * K, *dRk = dR + k * m * K;
        double *dTk = dT + k * D * D;
        double t[64], acc = 0.0;
        for (int64_t c = 0; c < D * D; c++) dTk[c] = 0.0;
        for (int64_t i = 0; i < m; i++) {
            const double *x = ua + i * D, *y = ub + i * D, *dl = dLk + i * K, *dr = dRk + i * K;
            double ea = dl[D], eb = dr[D + 1];
            acc += ea;
            for (int64_t j = 0; j < D; j++) t[j] = dl[j] + 0.5 * ea * x[j];
            for (int64_t c = 0; c < D; c++)
                for (int64_t j = 0; j < D; j++) dTk[c * D + j] += x[c] * t[j];
            for (int64_t c = 0; c < D; c++)
                for (int64_t j = 0; j < D; j++) dTk[c * D + j] += 0.5 * eb * y[c] * y[j];
        }
        dcst[k] = acc;
    }
#pragma omp parallel for num_threads(team()) schedule(static) if (par)
    for (int64_t ne = 0; ne < N * E; ne++) {
        int64_t n = ne / E, e = ne % E;
        const double *ue = u + ne * m * D;
        double *due = du + ne * m * D, *dge = dg + ne * m;
        double t[64], Tt[64 * 64];
        for (int64_t c = 0; c < m * D; c++) due[c] = 0.0;
        for (int64_t c = 0; c < m; c++) dge[c] = 0.0;
        for (int64_t p = 0; p < P; p++) {
            int side_l = ia[p] == e, side_r = ib[p] == e;
            if (!side_l && !side_r) continue;
            int64_t k = n * P + p;
            const double *Tk = T + k * D * D, *Lk = left + k * m * K;
            const double *dLk = dL + k * m * K, *dRk = dR + k * m * K;
            for (int64_t c = 0; c < D; c++) /* Tt = T': the products T v below become axpy loops */
                for (int64_t j = 0; j < D; j++) Tt[j * D + c] = Tk[c * D + j];
            for (int64_t i = 0; i < m; i++) {
                const double *x = ue + i * D;
                double *d = due + i * D;
                if (side_l) {
                    const double *dl = dLk + i * K, *xT = Lk + i * K;
                    double ea = dl[D];
                    for (int64_t j = 0; j < D; j++) { t[j] = dl[j] + 0.5 * ea * x[j]; d[j] += 0.5 * ea * xT[j]; }
                    for (int64_t j = 0; j < D; j++) {
                        const double tj = t[j], *row = Tt + j * D;
                        for (int64_t c = 0; c < D; c++) d[c] += row[c] * tj;
                    }
                    dge[i] -= ea;
                }
                if (side_r) {
                    const double *dr = dRk + i * K;
                    double eb = 0.5 * dr[D + 1];
                    /* d/dx of eb x'Tx/2 is eb (T + T') x / 2 */
                    for (int64_t j = 0; j < D; j++) d[j] += dr[j];
                    for (int64_t j = 0; j < D; j++) {
                        const double xj = eb * x[j], *row = Tk + j * D, *rowt = Tt + j * D;
                        for (int64_t c = 0; c < D; c++) d[c] += (row[c] + rowt[c]) * xj;
                    }
                    dge[i] -= dr[D + 1];
                }
            }
        }
    }
}

/* ---- gradient parts of moment_match._PairContract ---------------------------------------------------
 * For each of N*P pairs k = (n, p) with outputs a = ia[p], b = ib[p], from qc_forward's yl (m x (D + 2))
 * and ca (m), and ua_i = u[n,a,i,:], ub_j = u[n,b,j,:]:
 *
 *     r_i = wl_i yl_i[D],   c_j = wr_j ca_j                        (row / column sums of d val / d X)
 *     NT  = sum_i ua_i (wl_i yl_i[:D] + r_i ua_i / 2)' + sum_j c_j ub_j ub_j' / 2          (D x D)
 *     uar = sum_i r_i ua_i,   ubc = sum_j c_j ub_j                                          (D)
 *
 * Shapes (contiguous): u N x E x m x D, wl/wr/ca/r/c N x P x m, yl N x P x m x (D + 2), NT N x P x D x D,
 * uar/ubc N x P x D. D at most 64. */
void pc_parts(int64_t N, int64_t E, int64_t P, int64_t m, int64_t D, const double *u, const int64_t *ia,
              const int64_t *ib, const double *wl, const double *wr, const double *yl, const double *ca,
              double *r, double *c, double *NT, double *uar, double *ubc) {
    const int64_t K = D + 2, De = (D + VW - 1) / VW * VW, Dq = (D + PO_CW - 1) / PO_CW * PO_CW;
#pragma omp parallel num_threads(team()) if (N * P * m * D * D >= PARALLEL_ENTRIES * 8)
    {
    /* per thread: the pair's rows t_i and h_i (m x Dq, zero-padded columns) */
    size_t bytes = ((size_t)(m * Dq) * sizeof(double) + 63) / 64 * 64;
    double *tb = aligned_alloc(64, bytes);
    double *hb = aligned_alloc(64, bytes);
    int ok = tb != NULL && hb != NULL;
    if (ok) {
        memset(tb, 0, (size_t)(m * Dq) * sizeof(double));
        memset(hb, 0, (size_t)(m * Dq) * sizeof(double));
    }
#pragma omp for schedule(static)
    for (int64_t k = 0; k < N * P; k++) {
        int64_t n = k / P, p = k % P;
        const double *ua = u + (n * E + ia[p]) * m * D, *ub = u + (n * E + ib[p]) * m * D;
        const double *wlk = wl + k * m, *wrk = wr + k * m, *ylk = yl + k * m * K, *cak = ca + k * m;
        double *rk = r + k * m, *ck = c + k * m, *Nk = NT + k * D * D, *sa = uar + k * D, *sb = ubc + k * D;
        for (int64_t q = 0; q < D; q++) sa[q] = sb[q] = 0.0;
        for (int64_t i = 0; i < m; i++) {
            const double *x = ua + i * D, *y = ub + i * D, *yi = ylk + i * K;
            const double ri = wlk[i] * yi[D], ci = wrk[i] * cak[i];
            rk[i] = ri;
            ck[i] = ci;
            for (int64_t q = 0; q < D; q++) {
                sa[q] += ri * x[q];
                sb[q] += ci * y[q];
            }
            if (ok) {
                double *ti = tb + i * Dq, *hi = hb + i * Dq;
                for (int64_t q = 0; q < D; q++) {
                    ti[q] = wlk[i] * yi[q] + 0.5 * ri * x[q];
                    hi[q] = 0.5 * ci * y[q];
                }
            }
        }
        if (!ok) { /* out of memory for the row buffers: the same sums one row at a time */
            for (int64_t q = 0; q < D * D; q++) Nk[q] = 0.0;
            for (int64_t i = 0; i < m; i++) {
                const double *x = ua + i * D, *y = ub + i * D, *yi = ylk + i * K;
                for (int64_t e = 0; e < D; e++)
                    for (int64_t q = 0; q < D; q++)
                        Nk[e * D + q] += x[e] * (wlk[i] * yi[q] + 0.5 * rk[i] * x[q]) + y[e] * 0.5 * ck[i] * y[q];
            }
            continue;
        }
        /* NT = sum_i x_i t_i' + y_i h_i': blocks of VW rows e x PO_CW columns q in registers, i in order */
        for (int64_t e0 = 0; e0 < De; e0 += VW) {
            int er = D - e0 < VW ? (int)(D - e0) : VW;
            for (int64_t q0 = 0; q0 < Dq; q0 += PO_CW) {
                vd acc[VW][3];
                for (int a = 0; a < VW; a++) acc[a][0] = acc[a][1] = acc[a][2] = bc(0.0);
                for (int64_t i = 0; i < m; i++) {
                    const double *ti = tb + i * Dq + q0, *hi = hb + i * Dq + q0;
                    const double *x = ua + i * D + e0, *y = ub + i * D + e0;
                    vd t0 = ld(ti), t1 = ld(ti + VW), t2 = ld(ti + 2 * VW);
                    vd h0 = ld(hi), h1 = ld(hi + VW), h2 = ld(hi + 2 * VW);
                    for (int a = 0; a < er; a++) {
                        vd xa = bc(x[a]), ya = bc(y[a]);
                        acc[a][0] += xa * t0 + ya * h0;
                        acc[a][1] += xa * t1 + ya * h1;
                        acc[a][2] += xa * t2 + ya * h2;
                    }
                }
                for (int a = 0; a < er; a++) {
                    double row[PO_CW];
                    for (int v = 0; v < 3; v++) st(row + v * VW, acc[a][v]);
                    int64_t qn = D - q0 < PO_CW ? D - q0 : PO_CW;
                    memcpy(Nk + (e0 + a) * D + q0, row, (size_t)qn * sizeof(double));
                }
            }
        }
    }
    free(tb);
    free(hb);
    }
}

/* ---- sin/cos moments of Gaussian angles (dynamics_models.trig._TrigMomentsFused) ---------------------
 * For each of N items (mean D, cov D x D, contiguous) and the A angle entries it[k] with amplitudes e[k]:
 *
 *     es_k = e_k exp(-v_k / 2) sin m_k,  ec_k = e_k exp(-v_k / 2) cos m_k      (m = mean[it], v = diag s)
 *     dm_kl = exp(-(v_k + v_l - 2 s_kl) / 2),  dp_kl = exp(-(v_k + v_l + 2 s_kl) / 2)
 *     Cov[sin_k, sin_l] = ee (dm cos(m_k - m_l) - dp cos(m_k + m_l)) / 2 - es_k es_l
 *     Cov[cos_k, cos_l] = ee (dm cos(m_k - m_l) + dp cos(m_k + m_l)) / 2 - ec_k ec_l
 *     Cov[sin_k, cos_l] = ee (dp sin(m_k + m_l) + dm sin(m_k - m_l)) / 2 - es_k ec_l
 *
 * laid out interleaved: M (N x 2A) = (es_k, ec_k), S (N x 2A x 2A), Vb (N x 2A) = (ec_k, -es_k).
 * tm_backward gives d/dmean (N x D) and d/dcov (N x D x D, nonzero only at the angle entries) for incoming
 * gM, gS, gVb (each may be NULL), with the formulas of trig._TrigMoments.backward. A at most 64. */
#define TM_MAX 64
typedef struct {
    double m[TM_MAX], v[TM_MAX], es[TM_MAX], ec[TM_MAX];
} tm_vec_t;

static void tm_prepare(int64_t D, int64_t A, const double *mean, const double *cov, const int64_t *it,
                       const double *e, tm_vec_t *t) {
    for (int64_t k = 0; k < A; k++) {
        t->m[k] = mean[it[k]];
        t->v[k] = cov[it[k] * D + it[k]];
        double damp = e[k] * exp(-0.5 * t->v[k]);
        t->es[k] = damp * sin(t->m[k]);
        t->ec[k] = damp * cos(t->m[k]);
    }
}

/* The (k, l) terms: dm cos / sin (m_k - m_l) and dp cos / sin (m_k + m_l), and ee = e_k e_l / 2 (s_kl
 * symmetrised). */
typedef struct { double cmin, cplus, smin, splus, ee; } tm_pair_t;

static inline tm_pair_t tm_pair(int64_t D, const double *cv, const int64_t *it, const double *e,
                                const tm_vec_t *t, int64_t k, int64_t l) {
    double skl = 0.5 * (cv[it[k] * D + it[l]] + cv[it[l] * D + it[k]]);
    double dm = exp(-0.5 * (t->v[k] + t->v[l] - 2.0 * skl));
    double dp = exp(-0.5 * (t->v[k] + t->v[l] + 2.0 * skl));
    tm_pair_t p = {dm * cos(t->m[k] - t->m[l]), dp * cos(t->m[k] + t->m[l]), dm * sin(t->m[k] - t->m[l]),
                   dp * sin(t->m[k] + t->m[l]), 0.5 * e[k] * e[l]};
    return p;
}

void tm_forward(int64_t N, int64_t D, int64_t A, const double *mean, const double *cov, const int64_t *it,
                const double *e, double *M, double *S, double *Vb) {
    const int64_t W = 2 * A;
    for (int64_t n = 0; n < N; n++) {
        const double *mu = mean + n * D, *cv = cov + n * D * D;
        double *Mn = M + n * W, *Sn = S + n * W * W, *Vn = Vb + n * W;
        tm_vec_t t;
        tm_prepare(D, A, mu, cv, it, e, &t);
        for (int64_t k = 0; k < A; k++) {
            Mn[2 * k] = t.es[k];
            Mn[2 * k + 1] = t.ec[k];
            Vn[2 * k] = t.ec[k];
            Vn[2 * k + 1] = -t.es[k];
        }
        for (int64_t k = 0; k < A; k++)
            for (int64_t l = k; l < A; l++) {
                tm_pair_t p = tm_pair(D, cv, it, e, &t, k, l);
                double ss = p.ee * (p.cmin - p.cplus) - t.es[k] * t.es[l];
                double cc = p.ee * (p.cmin + p.cplus) - t.ec[k] * t.ec[l];
                double sc = p.ee * (p.splus + p.smin) - t.es[k] * t.ec[l]; /* Cov[sin_k, cos_l] */
                double cs = p.ee * (p.splus - p.smin) - t.ec[k] * t.es[l]; /* Cov[cos_k, sin_l] */
                Sn[(2 * k) * W + 2 * l] = Sn[(2 * l) * W + 2 * k] = ss;
                Sn[(2 * k + 1) * W + 2 * l + 1] = Sn[(2 * l + 1) * W + 2 * k + 1] = cc;
                Sn[(2 * k) * W + 2 * l + 1] = Sn[(2 * l + 1) * W + 2 * k] = sc;
                Sn[(2 * k + 1) * W + 2 * l] = Sn[(2 * l) * W + 2 * k + 1] = cs;
            }
    }
}

void tm_backward(int64_t N, int64_t D, int64_t A, const double *mean, const double *cov, const int64_t *it,
                 const double *e, const double *gM, const double *gS, const double *gVb, double *gmean,
                 double *gcov) {
    const int64_t W = 2 * A;
    memset(gmean, 0, (size_t)(N * D) * sizeof(double));
    memset(gcov, 0, (size_t)(N * D * D) * sizeof(double));
    for (int64_t n = 0; n < N; n++) {
        const double *cv = cov + n * D * D;
        double *gc = gcov + n * D * D;
        tm_vec_t t;
        tm_prepare(D, A, mean + n * D, cv, it, e, &t);
        double g_es[TM_MAX] = {0}, g_ec[TM_MAX] = {0}, g_m[TM_MAX] = {0}, g_v[TM_MAX] = {0};
        for (int64_t k = 0; k < A; k++) {
            if (gM) {
                g_es[k] += gM[n * W + 2 * k];
                g_ec[k] += gM[n * W + 2 * k + 1];
            }
            if (gVb) {
                g_ec[k] += gVb[n * W + 2 * k];
                g_es[k] -= gVb[n * W + 2 * k + 1];
            }
        }
        if (gS) { /* every ordered (k, l): S[2k,2l] = ss_kl, S[2k+1,2l+1] = cc_kl, S[2k,2l+1] = sc_kl and
                   * S[2k+1,2l] = sc_lk, so sc_kl collects both gS[2k,2l+1] and gS[2l+1,2k] */
            const double *G = gS + n * W * W;
            for (int64_t k = 0; k < A; k++)
                for (int64_t l = 0; l < A; l++) {
                    double Gss = G[(2 * k) * W + 2 * l], Gcc = G[(2 * k + 1) * W + 2 * l + 1];
                    double Gsc = G[(2 * k) * W + 2 * l + 1] + G[(2 * l + 1) * W + 2 * k];
                    g_es[k] -= Gss * t.es[l] + Gsc * t.ec[l];
                    g_es[l] -= Gss * t.es[k];
                    g_ec[k] -= Gcc * t.ec[l];
                    g_ec[l] -= Gcc * t.ec[k] + Gsc * t.es[k];
                    tm_pair_t p = tm_pair(D, cv, it, e, &t, k, l);
                    double cmin = p.cmin, cplus = p.cplus, smin = p.smin, splus = p.splus;
                    double g_cmin = p.ee * (Gss + Gcc), g_cplus = p.ee * (Gcc - Gss), g_sin = p.ee * Gsc;
                    double g_dif = g_sin * cmin - g_cmin * smin, g_sum = g_sin * cplus - g_cplus * splus;
                    g_m[k] += g_dif + g_sum;
                    g_m[l] += g_sum - g_dif;
                    double gdm = g_cmin * cmin + g_sin * smin, gdp = g_cplus * cplus + g_sin * splus;
                    double gs = 0.5 * (gdm - gdp); /* s_kl enters symmetrised */
                    gc[it[k] * D + it[l]] += gs;
                    gc[it[l] * D + it[k]] += gs;
                    g_v[k] -= 0.5 * (gdm + gdp);
                    g_v[l] -= 0.5 * (gdm + gdp);
                }
        }
        for (int64_t k = 0; k < A; k++) { /* es = e exp(-v/2) sin m, ec = e exp(-v/2) cos m */
            g_m[k] += g_es[k] * t.ec[k] - g_ec[k] * t.es[k];
            g_v[k] -= 0.5 * (g_es[k] * t.es[k] + g_ec[k] * t.ec[k]);
            gmean[n * D + it[k]] = g_m[k];
            gc[it[k] * D + it[k]] += g_v[k];
        }
    }
}

/* ---- moments of the squash (transfer.pilco._squash._SquashMomentsFused) ------------------------------
 * u_a = c_a + h_a (9 sin x_a + sin 3 x_a) / 8 for x ~ N(mean, cov) (N items, F entries each): with the
 * 2F features y_k = sin(al_k x_a(k)) (k < F: al 1, a = k; k >= F: al 3, a = k - F), weights w_k (9 h / 8,
 * then h / 8), mu_k = al_k m_a, v_kl = al_k al_l s_a(k)a(l):
 *     E[y_k] = exp(-v_kk / 2) sin mu_k
 *     Cov[y_k, y_l] = (exp(g) expm1(v_kl) cos(mu_k - mu_l) - exp(g) expm1(-v_kl) cos(mu_k + mu_l)) / 2,
 *                     g = -(v_kk + v_ll) / 2   (exp(g + v) - exp(g) where v > 1, as _squash._exp_expm1)
 *     M = c + W E[y],  S = W Cov[y] W',  V = diagonal, V_aa = sum_k al_k w_k exp(-v_kk / 2) cos mu_k
 * (V the gain: Cov[x, u] = cov V). sq_backward: d/dmean (N x F), d/dcov (N x F x F) for incoming gM, gS,
 * gV (each may be NULL). F at most 32. */
#define SQ_MAX 32

static inline double sq_expexpm1(double g, double v) {
    return v > 1.0 ? exp(g + v) - exp(g) : exp(g) * expm1(v);
}

typedef struct {
    double mu[2 * SQ_MAX], vd[2 * SQ_MAX], damp[2 * SQ_MAX], w[2 * SQ_MAX], al[2 * SQ_MAX];
    int a[2 * SQ_MAX];
} sq_vec_t;

static void sq_prepare(int64_t F, const double *mean, const double *cov, const double *half, sq_vec_t *t) {
    for (int64_t k = 0; k < 2 * F; k++) {
        int a = (int)(k < F ? k : k - F);
        double al = k < F ? 1.0 : 3.0;
        t->a[k] = a;
        t->al[k] = al;
        t->mu[k] = al * mean[a];
        t->vd[k] = al * al * cov[a * F + a];
        t->damp[k] = exp(-0.5 * t->vd[k]);
        t->w[k] = (k < F ? 9.0 : 1.0) * half[a] / 8.0;
    }
}

void sq_forward(int64_t N, int64_t F, const double *mean, const double *cov, const double *centre,
                const double *half, double *M, double *S, double *V) {
    const int64_t K = 2 * F;
    for (int64_t n = 0; n < N; n++) {
        const double *mu = mean + n * F, *cv = cov + n * F * F;
        double *Mn = M + n * F, *Sn = S + n * F * F, *Vn = V + n * F * F;
        sq_vec_t t;
        sq_prepare(F, mu, cv, half, &t);
        memset(Sn, 0, (size_t)(F * F) * sizeof(double));
        memset(Vn, 0, (size_t)(F * F) * sizeof(double));
        for (int64_t a = 0; a < F; a++) Mn[a] = centre[a];
        for (int64_t k = 0; k < K; k++) {
            Mn[t.a[k]] += t.w[k] * t.damp[k] * sin(t.mu[k]);
            Vn[t.a[k] * F + t.a[k]] += t.al[k] * t.w[k] * t.damp[k] * cos(t.mu[k]);
        }
        for (int64_t k = 0; k < K; k++)
            for (int64_t l = k; l < K; l++) {
                int a = t.a[k], b = t.a[l];
                double v = t.al[k] * t.al[l] * 0.5 * (cv[a * F + b] + cv[b * F + a]);
                double g = -0.5 * (t.vd[k] + t.vd[l]);
                double sy = 0.5 * (sq_expexpm1(g, v) * cos(t.mu[k] - t.mu[l])
                                   - sq_expexpm1(g, -v) * cos(t.mu[k] + t.mu[l]));
                double c = t.w[k] * t.w[l] * sy;
                Sn[a * F + b] += c;
                if (l != k) Sn[b * F + a] += c;
            }
        for (int64_t a = 0; a < F; a++) /* exact symmetry (S_ab and S_ba summed in different orders) */
            for (int64_t b = a + 1; b < F; b++) Sn[a * F + b] = Sn[b * F + a] = 0.5 * (Sn[a * F + b] + Sn[b * F + a]);
    }
}

void sq_backward(int64_t N, int64_t F, const double *mean, const double *cov, const double *half,
                 const double *gM, const double *gS, const double *gV, double *gmean, double *gcov) {
    const int64_t K = 2 * F;
    memset(gmean, 0, (size_t)(N * F) * sizeof(double));
    memset(gcov, 0, (size_t)(N * F * F) * sizeof(double));
    for (int64_t n = 0; n < N; n++) {
        const double *cv = cov + n * F * F;
        double *gm = gmean + n * F, *gc = gcov + n * F * F;
        sq_vec_t t;
        sq_prepare(F, mean + n * F, cv, half, &t);
        double g_mu[2 * SQ_MAX] = {0}, g_vd[2 * SQ_MAX] = {0};
        for (int64_t k = 0; k < K; k++) {
            int a = t.a[k];
            double s = sin(t.mu[k]), c = cos(t.mu[k]);
            if (gM) { /* M_a += w damp sin mu */
                double gk = gM[n * F + a] * t.w[k];
                g_mu[k] += gk * t.damp[k] * c;
                g_vd[k] -= 0.5 * gk * t.damp[k] * s;
            }
            if (gV) { /* V_aa += al w damp cos mu */
                double gk = gV[n * F * F + a * F + a] * t.al[k] * t.w[k];
                g_mu[k] -= gk * t.damp[k] * s;
                g_vd[k] -= 0.5 * gk * t.damp[k] * c;
            }
        }
        if (gS) { /* every ordered (k, l) with the symmetrised incoming gradient */
            const double *G = gS + n * F * F;
            for (int64_t k = 0; k < K; k++)
                for (int64_t l = 0; l < K; l++) {
                    int a = t.a[k], b = t.a[l];
                    double gy = t.w[k] * t.w[l] * 0.5 * (G[a * F + b] + G[b * F + a]);
                    double v = t.al[k] * t.al[l] * 0.5 * (cv[a * F + b] + cv[b * F + a]);
                    double g = -0.5 * (t.vd[k] + t.vd[l]);
                    double e1 = sq_expexpm1(g, v), e2 = sq_expexpm1(g, -v);
                    double dif = t.mu[k] - t.mu[l], sum = t.mu[k] + t.mu[l];
                    double cd = cos(dif), cs = cos(sum), sd = sin(dif), ss = sin(sum);
                    double sy = 0.5 * (e1 * cd - e2 * cs);
                    double gv = gy * 0.5 * (exp(g + v) * cd + exp(g - v) * cs); /* d / d v_kl */
                    double gg = gy * sy;                                           /* d / d g */
                    g_mu[k] += gy * 0.5 * (-e1 * sd + e2 * ss);
                    g_mu[l] += gy * 0.5 * (e1 * sd + e2 * ss);
                    g_vd[k] -= 0.5 * gg;
                    g_vd[l] -= 0.5 * gg;
                    double gs = 0.5 * t.al[k] * t.al[l] * gv; /* s_ab enters symmetrised */
                    gc[a * F + b] += gs;
                    gc[b * F + a] += gs;
                }
        }
        for (int64_t k = 0; k < K; k++) {
            int a = t.a[k];
            gm[a] += t.al[k] * g_mu[k];
            gc[a * F + a] += t.al[k] * t.al[k] * g_vd[k];
        }
    }
}

/* ---- (I + A)^-1 and log det(I + A) for small symmetric PSD A (moment_match._SolveIPlus) ---------------
 * For each of N matrices A (D x D, contiguous, symmetric PSD): the Cholesky factor L of I + A with
 * L_ii² = 1 + delta_i, delta_i = A_ii - sum_{k<i} L_ik² (the Schur complements, formed from A and L's
 * off-diagonal, never as L_ii² - 1), log det(I + A) = sum log1p(delta_i) (delta clamped at -1/2, as
 * moment_match._logdet_i_plus), and B = (I + A)^-1 = L^-T L^-1. Returns 0, or 1 + the index of the first
 * matrix whose I + A is not positive definite. D at most 64. */
/* One matrix of sip_forward: B and *ld; returns 1 (B, *ld not written) when I + A is not PD. */
static int sip_one(int64_t D, const double *An, double *Bn, double *ld) {
    double L[64 * 64], Li[64 * 64];
    double acc_ld = 0.0;
    for (int64_t i = 0; i < D; i++) {
        for (int64_t j = 0; j < i; j++) {
            double s = 0.5 * (An[i * D + j] + An[j * D + i]);
            for (int64_t k = 0; k < j; k++) s -= L[i * D + k] * L[j * D + k];
            L[i * D + j] = s / L[j * D + j];
        }
        double delta = An[i * D + i];
        for (int64_t k = 0; k < i; k++) delta -= L[i * D + k] * L[i * D + k];
        if (!(1.0 + delta > 0.0)) return 1;
        L[i * D + i] = sqrt(1.0 + delta);
        acc_ld += log1p(delta > -0.5 ? delta : -0.5);
    }
    *ld = acc_ld;
    for (int64_t j = 0; j < D; j++) {
        Li[j * D + j] = 1.0 / L[j * D + j];
        for (int64_t i = j + 1; i < D; i++) {
            double s = 0.0;
            for (int64_t k = j; k < i; k++) s -= L[i * D + k] * Li[k * D + j];
            Li[i * D + j] = s / L[i * D + i];
        }
    }
    for (int64_t i = 0; i < D; i++)
        for (int64_t j = i; j < D; j++) {
            double s = 0.0;
            for (int64_t k = j; k < D; k++) s += Li[k * D + i] * Li[k * D + j];
            Bn[i * D + j] = Bn[j * D + i] = s;
        }
    return 0;
}

int sip_forward(int64_t N, int64_t D, const double *A, double *B, double *ld) {
    if (D > 64) return -1;
    int64_t first_bad = N + 1; /* 1 + the first matrix that is not positive definite */
#pragma omp parallel for num_threads(team()) schedule(static) if (N * D * D * D >= PARALLEL_ENTRIES * 4) reduction(min : first_bad)
    for (int64_t n = 0; n < N; n++)
        if (sip_one(D, A + n * D * D, B + n * D * D, ld + n) && n + 1 < first_bad) first_bad = n + 1;
    return first_bad <= N ? (int)first_bad : 0;
}

/* ---- the mean block of exact moment matching (moment_match._MeanBlock) --------------------------------
 * For each of N inputs (mean mu D, cov S D x D, symmetric) and E outputs a, with lengthscales l (D), signal
 * variance sf2, weights beta (m) and centres c (m x D, shared by the outputs when Ec = 1):
 *
 *     inn_i = (c_i - mu) / l,   A = diag(1/l) S diag(1/l),   B = (I + A)^-1,   ld = log det(I + A)
 *     t_i = B inn_i,   p_i = A' inn_i,   r_i = B p_i  (= inn_i - t_i, formed without the cancellation)
 *     q_i = exp(log sf2 - ld / 2 - inn_i . t_i / 2),   w_i = q_i beta_i,   M = sum_i w_i
 *     V = sum_i w_i t_i / l,   g_i = t_i . p_i / 2,   u_i = inn_i / l
 *
 * B and ld as sip_forward (Cholesky with the Schur complements, log1p). Shapes (contiguous): mean N x D,
 * cov N x D x D, centres N x Ec x m x D, ell N x E x D, sf2 N x E, beta N x E x m; out q, w, g N x E x m,
 * M, ld N x E, V N x E x D, u N x E x m x D, and (saved for mb_backward) B N x E x D x D, t, r
 * N x E x m x D. Returns 0, or 1 + the index n E + a of the first I + A that is not positive definite.
 * D at most 64. */
int mb_forward(int64_t N, int64_t E, int64_t Ec, int64_t m, int64_t D, const double *mean, const double *cov,
               const double *centres, const double *ell, const double *sf2, const double *beta, double *q,
               double *w, double *M, double *V, double *g, double *ld, double *u, double *B, double *t,
               double *r) {
    if (D > 64) return -1;
    int64_t first_bad = N * E + 1;
#pragma omp parallel for num_threads(team()) schedule(static) if (N * E * m * D * D >= PARALLEL_ENTRIES * 8) reduction(min : first_bad)
    for (int64_t k = 0; k < N * E; k++) {
        int64_t n = k / E, a = k % E;
        const double *mu = mean + n * D, *S = cov + n * D * D, *l = ell + k * D;
        const double *c = centres + (n * Ec + (Ec == 1 ? 0 : a)) * m * D, *bk = beta + k * m;
        double *Bk = B + k * D * D, A[64 * 64], il[64], inn[64], p[64];
        for (int64_t d = 0; d < D; d++) il[d] = 1.0 / l[d];
        for (int64_t d = 0; d < D; d++)
            for (int64_t e = 0; e < D; e++) A[d * D + e] = il[d] * S[d * D + e] * il[e];
        double ldk;
        if (sip_one(D, A, Bk, &ldk)) {
            if (k + 1 < first_bad) first_bad = k + 1;
            continue;
        }
        ld[k] = ldk;
        const double logc = log(sf2[k]) - 0.5 * ldk;
        double Mk = 0.0, *Vk = V + k * D;
        for (int64_t d = 0; d < D; d++) Vk[d] = 0.0;
        for (int64_t i = 0; i < m; i++) {
            const double *ci = c + i * D;
            double *ti = t + (k * m + i) * D, *ri = r + (k * m + i) * D, *ui = u + (k * m + i) * D;
            for (int64_t d = 0; d < D; d++) {
                inn[d] = (ci[d] - mu[d]) * il[d];
                ui[d] = inn[d] * il[d];
                ti[d] = p[d] = 0.0;
            }
            for (int64_t d = 0; d < D; d++) { /* t = B inn, p = A' inn (rows of B and A, in order) */
                const double x = inn[d], *Bd = Bk + d * D, *Ad = A + d * D;
                for (int64_t e = 0; e < D; e++) {
                    ti[e] += Bd[e] * x;
                    p[e] += Ad[e] * x;
                }
            }
            double s = 0.0, gp = 0.0;
            for (int64_t e = 0; e < D; e++) { ri[e] = 0.0; s += inn[e] * ti[e]; gp += ti[e] * p[e]; }
            for (int64_t d = 0; d < D; d++) { /* r = B p */
                const double x = p[d], *Bd = Bk + d * D;
                for (int64_t e = 0; e < D; e++) ri[e] += Bd[e] * x;
            }
            const double qi = exp(logc - 0.5 * s), wi = qi * bk[i];
            q[k * m + i] = qi;
            w[k * m + i] = wi;
            g[k * m + i] = 0.5 * gp;
            Mk += wi;
            for (int64_t d = 0; d < D; d++) Vk[d] += wi * ti[d] * il[d];
        }
        M[k] = Mk;
    }
    return first_bad <= N * E ? (int)first_bad : 0;
}

/* Gradients of mb_forward with respect to mean (N x D) and cov (N x D x D, symmetric) for incoming gq, gw,
 * gg (N x E x m), gM, gld (N x E), gV (N x E x D), each of which may be NULL (zero):
 *
 *     qb_i = gq_i + beta_i (gw_i + gM + gV . t_i / l),  cq_i = qb_i q_i,  z = B (gV / l)
 *     G_inn_i = -cq_i t_i + w_i z + gg_i r_i,           gmean = -sum_a sum_i G_inn_i / l
 *     G_A = sym((gld - sum_i cq_i / 2) B + sum_i (cq_i t_i t_i' + gg_i (t_i inn_i' - t_i r_i)) / 2
 *               - z (sum_i w_i t_i)'),                  gcov = sum_a G_A / (l l')
 *
 * (the t_i inn_i' term: g's direct dependence on A through p). Each thread keeps its own D x D and D
 * accumulators per input; the outputs are reduced over a in order. */
void mb_backward(int64_t N, int64_t E, int64_t Ec, int64_t m, int64_t D, const double *mean,
                 const double *centres, const double *ell, const double *beta, const double *q, const double *w,
                 const double *B, const double *t, const double *r, const double *gq, const double *gw,
                 const double *gg, const double *gM, const double *gld, const double *gV, double *gmean,
                 double *gcov, double *work) {
    /* work: N x E x (D x D + D) per-output partial gradients, reduced below */
#pragma omp parallel for num_threads(team()) schedule(static) if (N * E * m * D * D >= PARALLEL_ENTRIES * 8)
    for (int64_t k = 0; k < N * E; k++) {
        int64_t n = k / E, a = k % E;
        const double *mu = mean + n * D, *l = ell + k * D, *Bk = B + k * D * D;
        const double *c = centres + (n * Ec + (Ec == 1 ? 0 : a)) * m * D, *bk = beta + k * m;
        double *GA = work + k * (D * D + D), *Gm = GA + D * D;
        double il[64], z[64], gvl[64], swt[64], inn[64], Gi[64];
        for (int64_t d = 0; d < D; d++) {
            il[d] = 1.0 / l[d];
            gvl[d] = gV ? gV[k * D + d] * il[d] : 0.0;
            swt[d] = 0.0;
            Gm[d] = 0.0;
        }
        for (int64_t d = 0; d < D; d++) {
            double s = 0.0;
            for (int64_t e = 0; e < D; e++) s += Bk[d * D + e] * gvl[e];
            z[d] = s;
        }
        for (int64_t q2 = 0; q2 < D * D; q2++) GA[q2] = 0.0;
        const double gMk = gM ? gM[k] : 0.0;
        double sum_cq = 0.0;
        for (int64_t i = 0; i < m; i++) {
            const double *ti = t + (k * m + i) * D, *ri = r + (k * m + i) * D, *ci = c + i * D;
            double tv = 0.0;
            for (int64_t d = 0; d < D; d++) tv += gvl[d] * ti[d];
            const double qb = (gq ? gq[k * m + i] : 0.0) + bk[i] * ((gw ? gw[k * m + i] : 0.0) + gMk + tv);
            const double cq = qb * q[k * m + i], wi = w[k * m + i], ggi = gg ? gg[k * m + i] : 0.0;
            sum_cq += cq;
            for (int64_t d = 0; d < D; d++) {
                inn[d] = (ci[d] - mu[d]) * il[d];
                Gi[d] = -cq * ti[d] + wi * z[d] + ggi * ri[d];
                Gm[d] -= Gi[d] * il[d];
                swt[d] += wi * ti[d];
            }
            /* GA += (cq t t' + gg (t inn' - t r')) / 2 = t (cq t + gg (inn - r))' / 2, symmetrised below */
            for (int64_t d = 0; d < D; d++) {
                const double td = 0.5 * ti[d];
                double *row = GA + d * D;
                for (int64_t e = 0; e < D; e++) row[e] += td * (cq * ti[e] + ggi * (inn[e] - ri[e]));
            }
        }
        const double gl = (gld ? gld[k] : 0.0) - 0.5 * sum_cq;
        for (int64_t d = 0; d < D; d++)
            for (int64_t e = 0; e < D; e++) GA[d * D + e] += gl * Bk[d * D + e] - z[d] * swt[e];
        for (int64_t d = 0; d < D; d++) /* symmetrise, then to the covariance's scale */
            for (int64_t e = d; e < D; e++) {
                double s = 0.5 * (GA[d * D + e] + GA[e * D + d]) * il[d] * il[e];
                GA[d * D + e] = GA[e * D + d] = s;
            }
    }
    for (int64_t n = 0; n < N; n++) {
        double *gm = gmean + n * D, *gc = gcov + n * D * D;
        for (int64_t d = 0; d < D; d++) gm[d] = 0.0;
        for (int64_t q2 = 0; q2 < D * D; q2++) gc[q2] = 0.0;
        for (int64_t a = 0; a < E; a++) {
            const double *GA = work + (n * E + a) * (D * D + D), *Gm = GA + D * D;
            for (int64_t q2 = 0; q2 < D * D; q2++) gc[q2] += GA[q2];
            for (int64_t d = 0; d < D; d++) gm[d] += Gm[d];
        }
    }
}
