/* Decode-step kernels for parco.sampling's native backend (compiled at first use by parco.native).
 *
 * Every kernel works on a slice of Ps parts at once; activations are float32, row-major
 * (Ps, M, features), M = rows (batch x new positions). One call runs on the calling thread;
 * parco.sampling splits the parts over its Python threads (ctypes releases the GIL).
 *
 * Packed weights (parco.native.pack_*): for every part the (in K, out N) matrix is cut into
 * column blocks of NB = 64 (N padded with zero columns to a multiple of 64); block c holds
 *   fp32: K rows of 64 floats              (w[k][64c + j] at k*64 + j)
 *   bf16: K/2 rows of 64 pairs (k, k+1)    (w[k][64c + j] at (k/2)*128 + 2j + k%2)
 *   int8: as bf16, one byte per weight     (w[k][64c + j] = round(W / scale[64c + j]), |.| <= 127)
 * so a column block streams from memory as one contiguous run, and the bf16 pairs are the
 * operand layout of vdpbf16ps (two products per lane, float32 accumulation); the int8 pairs,
 * sign-extended to int16, that of vpdpwssd (AVX512-VNNI, int32 accumulation). int8 scales are
 * per output column (padded to 64c); the activations of every row are quantised to int16 with a
 * scale of their own (|q| <= I16_RANGE), so a row's result does not depend on the other rows.
 *
 * gemm epilogue, per output value: v = acc + bias; if gelu: v = gelu(v) (exact, erf);
 * if res: v = res + alpha * v.
 */
#include <immintrin.h>
#include <math.h>
#include <sched.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

#ifndef __AVX512F__
#error "parco native decode kernels need AVX-512 (the torch path is used instead)"
#endif

#define NB 64
#define MR_MAX 6

__m512 _ZGVeN16v_erff(__m512);   /* glibc libmvec: erff on 16 lanes */
__m512 _ZGVeN16v_expf(__m512);   /* glibc libmvec: expf on 16 lanes */

int parco_abi(void) { return 8; }

int parco_has_bf16(void) {
#ifdef __AVX512BF16__
    return 1;
#else
    return 0;
#endif
}

int parco_has_vnni(void) {
#ifdef __AVX512VNNI__
    return 1;
#else
    return 0;
#endif
}

typedef struct {
    const float *bias;   /* (N,) of this part or NULL */
    const float *res;    /* rows of the residual (stride ldy) or NULL */
    float alpha;
    int gelu;
    const float *wscale; /* int8: (N padded,) column scales of this part, else NULL */
    const float *xscale; /* int8: the tile's row scales, else NULL */
    int pf_every, pf_phase;   /* one-block tiles: prefetch the next block's rows k = pf_phase (mod pf_every) */
} epilogue;

static inline __m512 gelu16(__m512 v) {
    __m512 e = _ZGVeN16v_erff(_mm512_mul_ps(v, _mm512_set1_ps(0.70710678118654752f)));
    return _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5f), v), _mm512_add_ps(_mm512_set1_ps(1.0f), e));
}

/* A tile is MR rows x S column blocks (4 vectors of 16 each): MR * S * 4 <= 24 accumulators. Few
 * rows run several blocks at once: S separate sequential streams keep more memory requests in
 * flight than one (measured on 2 Xeon cores: one row, 6 streams ~1.5x the bandwidth of 1); a tile
 * of one block prefetches the next block alongside (a second stream). */
#define S_MAX 6
/* bf16 only: each stream of a multi-block tile also prefetches PF_AHEAD bytes ahead of its loads
 * (one row, paper weights, 2 threads: matmuls ~22-23 -> ~17.5-19 ms per step, 14-15 -> 17-19 GB/s;
 * a plain 2-thread read loop reaches ~20 GB/s on the same machine). The same prefetch in tile_f32
 * gained nothing (it is at that ceiling already). The loops over s and r are unrolled explicitly:
 * without it gcc kept the one-row 5- and 6-block tiles' accumulators on the stack (a load and a
 * store around every vdpbf16ps / vfmadd). */
#define PF_AHEAD 2048
#define UNROLL _Pragma("GCC unroll 8")
static const int S_OF_MR[MR_MAX + 1] = {0, 6, 3, 2, 1, 1, 1};

static inline __attribute__((always_inline)) void store_block(int MR, __m512 acc[MR_MAX][S_MAX][4], int s,
        float *y, long ldy, int c0, int N, const epilogue *ep) {
    for (int v = 0; v < 4; v++) {
        int left = N - c0 - 16 * v;
        if (left <= 0) break;
        __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1);
        __m512 b = ep->bias ? _mm512_maskz_loadu_ps(m, ep->bias + c0 + 16 * v) : _mm512_setzero_ps();
        for (int r = 0; r < MR; r++) {
            __m512 a = _mm512_add_ps(acc[r][s][v], b);
            if (ep->gelu) a = gelu16(a);
            if (ep->res) a = _mm512_fmadd_ps(_mm512_set1_ps(ep->alpha), a,
                                             _mm512_maskz_loadu_ps(m, ep->res + r * ldy + c0 + 16 * v));
            _mm512_mask_storeu_ps(y + r * ldy + c0 + 16 * v, m, a);
        }
    }
}

/* One-block tiles prefetch the next block's row k at every pf_every-th k (see PART_TILES); pf counts down. */
static inline __attribute__((always_inline)) int pf_due(int *pf, const epilogue *ep) {
    if (--*pf) return 0;
    *pf = ep->pf_every;
    return 1;
}

/* ---- fp32 ------------------------------------------------------------------------------ */
static inline __attribute__((always_inline)) void tile_f32(int MR, int S, int K, const float *x, long ldx,
        const float *w, float *y, long ldy, int c0, int N, const epilogue *ep) {
    __m512 acc[MR_MAX][S_MAX][4];
    UNROLL for (int r = 0; r < MR; r++)
        for (int s = 0; s < S; s++)
            for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_setzero_ps();
    int pf = ep->pf_phase + 1;
    for (int k = 0; k < K; k++)
        UNROLL for (int s = 0; s < S; s++) {
            __m512 wv[4];
            for (int v = 0; v < 4; v++) wv[v] = _mm512_loadu_ps(w + ((size_t)s * K + k) * NB + 16 * v);
            if (S == 1 && pf_due(&pf, ep))   /* a second stream: the next block's row k (paper weights, 8 rows: 98 -> 71 ms) */
                for (int v = 0; v < 4; v++) _mm_prefetch((const char *)(w + ((size_t)K + k) * NB + 16 * v), _MM_HINT_T1);
            UNROLL for (int r = 0; r < MR; r++) {
                __m512 xb = _mm512_set1_ps(x[r * ldx + k]);
                for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_fmadd_ps(xb, wv[v], acc[r][s][v]);
            }
        }
    for (int s = 0; s < S; s++) store_block(MR, acc, s, y, ldy, c0 + s * NB, N, ep);
}

/* every (MR, S) pair with S <= S_OF_MR[MR], as compile-time constants */
#define DISPATCH(FN, mr, s, ...) switch (mr * 8 + s) { \
    case 9: FN(1, 1, __VA_ARGS__); break; case 10: FN(1, 2, __VA_ARGS__); break; \
    case 11: FN(1, 3, __VA_ARGS__); break; case 12: FN(1, 4, __VA_ARGS__); break; \
    case 13: FN(1, 5, __VA_ARGS__); break; case 14: FN(1, 6, __VA_ARGS__); break; \
    case 17: FN(2, 1, __VA_ARGS__); break; case 18: FN(2, 2, __VA_ARGS__); break; \
    case 19: FN(2, 3, __VA_ARGS__); break; case 25: FN(3, 1, __VA_ARGS__); break; \
    case 26: FN(3, 2, __VA_ARGS__); break; case 33: FN(4, 1, __VA_ARGS__); break; \
    case 41: FN(5, 1, __VA_ARGS__); break; default: FN(6, 1, __VA_ARGS__); }

/* The tiles of part p: row tiles of up to MR_MAX rows, S_OF_MR blocks per tile. With one row tile
 * S blocks stream at once; with several, one block at a time serves every row tile (it stays in L2)
 * and each of the T row tiles prefetches every T-th row of the next block, so the next block streams
 * in during all of this block's tiles instead of during the first one only (fp32, 650 MB of paper
 * weight shapes, one thread: 16 rows 87 -> 76 ms, 32 rows 129 -> 109, 49 rows 177 -> 155; 1 row same). */
#define PART_TILES(TILE, XROW, LDX, WSCALE, XSCALE)                                                     \
    do {                                                                                               \
        int group = M <= MR_MAX ? S_OF_MR[M] : 1, n_tiles = (M + MR_MAX - 1) / MR_MAX;                 \
        for (int c0 = 0; c0 < nb; c0 += group)                                                         \
            for (int m0 = 0; m0 < M; m0 += MR_MAX) {                                                   \
                int mr = M - m0 < MR_MAX ? M - m0 : MR_MAX;                                            \
                size_t row = (size_t)p * M + m0;                                                       \
                epilogue ep = {bias ? bias + (size_t)p * N : NULL, res ? res + row * N : NULL, alpha, gelu,  \
                               WSCALE, XSCALE, n_tiles, m0 / MR_MAX};                                  \
                for (int c = c0; c < c0 + group && c < nb;) {                                          \
                    int s = nb - c < S_OF_MR[mr] ? nb - c : S_OF_MR[mr];                               \
                    s = c0 + group - c < s ? c0 + group - c : s;                                       \
                    DISPATCH(TILE, mr, s, K, XROW, LDX, wp + (size_t)K * NB * c, y + row * N, N, c * NB, N, &ep) \
                    c += s;                                                                            \
                }                                                                                      \
            }                                                                                          \
    } while (0)

/* y (Ps, M, N) = epilogue(x (Ps, M, K) @ W_p); w: packed parts, wstride elements apart;
 * bias (Ps, N) or NULL; res (Ps, M, N) or NULL. */
void parco_gemm_f32(int Ps, int M, int K, int N, const float *x, const float *w, long wstride,
                    const float *bias, int gelu, const float *res, float alpha, float *y) {
    int nb = (N + NB - 1) / NB;
    for (int p = 0; p < Ps; p++) {
        const float *wp = w + (size_t)p * wstride;
        PART_TILES(tile_f32, x + row * K, K, NULL, NULL);
    }
}

/* ---- bf16 weights, bf16-rounded activations, float32 accumulation (vdpbf16ps) ------------ */
#ifdef __AVX512BF16__
static inline __attribute__((always_inline)) void tile_bf16(int MR, int S, int K, const uint32_t *xp, long ldx,
        const uint16_t *w, float *y, long ldy, int c0, int N, const epilogue *ep) {
    __m512 acc[MR_MAX][S_MAX][4];
    UNROLL for (int r = 0; r < MR; r++)
        for (int s = 0; s < S; s++)
            for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_setzero_ps();
    int pf = ep->pf_phase + 1;
    for (int kk = 0; kk < K / 2; kk++)
        UNROLL for (int s = 0; s < S; s++) {
            __m512bh wv[4];
            for (int v = 0; v < 4; v++)
                wv[v] = (__m512bh)_mm512_loadu_si512((const void *)(w + ((size_t)s * K + (size_t)kk * 2) * NB + 32 * v));
            if (S == 1) {   /* a second stream, as in tile_f32 */
                if (pf_due(&pf, ep))
                    for (int v = 0; v < 4; v++)
                        _mm_prefetch((const char *)(w + ((size_t)K + (size_t)kk * 2) * NB + 32 * v), _MM_HINT_T1);
            } else        /* several streams: each prefetches ahead of its own loads */
                for (int v = 0; v < 4; v++)
                    _mm_prefetch((const char *)(w + ((size_t)s * K + (size_t)kk * 2) * NB + 32 * v) + PF_AHEAD,
                                 _MM_HINT_T0);
            UNROLL for (int r = 0; r < MR; r++) {
                __m512bh xb = (__m512bh)_mm512_set1_epi32((int)xp[r * ldx + kk]);
                for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_dpbf16_ps(acc[r][s][v], xb, wv[v]);
            }
        }
    for (int s = 0; s < S; s++) store_block(MR, acc, s, y, ldy, c0 + s * NB, N, ep);
}

static inline uint16_t bf16_round(float f) {   /* round to nearest even, like torch's .to(bfloat16) */
    union { float f; uint32_t u; } c = {f};
    if ((c.u & 0x7f800000u) == 0x7f800000u) return (uint16_t)((c.u >> 16) | ((c.u & 0xffff) ? 0x40 : 0));
    return (uint16_t)((c.u + 0x7fffu + ((c.u >> 16) & 1u)) >> 16);
}

static __thread uint16_t *xbuf;
static __thread size_t xcap;

int parco_gemm_bf16(int Ps, int M, int K, int N, const float *x, const uint16_t *w, long wstride,
                    const float *bias, int gelu, const float *res, float alpha, float *y) {
    size_t need = (size_t)M * K;
    int nb = (N + NB - 1) / NB;
    if (need > xcap) {
        uint16_t *nbuf = realloc(xbuf, need * sizeof(uint16_t));
        if (!nbuf) return -1;
        xbuf = nbuf;
        xcap = need;
    }
    for (int p = 0; p < Ps; p++) {
        const float *xs = x + (size_t)p * M * K;
        for (size_t i = 0; i < need; i++) xbuf[i] = bf16_round(xs[i]);
        const uint16_t *wp = w + (size_t)p * wstride;
        PART_TILES(tile_bf16, (const uint32_t *)(xbuf + (size_t)m0 * K), K / 2, NULL, NULL);
    }
    return 0;
}
#else
int parco_gemm_bf16(int Ps, int M, int K, int N, const float *x, const uint16_t *w, long wstride,
                    const float *bias, int gelu, const float *res, float alpha, float *y) {
    return -2;
}
#endif

/* ---- int8 weights, int16 activations, int32 accumulation (vpdpwssd) ----------------------- */
/* I16_RANGE * 127 * K < 2^31 for K <= I8_MAX_K (parco.native.pack refuses wider inputs) */
#define I16_RANGE 4095
#define I8_MAX_K 4096
int parco_i8_limits(int *max_k, int *i16_range) { *max_k = I8_MAX_K; *i16_range = I16_RANGE; return 0; }
#ifdef __AVX512VNNI__
static inline __attribute__((always_inline)) void tile_i8(int MR, int S, int K, const uint32_t *xp, long ldx,
        const int8_t *w, float *y, long ldy, int c0, int N, const epilogue *ep) {
    __m512i acc[MR_MAX][S_MAX][4];
    UNROLL for (int r = 0; r < MR; r++)
        for (int s = 0; s < S; s++)
            for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_setzero_si512();
    int pf = ep->pf_phase + 1;
    for (int kk = 0; kk < K / 2; kk++)
        UNROLL for (int s = 0; s < S; s++) {
            const int8_t *wr = w + ((size_t)s * K + (size_t)kk * 2) * NB;    /* 128 bytes: 2 lines */
            __m512i wv[4];
            for (int v = 0; v < 4; v++) wv[v] = _mm512_cvtepi8_epi16(_mm256_loadu_si256((const __m256i *)(wr + 32 * v)));
            if (S == 1) {   /* a second stream, as in tile_f32 */
                if (pf_due(&pf, ep))
                    for (int v = 0; v < 2; v++) _mm_prefetch((const char *)(wr + (size_t)K * NB + 64 * v), _MM_HINT_T1);
            } else
                for (int v = 0; v < 2; v++) _mm_prefetch((const char *)(wr + 64 * v) + PF_AHEAD, _MM_HINT_T0);
            UNROLL for (int r = 0; r < MR; r++) {
                __m512i xb = _mm512_set1_epi32((int)xp[r * ldx + kk]);
                for (int v = 0; v < 4; v++) acc[r][s][v] = _mm512_dpwssd_epi32(acc[r][s][v], xb, wv[v]);
            }
        }
    __m512 f[MR_MAX][S_MAX][4];
    UNROLL for (int r = 0; r < MR; r++)
        for (int s = 0; s < S; s++)
            for (int v = 0; v < 4; v++)
                f[r][s][v] = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][s][v]),
                                           _mm512_mul_ps(_mm512_loadu_ps(ep->wscale + c0 + s * NB + 16 * v),
                                                         _mm512_set1_ps(ep->xscale[r])));
    for (int s = 0; s < S; s++) store_block(MR, f, s, y, ldy, c0 + s * NB, N, ep);
}

static __thread int16_t *qbuf;
static __thread float *qscale;
static __thread size_t qcap, qrows;

/* y (Ps, M, N) = epilogue(x (Ps, M, K) @ (scale * W_p)); w: packed int8 parts, wstride bytes apart;
 * scale (Ps, N padded to 64), sstride floats apart. Returns -1 without memory, -3 for a K it cannot sum. */
int parco_gemm_i8(int Ps, int M, int K, int N, const float *x, const int8_t *w, long wstride, const float *scale,
                  long sstride, const float *bias, int gelu, const float *res, float alpha, float *y) {
    size_t need = (size_t)M * K;
    int nb = (N + NB - 1) / NB;
    if (K > I8_MAX_K || K % 2) return -3;
    if (need > qcap) {
        int16_t *nbuf = realloc(qbuf, need * sizeof(int16_t));
        if (!nbuf) return -1;
        qbuf = nbuf;
        qcap = need;
    }
    if ((size_t)M > qrows) {
        float *nsc = realloc(qscale, (size_t)M * sizeof(float));
        if (!nsc) return -1;
        qscale = nsc;
        qrows = M;
    }
    for (int p = 0; p < Ps; p++) {
        for (int m = 0; m < M; m++) {       /* per row: q = round(x / s), s = max|x| / I16_RANGE */
            const float *xr = x + ((size_t)p * M + m) * K;
            float amax = 0.0f;
            for (int k = 0; k < K; k++) amax = fabsf(xr[k]) > amax ? fabsf(xr[k]) : amax;
            float sc = amax > 0.0f ? amax / I16_RANGE : 1.0f, inv = 1.0f / sc;
            qscale[m] = sc;
            for (int k = 0; k < K; k++) qbuf[(size_t)m * K + k] = (int16_t)lrintf(xr[k] * inv);
        }
        const int8_t *wp = w + (size_t)p * wstride;
        PART_TILES(tile_i8, (const uint32_t *)(qbuf + (size_t)m0 * K), K / 2, scale + (size_t)p * sstride,
                   qscale + m0);
    }
    return 0;
}
#else
int parco_gemm_i8(int Ps, int M, int K, int N, const float *x, const int8_t *w, long wstride, const float *scale,
                  long sstride, const float *bias, int gelu, const float *res, float alpha, float *y) {
    return -2;
}
#endif

/* ---- LayerNorm over the last axis with per-part affine: y = (x - mean) / sqrt(var + eps) * g + b */
void parco_layernorm(int Ps, int M, int D, const float *x, const float *g, const float *b, float eps, float *y) {
    for (int p = 0; p < Ps; p++) {
        const float *gp = g + (size_t)p * D, *bp = b + (size_t)p * D;
        for (int m = 0; m < M; m++) {
            const float *xr = x + ((size_t)p * M + m) * D;
            float *yr = y + ((size_t)p * M + m) * D;
            double s = 0.0, ss = 0.0;
            for (int j = 0; j < D; j++) s += xr[j];
            float mean = (float)(s / D);
            for (int j = 0; j < D; j++) { float c = xr[j] - mean; ss += (double)c * c; }
            float inv = 1.0f / sqrtf((float)(ss / D) + eps);
            for (int j = 0; j < D; j++) yr[j] = (xr[j] - mean) * inv * gp[j] + bp[j];
        }
    }
}

/* ---- coordination input: row m of part p = concat over q != p (canonical order) of src[q][m] */
void parco_others(int P, int p0, int Ps, int M, int D, const float *src, float *out) {
    for (int p = p0; p < p0 + Ps; p++)
        for (int m = 0; m < M; m++) {
            float *o = out + ((size_t)(p - p0) * M + m) * (size_t)(P - 1) * D;
            for (int q = 0; q < P; q++) {
                if (q == p) continue;
                const float *s = src + ((size_t)q * M + m) * D;
                for (int j = 0; j < D; j++) *o++ = s[j];
            }
        }
}

/* ---- causal attention over the KV cache -----------------------------------------------------
 * qkv (Ps, B, n, 3, H, hd): the new positions pos..pos+n-1 of Ps parts; their keys and values
 * are written into kv (2, P_all, B, H, T, hd) at part offset p0, then every query j attends to
 * cache positions 0..pos+j. out (Ps, B, n, H, hd). */
void parco_attend(int P_all, int p0, int Ps, int B, int n, int H, int hd, int T, int pos,
                  const float *qkv, float *kv, float *out) {
    size_t plane = (size_t)P_all * B * H * T * hd;
    float scale = 1.0f / sqrtf((float)hd);
    float s[T > 0 ? T : 1];
    for (int p = 0; p < Ps; p++)
        for (int b = 0; b < B; b++)
            for (int h = 0; h < H; h++) {
                size_t head = ((((size_t)(p0 + p) * B + b) * H + h) * T) * hd;
                float *kc = kv + head, *vc = kv + plane + head;
                for (int j = 0; j < n; j++) {
                    const float *r = qkv + ((((size_t)p * B + b) * n + j) * 3) * H * hd;
                    for (int e = 0; e < hd; e++) {
                        kc[(size_t)(pos + j) * hd + e] = r[(size_t)(H + h) * hd + e];
                        vc[(size_t)(pos + j) * hd + e] = r[(size_t)(2 * H + h) * hd + e];
                    }
                }
                for (int j = 0; j < n; j++) {
                    const float *q = qkv + ((((size_t)p * B + b) * n + j) * 3) * H * hd + (size_t)h * hd;
                    int L = pos + j + 1;
                    float mx = -INFINITY;
                    for (int t = 0; t < L; t++) {
                        float a = 0.0f;
                        for (int e = 0; e < hd; e++) a += q[e] * kc[(size_t)t * hd + e];
                        s[t] = a * scale;
                        mx = s[t] > mx ? s[t] : mx;
                    }
                    float tot = 0.0f;
                    for (int t = 0; t < L; t += 16) {
                        int left = L - t;
                        __mmask16 m = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1);
                        __m512 e = _ZGVeN16v_expf(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, s + t), _mm512_set1_ps(mx)));
                        e = _mm512_maskz_mov_ps(m, e);
                        _mm512_mask_storeu_ps(s + t, m, e);
                        tot += _mm512_reduce_add_ps(e);
                    }
                    float inv = 1.0f / tot;
                    float *o = out + (((size_t)p * B + b) * n + j) * H * hd + (size_t)h * hd;
                    for (int e = 0; e < hd; e++) o[e] = 0.0f;
                    for (int t = 0; t < L; t++) {
                        float wgt = s[t] * inv;
                        for (int e = 0; e < hd; e++) o[e] += wgt * vc[(size_t)t * hd + e];
                    }
                }
            }
}

/* ---- one whole layer (coordination step, then the block) for the parts p0..p0+Ps-1 ----------
 * The same ops as the calls above, in one call (parco_layers runs all layers of a step). Intermediate
 * activations live in a per-thread scratch buffer. */
typedef struct {
    const void *w;           /* packed weights of all parts (float32, bf16 or int8 by layer_t.wtype) */
    long stride;             /* elements from one part's weights to the next */
    const float *bias;       /* (P, N) or NULL */
    const float *scale;      /* int8: (P, N padded to 64) column scales, else NULL */
    int K, N;
} lin_t;

typedef struct {
    int P, p0, Ps, M, B, n, pos, H, T, d, wtype, n_fuse, paper;   /* wtype: 0 fp32, 1 bf16, 2 int8 */
    float alpha, eps_ln1, eps_ln2, eps_coord, eps_next;
    const float *ln1_g, *ln1_b, *ln2_g, *ln2_b;
    lin_t qkv, proj, fc, fc2;
    const float *coord_g, *coord_b;   /* this layer's pre-fuse LayerNorm; NULL: no coordination step */
    lin_t fuse[4];
    const float *next_g, *next_b;     /* the next layer's pre-fuse LayerNorm (code variant) or NULL */
    const float *x;                   /* (Ps, M, d) the parts' streams */
    const float *src;                 /* (P, M, d) every part's coordination input, or NULL */
    float *kv;                        /* (2, P, B, H, T, hd) this layer's cache */
    float *out;                       /* (Ps, M, d) */
    float *src_next;                  /* (Ps, M, d) the next layer's coordination input, or NULL */
} layer_t;

static __thread float *scratch;
static __thread size_t scratch_cap;

static int lin_run(const layer_t *a, const lin_t *l, const float *x, int gelu, const float *res, float alpha,
                   float *y) {
    const float *bias = l->bias ? l->bias + (size_t)a->p0 * l->N : NULL;
    if (a->wtype == 2) {
        long sstride = (long)((l->N + NB - 1) / NB) * NB;
        return parco_gemm_i8(a->Ps, a->M, l->K, l->N, x, (const int8_t *)l->w + (size_t)a->p0 * l->stride, l->stride,
                             l->scale + (size_t)a->p0 * sstride, sstride, bias, gelu, res, alpha, y) ? -1 : 0;
    }
    if (a->wtype == 1)
        return parco_gemm_bf16(a->Ps, a->M, l->K, l->N, x, (const uint16_t *)l->w + (size_t)a->p0 * l->stride,
                               l->stride, bias, gelu, res, alpha, y);
    parco_gemm_f32(a->Ps, a->M, l->K, l->N, x, (const float *)l->w + (size_t)a->p0 * l->stride, l->stride,
                   bias, gelu, res, alpha, y);
    return 0;
}

int parco_layer(const layer_t *a) {
    int d = a->d, Ps = a->Ps, M = a->M, p0 = a->p0;
    size_t rows = (size_t)Ps * M;
    int wide = a->fc.N > 3 * d ? a->fc.N : 3 * d;
    for (int j = 0; a->coord_g && j < a->n_fuse; j++) {
        if (a->fuse[j].N > wide) wide = a->fuse[j].N;
        if (a->fuse[j].K > wide) wide = a->fuse[j].K;
    }
    size_t need = rows * ((size_t)3 * d + 2 * (size_t)wide);
    if (need > scratch_cap) {
        float *nbuf = realloc(scratch, need * sizeof(float));
        if (!nbuf) return -1;
        scratch = nbuf;
        scratch_cap = need;
    }
    float *xc = scratch, *x2 = xc + rows * d, *h = x2 + rows * d, *u = h + rows * d, *v = u + rows * wide;
    const float *x = a->x;
    if (a->coord_g) {
        parco_others(a->P, p0, Ps, M, d, a->src, u);
        float *in = u, *o = v;
        for (int j = 0; j < a->n_fuse - 1; j++) {
            if (lin_run(a, &a->fuse[j], in, 1, NULL, 1.0f, o)) return -1;
            float *t = in; in = o; o = t;
        }
        const lin_t *last = &a->fuse[a->n_fuse - 1];
        if (a->paper) {
            if (lin_run(a, last, in, 1, x, a->alpha, o)) return -1;
            parco_layernorm(Ps, M, d, o, a->coord_g + (size_t)p0 * d, a->coord_b + (size_t)p0 * d, a->eps_coord, xc);
        } else if (lin_run(a, last, in, 1, a->src + (size_t)p0 * M * d, a->alpha, xc)) {
            return -1;
        }
        x = xc;
    }
    parco_layernorm(Ps, M, d, x, a->ln1_g + (size_t)p0 * d, a->ln1_b + (size_t)p0 * d, a->eps_ln1, h);
    if (lin_run(a, &a->qkv, h, 0, NULL, 1.0f, u)) return -1;                       /* (rows, 3d) */
    parco_attend(a->P, p0, Ps, a->B, a->n, a->H, d / a->H, a->T, a->pos, u, a->kv, h);
    if (lin_run(a, &a->proj, h, 0, x, 1.0f, x2)) return -1;                        /* x + attn */
    parco_layernorm(Ps, M, d, x2, a->ln2_g + (size_t)p0 * d, a->ln2_b + (size_t)p0 * d, a->eps_ln2, h);
    if (lin_run(a, &a->fc, h, 1, NULL, 1.0f, u)) return -1;                        /* (rows, 4d) */
    if (lin_run(a, &a->fc2, u, 0, x2, 1.0f, a->out)) return -1;                    /* x + mlp */
    if (a->src_next)
        parco_layernorm(Ps, M, d, a->out, a->next_g + (size_t)p0 * d, a->next_b + (size_t)p0 * d, a->eps_next,
                        a->src_next);
    return 0;
}

/* ---- several layers in one call per part slice ----------------------------------------------
 * Every slice's thread calls parco_layers with its own layer_t per layer (outputs in buffers
 * shared by the slices); after each layer but the last the threads meet at a spinning barrier,
 * since layer i+1's coordination input is every slice's output of layer i. One hand-off per step
 * instead of one per layer (a sleeping thread's wake-up per layer cost more than the spin). Once
 * `failed` is set (a slice's layer failed here, or its caller failed before reaching this call) no
 * thread waits at the barrier any more and the remaining layers are skipped, so no thread hangs; a
 * slice returns -1 when it saw the failure (the caller raises from the failing slice). */
typedef struct {
    int count, gen, n, failed;   /* zeroed by the caller; n: threads that meet */
} parco_barrier;

static void barrier_wait(parco_barrier *b) {
    int g = __atomic_load_n(&b->gen, __ATOMIC_ACQUIRE);
    if (__atomic_add_fetch(&b->count, 1, __ATOMIC_ACQ_REL) == b->n) {
        __atomic_store_n(&b->count, 0, __ATOMIC_RELAXED);
        __atomic_store_n(&b->gen, g + 1, __ATOMIC_RELEASE);
        return;
    }
    for (long spins = 0; __atomic_load_n(&b->gen, __ATOMIC_ACQUIRE) == g
                         && !__atomic_load_n(&b->failed, __ATOMIC_ACQUIRE); spins++) {
        _mm_pause();
        if (spins > 1000) sched_yield();   /* ~0.1 ms: the other thread may have lost its core, let it run */
    }
}

int parco_layers(const layer_t *a, int n_layers, parco_barrier *b) {
    for (int i = 0; i < n_layers; i++) {
        if (!__atomic_load_n(&b->failed, __ATOMIC_ACQUIRE) && parco_layer(&a[i]))
            __atomic_store_n(&b->failed, 1, __ATOMIC_RELEASE);
        if (i + 1 < n_layers) barrier_wait(b);
    }
    return __atomic_load_n(&b->failed, __ATOMIC_ACQUIRE) ? -1 : 0;
}
