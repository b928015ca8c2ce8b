/* Fused float32 CPU kernels for inference (no autograd), called through ctypes by
 * backbones/common/native/__init__.py. Each function works on a range of independent items, so the
 * caller splits the items over threads (ctypes releases the GIL during the call). The caller checks
 * shapes, strides and dtypes; nothing here allocates.
 *
 * Vectors are GCC/Clang vector extensions of 16 float lanes; with -march=native the compiler maps
 * them to AVX-512 registers, or to two AVX2 registers, or to narrower units elsewhere. Denormals are
 * flushed inside each call and the caller's floating-point control word is restored before returning.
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

typedef float v16 __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));

static inline v16 load16(const float *p) { v16 v; memcpy(&v, p, sizeof v); return v; }
static inline void store16(float *p, v16 v) { memcpy(p, &v, sizeof v); }
static inline v16 splat16(float x) { v16 v = {x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; return v; }

static inline v16 select16(v16i mask, v16 a, v16 b) { /* mask lanes are all ones or all zeros */
    v16i ai, bi;
    memcpy(&ai, &a, sizeof a);
    memcpy(&bi, &b, sizeof b);
    const v16i ri = (mask & ai) | (~mask & bi);
    v16 r;
    memcpy(&r, &ri, sizeof r);
    return r;
}

/* e^x for x in [-87, 88]: x = k·ln2 + r with k the nearest integer to x/ln2 (|r| ≤ ln2/2, ln2 split in
 * two parts so that r is exact), e^r by Cephes' degree-6 expf polynomial, 2^k written into the exponent
 * bits. Relative error about 1e-7. */
static inline v16 exp16(v16 x) {
    const v16 round_shift = splat16(12582912.0f); /* 1.5·2^23: adding and subtracting rounds to an integer */
    const v16 k = (x * 1.44269504088896341f + round_shift) - round_shift;
    const v16 r = (x - k * 0.693359375f) + k * 2.12194440e-4f;
    v16 p = r * 1.9875691500e-4f + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    const v16i bits = (__builtin_convertvector(k, v16i) + 127) << 23;
    v16 scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

/* ------------------------------------------------------------------------------------------ Mish */

/* mish(x) = x·tanh(softplus(x)) = x / (1 + 2/n), n = eˣ(eˣ + 2), with x clamped to [−80, 20] inside the
 * exponential (above 20 the ratio is 1 in float32; below −80 the value is below 1.5e-33), as the
 * PyTorch inference form in backbones/common/layers.py. out may be x. */
static inline v16 mish16(v16 x) {
    const v16 lo = splat16(-80.0f), hi = splat16(20.0f);
    v16 c = select16(x < lo, lo, x);
    c = select16(c > hi, hi, c);
    const v16 e = exp16(c);
    const v16 half_n = e + 0.5f * e * e;
    return x / (1.0f + 1.0f / half_n);
}

void ef_mish_f32(const float *x, float *out, int64_t n) {
    SAVE_AND_FLUSH_DENORMALS();
    int64_t i = 0;
    for (; i + 16 <= n; i += 16) store16(out + i, mish16(load16(x + i)));
    if (i < n) { /* the tail through one padded vector */
        float tail[16] = {0};
        memcpy(tail, x + i, (size_t)(n - i) * sizeof(float));
        store16(tail, mish16(load16(tail)));
        memcpy(out + i, tail, (size_t)(n - i) * sizeof(float));
    }
    RESTORE_DENORMALS();
}

/* ------------------------------------------------------------------ row attention, relative positions */

#define MAX_HEAD_DIM 64

#define QUERY_TILE 4 /* queries that share each table load */
#define TABLE_PAD 32  /* zero columns after each table row: the last tile reads up to 2W + 29 */
#define KEY_PAD 16    /* zero columns before the transposed keys: tiles start at key 1 − QUERY_TILE */

/* Logits of QUERY_TILE consecutive queries i + r, query r against the n ≤ 2 blocks of 16 keys from
 * column r of kt (the item's keys transposed, d rows of stride kt_stride, already offset to the
 * tile's first key). Key j0 + r + l of query i + r has offset W−1−i+j0+l whatever r is, so the
 * table vectors (kr, qr: d rows of stride table_stride, offset to that first offset) are loaded once
 * for all the queries. q: the queries' rows (stride q_stride); logit: the queries' rows (stride
 * row_stride), offset to the tile's first key. */
static inline __attribute__((always_inline)) void logits_tile(const float *q, int64_t q_stride, const float *kt,
                                                              int64_t kt_stride, const float *kr, const float *qr,
                                                              int64_t table_stride, int64_t d, int n, float *logit,
                                                              int64_t row_stride) {
    v16 acc[QUERY_TILE][2] = {{{0}}};
    for (int64_t c = 0; c < d; ++c, kt += kt_stride, kr += table_stride, qr += table_stride) {
        v16 krc[2], qrc[2];
        for (int u = 0; u < n; ++u) {
            krc[u] = load16(kr + 16 * u);
            qrc[u] = load16(qr + 16 * u);
        }
        for (int r = 0; r < QUERY_TILE; ++r) {
            const v16 qc = splat16(q[r * q_stride + c]);
            for (int u = 0; u < n; ++u) {
                const v16 k = load16(kt + r + 16 * u);
                acc[r][u] += qc * (k + krc[u]);
                acc[r][u] += k * qrc[u];
            }
        }
    }
    for (int r = 0; r < QUERY_TILE; ++r)
        for (int u = 0; u < n; ++u) store16(logit + r * row_stride + r + 16 * u, acc[r][u]);
}

/* The same tile without tables: q·k alone. */
static inline __attribute__((always_inline)) void plain_logits_tile(const float *q, int64_t q_stride, const float *kt,
                                                                    int64_t kt_stride, int64_t d, int n, float *logit,
                                                                    int64_t row_stride) {
    v16 acc[QUERY_TILE][2] = {{{0}}};
    for (int64_t c = 0; c < d; ++c, kt += kt_stride)
        for (int r = 0; r < QUERY_TILE; ++r) {
            const v16 qc = splat16(q[r * q_stride + c]);
            for (int u = 0; u < n; ++u) acc[r][u] += qc * load16(kt + r + 16 * u);
        }
    for (int r = 0; r < QUERY_TILE; ++r)
        for (int u = 0; u < n; ++u) store16(logit + r * row_stride + r + 16 * u, acc[r][u]);
}

/* Logits of queries i .. i+QUERY_TILE−1 against all W ≥ 16 keys: row r of logit (stride row_stride,
 * KEY_PAD floats before key 0) gets a_{i+r, j} for j < W, and finite values or zeros up to the next
 * multiple of 16 past W + QUERY_TILE − 1. kt: keys transposed with KEY_PAD zero columns before key 0
 * and zeros after key W; kr, qr: (d, 2W−1+TABLE_PAD) tables or kr == 0. */
static void logits_rows(const float *q, int64_t q_stride, int64_t i, const float *kt, int64_t kt_stride,
                        const float *kr, const float *qr, int64_t table_stride, int64_t W, int64_t d, float *logit,
                        int64_t row_stride) {
    const int64_t lanes = W + QUERY_TILE - 1, start = 1 - QUERY_TILE; /* keys start .. start + lanes − 1 */
    for (int64_t j0 = start; j0 < start + lanes; j0 += 32) {
        const int n = start + lanes - j0 > 16 ? 2 : 1;
        const float *ktj = kt + j0;
        float *out = logit + j0;
        if (kr) {
            const int64_t first = W - 1 - i + j0; /* ≥ 0: i ≤ W − QUERY_TILE */
            if (n == 2)
                logits_tile(q, q_stride, ktj, kt_stride, kr + first, qr + first, table_stride, d, 2, out, row_stride);
            else
                logits_tile(q, q_stride, ktj, kt_stride, kr + first, qr + first, table_stride, d, 1, out, row_stride);
        } else if (n == 2) {
            plain_logits_tile(q, q_stride, ktj, kt_stride, d, 2, out, row_stride);
        } else {
            plain_logits_tile(q, q_stride, ktj, kt_stride, d, 1, out, row_stride);
        }
    }
}

/* The same logits one key at a time, for rows narrower than one block (W < 16). */
static void logits_row_narrow(const float *qi, const float *kt, int64_t kt_stride, const float *kr, const float *qr,
                              int64_t table_stride, int64_t keys, int64_t d, float *logit) {
    for (int64_t j = 0; j < keys; ++j) {
        float a = 0.0f, b = 0.0f;
        for (int64_t c = 0; c < d; ++c) {
            const float kj = kt[c * kt_stride + j];
            a += kr ? qi[c] * (kj + kr[c * table_stride + j]) : qi[c] * kj;
            b += kr ? kj * qr[c * table_stride + j] : 0.0f;
        }
        logit[j] = a + b;
    }
}

/* Lane reductions as trees (depth 4 instead of a chain of 15 dependent operations). */
static inline float lane_max(v16 x) {
    float m[16];
    memcpy(m, &x, sizeof m);
    for (int width = 8; width >= 1; width /= 2)
        for (int lane = 0; lane < width; ++lane) m[lane] = m[lane + width] > m[lane] ? m[lane + width] : m[lane];
    return m[0];
}

static inline float lane_sum(v16 x) {
    float s[16];
    memcpy(s, &x, sizeof s);
    for (int width = 8; width >= 1; width /= 2)
        for (int lane = 0; lane < width; ++lane) s[lane] += s[lane + width];
    return s[0];
}

/* The lanes j0 + l < n of x; the others −inf (in registers: a vector load right after scalar
 * stores to the same line would wait for the stores to drain). */
static inline v16 keys_only(v16 x, int64_t j0, int64_t n) {
    const v16 lane = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
    return j0 + 16 <= n ? x : select16(lane < splat16((float)(n - j0)), x, splat16(-__builtin_inff()));
}

/* Maximum of x[0..n), n ≥ 1 (NaN lanes are passed over: the row then turns NaN anyway, through its
 * sum, as in torch's softmax). Reads x up to n rounded up to 16. */
static float row_max(const float *x, int64_t n) {
    v16 m = keys_only(load16(x), 0, n);
    for (int64_t j = 16; j < n; j += 16) {
        const v16 xj = keys_only(load16(x + j), j, n);
        m = select16(xj > m, xj, m);
    }
    return lane_max(m);
}

/* p[j] ← exp(p[j] − m) for j < n rounded up to 16, lanes j ≥ n set to 0 (as is everything below
 * e^−87); returns Σ p[j]. */
static float softmax_numerator(float *p, int64_t n, float m) {
    const v16 m16 = splat16(m), floor16 = splat16(-87.0f), zero = {0};
    v16 sum16 = {0};
    for (int64_t j = 0; j < n; j += 16) {
        const v16 x = keys_only(load16(p + j), j, n) - m16;
        const v16i tail = x < floor16;
        const v16 e = select16(tail, zero, exp16(select16(tail, floor16, x)));
        store16(p + j, e);
        sum16 += e;
    }
    return lane_sum(sum16);
}

/* out[c] = scale · Σ_j p[j]·v[j·d + c] for c < d, v contiguous (n, d). */
static void weighted_sum(const float *p, int64_t n, const float *v, int64_t d, float scale, float *out) {
    if (d == 16) { /* four independent accumulators hide the FMA latency */
        v16 a[4] = {{0}};
        int64_t j = 0;
        for (; j + 4 <= n; j += 4)
            for (int u = 0; u < 4; ++u) a[u] += splat16(p[j + u]) * load16(v + (j + u) * 16);
        for (; j < n; ++j) a[0] += splat16(p[j]) * load16(v + j * 16);
        store16(out, ((a[0] + a[1]) + (a[2] + a[3])) * splat16(scale));
        return;
    }
    float acc[MAX_HEAD_DIM] = {0};
    for (int64_t j = 0; j < n; ++j)
        for (int64_t c = 0; c < d; ++c) acc[c] += p[j] * v[j * d + c];
    for (int64_t c = 0; c < d; ++c) out[c] = acc[c] * scale;
}

/* Layout of one call's scratch (floats): the item's keys transposed (d rows of kt_stride, KEY_PAD
 * zero columns first), its values packed (W × d; a strided walk would keep evicting itself from L1)
 * and two sets of QUERY_TILE logit rows of row_stride (KEY_PAD floats before key 0). */
static void scratch_layout(int64_t W, int64_t d, int64_t *kt_stride, int64_t *row_stride, int64_t *total) {
    *kt_stride = (KEY_PAD + W + QUERY_TILE + 47) & ~(int64_t)15;
    *row_stride = *kt_stride;
    *total = d * *kt_stride + W * d + 2 * QUERY_TILE * *row_stride;
}

/* Floats of scratch one ef_row_attention_f32 call needs. */
int64_t ef_row_attention_scratch(int64_t W, int64_t d) {
    int64_t kt_stride, row_stride, total;
    scratch_layout(W, d, &kt_stride, &row_stride, &total);
    return total;
}

/* Columns of each positional table row: 2W − 1 offsets, then TABLE_PAD zeros. */
int64_t ef_row_attention_table_columns(int64_t W) { return 2 * W - 1 + TABLE_PAD; }

/* Softmax over keys < keys of one logit row (already holding a_ij) and the value product into out. */
static void finish_query(float *logit, int64_t keys, const float *vp, int64_t d, float *out) {
    const float total = softmax_numerator(logit, keys, row_max(logit, keys));
    weighted_sum(logit, keys, vp, d, 1.0f / total, out);
}

/* Attention along rows with STTR's relative positional terms, for items [start, stop) of the
 * heads × rows sequences (item = head·rows + row):
 *
 *   out_i = Σ_j softmax_j(a_ij) v_j,  a_ij = q_i·k_j + q_i·k^r_{W−1−i+j} + k_j·q^r_{W−1−i+j}
 *
 * q, k, v, out: (heads, rows, W, d) through their element strides (*_strides[0..2]: head, row,
 * position; the last dimension is contiguous). krT, qrT: (heads, d, ef_row_attention_table_columns(W))
 * contiguous tables, or both 0 for plain attention. causal: keys j > i are left out. scratch:
 * ef_row_attention_scratch(W, d) floats for this call alone. d ≤ 64. */
void ef_row_attention_f32(const float *q, const int64_t *q_strides, const float *k, const int64_t *k_strides,
                          const float *v, const int64_t *v_strides, float *out, const int64_t *out_strides,
                          const float *krT, const float *qrT, int64_t rows, int64_t W, int64_t d, int32_t causal,
                          float *scratch, int64_t start, int64_t stop) {
    SAVE_AND_FLUSH_DENORMALS();
    const int64_t columns = ef_row_attention_table_columns(W);
    int64_t kt_stride, row_stride, total;
    scratch_layout(W, d, &kt_stride, &row_stride, &total);
    memset(scratch, 0, (size_t)total * sizeof(float)); /* the key padding stays zero for every item */
    float *kt = scratch + KEY_PAD;         /* key 0 of channel 0 */
    float *vp = scratch + d * kt_stride;   /* W × d */
    float *logit = vp + W * d + KEY_PAD;   /* key 0 of logit row 0 */
    for (int64_t item = start; item < stop; ++item) {
        const int64_t head = item / rows, row = item % rows;
        const float *qb = q + head * q_strides[0] + row * q_strides[1];
        const float *kb = k + head * k_strides[0] + row * k_strides[1];
        const float *vb = v + head * v_strides[0] + row * v_strides[1];
        float *ob = out + head * out_strides[0] + row * out_strides[1];
        if (d == 16) /* STTR's head size: whole vectors */
            for (int64_t j = 0; j < W; ++j) {
                const v16 kj = load16(kb + j * k_strides[2]);
                for (int c = 0; c < 16; ++c) kt[c * kt_stride + j] = kj[c];
                store16(vp + j * 16, load16(vb + j * v_strides[2]));
            }
        else
            for (int64_t j = 0; j < W; ++j) {
                for (int64_t c = 0; c < d; ++c) kt[c * kt_stride + j] = kb[j * k_strides[2] + c];
                memcpy(vp + j * d, vb + j * v_strides[2], (size_t)d * sizeof(float));
            }
        const float *kr = krT ? krT + head * d * columns : 0;
        const float *qr = qrT ? qrT + head * d * columns : 0;
        if (W < 16) {
            for (int64_t i = 0; i < W; ++i) {
                const int64_t keys = causal ? i + 1 : W, first = W - 1 - i;
                logits_row_narrow(qb + i * q_strides[2], kt, kt_stride, kr ? kr + first : 0, qr ? qr + first : 0,
                                  columns, keys, d, logit);
                finish_query(logit, keys, vp, d, ob + i * out_strides[2]);
            }
            continue;
        }
        /* Tile t's logits go to buffer t % 2 and are finished after tile t + 1's logits are made, when
         * their (unaligned) stores have long left the store buffer, so the aligned loads that read them
         * back are not held up waiting for store forwarding. */
        int64_t pending = -1;
        for (int64_t base = 0; base < W + QUERY_TILE; base += QUERY_TILE) {
            /* the last tile moves back to end at query W − 1 (recomputing a few queries alike) */
            const int64_t i = base + QUERY_TILE <= W ? base : W - QUERY_TILE;
            float *rows_now = logit + (base / QUERY_TILE % 2) * QUERY_TILE * row_stride;
            if (base < W)
                logits_rows(qb + i * q_strides[2], q_strides[2], i, kt, kt_stride, kr, qr, columns, W, d, rows_now,
                            row_stride);
            if (pending >= 0) {
                float *rows_then = logit + ((base / QUERY_TILE + 1) % 2) * QUERY_TILE * row_stride;
                for (int64_t r = 0; r < QUERY_TILE; ++r)
                    finish_query(rows_then + r * row_stride, causal ? pending + r + 1 : W, vp, d,
                                 ob + (pending + r) * out_strides[2]);
            }
            pending = base < W ? i : -1;
        }
    }
    RESTORE_DENORMALS();
}

/* ------------------------------------------------------------------ disparity regression of a cost volume */

/* Floats of scratch one ef_disparity_regression_f32 call needs: the block's coarse costs and projected
 * probabilities (2 × D × 16) and its resized costs, then probabilities (K × 16). */
int64_t ef_disparity_regression_scratch(int64_t D, int64_t K) { return (2 * D + K) * 16; }

/* One block of 16 pixels p0 .. p0+15 of every channel row (stride D·P floats per channel, P per
 * disparity). See ef_disparity_regression_f32. */
static void regress_block(const float *volume, int64_t D, int64_t P, int64_t K, const int64_t *i0, const int64_t *i1,
                          const float *lam, int64_t p0, float *scratch, float *delta, float *logit) {
    float *coarse = scratch, *q = scratch + D * 16, *prob = scratch + 2 * D * 16;
    const float *cost = volume + p0;
    for (int64_t d = 0; d < D; ++d) store16(coarse + d * 16, load16(cost + d * P));
    v16 m = splat16(-__builtin_inff());
    for (int64_t k = 0; k < K; ++k) { /* the linear resize along disparity (align_corners) */
        const v16 c = load16(coarse + i0[k] * 16) * (1.0f - lam[k]) + load16(coarse + i1[k] * 16) * lam[k];
        store16(prob + k * 16, c);
        m = select16(c > m, c, m);
    }
    const v16 floor16 = splat16(-87.0f), zero = {0};
    v16 total = {0}, weighted = {0};
    for (int64_t d = 0; d < D; ++d) store16(q + d * 16, zero);
    for (int64_t k = 0; k < K; ++k) {
        const v16 x = load16(prob + k * 16) - m;
        const v16i tail = x < floor16;
        const v16 e = select16(tail, zero, exp16(select16(tail, floor16, x)));
        total += e;
        weighted += e * (float)k;
        store16(q + i0[k] * 16, load16(q + i0[k] * 16) + e * (1.0f - lam[k])); /* q = Rᵀ·e */
        store16(q + i1[k] * 16, load16(q + i1[k] * 16) + e * lam[k]);
    }
    const v16 inverse = 1.0f / total;
    store16(delta + p0, weighted * inverse);
    for (int c = 0; c < 3; ++c) {
        const float *values = volume + (int64_t)(c + 1) * D * P + p0;
        v16 acc = {0};
        for (int64_t d = 0; d < D; ++d) acc += load16(values + d * P) * load16(q + d * 16);
        store16(logit + (int64_t)c * P + p0, acc * inverse);
    }
}

/* The trustworthy-regression readout of a 4-channel cost volume, items [start, stop) of the
 * batch × ⌈P/16⌉ blocks of 16 pixels (item = b·blocks + block):
 *
 *   c_k = (1−λ_k)·V_δ[i0_k] + λ_k·V_δ[i1_k]  (k < K: the resize to K disparities),
 *   p = softmax_k(c),  δ = Σ_k k·p_k,  logit_c = Σ_d V_c[d]·q_d with q = Rᵀp  (c = γ, α, β).
 *
 * volume: (B, 4, D, P) contiguous; i0, i1, lam: (K) resize indices and weights; delta: (B, P);
 * logit: (B, 3, P); scratch: ef_disparity_regression_scratch(D, K) floats for this call alone.
 * P ≥ 16 (the last block is moved back to end at P, recomputing a few pixels alike). */
void ef_disparity_regression_f32(const float *volume, int64_t D, int64_t P, int64_t K, const int64_t *i0,
                                 const int64_t *i1, const float *lam, float *delta, float *logit, float *scratch,
                                 int64_t start, int64_t stop) {
    SAVE_AND_FLUSH_DENORMALS();
    const int64_t blocks = (P + 15) / 16;
    for (int64_t item = start; item < stop; ++item) {
        const int64_t b = item / blocks, block = item % blocks;
        const int64_t p0 = 16 * block + 16 <= P ? 16 * block : P - 16;
        regress_block(volume + b * 4 * D * P, D, P, K, i0, i1, lam, p0, scratch, delta + b * P, logit + b * 3 * P);
    }
    RESTORE_DENORMALS();
}
