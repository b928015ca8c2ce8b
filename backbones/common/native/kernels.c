/* Fused float32 CPU kernels for inference (no autograd), called through ctypes by
 * backbones/common/native/__init__.py. Each function works on a range of independent items, so the
 * caller splits the items over threads (ctypes releases the GIL during the call). The caller checks
 * shapes, strides and dtypes; nothing here allocates.
 *
 * Vectors are GCC/Clang vector extensions of 8 and 16 float lanes; with -march=native the compiler maps
 * them to AVX-512 or AVX2 registers (16 lanes as two AVX2 registers), or to narrower units elsewhere. Denormals are flushed inside each call and the
 * caller's floating-point control word is restored before returning.
 */
#include <stdint.h>
#include <string.h>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define SAVE_AND_FLUSH_DENORMALS() const unsigned int saved_csr = _mm_getcsr(); _mm_setcsr(saved_csr | 0x8040)
#define RESTORE_DENORMALS() _mm_setcsr(saved_csr)
#else
#define SAVE_AND_FLUSH_DENORMALS() do {} while (0)
#define RESTORE_DENORMALS() do {} while (0)
#endif

typedef float v8 __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));

static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }
static inline v8 splat8(float x) { v8 v = {x, x, x, x, x, x, x, x}; return v; }

typedef float v16 __attribute__((vector_size(64)));
static inline v16 load16(const float *p) { v16 v; memcpy(&v, p, sizeof v); return v; }
static inline void store16(float *p, v16 v) { memcpy(p, &v, sizeof v); }
static inline v16 splat16(float x) { v16 v = {x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; return v; }

static inline v8 select8(v8i mask, v8 a, v8 b) { /* mask lanes are all ones or all zeros */
    v8i ai, bi;
    memcpy(&ai, &a, sizeof a);
    memcpy(&bi, &b, sizeof b);
    const v8i ri = (mask & ai) | (~mask & bi);
    v8 r;
    memcpy(&r, &ri, sizeof r);
    return r;
}

/* e^x for x in [-87, 88]: x = k·ln2 + r with k the nearest integer to x/ln2 (|r| ≤ ln2/2, ln2 split in
 * two parts so that r is exact), e^r by Cephes' degree-6 expf polynomial, 2^k written into the exponent
 * bits. Relative error about 1e-7. */
static inline v8 exp8(v8 x) {
    const v8 round_shift = splat8(12582912.0f); /* 1.5·2^23: adding and subtracting rounds to an integer */
    const v8 k = (x * 1.44269504088896341f + round_shift) - round_shift;
    const v8 r = (x - k * 0.693359375f) + k * 2.12194440e-4f;
    v8 p = r * 1.9875691500e-4f + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    const v8i bits = (__builtin_convertvector(k, v8i) + 127) << 23;
    v8 scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

/* ------------------------------------------------------------------------------------------ Mish */

/* mish(x) = x·tanh(softplus(x)) = x / (1 + 2/n), n = eˣ(eˣ + 2), with x clamped to [−80, 20] inside the
 * exponential (above 20 the ratio is 1 in float32; below −80 the value is below 1.5e-33), as the
 * PyTorch inference form in backbones/common/layers.py. out may be x. */
static inline v8 mish8(v8 x) {
    const v8 lo = splat8(-80.0f), hi = splat8(20.0f);
    v8 c = select8(x < lo, lo, x);
    c = select8(c > hi, hi, c);
    const v8 e = exp8(c);
    const v8 half_n = e + 0.5f * e * e;
    return x / (1.0f + 1.0f / half_n);
}

void ef_mish_f32(const float *x, float *out, int64_t n) {
    SAVE_AND_FLUSH_DENORMALS();
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) store8(out + i, mish8(load8(x + i)));
    if (i < n) { /* the tail through one padded vector */
        float tail[8] = {0};
        memcpy(tail, x + i, (size_t)(n - i) * sizeof(float));
        store8(tail, mish8(load8(tail)));
        memcpy(out + i, tail, (size_t)(n - i) * sizeof(float));
    }
    RESTORE_DENORMALS();
}

/* ------------------------------------------------------------------ row attention, relative positions */

#define KEY_BLOCK 64 /* keys per register block of the logit loop: four 16-lane vectors */
#define MAX_HEAD_DIM 64

/* One 16-key block of logits_row, keys j0 .. j0+15 (every block size computes each lane alike). */
static inline v16 logits16(const float *qi, const float *kt, int64_t kt_stride, const float *kr, const float *qr,
                           int64_t table_stride, int64_t d, int64_t j0) {
    v16 acc = {0};
    for (int64_t c = 0; c < d; ++c) {
        const v16 k = load16(kt + c * kt_stride + j0);
        acc += kr ? splat16(qi[c]) * (k + load16(kr + c * table_stride + j0)) + k * load16(qr + c * table_stride + j0)
                  : splat16(qi[c]) * k;
    }
    return acc;
}

/* logit[j] = q_i·k_j + q_i·k^r[j] + k_j·q^r[j] for j < W, where kt is the item's keys transposed
 * (d rows of stride kt_stride) and kr, qr are the (d, 2W−1) tables already offset to row i's first
 * offset (W−1−i), so that key j uses column j. Without tables (kr == 0) only q_i·k_j. Blocks of 64
 * keys (four independent accumulators), then of 16, the last one overlapping its neighbour. */
static void logits_row(const float *qi, const float *kt, int64_t kt_stride, const float *kr, const float *qr,
                       int64_t table_stride, int64_t W, int64_t d, float *logit) {
    int64_t j0 = 0;
    for (; j0 + KEY_BLOCK <= W; j0 += KEY_BLOCK) {
        v16 a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};
        for (int64_t c = 0; c < d; ++c) {
            const v16 qc = splat16(qi[c]);
            const float *ktc = kt + c * kt_stride + j0;
            const v16 k0 = load16(ktc), k1 = load16(ktc + 16), k2 = load16(ktc + 32), k3 = load16(ktc + 48);
            if (kr) {
                const float *krc = kr + c * table_stride + j0, *qrc = qr + c * table_stride + j0;
                a0 += qc * (k0 + load16(krc)) + k0 * load16(qrc);
                a1 += qc * (k1 + load16(krc + 16)) + k1 * load16(qrc + 16);
                a2 += qc * (k2 + load16(krc + 32)) + k2 * load16(qrc + 32);
                a3 += qc * (k3 + load16(krc + 48)) + k3 * load16(qrc + 48);
            } else {
                a0 += qc * k0;
                a1 += qc * k1;
                a2 += qc * k2;
                a3 += qc * k3;
            }
        }
        store16(logit + j0, a0);
        store16(logit + j0 + 16, a1);
        store16(logit + j0 + 32, a2);
        store16(logit + j0 + 48, a3);
    }
    if (j0 < W && W >= 16) {
        for (; j0 + 16 <= W; j0 += 16) store16(logit + j0, logits16(qi, kt, kt_stride, kr, qr, table_stride, d, j0));
        if (j0 < W) store16(logit + W - 16, logits16(qi, kt, kt_stride, kr, qr, table_stride, d, W - 16));
        return;
    }
    for (int64_t j = j0; j < W; ++j) {
        float acc = 0.0f;
        for (int64_t c = 0; c < d; ++c) {
            const float kj = kt[c * kt_stride + j];
            acc += kr ? qi[c] * (kj + kr[c * table_stride + j]) + kj * qr[c * table_stride + j] : qi[c] * kj;
        }
        logit[j] = acc;
    }
}

static float row_max(const float *x, int64_t n) {
    int64_t j = 0;
    float m = x[0];
    if (n >= 8) {
        v8 m8 = load8(x);
        for (j = 8; j + 8 <= n; j += 8) {
            const v8 xj = load8(x + j);
            m8 = select8(xj > m8, xj, m8);
        }
        for (int lane = 0; lane < 8; ++lane) m = m8[lane] > m ? m8[lane] : m;
    }
    for (; j < n; ++j) m = x[j] > m ? x[j] : m;
    return m;
}

/* p[j] ← exp(p[j] − m) in place (0 below e^−87, which includes masked −inf keys); returns Σ p[j] */
static float softmax_numerator(float *p, int64_t n, float m) {
    const v8 m8 = splat8(m), floor8 = splat8(-87.0f), zero = {0};
    v8 sum8 = {0};
    int64_t j = 0;
    for (; j + 8 <= n; j += 8) {
        const v8 x = load8(p + j) - m8;
        const v8i tail = x < floor8;
        const v8 e = select8(tail, zero, exp8(select8(tail, floor8, x)));
        store8(p + j, e);
        sum8 += e;
    }
    float s = 0.0f;
    if (j < n) {
        float rest[8];
        for (int lane = 0; lane < 8; ++lane) rest[lane] = j + lane < n ? p[j + lane] - m : -1e30f;
        const v8 x = load8(rest);
        const v8i tail = x < floor8;
        store8(rest, select8(tail, zero, exp8(select8(tail, floor8, x))));
        for (int lane = 0; j + lane < n; ++lane) { p[j + lane] = rest[lane]; s += rest[lane]; }
    }
    for (int lane = 0; lane < 8; ++lane) s += sum8[lane];
    return s;
}

/* out[c] = scale · Σ_j p[j]·v[j·stride + c] for c < d */
static void weighted_sum(const float *p, int64_t n, const float *v, int64_t stride, int64_t d, float scale,
                         float *out) {
    if (d == 16) { /* four independent accumulators hide the FMA latency */
        v16 a[4] = {{0}};
        int64_t j = 0;
        for (; j + 4 <= n; j += 4)
            for (int u = 0; u < 4; ++u) {
                a[u] += splat16(p[j + u]) * load16(v + (j + u) * stride);
            }
        for (; j < n; ++j) {
            a[0] += splat16(p[j]) * load16(v + j * stride);
        }
        store16(out, ((a[0] + a[1]) + (a[2] + a[3])) * splat16(scale));
        return;
    }
    float acc[MAX_HEAD_DIM] = {0};
    for (int64_t j = 0; j < n; ++j)
        for (int64_t c = 0; c < d; ++c) acc[c] += p[j] * v[j * stride + c];
    for (int64_t c = 0; c < d; ++c) out[c] = acc[c] * scale;
}

/* Attention along rows with STTR's relative positional terms, for items [start, stop) of the
 * heads × rows sequences (item = head·rows + row):
 *
 *   out_i = Σ_j softmax_j(a_ij) v_j,  a_ij = q_i·k_j + q_i·k^r_{W−1−i+j} + k_j·q^r_{W−1−i+j}
 *
 * q, k, v, out: (heads, rows, W, d) through their element strides (*_strides[0..2]: head, row,
 * position; the last dimension is contiguous). krT, qrT: (heads, d, 2W−1) contiguous tables, or both 0
 * for plain attention. causal: keys j > i are left out. scratch: (d + 1)·(W rounded up to 8) floats
 * for this call alone. d ≤ 64. */
void ef_row_attention_f32(const float *q, const int64_t *q_strides, const float *k, const int64_t *k_strides,
                          const float *v, const int64_t *v_strides, float *out, const int64_t *out_strides,
                          const float *krT, const float *qrT, int64_t rows, int64_t W, int64_t d, int32_t causal,
                          float *scratch, int64_t start, int64_t stop) {
    SAVE_AND_FLUSH_DENORMALS();
    const int64_t offsets = 2 * W - 1;
    const int64_t padded = (W + 7) & ~(int64_t)7;
    float *kt = scratch;              /* d × padded: the item's keys, transposed */
    float *logit = scratch + d * padded; /* padded */
    for (int64_t item = start; item < stop; ++item) {
        const int64_t head = item / rows, row = item % rows;
        const float *qb = q + head * q_strides[0] + row * q_strides[1];
        const float *kb = k + head * k_strides[0] + row * k_strides[1];
        const float *vb = v + head * v_strides[0] + row * v_strides[1];
        float *ob = out + head * out_strides[0] + row * out_strides[1];
        for (int64_t j = 0; j < W; ++j)
            for (int64_t c = 0; c < d; ++c) kt[c * padded + j] = kb[j * k_strides[2] + c];
        const float *kr = krT ? krT + head * d * offsets : 0;
        const float *qr = qrT ? qrT + head * d * offsets : 0;
        for (int64_t i = 0; i < W; ++i) {
            const int64_t first = W - 1 - i; /* key j uses offset row first + j */
            logits_row(qb + i * q_strides[2], kt, padded, kr ? kr + first : 0, qr ? qr + first : 0, offsets, W, d,
                       logit);
            const int64_t keys = causal ? i + 1 : W;
            const float total = softmax_numerator(logit, keys, row_max(logit, keys));
            weighted_sum(logit, keys, vb, v_strides[2], d, 1.0f / total, ob + i * out_strides[2]);
        }
    }
    RESTORE_DENORMALS();
}
