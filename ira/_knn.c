/* Exact k-nearest-neighbour search over the explored-action buffer (native kernel).
 *
 * Compiled on first use by ira/retrieval.py (gcc -O3 -march=native -ffp-contract=off) and
 * called through ctypes on tensor data pointers; ira/retrieval.py's module docstring gives
 * the algorithm and the argument for exactness. Two engines: the bitmap index (knn_*, for
 * action dimensions above 12) and the box engine (kbox_*, at the end of this file). The
 * bitmap index, in short:
 *
 *   For every dimension j the index keeps nb[j] sorted boundaries beta[j][0..nb-1] and, for
 *   every boundary i, a bitmap G[j][i] over buffer slots: bit s is set iff
 *   data[s][j] >= beta[j][i]. A point at distance < t from query q (any of the three
 *   metrics) has |fl(q_j - a_j)| < t in every dimension, so a_j lies in an exact float
 *   interval [lo_j, hi_j]; "a_j >= lo_j" implies one bitmap, "a_j <= hi_j" the complement
 *   of another. ANDing those bitmaps 512 slots per instruction leaves a superset of the
 *   points that can still enter the k nearest; each survivor gets its exact distance.
 *
 * Bitmap layout: bits[((chunk * d + j) * nbmax + i) * WORDS + w], CHUNK slots per chunk, so
 * one chunk's bitmaps are contiguous and stay in L2 while a block of queries scans them.
 *
 * Floating point: distances are computed exactly as brute_force_knn computes them in torch:
 * e_j = fl(q_j - a_j), then max_j |e_j| (linf), or a sequential float32 sum over
 * j = 0..d-1 of |e_j| (l1) or of fl(e_j * e_j) (l2: the kernel works with this squared
 * distance; Python takes the square root of the results). -ffp-contract=off forbids fused
 * multiply-adds, which would change the rounding.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#define KNN_ABI 8
#define CHUNK 4096                /* slots per chunk */
#define WORDS (CHUNK / 64)        /* uint64 words per bitmap per chunk */
#define BLOCK_WORDS 8             /* one 512-bit block = 512 slots */
#define BLOCKS (WORDS / BLOCK_WORDS)
#define MAX_TERM_SEL 0.97f        /* a term passing more than this share is not worth a load */

#define PREFETCH_AHEAD 16         /* candidate rows prefetched ahead of their exact check */
#define REFILTER_MIN 64           /* candidates left that make a tighter bound re-filter */
#define DENSE_MIN 128             /* l1/l2 candidates of a chunk checked 16 at a time */
#define SAMPLE_GROUP 16           /* sample distances are computed 16 points at a time */

enum { METRIC_LINF = 0, METRIC_L1 = 1, METRIC_L2 = 2 };

/* The float loops' vector: every 16-lane float loop below (the box bounds kb_gap16, the
 * box engine's block distances and superblock scans, the bitmap engine's dense checks and
 * sample bounds) is written once, on v16 and the operations below. What -march=native
 * defines (or the arch flags of retrieval.load_native) picks the width that implements it,
 * as the bitmaps' blk_t is picked: one AVX-512 register, two AVX2 8-float halves (for CPUs
 * without AVX-512), or plain C (gcc's generic 16-float vectors). Each operation is the same
 * IEEE operation per lane in every width (max/min as the x86 instructions define them:
 * a > b ? a : b, a < b ? a : b), and a loop's lanes accumulate over the dimensions in the
 * same order, so all three return the same bits (tests/test_retrieval.py builds each one
 * and compares; bench/archive/retrieval/knn_widths_bitcheck.py compares each with its form
 * before this layer, when each loop was written out three times). v16_reduce_min and
 * v16_mask_min only take minima, which are exact in any order (no NaN reaches them: the
 * index refuses non-finite data and queries). */
#if defined(__AVX512F__)
typedef __m512 v16;
static inline v16 v16_set1(float x) { return _mm512_set1_ps(x); }
static inline v16 v16_load(const float *p) { return _mm512_loadu_ps(p); }
static inline void v16_store(float *p, v16 a) { _mm512_storeu_ps(p, a); }
static inline v16 v16_add(v16 a, v16 b) { return _mm512_add_ps(a, b); }
static inline v16 v16_sub(v16 a, v16 b) { return _mm512_sub_ps(a, b); }
static inline v16 v16_mul(v16 a, v16 b) { return _mm512_mul_ps(a, b); }
static inline v16 v16_max(v16 a, v16 b) { return _mm512_max_ps(a, b); }
static inline v16 v16_min(v16 a, v16 b) { return _mm512_min_ps(a, b); }
static inline v16 v16_abs(v16 a) {
    return _mm512_and_ps(a, _mm512_castsi512_ps(_mm512_set1_epi32(0x7fffffff)));
}
/* 16-bit masks, bit u for lane u (__mmask16) */
static inline unsigned v16_lt(v16 a, v16 b) { return _mm512_cmp_ps_mask(a, b, _CMP_LT_OQ); }
static inline unsigned v16_le(v16 a, v16 b) { return _mm512_cmp_ps_mask(a, b, _CMP_LE_OQ); }
static inline unsigned v16_ge(v16 a, v16 b) { return _mm512_cmp_ps_mask(a, b, _CMP_GE_OQ); }
static inline unsigned v16_eq(v16 a, v16 b) { return _mm512_cmp_ps_mask(a, b, _CMP_EQ_OQ); }
/* lanes of mask m: min(a, b); the others: a */
static inline v16 v16_mask_min(v16 a, unsigned m, v16 b) {
    return _mm512_mask_min_ps(a, (__mmask16)m, a, b);
}
static inline float v16_reduce_min(v16 a) { return _mm512_reduce_min_ps(a); }
/* the mask of the lanes u with p[u] != 0 */
static inline unsigned v16_nonzero_u32(const uint32_t *p) {
    const __m512i v = _mm512_loadu_si512((const void *)p);
    return _mm512_test_epi32_mask(v, v);
}
/* base + u for each lane u of mask m, in increasing u, into dst; returns how many */
static inline int v16_compress_index(int32_t *dst, unsigned m, int32_t base) {
    const __m512i iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    _mm512_mask_compressstoreu_epi32(dst, (__mmask16)m, _mm512_add_epi32(iota, _mm512_set1_epi32(base)));
    return __builtin_popcount(m);
}
#elif defined(__AVX2__)
typedef struct { __m256 h[2]; } v16;
#define V16_OP(name, op)                                                                   \
    static inline v16 name(v16 a, v16 b) {                                                 \
        v16 r = {{op(a.h[0], b.h[0]), op(a.h[1], b.h[1])}};                                \
        return r;                                                                          \
    }
V16_OP(v16_add, _mm256_add_ps)
V16_OP(v16_sub, _mm256_sub_ps)
V16_OP(v16_mul, _mm256_mul_ps)
V16_OP(v16_max, _mm256_max_ps) /* (a, b): b where either is NaN, as _mm512_max_ps */
V16_OP(v16_min, _mm256_min_ps)
#define V16_CMP(name, pred)                                                                \
    static inline unsigned name(v16 a, v16 b) {                                            \
        return (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(a.h[0], b.h[0], pred)) |          \
               (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(a.h[1], b.h[1], pred)) << 8;     \
    }
V16_CMP(v16_lt, _CMP_LT_OQ)
V16_CMP(v16_le, _CMP_LE_OQ)
V16_CMP(v16_ge, _CMP_GE_OQ)
V16_CMP(v16_eq, _CMP_EQ_OQ)
static inline v16 v16_set1(float x) {
    v16 r = {{_mm256_set1_ps(x), _mm256_set1_ps(x)}};
    return r;
}
static inline v16 v16_load(const float *p) {
    v16 r = {{_mm256_loadu_ps(p), _mm256_loadu_ps(p + 8)}};
    return r;
}
static inline void v16_store(float *p, v16 a) {
    _mm256_storeu_ps(p, a.h[0]);
    _mm256_storeu_ps(p + 8, a.h[1]);
}
static inline v16 v16_abs(v16 a) {
    const __m256 m = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    v16 r = {{_mm256_and_ps(a.h[0], m), _mm256_and_ps(a.h[1], m)}};
    return r;
}
/* 8 bits of a mask as 8 lanes of all ones / zeros */
static inline __m256 v16_lanes8(unsigned m) {
    const __m256i bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    return _mm256_castsi256_ps(
        _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32((int)(m & 0xffu)), bit), bit));
}
static inline v16 v16_mask_min(v16 a, unsigned m, v16 b) {
    v16 r = {{_mm256_blendv_ps(a.h[0], _mm256_min_ps(a.h[0], b.h[0]), v16_lanes8(m)),
              _mm256_blendv_ps(a.h[1], _mm256_min_ps(a.h[1], b.h[1]), v16_lanes8(m >> 8))}};
    return r;
}
static inline float v16_reduce_min(v16 a) {
    float f[16], m = INFINITY;
    v16_store(f, a);
    for (int u = 0; u < 16; u++) m = f[u] < m ? f[u] : m;
    return m;
}
static inline unsigned v16_nonzero_u32(const uint32_t *p) {
    const __m256i zero = _mm256_setzero_si256();
    unsigned dead = (unsigned)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpeq_epi32(
                        _mm256_loadu_si256((const __m256i *)p), zero))) |
                    (unsigned)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpeq_epi32(
                        _mm256_loadu_si256((const __m256i *)(p + 8)), zero))) << 8;
    return ~dead & 0xffffu;
}
#else
/* GCC's generic vectors (the kernel is built by gcc, -std=gnu11): 16 floats that gcc splits
 * into whatever the target has (SSE2's 4-float registers on any x86-64), lane by lane the
 * same IEEE operations as plain float code. max and min select one operand's bits, as the
 * x86 instructions do: a > b ? a : b, a < b ? a : b (so b where either is NaN). */
typedef float v16 __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));
static inline v16 v16_set1(float x) {
    const v16 r = {x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x};
    return r;
}
static inline v16 v16_load(const float *p) {
    v16 r;
    memcpy(&r, p, sizeof r);
    return r;
}
static inline void v16_store(float *p, v16 a) { memcpy(p, &a, sizeof a); }
static inline v16 v16_add(v16 a, v16 b) { return a + b; }
static inline v16 v16_sub(v16 a, v16 b) { return a - b; }
static inline v16 v16_mul(v16 a, v16 b) { return a * b; }
static inline v16 v16_select(v16i m, v16 a, v16 b) { /* a where m, else b */
    return (v16)((m & (v16i)a) | (~m & (v16i)b));
}
static inline v16 v16_max(v16 a, v16 b) { return v16_select(a > b, a, b); }
static inline v16 v16_min(v16 a, v16 b) { return v16_select(a < b, a, b); }
static inline v16 v16_abs(v16 a) { return (v16)((v16i)a & 0x7fffffff); }
static inline unsigned v16_bits(v16i m) { /* lanes of all ones -> bit u */
    unsigned r = 0;
    for (int u = 0; u < 16; u++) r |= (unsigned)(m[u] & 1) << u;
    return r;
}
static inline unsigned v16_lt(v16 a, v16 b) { return v16_bits(a < b); }
static inline unsigned v16_le(v16 a, v16 b) { return v16_bits(a <= b); }
static inline unsigned v16_ge(v16 a, v16 b) { return v16_bits(a >= b); }
static inline unsigned v16_eq(v16 a, v16 b) { return v16_bits(a == b); }
static inline v16 v16_mask_min(v16 a, unsigned m, v16 b) {
    v16i lanes;
    for (int u = 0; u < 16; u++) lanes[u] = -(int32_t)(m >> u & 1u);
    return v16_select(lanes, v16_min(a, b), a);
}
static inline float v16_reduce_min(v16 a) {
    float m = INFINITY;
    for (int u = 0; u < 16; u++) m = a[u] < m ? a[u] : m;
    return m;
}
static inline unsigned v16_nonzero_u32(const uint32_t *p) {
    unsigned m = 0;
    for (int u = 0; u < 16; u++) m |= (unsigned)(p[u] != 0) << u;
    return m;
}
#endif
#if !defined(__AVX512F__)
static inline int v16_compress_index(int32_t *dst, unsigned m, int32_t base) {
    int n = 0;
    for (; m; m &= m - 1) dst[n++] = base + __builtin_ctz(m);
    return n;
}
#endif

enum { ST_CHUNKS, ST_TERMS, ST_CANDIDATES, ST_PUSHES, ST_TERM_BUILDS, ST_FALLBACKS,
       ST_REFILTERS, ST_N };

/* The index, shared with Python (ctypes.Structure _IndexStruct in ira/retrieval.py); the
 * arrays are tensors owned by the KNNIndex. */
typedef struct {
    int64_t capacity;
    int32_t d, nbmax;
    const float *bounds; /* [d][nbmax] boundaries, ascending, nb[j] of them used */
    const int32_t *nb;   /* [d] */
    const float *sel;    /* [d][nbmax] estimated share of points with a_j >= bounds */
    uint64_t *bits;      /* [chunks][d][nbmax][WORDS] */
    uint8_t *codes;      /* [capacity][d] number of boundaries <= the coordinate */
    int32_t m;           /* sample size (a multiple of SAMPLE_GROUP), 0 = no sample */
    int64_t sample_n;    /* sample point p is slot (p * sample_n) / m */
    float *sample;       /* [d][m] the sample points' coordinates, structure of arrays */
    float *soa;          /* [chunks][d][CHUNK] copy of the data by dimension, or NULL
                          * (kept for l1/l2, whose filters leave many candidates) */
} knn_index;

int knn_abi_version(void) { return KNN_ABI; }
int knn_chunk_size(void) { return CHUNK; }
int knn_stats_size(void) { return ST_N; }

/* ------------------------------------------------------------------ small parallel-for */

typedef void (*task_fn)(void *ctx, int64_t task);

typedef struct {
    task_fn fn;
    void *ctx;
    int64_t ntasks;
    int64_t next; /* atomic work counter */
} pool_t;

static void *pool_worker(void *arg) {
    pool_t *p = (pool_t *)arg;
    for (;;) {
        int64_t t = __atomic_fetch_add(&p->next, 1, __ATOMIC_RELAXED);
        if (t >= p->ntasks) break;
        p->fn(p->ctx, t);
    }
    return NULL;
}

/* Runs fn(ctx, 0..ntasks-1) on up to nthreads threads (the caller is one of them). */
static void parallel_for(int nthreads, int64_t ntasks, task_fn fn, void *ctx) {
    pool_t p = {fn, ctx, ntasks, 0};
    if (nthreads > ntasks) nthreads = (int)ntasks;
    if (nthreads > 64) nthreads = 64;
    pthread_t tid[64];
    int started = 0;
    for (int i = 1; i < nthreads; i++)
        if (pthread_create(&tid[started], NULL, pool_worker, &p) == 0) started++;
    pool_worker(&p);
    for (int i = 0; i < started; i++) pthread_join(tid[i], NULL);
}

/* ------------------------------------------------------------------ codes and bitmaps */

/* Number of boundaries <= v (boundaries ascending); NaN gives 0. */
static inline int code_of(const float *b, int nb, float v) {
    int base = 0, len = nb;
    while (len > 0) { /* branch-free lower bound: first index with b[i] > v */
        int half = len >> 1;
        int go = b[base + half] <= v;
        base = go ? base + half + 1 : base;
        len = go ? len - half - 1 : half;
    }
    return base;
}

/* Moves slot s of dimension j to `code`, flipping its bit in G[j][i] for the i between. */
static inline void set_code(knn_index *ix, int64_t s, int j, int code) {
    int d = ix->d, old = ix->codes[s * d + j];
    if (old == code) return;
    uint64_t *w = ix->bits + ((size_t)((s / CHUNK) * d + j) * ix->nbmax) * WORDS + (s % CHUNK) / 64;
    uint64_t m = 1ull << (s % 64);
    if (code > old)
        for (int i = old; i < code; i++) w[(size_t)i * WORDS] |= m;
    else
        for (int i = code; i < old; i++) w[(size_t)i * WORDS] &= ~m;
    ix->codes[s * d + j] = (uint8_t)code;
}

/* Re-encodes slot s from data; keeps the sample copy current. Returns the number of
 * non-finite coordinates. */
static int encode_slot(knn_index *ix, const float *data, int64_t s) {
    int d = ix->d, bad = 0;
    for (int j = 0; j < d; j++) {
        float v = data[s * d + j];
        bad += !isfinite(v);
        set_code(ix, s, j, code_of(ix->bounds + (size_t)j * ix->nbmax, ix->nb[j], v));
    }
    if (ix->soa)
        for (int j = 0; j < d; j++)
            ix->soa[((size_t)(s / CHUNK) * d + j) * CHUNK + s % CHUNK] = data[s * d + j];
    if (ix->m > 0 && s < ix->sample_n) {
        int64_t p = (s * ix->m + ix->sample_n - 1) / ix->sample_n; /* ceil(s m / sample_n) */
        if (p < ix->m && (p * ix->sample_n) / ix->m == s)
            for (int j = 0; j < d; j++) ix->sample[(size_t)j * ix->m + p] = data[s * d + j];
    }
    return bad;
}

typedef struct {
    knn_index *ix;
    const float *data;
    int64_t n;
    int64_t nonfinite;
} build_ctx;

/* Bitmap word: bit u set iff code[u] > i, for 64 codes. */
static inline uint64_t codes_above(const uint8_t *code, int i) {
#if defined(__AVX512BW__)
    return _mm512_cmpgt_epu8_mask(_mm512_loadu_si512((const void *)code), _mm512_set1_epi8((char)i));
#elif defined(__AVX2__)
    /* unsigned bytes compare as signed ones after flipping their top bit */
    const __m256i flip = _mm256_set1_epi8((char)0x80), vi = _mm256_set1_epi8((char)(i ^ 0x80));
    __m256i c0 = _mm256_xor_si256(_mm256_loadu_si256((const __m256i *)code), flip);
    __m256i c1 = _mm256_xor_si256(_mm256_loadu_si256((const __m256i *)(code + 32)), flip);
    uint64_t lo = (uint32_t)_mm256_movemask_epi8(_mm256_cmpgt_epi8(c0, vi));
    uint64_t hi = (uint32_t)_mm256_movemask_epi8(_mm256_cmpgt_epi8(c1, vi));
    return lo | hi << 32;
#else
    uint64_t w = 0;
    for (int u = 0; u < 64; u++) w |= (uint64_t)(code[u] > i) << u;
    return w;
#endif
}

/* Encodes the slots of chunk c below n: codes first, then every bitmap word of the chunk
 * directly (64 slots per comparison), which is far cheaper than setting bits one by one. */
static void build_chunk(void *arg, int64_t c) {
    build_ctx *x = (build_ctx *)arg;
    knn_index *ix = x->ix;
    int d = ix->d;
    int64_t s0 = c * CHUNK, cnt = (c + 1) * CHUNK < x->n ? CHUNK : x->n - s0, bad = 0;
    float val[CHUNK];
    int32_t cnt32[CHUNK];
    uint8_t col[CHUNK];
    for (int j = 0; j < d; j++) {
        const float *b = ix->bounds + (size_t)j * ix->nbmax;
        int nb = ix->nb[j];
        for (int64_t r = 0; r < cnt; r++) {
            val[r] = x->data[(s0 + r) * d + j];
            bad += !isfinite(val[r]);
            cnt32[r] = 0;
        }
        if (ix->soa) {
            float *dst = ix->soa + ((size_t)c * d + j) * CHUNK;
            memcpy(dst, val, sizeof(float) * cnt);
            memset(dst + cnt, 0, sizeof(float) * (CHUNK - cnt));
        }
        for (int i = 0; i < nb; i++) { /* code = number of boundaries <= value (vectorised) */
            float bi = b[i];
            for (int64_t r = 0; r < cnt; r++) cnt32[r] += val[r] >= bi;
        }
        for (int64_t r = 0; r < cnt; r++) {
            col[r] = (uint8_t)cnt32[r];
            ix->codes[(s0 + r) * d + j] = col[r];
        }
        memset(col + cnt, 0, CHUNK - cnt);
        uint64_t *w = ix->bits + ((size_t)(c * d + j) * ix->nbmax) * WORDS;
        for (int i = 0; i < nb; i++)
            for (int u = 0; u < WORDS; u++) w[(size_t)i * WORDS + u] = codes_above(col + 64 * u, i);
    }
    if (ix->m > 0)
        for (int64_t s = s0; s < s0 + cnt && s < ix->sample_n; s++) {
            int64_t p = (s * ix->m + ix->sample_n - 1) / ix->sample_n;
            if (p < ix->m && (p * ix->sample_n) / ix->m == s)
                for (int j = 0; j < d; j++) ix->sample[(size_t)j * ix->m + p] = x->data[s * d + j];
        }
    if (bad) __atomic_fetch_add(&x->nonfinite, bad, __ATOMIC_RELAXED);
}

/* Encodes slots 0..n-1 (the bits of later chunks must be zero) and fills the sample.
 * Returns the number of non-finite coordinates seen. */
int64_t knn_build(knn_index *ix, const float *data, int64_t n, int32_t nthreads) {
    build_ctx x = {ix, data, n, 0};
    parallel_for(nthreads, (n + CHUNK - 1) / CHUNK, build_chunk, &x);
    return x.nonfinite;
}

/* Re-encodes the `count` slots start, start+1, ... (mod capacity) after they were
 * overwritten. Returns the number of non-finite coordinates seen. */
int64_t knn_update(knn_index *ix, const float *data, int64_t start, int64_t count) {
    int64_t bad = 0;
    for (int64_t r = 0; r < count; r++) bad += encode_slot(ix, data, (start + r) % ix->capacity);
    return bad;
}

/* ------------------------------------------------------------------ exact distances */

/* Exact distance from q to a, or +inf as soon as it is certain to be >= bound. A finite
 * result is bit-identical to brute_force_knn's (for l2 the squared distance, which defines
 * the order; the square root is taken in torch). */
static inline float exact_dist(const float *q, const float *a, int d, int metric, float bound) {
    if (metric == METRIC_LINF) {
        float r = 0.0f;
        for (int j = 0; j < d; j++) {
            float e = fabsf(q[j] - a[j]);
            if (e >= bound) return INFINITY;
            r = e > r ? e : r;
        }
        return r;
    }
    float s = 0.0f;
    for (int j = 0; j < d; j++) {
        float e = q[j] - a[j];
        if (metric == METRIC_L1) {
            s = s + fabsf(e);
        } else {
            float e2 = e * e;
            s = s + e2;
        }
        if (s >= bound) return INFINITY; /* partial sums of non-negative terms only grow */
    }
    return s;
}

/* ------------------------------------------------------------------ search */

typedef struct {
    const knn_index *ix;
    const float *data;
    int64_t n;
    int d, k, metric;
    const float *Q;
    int64_t B;
    int block; /* queries per task */
    float *out_d;
    int64_t *out_s;
    int64_t *stats; /* optional counters, see ST_* */
    int flags;      /* FLAG_* */
    int64_t status; /* < 0: a task could not allocate its work buffers */
} search_ctx;

/* Test hook: start every query from a far too tight bound, so that the safety net runs. */
#define FLAG_TEST_FALLBACK 1

/* Per-query search state. A "side" is one end of a dimension's interval: side 2j is
 * a_j >= lo_j, side 2j+1 is a_j <= hi_j. */
typedef struct {
    const float *q;
    float *hd;      /* [k] distances of the neighbours found so far, ascending */
    int64_t *hs;    /* [k] their slots */
    float bound;    /* accept a point iff its distance < bound */
    float tfilt;    /* bound the filter terms were made for (>= bound) */
    float tnext;    /* (about) the largest bound at which some side code would change */
    int count;      /* neighbours found so far (<= k) */
    int dirty;      /* bound tightened since the terms were made */
    int done;       /* no point can enter the list any more */
    int coded;      /* `code` holds valid codes (for a bound >= the current one) */
    int rescan;     /* in the unpruned second pass */
    int nterms;     /* filter terms, in the order they are applied */
    int nfirst;     /* leading terms applied before testing for survivors */
    int32_t *off;   /* [2d] per term: offset of its bitmap within a chunk */
    uint64_t *neg;  /* [2d] per term: 0 (a_j >= beta) or ~0 (a_j < beta) */
    float *tsel;    /* [2d] per term: estimated share of points it passes */
    int16_t *side;  /* [2d] per term: its side */
    int16_t *tpos;  /* [2d] per side: its term, or -1 */
    int16_t *code;  /* [2d] per side: number of boundaries <= lo_j, <= hi_j */
} qstate;

/* The next float above / below finite x (nextafterf without the library call). */
static inline float next_up(float x) {
    uint32_t u;
    if (x == 0.0f) return 0x1p-149f;
    memcpy(&u, &x, sizeof u);
    u += (u >> 31) ? -1 : 1;
    memcpy(&x, &u, sizeof u);
    return x;
}
static inline float next_down(float x) { return -next_up(-x); }

/* The smallest float a with fl(q - a) < b (b > 0). fl(r) < b exactly for the reals r below
 * mid, the midpoint of b and the float under it (passed in, in double), so a is the float
 * next to q - mid; a check or two in float arithmetic settles rounding and ties. Should
 * that not converge (exotic magnitudes), a value safely below the answer is returned,
 * which only makes the filter slightly looser. */
static inline float lower_end(float q, float b, double mid) {
    double c = (double)q - mid;
    float a = (float)c;
    int i = 0;
    if (q - a < b) {
        while (i++ < 4 && q - next_down(a) < b) a = next_down(a);
    } else {
        while (i++ < 4 && !(q - a < b)) a = next_up(a);
    }
    if (i <= 4 || (q - a < b && !(q - next_down(a) < b))) return a;
    return (float)(c - 1e-6 * (fabs((double)q) + (double)b)) - 0x1p-126f;
}

/* Recomputes the side codes for bound t. A point at distance < t has |fl(q_j - a_j)| < t in
 * every dimension (linf: it is one of the terms of the max; l1: a sum of non-negative terms
 * is never below one of them, also after rounding; l2: see below), so a_j lies in the
 * float interval [lower_end(q_j, t), -lower_end(-q_j, t)] (fl(q - a) is monotone in a, and
 * fl(q - a) > -t iff fl(a - q) < t). As t only shrinks during a search the codes only
 * move inwards: after the first (binary-search) pass an update is a step or two, and only
 * where a boundary is near. Returns 0 if no point can have distance < t. */
static int update_codes(const search_ctx *x, qstate *st, float t, int fresh,
                        uint64_t *changed) {
    const knn_index *ix = x->ix;
    float tn = -INFINITY;
    if (!(t > 0.0f)) return 0;
    /* l2 works with squared distances s: fl(e_j^2) <= s < t gives |e_j| < sqrt(t) (1 + 2^-24) */
    if (x->metric == METRIC_L2) t = next_up((float)sqrt((double)t * (1.0 + 0x1p-20)));
    double mid = 0.5 * ((double)t + (double)next_down(t));
    for (int j = 0; j < x->d; j++) {
        const float *b = ix->bounds + (size_t)j * ix->nbmax;
        int nb = ix->nb[j];
        float q = st->q[j];
        int cl, ch; /* number of boundaries <= lo_j, <= hi_j */
        if (fresh) {
            cl = code_of(b, nb, lower_end(q, t, mid));
            ch = code_of(b, nb, -lower_end(-q, t, mid));
        } else {
            /* the exact ends (about q -+ t) are only worked out where the next boundary is
             * within reach; `slack` exceeds the rounding of these float comparisons */
            float slack = 0x1p-20f * (fabsf(q) + t) + 0x1p-126f;
            cl = st->code[2 * j];
            ch = st->code[2 * j + 1];
            if (cl < nb && q - b[cl] >= t - slack) {
                float lo = lower_end(q, t, mid);
                while (cl < nb && b[cl] <= lo) cl++;
                if (cl != st->code[2 * j]) changed[(2 * j) >> 6] |= 1ull << ((2 * j) & 63);
            }
            if (ch > 0 && b[ch - 1] - q >= t - slack) {
                float hi = -lower_end(-q, t, mid);
                while (ch > 0 && b[ch - 1] > hi) ch--;
                if (ch != st->code[2 * j + 1])
                    changed[(2 * j + 1) >> 6] |= 1ull << ((2 * j + 1) & 63);
            }
        }
        st->code[2 * j] = (int16_t)cl;
        st->code[2 * j + 1] = (int16_t)ch;
        /* the lower code moves once q_j - t passes b[cl], the upper once q_j + t drops
         * below b[ch-1]: the largest such t is when to look again (approximately) */
        if (cl < nb) tn = fmaxf(tn, q - b[cl]);
        if (ch > 0) tn = fmaxf(tn, b[ch - 1] - q);
    }
    if (x->metric == METRIC_L2) tn = tn > 0.0f ? tn * tn * (1.0f - 0x1p-18f) : 0.0f;
    st->tnext = tn;
    return 1;
}

/* The term of side s under the current codes; returns 0 if the side filters too little. */
static inline int side_term(const search_ctx *x, const qstate *st, int s, int32_t *off,
                            uint64_t *neg, float *sel) {
    const knn_index *ix = x->ix;
    int j = s >> 1, c = st->code[s];
    const float *sl = ix->sel + (size_t)j * ix->nbmax;
    size_t base = (size_t)j * ix->nbmax;
    if ((s & 1) == 0) { /* a_j >= lo_j implies a_j >= beta[c-1] */
        if (c < 1 || sl[c - 1] >= MAX_TERM_SEL) return 0;
        *off = (int32_t)((base + c - 1) * WORDS), *neg = 0, *sel = sl[c - 1];
    } else { /* a_j <= hi_j implies a_j < beta[c] */
        if (c >= ix->nb[j] || 1.0f - sl[c] >= MAX_TERM_SEL) return 0;
        *off = (int32_t)((base + c) * WORDS), *neg = ~0ull, *sel = 1.0f - sl[c];
    }
    return 1;
}

/* Leading terms to apply to a whole chunk before testing it for survivors: until fewer
 * than one survivor is expected, treating the terms as independent. Unconditional ANDs
 * are much cheaper than a test (and a mispredicted branch) after each term. */
static int leading_terms(const float *tsel, int nt) {
    float alive = (float)CHUNK;
    int nf = 0;
    while (nf < nt && alive >= 1.0f) alive *= tsel[nf++];
    return nf;
}

/* (Re)builds the filter of a query for bound t. With fresh = 0 the codes are updated
 * incrementally; terms whose side moved switch to their new bitmaps in place (a term's
 * selectivity only falls as t shrinks, so the order stays sensible), and only if a side
 * became worth a term are all terms re-sorted by selectivity. */
static void make_terms(const search_ctx *x, qstate *st, float t, int fresh) {
    int nside = 2 * x->d;
    st->tfilt = t;
    if (!(t < INFINITY)) {
        st->nterms = st->nfirst = st->coded = 0;
        for (int sd = 0; sd < nside; sd++) st->tpos[sd] = -1;
        return;
    }
    if (!st->coded) fresh = 1;
    st->coded = 1;
    uint64_t changed[2] = {0, 0};
    if (!update_codes(x, st, t, fresh, changed)) { /* nothing can beat the current k-th */
        st->done = 1;
        return;
    }
    int32_t o;
    uint64_t g;
    float s;
    if (!fresh) {
        if (!(changed[0] | changed[1])) return;
        int resort = 0;
        for (int w = 0; w < 2; w++) {
            for (uint64_t bits = changed[w]; bits; bits &= bits - 1) {
                int sd = 64 * w + __builtin_ctzll(bits), p = st->tpos[sd];
                if (p >= 0) resort |= !side_term(x, st, sd, &st->off[p], &st->neg[p], &st->tsel[p]);
                else resort |= side_term(x, st, sd, &o, &g, &s);
            }
        }
        if (!resort) {
            st->nfirst = leading_terms(st->tsel, st->nterms);
            return;
        }
    }
    int nt = 0;
    for (int sd = 0; sd < nside; sd++) {
        st->tpos[sd] = -1;
        if (!side_term(x, st, sd, &o, &g, &s)) continue;
        int p = nt++; /* insertion sort by selectivity, most selective first */
        while (p > 0 && st->tsel[p - 1] > s) {
            st->tsel[p] = st->tsel[p - 1], st->off[p] = st->off[p - 1];
            st->neg[p] = st->neg[p - 1], st->side[p] = st->side[p - 1];
            p--;
        }
        st->tsel[p] = s, st->off[p] = o, st->neg[p] = g, st->side[p] = (int16_t)sd;
    }
    for (int p = 0; p < nt; p++) st->tpos[st->side[p]] = (int16_t)p;
    st->nterms = nt;
    st->nfirst = leading_terms(st->tsel, nt);
}

/* Inserts (dist, slot) into the sorted top-k list. Slots arrive in increasing order, so
 * among equal distances the earlier (smaller) slot stays first, which is the tie rule. */
static inline void push(qstate *st, int k, float dist, int64_t slot) {
    float *hd = st->hd;
    int64_t *hs = st->hs;
    int p = st->count < k ? st->count : k - 1;
    while (p > 0 && hd[p - 1] > dist) {
        hd[p] = hd[p - 1];
        hs[p] = hs[p - 1];
        p--;
    }
    hd[p] = dist;
    hs[p] = slot;
    if (st->count < k) st->count++;
    if (st->count == k && hd[k - 1] < st->bound) {
        st->bound = hd[k - 1];
        st->dirty = 1;
    }
}

/* 512-slot blocks of bitmap words. */
#if defined(__AVX512F__)
typedef __m512i blk_t;
static inline blk_t blk_ones(void) { return _mm512_set1_epi64(-1); }
static inline blk_t blk_and(blk_t acc, const uint64_t *p, uint64_t neg) { /* acc & (p ^ neg) */
    return _mm512_ternarylogic_epi64(acc, _mm512_loadu_si512((const void *)p),
                                     _mm512_set1_epi64((long long)neg), 0x60);
}
static inline blk_t blk_or(blk_t a, blk_t b) { return _mm512_or_si512(a, b); }
static inline int blk_any(blk_t a) { return _mm512_test_epi64_mask(a, a) != 0; }
static inline void blk_store(uint64_t *w, blk_t a) { _mm512_storeu_si512((void *)w, a); }
#elif defined(__AVX2__)
typedef struct { __m256i h[2]; } blk_t;
static inline blk_t blk_ones(void) {
    blk_t a = {{_mm256_set1_epi64x(-1), _mm256_set1_epi64x(-1)}};
    return a;
}
static inline blk_t blk_and(blk_t acc, const uint64_t *p, uint64_t neg) {
    const __m256i g = _mm256_set1_epi64x((long long)neg);
    acc.h[0] = _mm256_and_si256(acc.h[0], _mm256_xor_si256(_mm256_loadu_si256((const __m256i *)p), g));
    acc.h[1] = _mm256_and_si256(acc.h[1],
                                _mm256_xor_si256(_mm256_loadu_si256((const __m256i *)(p + 4)), g));
    return acc;
}
static inline blk_t blk_or(blk_t a, blk_t b) {
    a.h[0] = _mm256_or_si256(a.h[0], b.h[0]);
    a.h[1] = _mm256_or_si256(a.h[1], b.h[1]);
    return a;
}
static inline int blk_any(blk_t a) {
    __m256i o = _mm256_or_si256(a.h[0], a.h[1]);
    return !_mm256_testz_si256(o, o);
}
static inline void blk_store(uint64_t *w, blk_t a) {
    _mm256_storeu_si256((__m256i *)w, a.h[0]);
    _mm256_storeu_si256((__m256i *)(w + 4), a.h[1]);
}
#else
typedef struct { uint64_t w[BLOCK_WORDS]; } blk_t;
static inline blk_t blk_ones(void) {
    blk_t a;
    for (int u = 0; u < BLOCK_WORDS; u++) a.w[u] = ~0ull;
    return a;
}
static inline blk_t blk_and(blk_t acc, const uint64_t *p, uint64_t neg) {
    for (int u = 0; u < BLOCK_WORDS; u++) acc.w[u] &= p[u] ^ neg;
    return acc;
}
static inline blk_t blk_or(blk_t a, blk_t b) {
    for (int u = 0; u < BLOCK_WORDS; u++) a.w[u] |= b.w[u];
    return a;
}
static inline int blk_any(blk_t a) {
    uint64_t any = 0;
    for (int u = 0; u < BLOCK_WORDS; u++) any |= a.w[u];
    return any != 0;
}
static inline void blk_store(uint64_t *w, blk_t a) { memcpy(w, a.w, sizeof a.w); }
#endif

static inline int chunk_any(const blk_t *acc) {
    blk_t o = acc[0];
    for (int b = 1; b < BLOCKS; b++) o = blk_or(o, acc[b]);
    return blk_any(o);
}

/* The survivors of a chunk's filter: a list of offsets, or (for many l1/l2 survivors, which
 * are checked 16 at a time) a bit mask over the chunk. */
typedef struct {
    int n, dense;
    uint64_t mask[WORDS];
    int32_t list[CHUNK];
} survivors;

/* Filters chunk c for one query: its terms, each over the whole chunk (term-major, eight
 * independent accumulators), the leading ones unconditionally, the rest while anything
 * survives. Stores the survivors (none past the filled part) in *out, prefetches the first
 * rows of a list, and returns their count. */
static int filter_chunk(const search_ctx *x, int64_t c, const qstate *st, survivors *out,
                        int64_t *stats) {
    const knn_index *ix = x->ix;
    const uint64_t *cb = ix->bits + (size_t)c * x->d * ix->nbmax * WORDS;
    int64_t slot0 = c * CHUNK;
    int nt = st->nterms, nfirst = st->nfirst;
    blk_t acc[BLOCKS];
    for (int b = 0; b < BLOCKS; b++) acc[b] = blk_ones();
    int t = 0;
    for (; t < nfirst; t++) {
        const uint64_t *bt = cb + st->off[t];
        uint64_t g = st->neg[t];
#pragma GCC unroll 8
        for (int b = 0; b < BLOCKS; b++) acc[b] = blk_and(acc[b], bt + b * BLOCK_WORDS, g);
    }
    int any = chunk_any(acc);
    for (; any && t < nt; t++) {
        const uint64_t *bt = cb + st->off[t];
        uint64_t g = st->neg[t];
#pragma GCC unroll 8
        for (int b = 0; b < BLOCKS; b++) acc[b] = blk_and(acc[b], bt + b * BLOCK_WORDS, g);
        any = chunk_any(acc);
    }
    stats[ST_CHUNKS]++;
    stats[ST_TERMS] += t;
    out->n = out->dense = 0;
    if (!any) return 0;
    int64_t left = x->n - slot0; /* filled slots in this chunk */
    if (ix->soa) { /* l1/l2: many survivors are checked from a mask */
        int nc = 0;
        for (int b = 0; b < BLOCKS; b++) blk_store(out->mask + b * BLOCK_WORDS, acc[b]);
        for (int w = 0; w < WORDS; w++) {
            int64_t lo = 64 * (int64_t)w;
            if (lo >= left) out->mask[w] = 0;
            else if (left - lo < 64) out->mask[w] &= (1ull << (left - lo)) - 1;
            nc += __builtin_popcountll(out->mask[w]);
        }
        if (nc >= DENSE_MIN) {
            out->n = nc, out->dense = 1;
            stats[ST_CANDIDATES] += nc;
            return nc;
        }
    }
    int nc = 0;
    for (int b = 0; b < BLOCKS; b++) {
        if (!blk_any(acc[b])) continue;
        uint64_t w[BLOCK_WORDS];
        blk_store(w, acc[b]);
        for (int u = 0; u < BLOCK_WORDS; u++) {
            int base = b * 512 + u * 64;
            for (uint64_t word = w[u]; word; word &= word - 1)
                out->list[nc++] = base + __builtin_ctzll(word);
        }
    }
    while (nc > 0 && out->list[nc - 1] >= left) nc--;
    const float *rows = x->data + slot0 * x->d;
    for (int i = 0; i < nc && i < PREFETCH_AHEAD; i++)
        __builtin_prefetch(rows + (int64_t)out->list[i] * x->d);
    out->n = nc;
    stats[ST_CANDIDATES] += nc;
    return nc;
}

/* Rebuilds the filter of a query whose bound has tightened enough to change it; returns
 * whether it did. */
static inline int refresh_terms(const search_ctx *x, qstate *st, int64_t *stats) {
    if (!st->dirty) return 0;
    st->dirty = 0;
    if (!(st->bound > 0.0f)) { /* distances are >= 0: the list cannot change any more */
        st->done = 1;
        return 1;
    }
    if (st->bound < st->tfilt && st->bound <= st->tnext * (1.0f + 1e-5f)) {
        make_terms(x, st, st->bound, 0);
        stats[ST_TERM_BUILDS]++;
        return 1;
    }
    return 0;
}

/* L1/L2 exact distances of 16 consecutive slots from the structure-of-arrays copy
 * (col: dimension 0 of the 16, row stride CHUNK), summed in the reference order; returns 0
 * early once all 16 are known to be >= bound. */
static inline int dense_group(const float *q, const float *col, int d, int metric, float bound,
                              float *acc) {
    const v16 vb = v16_set1(bound);
    v16 a = v16_set1(0.0f);
    for (int j = 0; j < d; j++) {
        v16 e = v16_sub(v16_set1(q[j]), v16_load(col + (size_t)j * CHUNK));
        a = v16_add(a, metric == METRIC_L1 ? v16_abs(e) : v16_mul(e, e));
        if ((j & 3) == 3 && !v16_lt(a, vb)) return 0;
    }
    v16_store(acc, a);
    return 1;
}

/* Exact distances, 16 slots at a time, of the survivors in mask at offsets >= from. */
static void check_dense(const search_ctx *x, int64_t c, qstate *st, const uint64_t *mask,
                        int from, int64_t *stats) {
    const float *soa = x->ix->soa + (size_t)c * x->d * CHUNK;
    float acc[16];
    for (int g = from / 16; g < CHUNK / 16; g++) {
        unsigned bits = (unsigned)(mask[g >> 2] >> (16 * (g & 3))) & 0xFFFFu;
        if (16 * g < from) bits &= ~0u << (from - 16 * g);
        if (!bits || !dense_group(st->q, soa + 16 * g, x->d, x->metric, st->bound, acc))
            continue;
        for (; bits; bits &= bits - 1) {
            int u = __builtin_ctz(bits);
            if (acc[u] < st->bound) {
                push(st, x->k, acc[u], c * CHUNK + 16 * g + u);
                stats[ST_PUSHES]++;
            }
        }
    }
}

/* Exact distances of the survivors *sv of chunk c, in increasing slot order; the better
 * ones enter the top-k list. A list is checked one by one (rows prefetched ahead); when the
 * bound tightens with many left (a loose first bound, or many points tied at the k-th
 * distance) the rest of the chunk is filtered again, into *spare. */
static void check_chunk(const search_ctx *x, int64_t c, qstate *st, survivors *sv,
                        survivors *spare, int64_t *stats) {
    if (sv->dense) {
        check_dense(x, c, st, sv->mask, 0, stats);
        return;
    }
    int64_t slot0 = c * CHUNK;
    const float *rows = x->data + slot0 * x->d;
    const int32_t *cand = sv->list;
    int nc = sv->n;
    for (int i = 0; i < nc; i++) {
        if (i + PREFETCH_AHEAD < nc)
            __builtin_prefetch(rows + (int64_t)cand[i + PREFETCH_AHEAD] * x->d);
        float dist = exact_dist(st->q, rows + (int64_t)cand[i] * x->d, x->d, x->metric,
                                st->bound);
        if (!(dist < st->bound)) continue;
        push(st, x->k, dist, slot0 + cand[i]);
        stats[ST_PUSHES]++;
        if (!st->dirty || (nc - i <= REFILTER_MIN && st->bound > 0.0f)) continue;
        int rebuilt = refresh_terms(x, st, stats);
        if (st->done) return;
        if (!rebuilt || st->nterms == 0) continue; /* the filter would not change */
        stats[ST_REFILTERS]++;
        int done_to = cand[i];
        filter_chunk(x, c, st, spare, stats);
        if (spare->dense) {
            check_dense(x, c, st, spare->mask, done_to + 1, stats);
            return;
        }
        survivors *t = sv; /* continue with the new list; the old one becomes the spare */
        sv = spare, spare = t;
        int first = 0;
        while (first < sv->n && sv->list[first] <= done_to) first++;
        cand = sv->list + first, nc = sv->n - first, i = -1;
    }
}

/* Distances from q to sample points p0..p0+15 into acc (structure-of-arrays sample with
 * row stride m), computed exactly as exact_dist does. Returns the mask of the points
 * whose distance is < thr, stopping early (mask 0) once all sixteen are known to be
 * >= thr. */
static inline unsigned sample_group(const float *q, const float *col, int64_t m, int d,
                                    int metric, float thr, float *acc) {
    const v16 vlim = v16_set1(thr);
    v16 a = v16_set1(0.0f);
    for (int j = 0; j < d; j++) {
        v16 e = v16_sub(v16_set1(q[j]), v16_load(col + (size_t)j * m));
        if (metric == METRIC_LINF) a = v16_max(a, v16_abs(e));
        else if (metric == METRIC_L1) a = v16_add(a, v16_abs(e));
        else a = v16_add(a, v16_mul(e, e));
        if ((j & 3) == 3 && !v16_lt(a, vlim)) return 0;
    }
    v16_store(acc, a);
    return v16_lt(a, vlim);
}

/* Upper bound on the k-th neighbour distance of q: the k-th smallest distance to the
 * sample (computed exactly as exact_dist does, so those k sample points pass
 * `dist <= bound`). Groups of sample points whose distances are all known to be at least
 * the current k-th are skipped early: they cannot change the k-th. */
static float sample_bound(const search_ctx *x, const float *q, float *top) {
    const knn_index *ix = x->ix;
    int m = ix->m, k = x->k, cnt = 0;
    if (m < k) return INFINITY;
    float thr = INFINITY; /* current k-th smallest (inf until k are known) */
    float acc[SAMPLE_GROUP];
    for (int p0 = 0; p0 < m; p0 += SAMPLE_GROUP) {
        unsigned mask = sample_group(q, ix->sample + p0, m, x->d, x->metric, thr, acc);
        for (; mask; mask &= mask - 1) {
            float v = acc[__builtin_ctz(mask)];
            if (cnt == k && v >= thr) continue;
            int pos = cnt < k ? cnt++ : k - 1;
            while (pos > 0 && top[pos - 1] > v) {
                top[pos] = top[pos - 1];
                pos--;
            }
            top[pos] = v;
            if (cnt == k) thr = top[k - 1];
        }
    }
    return cnt == k ? top[k - 1] : INFINITY;
}

/* One task: a block of queries scans all chunks, chunk by chunk, so that each chunk's
 * bitmaps are reused from L2 by the whole block. The exact checks of a query's candidates
 * wait until the next query has been filtered, so that their rows arrive meanwhile. */
static void search_task(void *arg, int64_t task) {
    search_ctx *x = (search_ctx *)arg;
    int64_t q0 = task * x->block;
    int64_t q1 = q0 + x->block < x->B ? q0 + x->block : x->B;
    int nq = (int)(q1 - q0), d = x->d, k = x->k, nside = 2 * d;
    int64_t stats[ST_N] = {0};
    qstate *st = (qstate *)calloc(nq, sizeof(qstate));
    int32_t *off = (int32_t *)malloc(sizeof(int32_t) * nq * nside);
    uint64_t *neg = (uint64_t *)malloc(sizeof(uint64_t) * nq * nside);
    int16_t *side = (int16_t *)malloc(sizeof(int16_t) * nq * nside);
    int16_t *code = (int16_t *)malloc(sizeof(int16_t) * nq * nside);
    int16_t *tpos = (int16_t *)malloc(sizeof(int16_t) * nq * nside);
    float *tsel = (float *)malloc(sizeof(float) * nq * nside);
    float *top = (float *)malloc(sizeof(float) * k);
    survivors *sv = (survivors *)malloc(sizeof(survivors) * 3); /* 2 in flight + spare */
    if (!st || !off || !neg || !side || !code || !tpos || !tsel || !top || !sv) {
        __atomic_store_n(&x->status, -1, __ATOMIC_RELAXED);
        goto done;
    }
    for (int i = 0; i < nq; i++) {
        qstate *s = &st[i];
        s->q = x->Q + (q0 + i) * d;
        s->hd = x->out_d + (q0 + i) * k;
        s->hs = x->out_s + (q0 + i) * k;
        s->off = off + i * nside, s->neg = neg + i * nside;
        s->side = side + i * nside, s->code = code + i * nside;
        s->tpos = tpos + i * nside, s->tsel = tsel + i * nside;
        float t0 = x->flags & FLAG_TEST_FALLBACK ? 0.0f : sample_bound(x, s->q, top);
        /* accept dist <= t0, which at least k sample points satisfy */
        s->bound = t0 < INFINITY ? next_up(t0) : INFINITY;
        make_terms(x, s, s->bound, 1);
        stats[ST_TERM_BUILDS]++;
    }
    int64_t nchunks = (x->n + CHUNK - 1) / CHUNK;
    for (int pass = 0; pass < 2; pass++) {
        for (int64_t c = 0; c < nchunks; c++) {
            qstate *pend = NULL; /* filtered, awaiting its exact checks in sv[1 - buf] */
            int buf = 0;
            for (int i = 0; i < nq; i++) {
                qstate *s = &st[i];
                if (s->done || (pass == 1 && !s->rescan)) continue;
                refresh_terms(x, s, stats);
                if (s->done) continue;
                int nc = filter_chunk(x, c, s, &sv[buf], stats);
                if (pend) check_chunk(x, c, pend, &sv[1 - buf], &sv[2], stats);
                pend = nc > 0 ? s : NULL;
                if (pend) buf = 1 - buf;
            }
            if (pend) check_chunk(x, c, pend, &sv[1 - buf], &sv[2], stats);
        }
        if (pass == 1) break; /* the unpruned pass found every point at a finite distance */
        /* Safety net: should a sample bound ever have been too tight (fewer than k found),
         * those queries rescan without pruning. The argument in retrieval.py rules it out
         * (but for points at distance +inf, which no bound accepts: see below). */
        int again = 0;
        for (int i = 0; i < nq; i++) {
            qstate *s = &st[i];
            if (s->count == k) continue;
            again = s->rescan = 1;
            stats[ST_FALLBACKS]++;
            s->bound = INFINITY;
            s->count = s->dirty = s->done = 0;
            make_terms(x, s, INFINITY, 1);
        }
        if (!again) break;
    }
    /* A point at distance +inf (finite inputs whose difference, sum or square overflows) is
     * never accepted (acceptance needs dist < bound): if fewer than k points are at a finite
     * distance, the unpruned pass found them all, and the list ends with the smallest of
     * the other slots, at +inf, which is how brute force orders them. */
    for (int i = 0; i < nq; i++) {
        qstate *s = &st[i];
        for (int64_t slot = 0; s->count < k && slot < x->n; slot++) {
            int listed = 0;
            for (int j = 0; j < s->count; j++) listed |= s->hs[j] == slot;
            if (!listed) {
                s->hd[s->count] = INFINITY;
                s->hs[s->count] = slot;
                s->count++;
            }
        }
    }
    if (x->stats)
        for (int i = 0; i < ST_N; i++) __atomic_fetch_add(&x->stats[i], stats[i], __ATOMIC_RELAXED);
done:
    free(st), free(off), free(neg), free(side), free(code), free(tpos), free(tsel), free(top);
    free(sv);
}

/* Exact k nearest neighbours of the B queries Q [B][d] among slots 0..n-1 (n >= k):
 * out_d [B][k] ascending, out_s [B][k], ties broken by the smaller slot. `stats` (or NULL)
 * gets ST_N counters added; flags: FLAG_* (tests only). Returns 0, or -1 if work buffers
 * could not be allocated. */
int64_t knn_search(const knn_index *ix, const float *data, int64_t n, const float *Q, int64_t B,
                   int32_t k, int32_t metric, float *out_d, int64_t *out_s, int32_t nthreads,
                   int32_t block, int64_t *stats, int32_t flags) {
    search_ctx x;
    memset(&x, 0, sizeof x);
    x.ix = ix, x.data = data, x.n = n, x.d = ix->d, x.k = k, x.metric = metric;
    x.Q = Q, x.B = B, x.out_d = out_d, x.out_s = out_s, x.stats = stats, x.flags = flags;
    x.block = block > 0 ? block : 64;
    parallel_for(nthreads, (B + x.block - 1) / x.block, search_task, &x);
    return x.status;
}

/* ================================================================== the box engine
 *
 * A second index over the same buffer for low action dimension (ira/retrieval.py chooses
 * it by d; its docstring has the argument for exactness). The buffer's points are copied,
 * in a spatial order, into blocks of BL points, BL blocks forming a superblock of SP
 * points: a k-d partition (median splits on the dimension of largest spread, at multiples
 * of SP while a range holds more, then of BL) makes each block and superblock a tight box.
 * Boxes are stored as [lo, hi] per dimension, structure of arrays, so that one AVX-512
 * vector (two AVX2 ones) tests 16 boxes. Points written since that snapshot go to a tail,
 * time-ordered, in blocks and superblocks of their own whose boxes grow as points arrive; an overwritten
 * slot's old entry is switched off in its block's lane mask (boxes never shrink, so they
 * stay supersets). The snapshot is rebuilt when the tail is full (the caller decides).
 *
 * Search, per query: a lower bound on the distance to every superblock box, the nearest
 * superblock first, then every superblock whose bound does not exceed the current k-th
 * distance, inside it every such block, inside those the exact distances of all 16 lanes
 * at once. Slots arrive in no particular order, so the top-k list orders by (distance,
 * slot) itself: that is the tie rule. A box's bound is computed with the same float
 * operations as the distance, with the gap to the box in place of each |q_j - a_j|; as
 * fl(q - a) is monotone in a, and sums and maxima are monotone in each term, it never
 * exceeds the distance of any point inside. */

#define BL 16       /* points per block: one vector per dimension */
#define SB 16       /* blocks per superblock */
#define SP (BL * SB)
#define KB_MAX_DIM 64
#define KB_SPLIT 8  /* more candidate superblocks than this: visit them roughly by bound */
#define KB_BUCKETS 16

typedef struct {
    int32_t d;
    int64_t capacity;
    int64_t tail_cap;   /* points the tail can hold (a multiple of SP) */
    int64_t nsup_max;   /* superblocks the arrays hold: snapshot + tail, a multiple of 16 */
    int64_t nsnap_sup;  /* superblocks of the current snapshot */
    int64_t ntail;      /* points in the tail */
    float *pts;         /* [nsup_max * SB][d][BL] coordinates of each block's points */
    int64_t *slot;      /* [nsup_max * SP] slot of each entry */
    uint32_t *valid;    /* [nsup_max * SB] live lanes of each block */
    float *blo, *bhi;   /* [nsup_max][d][SB] block boxes */
    float *slo, *shi;   /* [d][nsup_max] superblock boxes */
    int64_t *bmin;      /* [nsup_max * SB] smallest slot each block ever held */
    int64_t *smin;      /* [nsup_max] the same per superblock */
    int64_t *pos;       /* [capacity] entry holding each slot, -1 if none */
    int64_t *order;     /* [capacity] build scratch */
} kbox;

void kbox_free(kbox *b) {
    if (!b) return;
    free(b->pts), free(b->slot), free(b->valid), free(b->blo), free(b->bhi);
    free(b->slo), free(b->shi), free(b->pos), free(b->order), free(b->bmin), free(b->smin);
    free(b);
}

/* An empty index for a buffer of `capacity` slots of d floats, with a tail of at most
 * tail_cap points; NULL if memory is short. */
kbox *kbox_new(int64_t capacity, int32_t d, int64_t tail_cap) {
    if (d < 1 || d > KB_MAX_DIM || capacity < 1) return NULL;
    kbox *b = (kbox *)calloc(1, sizeof(kbox));
    if (!b) return NULL;
    b->d = d, b->capacity = capacity;
    b->tail_cap = (tail_cap + SP - 1) / SP * SP;
    int64_t nsup = (capacity + SP - 1) / SP + b->tail_cap / SP;
    b->nsup_max = (nsup + 15) / 16 * 16;
    int64_t nblk = b->nsup_max * SB, npt = b->nsup_max * SP;
    b->pts = (float *)malloc(sizeof(float) * npt * d);
    b->slot = (int64_t *)malloc(sizeof(int64_t) * npt);
    b->valid = (uint32_t *)calloc(nblk, sizeof(uint32_t));
    b->blo = (float *)malloc(sizeof(float) * nblk * d);
    b->bhi = (float *)malloc(sizeof(float) * nblk * d);
    b->slo = (float *)malloc(sizeof(float) * b->nsup_max * d);
    b->shi = (float *)malloc(sizeof(float) * b->nsup_max * d);
    b->bmin = (int64_t *)malloc(sizeof(int64_t) * nblk);
    b->smin = (int64_t *)malloc(sizeof(int64_t) * b->nsup_max);
    b->pos = (int64_t *)malloc(sizeof(int64_t) * (capacity > 0 ? capacity : 1));
    b->order = (int64_t *)malloc(sizeof(int64_t) * (capacity > 0 ? capacity : 1));
    if (!b->pts || !b->slot || !b->valid || !b->blo || !b->bhi || !b->slo || !b->shi ||
        !b->pos || !b->order || !b->bmin || !b->smin) {
        kbox_free(b);
        return NULL;
    }
    return b;
}

/* Whether slot s sorts before slot u by (coordinate j, slot): equal actions (many are,
 * e.g. clipped at +-1) are thus split by slot, so that blocks of equal points hold runs of
 * slots and a block whose smallest slot is too large can be skipped at a tie. */
static inline int kb_before(const float *data, int d, int j, int64_t s, int64_t u) {
    float a = data[s * d + j], b = data[u * d + j];
    return a < b || (a == b && s < u);
}

/* Reorders o[lo..hi) so that o[nth] holds the element of rank nth by (coordinate j, slot),
 * none after it before it in that order and none before it after. */
static void kb_select(int64_t *o, int64_t lo, int64_t hi, int64_t nth, const float *data,
                      int d, int j) {
    uint64_t rng = 0x9E3779B97F4A7C15ull ^ (uint64_t)(hi - lo);
    while (hi - lo > 1) {
        rng ^= rng << 13, rng ^= rng >> 7, rng ^= rng << 17;
        int64_t p = o[lo + (int64_t)(rng % (uint64_t)(hi - lo))];
        int64_t lt = lo, i = lo, gt = hi; /* [lo,lt) before p, [lt,i) == p, [gt,hi) after */
        while (i < gt) {
            int64_t t = o[i];
            if (kb_before(data, d, j, t, p)) o[i++] = o[lt], o[lt++] = t;
            else if (t != p) o[i] = o[--gt], o[gt] = t;
            else i++;
        }
        if (nth < lt) hi = lt;
        else if (nth >= gt) lo = gt;
        else return;
    }
}

/* The k-d order of o[lo..hi): ranges of more than SP points split at a multiple of SP
 * (so every superblock is one subtree), smaller ones at a multiple of BL. */
static void kb_partition(int64_t *o, int64_t lo, int64_t hi, const float *data, int d) {
    while (hi - lo > BL) {
        int64_t g = hi - lo > SP ? SP : BL;
        int64_t half = (hi - lo + 1) / 2;
        int64_t mid = lo + (half + g - 1) / g * g;
        if (mid >= hi) mid = hi - g;
        float mn[KB_MAX_DIM], mx[KB_MAX_DIM];
        for (int j = 0; j < d; j++) mn[j] = INFINITY, mx[j] = -INFINITY;
        for (int64_t i = lo; i < hi; i++) { /* one pass over the rows */
            const float *a = data + o[i] * d;
            for (int j = 0; j < d; j++)
                mn[j] = a[j] < mn[j] ? a[j] : mn[j], mx[j] = a[j] > mx[j] ? a[j] : mx[j];
        }
        int best = 0;
        float spread = -1.0f;
        for (int j = 0; j < d; j++)
            if (mx[j] - mn[j] > spread) spread = mx[j] - mn[j], best = j;
        kb_select(o, lo, hi, mid, data, d, best);
        kb_partition(o, lo, mid, data, d); /* depth ~ log2(n / BL) */
        lo = mid;
    }
}

static inline void kb_box_add(float *lo, float *hi, size_t stride, int d, const float *a) {
    for (int j = 0; j < d; j++) {
        lo[j * stride] = a[j] < lo[j * stride] ? a[j] : lo[j * stride];
        hi[j * stride] = a[j] > hi[j * stride] ? a[j] : hi[j * stride];
    }
}

/* Puts (slot s, coordinates a) at entry e and grows its boxes. */
static inline void kb_place(kbox *b, int64_t e, int64_t s, const float *a) {
    int d = b->d;
    int64_t blk = e / BL, sup = e / SP;
    int lane = (int)(e % BL);
    for (int j = 0; j < d; j++) b->pts[(blk * d + j) * BL + lane] = a[j];
    b->slot[e] = s;
    b->valid[blk] |= 1u << lane;
    b->pos[s] = e;
    b->bmin[blk] = s < b->bmin[blk] ? s : b->bmin[blk];
    b->smin[sup] = s < b->smin[sup] ? s : b->smin[sup];
    kb_box_add(b->blo + (size_t)sup * d * SB + blk % SB, b->bhi + (size_t)sup * d * SB + blk % SB,
               SB, d, a);
    kb_box_add(b->slo + sup, b->shi + sup, (size_t)b->nsup_max, d, a);
}

static void kb_clear(kbox *b, int64_t sup0, int64_t sup1) {
    int d = b->d;
    for (int64_t s = sup0; s < sup1; s++) {
        for (int j = 0; j < d; j++) {
            b->slo[j * b->nsup_max + s] = INFINITY, b->shi[j * b->nsup_max + s] = -INFINITY;
            for (int u = 0; u < SB; u++) {
                b->blo[((size_t)s * d + j) * SB + u] = INFINITY;
                b->bhi[((size_t)s * d + j) * SB + u] = -INFINITY;
            }
        }
        memset(b->valid + s * SB, 0, sizeof(uint32_t) * SB);
        b->smin[s] = INT64_MAX;
        for (int u = 0; u < SB; u++) b->bmin[s * SB + u] = INT64_MAX;
    }
}

/* Snapshot of slots 0..n-1 of data [capacity][d]; empties the tail. Returns the number of
 * non-finite coordinates (the index is then unusable until rebuilt). */
int64_t kbox_build(kbox *b, const float *data, int64_t n) {
    int d = b->d;
    int64_t bad = 0;
    for (int64_t i = 0; i < n * d; i++) bad += !isfinite(data[i]);
    if (bad) return bad;
    for (int64_t s = 0; s < b->capacity; s++) b->pos[s] = -1;
    for (int64_t s = 0; s < n; s++) b->order[s] = s;
    kb_partition(b->order, 0, n, data, d);
    b->nsnap_sup = (n + SP - 1) / SP;
    b->ntail = 0;
    kb_clear(b, 0, b->nsup_max);
    for (int64_t e = 0; e < n; e++) kb_place(b, e, b->order[e], data + b->order[e] * d);
    return 0;
}

/* Follows the `count` slots start, start+1, ... (mod capacity) that were overwritten: their
 * old entries go dark, the new values join the tail. Returns the number of non-finite
 * coordinates, or -1 if the tail is full (rebuild instead). */
int64_t kbox_update(kbox *b, const float *data, int64_t start, int64_t count) {
    int d = b->d;
    if (b->ntail + count > b->tail_cap) return -1;
    int64_t bad = 0;
    for (int64_t r = 0; r < count; r++) {
        int64_t s = (start + r) % b->capacity;
        const float *a = data + s * d;
        for (int j = 0; j < d; j++) bad += !isfinite(a[j]);
        int64_t e = b->pos[s];
        if (e >= 0) b->valid[e / BL] &= ~(1u << (e % BL));
        kb_place(b, b->nsnap_sup * SP + b->ntail++, s, a);
    }
    return bad;
}

int64_t kbox_tail(const kbox *b) { return b->ntail; }

typedef struct {
    const kbox *b;
    const float *Q;
    int64_t B;
    int k, metric, block;
    float *out_d;
    int64_t *out_s;
    int64_t *stats;
    int64_t status;
} kb_ctx;

typedef struct {
    float *hd;
    int64_t *hs;
    int count, k;
} kb_top;

static inline float kb_kth(const kb_top *t) { return t->count < t->k ? INFINITY : t->hd[t->k - 1]; }

/* Whether a box at lower bound lb whose smallest slot is smin may hold a point that enters
 * the list: one strictly closer than the k-th, or tied with it at a smaller slot. */
static inline int kb_may(const kb_top *t, float lb, int64_t smin) {
    if (t->count < t->k) return 1;
    float kth = t->hd[t->k - 1];
    return lb < kth || (lb == kth && smin < t->hs[t->k - 1]);
}

/* Offers (dist, slot) to the list, ordered by (distance, slot). */
static inline void kb_push(kb_top *t, float dist, int64_t slot) {
    int k = t->k;
    float *hd = t->hd;
    int64_t *hs = t->hs;
    if (t->count == k && !(dist < hd[k - 1] || (dist == hd[k - 1] && slot < hs[k - 1]))) return;
    int p = t->count < k ? t->count++ : k - 1;
    while (p > 0 && (hd[p - 1] > dist || (hd[p - 1] == dist && hs[p - 1] > slot))) {
        hd[p] = hd[p - 1], hs[p] = hs[p - 1];
        p--;
    }
    hd[p] = dist, hs[p] = slot;
}

/* Lower bounds of the distance from q to 16 boxes (lo/hi: dimension j at j * stride): the
 * distance's float operations with the gap max(lo_j - q_j, q_j - hi_j, 0) for |q_j - a_j|. */
static inline v16 kb_gap16(const float *q, const float *lo, const float *hi, size_t stride,
                           int d, int metric) {
    v16 a = v16_set1(0.0f), z = v16_set1(0.0f);
    for (int j = 0; j < d; j++) {
        v16 vq = v16_set1(q[j]);
        v16 g = v16_max(v16_sub(v16_load(lo + j * stride), vq), v16_sub(vq, v16_load(hi + j * stride)));
        g = v16_max(g, z);
        if (metric == METRIC_LINF) a = v16_max(a, g);
        else if (metric == METRIC_L1) a = v16_add(a, g);
        else a = v16_add(a, v16_mul(g, g));
    }
    return a;
}

/* Exact distances of block blk's live lanes; the ones that beat the k-th enter the list. */
static inline void kb_block(const kbox *b, int64_t blk, const float *q, int metric, kb_top *t,
                            int64_t *stats) {
    int d = b->d;
    const float *p = b->pts + (size_t)blk * d * BL;
    uint32_t live = b->valid[blk];
    float dist[BL];
    v16 a = v16_set1(0.0f);
    for (int j = 0; j < d; j++) {
        v16 e = v16_sub(v16_set1(q[j]), v16_load(p + j * BL));
        if (metric == METRIC_LINF) a = v16_max(a, v16_abs(e));
        else if (metric == METRIC_L1) a = v16_add(a, v16_abs(e));
        else a = v16_add(a, v16_mul(e, e));
    }
    live &= v16_le(a, v16_set1(kb_kth(t)));
    v16_store(dist, a);
    stats[ST_CANDIDATES] += BL;
    for (; live; live &= live - 1) {
        int u = __builtin_ctz(live);
        kb_push(t, dist[u], b->slot[blk * BL + u]);
        stats[ST_PUSHES]++;
    }
}

/* Visit order of boxes: nearest bound first, at equal bounds the smaller slots first. */
static inline int kb_sooner(float lb1, int64_t m1, float lb2, int64_t m2) {
    return lb1 < lb2 || (lb1 == lb2 && m1 < m2);
}

/* Superblock s: each block whose box may hold a point that beats the k-th, nearest first. */
static inline void kb_super(const kbox *b, int64_t s, const float *q, int metric, kb_top *t,
                            int64_t *stats) {
    int d = b->d;
    const float *lo = b->blo + (size_t)s * d * SB, *hi = b->bhi + (size_t)s * d * SB;
    const uint32_t *valid = b->valid + s * SB;
    const int64_t *bmin = b->bmin + s * SB;
    float lb[SB];
    const v16 v = kb_gap16(q, lo, hi, SB, d, metric);
    /* blocks with live points and a bound <= the k-th */
    uint32_t cand = v16_le(v, v16_set1(kb_kth(t))) & v16_nonzero_u32(valid);
    v16_store(lb, v);
    stats[ST_CHUNKS]++;
    int idx[SB], n = 0;
    for (; cand; cand &= cand - 1) {
        int u = __builtin_ctz(cand), p = n++;
        while (p > 0 && kb_sooner(lb[u], bmin[u], lb[idx[p - 1]], bmin[idx[p - 1]]))
            idx[p] = idx[p - 1], p--;
        idx[p] = u;
    }
    for (int i = 0; i < n; i++) {
        if (!kb_may(t, lb[idx[i]], bmin[idx[i]])) continue;
        stats[ST_TERMS]++;
        kb_block(b, s * SB + idx[i], q, metric, t, stats);
    }
}

/* The bin of bound v in [lbmin, lbmin + KB_BUCKETS / scale], always within 0..KB_BUCKETS-1
 * (also if scale overflowed to inf and the product is NaN). */
static inline int kb_bin(float v, float lbmin, float scale) {
    float f = (v - lbmin) * scale;
    if (!(f >= 0.0f)) return 0;
    return f < (float)(KB_BUCKETS - 1) ? (int)f : KB_BUCKETS - 1;
}

static void kb_task(void *arg, int64_t task) {
    kb_ctx *x = (kb_ctx *)arg;
    const kbox *b = x->b;
    int d = b->d;
    int64_t nsup = b->nsnap_sup + (b->ntail + SP - 1) / SP;
    int64_t nvec = (nsup + 15) / 16 * 16; /* within nsup_max; unused ones are empty boxes */
    int64_t stats[ST_N] = {0};
    float *lb = (float *)malloc(sizeof(float) * (nvec > 0 ? nvec : 1));
    int32_t *next = (int32_t *)malloc(sizeof(int32_t) * (nvec > 0 ? nvec : 1));
    int32_t *order = (int32_t *)malloc(sizeof(int32_t) * (nvec > 0 ? nvec : 1));
    if (!lb || !next || !order) {
        free(lb), free(next), free(order);
        __atomic_store_n(&x->status, -1, __ATOMIC_RELAXED);
        return;
    }
    int64_t q0 = task * x->block, q1 = q0 + x->block < x->B ? q0 + x->block : x->B;
    for (int64_t qi = q0; qi < q1; qi++) {
        const float *q = x->Q + qi * d;
        kb_top t = {x->out_d + qi * x->k, x->out_s + qi * x->k, 0, x->k};
        for (int64_t s = 0; s < nvec; s += 16)
            v16_store(lb + s, kb_gap16(q, b->slo + s, b->shi + s, (size_t)b->nsup_max, d,
                                       x->metric));
        /* the nearest superblock first (a first k-th), then the others whose bound does
         * not exceed it, roughly nearest first (below) */
        int64_t best = 0, nc = 0;
        v16 vm = v16_set1(INFINITY);
        for (int64_t s = 0; s < nvec; s += 16) vm = v16_min(vm, v16_load(lb + s));
        const float m = v16_reduce_min(vm);
        for (int64_t s = 0; s < nvec; s += 16) { /* the first superblock at the minimum */
            unsigned hit = v16_eq(v16_load(lb + s), v16_set1(m));
            if (hit) { best = s + __builtin_ctz(hit); break; }
        }
        kb_super(b, best, q, x->metric, &t, stats);
        lb[best] = -1.0f; /* done (bounds are never negative) */
        const float lim = kb_kth(&t);
        /* Padding boxes (past nsup) are empty: bound inf, kept only while lim is inf, i.e.
         * fewer than k were found; they then come last in `order` (no bins below, lim being
         * inf), after every real superblock, so they are reached only if the whole index
         * holds fewer than k points, and then hold none either. */
        v16 vmin = v16_set1(INFINITY);
        for (int64_t s = 0; s < nvec; s += 16) {
            v16 v = v16_load(lb + s);
            unsigned keep = v16_ge(v, v16_set1(0.0f)) & v16_le(v, v16_set1(lim));
            nc += v16_compress_index(next + nc, keep, (int32_t)s);
            vmin = v16_mask_min(vmin, keep, v);
        }
        const float lbmin = v16_reduce_min(vmin);
        /* visit them by bound, roughly: a counting sort into KB_BUCKETS bins of the bound
         * (the k-th shrinks fastest that way) */
        if (nc > KB_SPLIT && lim < INFINITY && lim > lbmin) {
            int cnt[KB_BUCKETS + 1] = {0};
            float scale = (float)KB_BUCKETS / (lim - lbmin);
            for (int64_t i = 0; i < nc; i++) cnt[1 + kb_bin(lb[next[i]], lbmin, scale)]++;
            for (int u = 0; u < KB_BUCKETS; u++) cnt[u + 1] += cnt[u];
            for (int64_t i = 0; i < nc; i++) order[cnt[kb_bin(lb[next[i]], lbmin, scale)]++] = next[i];
        } else {
            memcpy(order, next, sizeof(int32_t) * (size_t)nc);
        }
        for (int64_t i = 0; i < nc; i++) {
            int64_t s = order[i];
            if (kb_may(&t, lb[s], b->smin[s])) kb_super(b, s, q, x->metric, &t, stats);
        }
        if (t.count < x->k) __atomic_store_n(&x->status, -2, __ATOMIC_RELAXED);
    }
    free(lb), free(next), free(order);
    if (x->stats)
        for (int i = 0; i < ST_N; i++) __atomic_fetch_add(&x->stats[i], stats[i], __ATOMIC_RELAXED);
}

/* Exact k nearest neighbours of the B queries Q [B][d] among the index's live entries
 * (which must number >= k): out_d [B][k] ascending (l2: squared), out_s [B][k], ties
 * broken by the smaller slot. Returns 0, -1 if memory is short, -2 if fewer than k were
 * found (the index did not hold k points). */
int64_t kbox_search(const kbox *b, const float *Q, int64_t B, int32_t k, int32_t metric,
                    float *out_d, int64_t *out_s, int32_t nthreads, int64_t *stats) {
    kb_ctx x = {b, Q, B, k, metric, 16, out_d, out_s, stats, 0};
    parallel_for(nthreads, (B + x.block - 1) / x.block, kb_task, &x);
    return x.status;
}
