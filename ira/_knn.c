/* Exact k-nearest-neighbour search over the explored-action buffer (native kernel).
 *
 * Compiled on first use by ira/retrieval.py (gcc -O3 -march=native -ffp-contract=off) and
 * called through ctypes on tensor data pointers. See the module docstring of
 * ira/retrieval.py for the algorithm and the argument for exactness; in short:
 *
 *   For every dimension j the index keeps `nb[j]` sorted boundaries beta[j][0..nb-1] and,
 *   for every boundary i, a bitmap G[j][i] over buffer slots: bit s is set iff
 *   data[s][j] >= beta[j][i]. A point within distance t of query q (any of the three metrics)
 *   has |q_j - a_j| <= t in every dimension, so it lies in the conjunction over j of
 *   "a_j >= lo_j" and "a_j <= hi_j", each of which is contained in one bitmap (or its
 *   complement). ANDing those bitmaps 512 slots at a time yields a superset of the points
 *   within t; each survivor is then checked with the exact float32 distance.
 *
 * Bitmap layout: bits[((chunk * d + j) * nbmax + i) * WORDS + w], chunks of CHUNK slots, so
 * one chunk's bitmaps are contiguous and stay in L2 while a block of queries scans them.
 *
 * Floating point: distances are computed exactly as brute_force_knn computes them in torch:
 * diff = q_j - a_j (float32, rounded), then max |diff| (linf), or a sequential float32 sum
 * over j = 0..d-1 of |diff| (l1) or of diff*diff rounded before adding (l2, then sqrtf).
 * -ffp-contract=off forbids fused multiply-adds that would change the rounding.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define KNN_ABI 3
#define CHUNK 4096               /* slots per chunk */
#define WORDS (CHUNK / 64)       /* uint64 words per bitmap per chunk */
#define BLOCK_WORDS 8            /* one 512-bit block = 512 slots */
#define BLOCKS (WORDS / BLOCK_WORDS)
#define MAX_TERM_SEL 0.97f       /* filter terms passing more than this are not worth a load */

enum { METRIC_LINF = 0, METRIC_L1 = 1, METRIC_L2 = 2 };

int knn_abi_version(void) { return KNN_ABI; }
int knn_chunk_size(void) { return CHUNK; }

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
    for (int i = 1; i < nthreads; i++) {
        if (pthread_create(&tid[started], NULL, pool_worker, &p) == 0) started++;
    }
    pool_worker(&p);
    for (int i = 0; i < started; i++) pthread_join(tid[i], NULL);
}

/* ------------------------------------------------------------------ codes and bitmaps */

/* Number of boundaries <= v (boundaries sorted ascending); NaN gives 0. */
static inline int code_of(const float *b, int nb, double v) {
    int lo = 0, hi = nb;
    while (lo < hi) {
        int mid = (lo + hi) >> 1;
        if ((double)b[mid] <= v) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}

typedef struct {
    const float *data;
    int64_t n;
    int d, nbmax;
    const float *bounds;
    const int32_t *nb;
    uint64_t *bits;
    uint8_t *codes;
    int64_t nonfinite;
} build_ctx;

/* Moves slot s of dimension j from its stored code to `code`, flipping G[j][i] bits. */
static inline void set_code(uint64_t *bits, uint8_t *codes, int d, int nbmax, int64_t s, int j,
                            int code) {
    int old = codes[s * d + j];
    if (old == code) return;
    int64_t c = s / CHUNK;
    uint64_t *w = bits + ((size_t)(c * d + j) * nbmax) * WORDS + (s % CHUNK) / 64;
    uint64_t m = 1ull << (s % 64);
    if (code > old)
        for (int i = old; i < code; i++) w[(size_t)i * WORDS] |= m;
    else
        for (int i = code; i < old; i++) w[(size_t)i * WORDS] &= ~m;
    codes[s * d + j] = (uint8_t)code;
}

static void build_chunk(void *arg, int64_t c) {
    build_ctx *x = (build_ctx *)arg;
    int64_t end = (c + 1) * CHUNK < x->n ? (c + 1) * CHUNK : x->n;
    int64_t bad = 0;
    for (int64_t s = c * CHUNK; s < end; s++) {
        for (int j = 0; j < x->d; j++) {
            float v = x->data[s * x->d + j];
            if (!isfinite(v)) bad++;
            set_code(x->bits, x->codes, x->d, x->nbmax, s, j,
                     code_of(x->bounds + (size_t)j * x->nbmax, x->nb[j], v));
        }
    }
    if (bad) __atomic_fetch_add(&x->nonfinite, bad, __ATOMIC_RELAXED);
}

/* Fills codes/bitmaps for slots 0..n-1 (bits and codes must be zero on entry).
 * Returns the number of non-finite coordinates seen. */
int64_t knn_build(const float *data, int64_t n, int32_t d, const float *bounds,
                  const int32_t *nb, int32_t nbmax, uint64_t *bits, uint8_t *codes,
                  int32_t nthreads) {
    build_ctx x = {data, n, d, nbmax, bounds, nb, bits, codes, 0};
    parallel_for(nthreads, (n + CHUNK - 1) / CHUNK, build_chunk, &x);
    return x.nonfinite;
}

/* Re-encodes the m slots start, start+1, ... (mod capacity) after they were overwritten.
 * Returns the number of non-finite coordinates seen. */
int64_t knn_update(const float *data, int64_t start, int64_t m, int64_t capacity, int32_t d,
                   const float *bounds, const int32_t *nb, int32_t nbmax, uint64_t *bits,
                   uint8_t *codes) {
    int64_t bad = 0;
    for (int64_t r = 0; r < m; r++) {
        int64_t s = (start + r) % capacity;
        for (int j = 0; j < d; j++) {
            float v = data[s * d + j];
            if (!isfinite(v)) bad++;
            set_code(bits, codes, d, nbmax, s, j,
                     code_of(bounds + (size_t)j * nbmax, nb[j], v));
        }
    }
    return bad;
}

/* ------------------------------------------------------------------ exact distances */

/* Exact distance of a to q, or +inf as soon as it is certain to be >= bound.
 * The returned value, when finite, is bit-identical to brute_force_knn's. */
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
    if (metric == METRIC_L1) {
        for (int j = 0; j < d; j++) {
            s = s + fabsf(q[j] - a[j]);
            if (s >= bound) return INFINITY; /* partial sums only grow */
        }
        return s;
    }
    /* l2: s > bound^2 (1 + 1e-6) implies sqrtf(s) >= bound, with margin for rounding */
    float sq = (float)((double)bound * (double)bound * (1.0 + 1e-6));
    for (int j = 0; j < d; j++) {
        float e = q[j] - a[j];
        float e2 = e * e;
        s = s + e2;
        if (s > sq) return INFINITY;
    }
    return sqrtf(s);
}

/* ------------------------------------------------------------------ search */

typedef struct {
    const float *data;
    int64_t n;
    int d, k, metric, nbmax;
    const float *Q;
    int64_t B;
    const uint64_t *bits;
    const float *bounds;
    const int32_t *nb;
    const float *sel;
    const float *sample; /* [d][m], structure of arrays */
    int m;
    int block; /* queries per task */
    float *out_d;
    int64_t *out_s;
    int64_t failed; /* queries that needed the unpruned fallback (should stay 0) */
} search_ctx;

typedef struct {
    float bound;  /* accept a point iff its distance < bound */
    int count;    /* neighbours found so far (<= k) */
    int nterms;
    int dirty;    /* bound tightened since the terms were made */
    float tfilt;  /* threshold the current terms were made for */
} qstate;

/* Builds the filter terms of query q for threshold t: offsets of bitmaps within a chunk
 * and XOR masks (0: a_j >= beta, ~0: a_j < beta), most selective first. */
static int make_terms(const search_ctx *x, const float *q, float t, int32_t *off,
                      uint64_t *neg) {
    if (!(t < INFINITY)) return 0;
    int nt = 0;
    float tsel[2 * 64];
    for (int j = 0; j < x->d; j++) {
        const float *b = x->bounds + (size_t)j * x->nbmax;
        const float *sl = x->sel + (size_t)j * x->nbmax;
        double qd = q[j], td = t;
        double delta = 1e-6 * (fabs(qd) + td) + 1e-30; /* covers float32 rounding */
        int cl = code_of(b, x->nb[j], qd - td - delta);
        int ch = code_of(b, x->nb[j], qd + td + delta);
        size_t base = (size_t)j * x->nbmax;
        if (cl >= 1 && sl[cl - 1] < MAX_TERM_SEL) { /* a_j >= beta[cl-1] */
            off[nt] = (int32_t)((base + cl - 1) * WORDS);
            neg[nt] = 0;
            tsel[nt++] = sl[cl - 1];
        }
        if (ch < x->nb[j] && 1.0f - sl[ch] < MAX_TERM_SEL) { /* a_j < beta[ch] */
            off[nt] = (int32_t)((base + ch) * WORDS);
            neg[nt] = ~0ull;
            tsel[nt++] = 1.0f - sl[ch];
        }
    }
    for (int i = 1; i < nt; i++) { /* insertion sort by selectivity */
        float s = tsel[i];
        int32_t o = off[i];
        uint64_t g = neg[i];
        int p = i;
        while (p > 0 && tsel[p - 1] > s) {
            tsel[p] = tsel[p - 1];
            off[p] = off[p - 1];
            neg[p] = neg[p - 1];
            p--;
        }
        tsel[p] = s;
        off[p] = o;
        neg[p] = g;
    }
    return nt;
}

/* Inserts (dist, slot) into the sorted top-k list; slots arrive in increasing order, so
 * equal distances keep the smaller slot first. */
static inline void push(float *hd, int64_t *hs, qstate *st, int k, float dist, int64_t slot) {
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

static inline void check_word(const search_ctx *x, const float *q, float *hd, int64_t *hs,
                              qstate *st, uint64_t word, int64_t slot0) {
    while (word) {
        int64_t s = slot0 + __builtin_ctzll(word);
        word &= word - 1;
        if (s >= x->n) return;
        float dist = exact_dist(q, x->data + s * x->d, x->d, x->metric, st->bound);
        if (dist < st->bound) push(hd, hs, st, x->k, dist, s);
    }
}

/* Scans chunk c for one query with its current terms. */
static void scan_chunk(const search_ctx *x, int64_t c, const float *q, float *hd, int64_t *hs,
                       qstate *st, const int32_t *off, const uint64_t *neg) {
    const uint64_t *cb = x->bits + (size_t)c * x->d * x->nbmax * WORDS;
    int64_t slot0 = c * CHUNK;
    int64_t left = x->n - slot0;
    int nblk = left >= CHUNK ? BLOCKS : (int)((left + 511) / 512);
    int nt = st->nterms;
    for (int blk = 0; blk < nblk; blk++) {
        const uint64_t *bb = cb + blk * BLOCK_WORDS;
        uint64_t w[BLOCK_WORDS];
#if defined(__AVX512F__)
        __m512i acc = _mm512_set1_epi64(-1);
        int t = 0;
        for (; t + 1 < nt; t += 2) {
            __m512i x0 = _mm512_loadu_si512((const void *)(bb + off[t]));
            __m512i x1 = _mm512_loadu_si512((const void *)(bb + off[t + 1]));
            acc = _mm512_ternarylogic_epi64(acc, x0, _mm512_set1_epi64((long long)neg[t]), 0x60);
            acc = _mm512_ternarylogic_epi64(acc, x1, _mm512_set1_epi64((long long)neg[t + 1]),
                                            0x60);
            if (!_mm512_test_epi64_mask(acc, acc)) break;
        }
        if (t + 1 < nt) continue; /* left the loop early: nothing survived */
        if (t < nt) {
            __m512i x0 = _mm512_loadu_si512((const void *)(bb + off[t]));
            acc = _mm512_ternarylogic_epi64(acc, x0, _mm512_set1_epi64((long long)neg[t]), 0x60);
        }
        if (!_mm512_test_epi64_mask(acc, acc)) continue;
        _mm512_storeu_si512((void *)w, acc);
#else
        for (int u = 0; u < BLOCK_WORDS; u++) w[u] = ~0ull;
        for (int t = 0; t < nt; t++) {
            uint64_t any = 0;
            for (int u = 0; u < BLOCK_WORDS; u++) {
                w[u] &= bb[off[t] + u] ^ neg[t];
                any |= w[u];
            }
            if (!any) break;
        }
#endif
        for (int u = 0; u < BLOCK_WORDS; u++)
            if (w[u]) check_word(x, q, hd, hs, st, w[u], slot0 + blk * 512 + u * 64);
    }
}

/* k-th smallest of v[0..m-1] (v is reordered). */
static float kth_smallest(float *v, int m, int k) {
    int lo = 0, hi = m - 1, want = k - 1;
    while (lo < hi) {
        float pivot = v[(lo + hi) >> 1];
        int i = lo, j = hi;
        while (i <= j) {
            while (v[i] < pivot) i++;
            while (v[j] > pivot) j--;
            if (i <= j) {
                float tmp = v[i];
                v[i] = v[j];
                v[j] = tmp;
                i++;
                j--;
            }
        }
        if (want <= j) hi = j;
        else if (want >= i) lo = i;
        else return v[want];
    }
    return v[want];
}

/* Upper bound on the k-th neighbour distance of q: the k-th distance within the sample. */
static float sample_bound(const search_ctx *x, const float *q, float *sd) {
    int m = x->m, d = x->d;
    if (m < x->k) return INFINITY;
    for (int p = 0; p < m; p++) sd[p] = 0.0f;
    for (int j = 0; j < d; j++) {
        const float *col = x->sample + (size_t)j * m;
        float qj = q[j];
        if (x->metric == METRIC_LINF) {
            for (int p = 0; p < m; p++) {
                float e = fabsf(qj - col[p]);
                sd[p] = e > sd[p] ? e : sd[p];
            }
        } else if (x->metric == METRIC_L1) {
            for (int p = 0; p < m; p++) sd[p] = sd[p] + fabsf(qj - col[p]);
        } else {
            for (int p = 0; p < m; p++) {
                float e = qj - col[p];
                float e2 = e * e;
                sd[p] = sd[p] + e2;
            }
        }
    }
    if (x->metric == METRIC_L2)
        for (int p = 0; p < m; p++) sd[p] = sqrtf(sd[p]);
    return kth_smallest(sd, m, x->k);
}

static void search_task(void *arg, int64_t task) {
    search_ctx *x = (search_ctx *)arg;
    int64_t q0 = task * x->block;
    int64_t q1 = q0 + x->block < x->B ? q0 + x->block : x->B;
    int nq = (int)(q1 - q0), d = x->d, k = x->k;
    int maxt = 2 * d;
    qstate *st = (qstate *)malloc(sizeof(qstate) * nq);
    int32_t *off = (int32_t *)malloc(sizeof(int32_t) * nq * maxt);
    uint64_t *neg = (uint64_t *)malloc(sizeof(uint64_t) * nq * maxt);
    float *sd = (float *)malloc(sizeof(float) * (x->m > 0 ? x->m : 1));
    if (!st || !off || !neg || !sd) {
        __atomic_fetch_add(&x->failed, -1000000000LL, __ATOMIC_RELAXED);
        free(st), free(off), free(neg), free(sd);
        return;
    }
    for (int i = 0; i < nq; i++) {
        const float *q = x->Q + (q0 + i) * d;
        float t0 = sample_bound(x, q, sd);
        /* accept dist <= t0: at least k sample points qualify */
        st[i].bound = t0 < INFINITY ? nextafterf(t0, INFINITY) : INFINITY;
        st[i].count = 0;
        st[i].dirty = 0;
        st[i].tfilt = st[i].bound;
        st[i].nterms = make_terms(x, q, st[i].bound, off + i * maxt, neg + i * maxt);
    }
    int64_t nchunks = (x->n + CHUNK - 1) / CHUNK;
    for (int64_t c = 0; c < nchunks; c++) {
        for (int i = 0; i < nq; i++) {
            const float *q = x->Q + (q0 + i) * d;
            if (st[i].dirty) {
                st[i].dirty = 0;
                if (st[i].bound < st[i].tfilt) {
                    st[i].tfilt = st[i].bound;
                    st[i].nterms = make_terms(x, q, st[i].bound, off + i * maxt, neg + i * maxt);
                }
            }
            scan_chunk(x, c, q, x->out_d + (q0 + i) * k, x->out_s + (q0 + i) * k, &st[i],
                       off + i * maxt, neg + i * maxt);
        }
    }
    /* Safety net: should the sample bound ever have been too tight, rescan unpruned. */
    for (int i = 0; i < nq; i++) {
        if (st[i].count == k) continue;
        __atomic_fetch_add(&x->failed, 1, __ATOMIC_RELAXED);
        const float *q = x->Q + (q0 + i) * d;
        st[i].bound = INFINITY;
        st[i].count = 0;
        st[i].nterms = 0;
        for (int64_t c = 0; c < nchunks; c++)
            scan_chunk(x, c, q, x->out_d + (q0 + i) * k, x->out_s + (q0 + i) * k, &st[i],
                       off + i * maxt, neg + i * maxt);
    }
    free(st), free(off), free(neg), free(sd);
}

/* Exact k nearest neighbours of the B queries among slots 0..n-1 (n >= k).
 * out_d [B][k] ascending, out_s [B][k]; ties broken by the smaller slot.
 * Returns the number of queries that needed the unpruned fallback (>= 0), or < 0 on
 * allocation failure. */
int64_t knn_search(const float *data, int64_t n, int32_t d, const float *Q, int64_t B,
                   int32_t k, int32_t metric, const uint64_t *bits, const float *bounds,
                   const int32_t *nb, const float *sel, int32_t nbmax, float *out_d,
                   int64_t *out_s, int32_t nthreads, int32_t sample_size, int32_t block) {
    search_ctx x;
    memset(&x, 0, sizeof x);
    x.data = data, x.n = n, x.d = d, x.k = k, x.metric = metric, x.nbmax = nbmax;
    x.Q = Q, x.B = B, x.bits = bits, x.bounds = bounds, x.nb = nb, x.sel = sel;
    x.out_d = out_d, x.out_s = out_s;
    x.block = block > 0 ? block : 32;
    /* strided sample of slots for the initial bound; pointless when n is small */
    int m = sample_size;
    if (m < k) m = 0;
    if ((int64_t)m * 4 > n) m = 0;
    float *sample = NULL;
    if (m > 0) {
        sample = (float *)malloc(sizeof(float) * (size_t)m * d);
        if (!sample) return -1;
        for (int p = 0; p < m; p++) {
            int64_t s = ((int64_t)p * n) / m;
            for (int j = 0; j < d; j++) sample[(size_t)j * m + p] = data[s * d + j];
        }
    }
    x.sample = sample, x.m = m;
    parallel_for(nthreads, (B + x.block - 1) / x.block, search_task, &x);
    free(sample);
    return x.failed;
}
