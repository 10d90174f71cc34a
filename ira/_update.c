/* The learner's update (agent.py) as native calls, for the CPU: TD3 / DDPG, and IRA's terms;
 * SAC's (sac.py) in upd_sac_update, from the same pieces (at the end of this file).
 *
 * The same arithmetic as `Agent.update` with the torch backend: target policy smoothing
 * and the clipped double-Q target (Eq. 10's y), the critics' squared TD error, the
 * deterministic policy gradient through Q1 (Eq. 2), Adam (ira/optim.py's FlatAdam) and the
 * Polyak average of the targets; with neighbours from the retrieval (IRA, NNTD3): their
 * ranking by min_i Q'_i in one target-critic pass (Eq. 7), RDE (Eq. 9) and GAG (Eq. 12);
 * PEER's representation term (He et al. 2023; losses.peer_loss) in RDE's place. Each loss
 * term is one function named as its ira/losses.py counterpart, with its value and its
 * gradient w.r.t. its inputs ("the loss terms" below; SAC's in the SAC section).
 * The matrix products call the BLAS sgemm_ that PyTorch itself uses (its address comes
 * from ira/native_update.py); the rest is done in a few fused loops with no per-operation
 * dispatch: bias + ReLU after each product, bias gradients accumulated in the ReLU backward,
 * one loop per Adam step and per Polyak average. Backward passes are written out by hand;
 * tests/test_native_update.py checks every gradient against autograd.
 *
 * Precision (agent.precision): "fp32" runs every product in sgemm_. "bf16" runs the wide
 * products (half_product(): use_bf16()'s shapes, outside the parts kept in fp32) with bf16
 * inputs and fp32 accumulation and output: on AMX tiles (amx_gemm(), its own section below)
 * where upd_net.amx is set, else in MKL's cblas_gemm_bf16bf16f32, also taken from
 * libtorch_cpu. Their inputs are bf16 copies ("twins") written by the
 * loops that produce the fp32 values: the epilogues after each product, the ReLU / tanh
 * backward, the concatenations, and, for the weights, the Adam and Polyak loops (the four
 * parameter vectors have bf16 shadows of the same layout, kept current as they are
 * written; upd_sync() rebuilds them after the parameters were changed from outside). Kept
 * fp32, by measurement on trained networks (bench/bf16_equivalence.log): the master
 * weights, Adam, Polyak, the biases, every activation and gradient (each product's output),
 * the losses, TD targets and the ranking's comparisons; the first layers' forward (mm32:
 * observations and actions are not rounded to 8 bits) and the input gradient of the
 * critic's first layer; both critics' output layers (N = 1); the parts in fp32_parts
 * (by default the actor step's forward path, pi(s) and Q1(s, pi(s)); see
 * ira/native_update.py). The ranking's hidden layers use a delta split (rank_layers) that
 * keeps the Q differences between neighbours at about fp32 precision.
 *
 * Layouts (float32, row-major, as the PyTorch modules hold them):
 *   actor layer l:  W [out, in], b [out]             (nn.Linear)
 *   critic layer l: W [E, in, out], b [E, out]       (EnsembleCritic, E members)
 * The caller owns every buffer; `scratch` holds upd_scratch_floats() floats, 64-byte aligned.
 */

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__)
/* Elementwise loops in 512-bit vectors where the CPU has them (gcc prefers 256 bits
 * otherwise): the same IEEE operations per element, so the same results. */
#pragma GCC target("prefer-vector-width=512")
#endif

#define UPD_ABI 8
#define MAXL 8

typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *,
                         const float *, const float *, const int *, const float *, const int *,
                         const float *, float *, const int *);
typedef uint16_t bf16;  /* the upper half of an IEEE float32 */
/* MKL: C = alpha op(A) op(B) + beta C, bf16 A and B, float C (CBLAS enums as ints) */
typedef void (*gemm_bf16_fn)(int layout, int transa, int transb, int M, int N, int K,
                             float alpha, const bf16 *A, int lda, const bf16 *B, int ldb,
                             float beta, float *C, int ldc);
enum { CBLAS_ROW_MAJOR = 101, CBLAS_NO_TRANS = 111, CBLAS_TRANS = 112 };

typedef struct {
    int32_t batch, members, layers;  /* B, E, L (linear layers per network, >= 2) */
    int32_t max_k;                   /* most neighbours ranked per state (0: no ranking) */
    int32_t asz[MAXL + 1];           /* actor widths: obs, hidden..., act */
    int32_t csz[MAXL + 1];           /* critic widths: obs + act, hidden..., 1 */
    float *aw[MAXL], *ab[MAXL];      /* actor */
    float *atw[MAXL], *atb[MAXL];    /* target actor */
    float *agw[MAXL], *agb[MAXL];    /* actor gradient */
    float *cw[MAXL], *cb[MAXL];      /* critics */
    float *ctw[MAXL], *ctb[MAXL];    /* target critics */
    float *cgw[MAXL], *cgb[MAXL];    /* critic gradient */
    float *a_flat, *at_flat, *ag_flat, *a_m, *a_v;  /* flat vectors for Adam and Polyak */
    float *c_flat, *ct_flat, *cg_flat, *c_m, *c_v;
    int64_t a_n, c_n;
    float *scratch;
    void *sgemm;
    /* bf16 (precision "bf16"; all NULL / 0 for "fp32") */
    int32_t bf16;
    void *gemm_bf16;                                  /* cblas_gemm_bf16bf16f32 */
    bf16 *a_flat_h, *at_flat_h, *c_flat_h, *ct_flat_h;  /* shadows of the four vectors */
    bf16 *scratch_h;   /* twin of scratch: [i] = bf16 of scratch[i] where a loop wrote it */
    int64_t scratch_n; /* floats in scratch (and bf16s in scratch_h) */
    /* optional product trace for tools/bench.py and the tests: trace[0] counts the
     * products (also past trace_cap), then 6 ints each: ta, tb, M, N, K, 1 if in bf16 */
    int32_t *trace;
    int32_t trace_cap;
    /* bf16: parts of the update whose products stay fp32 (PART_* bits; their loops still
     * write the twins that later parts read) */
    int32_t fp32_parts;
    int32_t rank_plain;  /* bf16: 1 ranks without the delta split (for measurements only) */
    /* SAC (upd_sac_update): the actor is a squashed Gaussian, its last layer linear with
     * 2A outputs (mean, log_std), log_std clamped to [log_std_min, log_std_max]; the
     * target-actor pointers alias the actor's (SAC has no target actor) */
    int32_t gaussian;
    float log_std_min, log_std_max;
    int32_t amx;  /* bf16: 1 runs the bf16 products on AMX tiles (amx_gemm), 0 in MKL */
} upd_net;

enum {
    PART_TARGET = 1,      /* target actor and target critics at (s', a') */
    PART_RANK = 2,        /* the ranking pass over the neighbours */
    PART_CRITIC_FWD = 4,  /* the critics' forward pass of the critic step */
    PART_CRITIC_BWD = 8,  /* its backward */
    PART_Q1 = 16,         /* the actor step's Q1(s, pi(s)) */
    PART_Q1_BWD = 128,    /* Q1's backward to pi */
    PART_ACTOR_BWD = 32,  /* the actor's backward */
    PART_POLICY = 64,     /* pi(s) */
};
static _Thread_local int part;  /* the part of the update running now */

typedef struct {  /* one update */
    const float *obs, *action, *reward, *discount, *next_obs;  /* [B,O] [B,A] [B] [B] [B,O] */
    const float *noise;               /* [B, A] standard normal draws */
    float gamma, tau, noise_std, noise_clip;
    int32_t update_actor;
    float beta1, beta2, eps;          /* Adam */
    float c_step, c_bias2_sqrt;       /* critic: -lr / (1 - beta1^t), sqrt(1 - beta2^t) */
    float a_step, a_bias2_sqrt;       /* actor, at its own t */
    /* guided (IRA, NNTD3): upd_policy() has computed pi(s); neighbours are its K nearest */
    int32_t guided, k;
    int32_t rank;                     /* 1: rank the K by min_i Q'_i (IRA); 0: a_opt = nearest */
    int32_t rde;                      /* RDE_*: the critic's representation term */
    float alpha, mu;
    int32_t gag_mean;                 /* 1: GAG averages over action dimensions too */
    int32_t gag_scale;                /* GAG_SCALE_*: how the actor's Q term is weighed */
    const float *neighbours;          /* [B, K, A] */
    float *target_q;                  /* out [B, K] (rank) */
    int64_t *opt, *sub;               /* out [B] (rank) */
    float *a_opt;                     /* out [B, A] (guided) */
    float *metrics;                   /* out [M_COUNT]: see M_* */
    float *td_target;                 /* out [B] (optional): y of Eq. 10 */
    /* SAC (upd_sac_update): noise [B, A] above is the critic step's draws for a' ~ pi(.|s') */
    const float *actor_noise;         /* [B, A]: the actor step's draws (update_actor) */
    float *log_alpha, *alpha_m, *alpha_v;  /* the temperature log(alpha) [1] and its Adam */
    float t_step, t_bias2_sqrt;       /* its Adam scalars, at its own t */
    float target_entropy;             /* H_target of Eq. 18 */
} upd_call;

/* M_QW, M_GAGW: the weights the actor step gave its Q term and its GAG term; M_ALPHA,
 * M_TEMPERATURE, M_ENTROPY (SAC): alpha at the update's start, Eq. 18's loss, -mean log pi */
enum { M_CRITIC, M_TD, M_Q1, M_Q2, M_Y, M_ACTOR, M_RDE, M_GAG, M_QW, M_GAGW, M_ALPHA,
       M_TEMPERATURE, M_ENTROPY, M_COUNT };
/* upd_call.rde: none; RDE at (s, pi(s)) (Eq. 9); RDE at the replayed (s, a) (the authors'
 * code); PEER's alpha <phi(s, a), phi'(s', a')> (not guided) */
enum { RDE_NONE = 0, RDE_POLICY = 1, RDE_REPLAY = 2, RDE_PEER = 3 };
/* upd_call.gag_scale (ira.gag_scale): the Q term's weight 1; 1 / mean |Q1| ("q");
 * mean ||dQ1/da|| normalised ("grad") */
enum { GAG_SCALE_NONE = 0, GAG_SCALE_Q = 1, GAG_SCALE_GRAD = 2 };

int upd_abi_version(void) { return UPD_ABI; }
int upd_max_layers(void) { return MAXL; }

/* The seam with ira/native_update.py, checked there at load: the size of the two structs it
 * mirrors with ctypes, the offset of each of their fields by name, and the value of each
 * named constant both sides use, so that a disagreement is a one-line error, not a crash. */
typedef struct { const char *name; int64_t value; } upd_entry;
#define FIELD(s, f) {#f, (int64_t)offsetof(s, f)}
static const upd_entry NET_FIELDS[] = {
    FIELD(upd_net, batch), FIELD(upd_net, members), FIELD(upd_net, layers),
    FIELD(upd_net, max_k), FIELD(upd_net, asz), FIELD(upd_net, csz), FIELD(upd_net, aw),
    FIELD(upd_net, ab), FIELD(upd_net, atw), FIELD(upd_net, atb), FIELD(upd_net, agw),
    FIELD(upd_net, agb), FIELD(upd_net, cw), FIELD(upd_net, cb), FIELD(upd_net, ctw),
    FIELD(upd_net, ctb), FIELD(upd_net, cgw), FIELD(upd_net, cgb), FIELD(upd_net, a_flat),
    FIELD(upd_net, at_flat), FIELD(upd_net, ag_flat), FIELD(upd_net, a_m), FIELD(upd_net, a_v),
    FIELD(upd_net, c_flat), FIELD(upd_net, ct_flat), FIELD(upd_net, cg_flat),
    FIELD(upd_net, c_m), FIELD(upd_net, c_v), FIELD(upd_net, a_n), FIELD(upd_net, c_n),
    FIELD(upd_net, scratch), FIELD(upd_net, sgemm), FIELD(upd_net, bf16),
    FIELD(upd_net, gemm_bf16), FIELD(upd_net, a_flat_h), FIELD(upd_net, at_flat_h),
    FIELD(upd_net, c_flat_h), FIELD(upd_net, ct_flat_h), FIELD(upd_net, scratch_h),
    FIELD(upd_net, scratch_n), FIELD(upd_net, trace), FIELD(upd_net, trace_cap),
    FIELD(upd_net, fp32_parts), FIELD(upd_net, rank_plain), FIELD(upd_net, gaussian),
    FIELD(upd_net, log_std_min), FIELD(upd_net, log_std_max), FIELD(upd_net, amx),
};
static const upd_entry CALL_FIELDS[] = {
    FIELD(upd_call, obs), FIELD(upd_call, action), FIELD(upd_call, reward),
    FIELD(upd_call, discount), FIELD(upd_call, next_obs), FIELD(upd_call, noise),
    FIELD(upd_call, gamma), FIELD(upd_call, tau), FIELD(upd_call, noise_std),
    FIELD(upd_call, noise_clip), FIELD(upd_call, update_actor), FIELD(upd_call, beta1),
    FIELD(upd_call, beta2), FIELD(upd_call, eps), FIELD(upd_call, c_step),
    FIELD(upd_call, c_bias2_sqrt), FIELD(upd_call, a_step), FIELD(upd_call, a_bias2_sqrt),
    FIELD(upd_call, guided), FIELD(upd_call, k), FIELD(upd_call, rank), FIELD(upd_call, rde),
    FIELD(upd_call, alpha), FIELD(upd_call, mu), FIELD(upd_call, gag_mean),
    FIELD(upd_call, gag_scale), FIELD(upd_call, neighbours), FIELD(upd_call, target_q),
    FIELD(upd_call, opt), FIELD(upd_call, sub), FIELD(upd_call, a_opt),
    FIELD(upd_call, metrics), FIELD(upd_call, td_target), FIELD(upd_call, actor_noise),
    FIELD(upd_call, log_alpha), FIELD(upd_call, alpha_m), FIELD(upd_call, alpha_v),
    FIELD(upd_call, t_step), FIELD(upd_call, t_bias2_sqrt), FIELD(upd_call, target_entropy),
};
#undef FIELD
#define CONSTANT(c) {#c, (int64_t)(c)}
static const upd_entry CONSTANTS[] = {
    CONSTANT(MAXL), CONSTANT(M_CRITIC), CONSTANT(M_TD), CONSTANT(M_Q1), CONSTANT(M_Q2),
    CONSTANT(M_Y), CONSTANT(M_ACTOR), CONSTANT(M_RDE), CONSTANT(M_GAG), CONSTANT(M_QW),
    CONSTANT(M_GAGW), CONSTANT(M_ALPHA), CONSTANT(M_TEMPERATURE), CONSTANT(M_ENTROPY),
    CONSTANT(M_COUNT), CONSTANT(RDE_NONE), CONSTANT(RDE_POLICY), CONSTANT(RDE_REPLAY),
    CONSTANT(RDE_PEER), CONSTANT(GAG_SCALE_NONE), CONSTANT(GAG_SCALE_Q),
    CONSTANT(GAG_SCALE_GRAD), CONSTANT(PART_TARGET), CONSTANT(PART_RANK),
    CONSTANT(PART_CRITIC_FWD), CONSTANT(PART_CRITIC_BWD), CONSTANT(PART_Q1),
    CONSTANT(PART_Q1_BWD), CONSTANT(PART_ACTOR_BWD), CONSTANT(PART_POLICY),
};
#undef CONSTANT

static const upd_entry *seam_table(int which, int *count) {
    switch (which) {
    case 0: *count = (int)(sizeof NET_FIELDS / sizeof *NET_FIELDS); return NET_FIELDS;
    case 1: *count = (int)(sizeof CALL_FIELDS / sizeof *CALL_FIELDS); return CALL_FIELDS;
    default: *count = (int)(sizeof CONSTANTS / sizeof *CONSTANTS); return CONSTANTS;
    }
}

/* which: 0 upd_net, 1 upd_call: its sizeof */
int64_t upd_seam_sizeof(int which) {
    return which == 0 ? (int64_t)sizeof(upd_net) : (int64_t)sizeof(upd_call);
}
/* which: 0 upd_net's fields, 1 upd_call's, 2 the named constants: how many */
int upd_seam_count(int which) {
    int count;
    seam_table(which, &count);
    return count;
}
/* the i-th entry's name, and its offset (fields) or value (constants) in *value */
const char *upd_seam_entry(int which, int i, int64_t *value) {
    int count;
    const upd_entry *t = seam_table(which, &count);
    if (i < 0 || i >= count) return NULL;
    *value = t[i].value;
    return t[i].name;
}

/* float32 -> bf16, round to nearest even (as torch's .bfloat16(); NaN -> 0x7fc0) */
static inline bf16 to_bf16(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return 0x7fc0;
    return (bf16)((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
}

static int in_range(const float *p, const float *base, int64_t count) {
    const uintptr_t a = (uintptr_t)p, b = (uintptr_t)base;
    return base && a >= b && a < b + (uintptr_t)count * sizeof(float);
}

/* The bf16 twin of p (a pointer into the scratch or into one of the parameter vectors), or
 * NULL where there is none (fp32 precision, the gradient vectors, the caller's inputs). */
static bf16 *twin(const upd_net *n, const float *p) {
    if (!n->bf16) return NULL;
    if (in_range(p, n->scratch, n->scratch_n)) return n->scratch_h + (p - n->scratch);
    if (in_range(p, n->a_flat, n->a_n)) return n->a_flat_h + (p - n->a_flat);
    if (in_range(p, n->at_flat, n->a_n)) return n->at_flat_h + (p - n->at_flat);
    if (in_range(p, n->c_flat, n->c_n)) return n->c_flat_h + (p - n->c_flat);
    if (in_range(p, n->ct_flat, n->c_n)) return n->ct_flat_h + (p - n->ct_flat);
    return NULL;
}

/* Which products may run in bf16 (measured, bench/bf16_gemm_probe.log): those with
 * M, K >= 16 and N >= 2. A dimension of 1 to 6 (the action's, the critics' output) makes
 * MKL's bf16 kernel no faster or slower than sgemm_ (its packing costs what AMX saves),
 * except N = 6 (the actor's output layer), 1.6x faster. N = 1 (Q = phi w) stays fp32. On
 * top of the shape rule, by measurement on trained networks (bench/bf16_equivalence.log):
 * the first layer's forward is always fp32 (mm32: rounding observations and actions to 8
 * bits was the largest error of all, and these products are narrow, K = obs + act, so bf16
 * gains little there), and the ranking's hidden layers use the delta split (rank_layers). */
#define BF16_MIN 16
static int use_bf16(int M, int N, int K) { return M >= BF16_MIN && K >= BF16_MIN && N >= 2; }

/* ------------------------------------------------------------------ bf16 products on AMX
 * amx_gemm(): row-major C[M, N] = op(A)[M, K] op(B)[K, N], bf16 inputs, fp32 accumulation
 * and output, on the CPU's AMX tile unit (Sapphire Rapids and later), used in place of MKL's
 * cblas_gemm_bf16bf16f32 where upd_net.amx is set (ira/native_update.py sets it where the
 * CPU lists amx_bf16 and upd_amx_available() says this build can use it).
 *
 * Tiles: TDPBF16PS C += A B takes a C tile of 16 x 16 fp32, an A tile of 16 rows x 32 bf16
 * (row m: A[m][k0 .. k0 + 32]) and a B tile in "VNNI" layout, 16 rows x 16 pairs: row p,
 * pair n = (B[k0 + 2p][n], B[k0 + 2p + 1][n]) (pairs of K rows interleaved). The operands
 * are packed per call into a thread-local buffer as a sequence of such 1 KB tiles, zero
 * padded to multiples of 32 in M, N and K (so odd sizes need no special kernel: the padding
 * adds zeros to the dot products), with AVX-512 moves:
 *   A (ta = 0): not packed where M and K are multiples of 32 (tiles are loaded from A with
 *     its row stride), else row m of a tile is a masked 64-byte load of A's row;
 *   A (ta = 1, A stored [K, M]: the weight gradients' X^T and dY^T): rows 2p and 2p + 1
 *     interleaved into 32-bit pairs (p, m), then a 16 x 16 transpose of the 32-bit words;
 *   B (tb = 0, B stored [K, N]): rows 2p and 2p + 1 interleaved;
 *   B (tb = 1, B stored [N, K]: the actor's forward W^T, the backward's W^T): row n's 32
 *     bf16 are already 16 pairs (n, p): a 16 x 16 transpose of the 32-bit words.
 * The kernel then runs 2 x 2 C tiles (32 x 32 of C) at a time over K: per 32 of K, 2 A and
 * 2 B tile loads feed 4 TDPBF16PS. Tiles inside C are stored straight into C, edge tiles
 * through a 16 x 16 buffer. The products of bf16 pairs are exact in fp32 and accumulated in
 * fp32 in K order, as MKL's: at every shape of the update the two give the same bits
 * (tests/test_amx.py holds them to the accumulation bound only).
 *
 * Measured (bench/amx_gemm_probe.log, bench/README.md): a 256^3 product alone takes
 * 27-30 us here, packing 6-8 us of it, against MKL's 33-38 us: MKL's bf16 call is not
 * slow when hot, and a whole update gains 1.0-1.25x. Not done, since it would not pay:
 * weights kept pre-packed by the Adam and Polyak loops (the B packing is 5-9 us per call,
 * and each weight is used once or twice per update between two writes, so it would move
 * the cost, not remove it; it needs two packed copies per weight, for W and W^T).
 * Without AMX in the build (no -march=native, or a CPU without it) upd_amx_available() is 0
 * and every bf16 product goes to MKL. */
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BW__) && \
    defined(__AVX512VL__) && defined(__linux__)
#define UPD_AMX 1
#include <cpuid.h>
#include <immintrin.h>
#include <stdlib.h>
#include <sys/syscall.h>
#include <unistd.h>

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18
#define AMX_TILE_BF16 512  /* bf16 per packed tile: 16 rows x 64 bytes */

static int amx_state = -1;  /* -1: not asked yet; 0: unavailable; 1: usable */

/* 1 if this process can run AMX tiles: the CPU has AMX-TILE and AMX-BF16 (CPUID leaf 7,
 * EDX bits 24 and 22) and Linux granted the tile data state (asked once per process). */
int upd_amx_available(void) {
    if (amx_state < 0) {
        unsigned a, b, c, d;
        int ok = __get_cpuid_count(7, 0, &a, &b, &c, &d) && (d >> 24 & 1) && (d >> 22 & 1);
        ok = ok && syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0;
        amx_state = ok;
    }
    return amx_state;
}

typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} amx_config;

/* The thread's packing buffer, grown as needed (never shrunk). NULL if malloc fails. */
static _Thread_local bf16 *amx_buf;
static _Thread_local size_t amx_cap;
static bf16 *amx_space(size_t count) {
    if (count > amx_cap) {
        free(amx_buf);
        amx_buf = aligned_alloc(64, (count * sizeof(bf16) + 63) & ~(size_t)63);
        amx_cap = amx_buf ? count : 0;
    }
    return amx_buf;
}

static inline int round32(int x) { return (x + 31) & ~31; }

/* lanes [0, count) of a 16- or 32-lane mask (count clipped to [0, lanes]) */
static inline __mmask32 lanes(int count, int max) {
    count = count < 0 ? 0 : (count > max ? max : count);
    return count >= 32 ? 0xffffffffu : ((1u << count) - 1u);
}

/* 16 x 16 transpose of 32-bit words: r[i] word j <-> r[j] word i. Four rounds of swapping
 * the off-diagonal d x d blocks (d = 8, 4, 2, 1) of each 2d x 2d block: row i (i & d = 0)
 * takes its top-right block from row i + d, row i + d its bottom-left from row i. */
static const int32_t transpose_lo[4][16] __attribute__((aligned(64))) = {
    {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23},
    {0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27},
    {0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29},
    {0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30}};
static const int32_t transpose_hi[4][16] __attribute__((aligned(64))) = {
    {8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31},
    {4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31},
    {2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31},
    {1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31}};
static inline void transpose32(__m512i *r) {
    for (int s = 0, d = 8; s < 4; s++, d /= 2) {
        const __m512i lo = _mm512_load_si512(transpose_lo[s]);
        const __m512i hi = _mm512_load_si512(transpose_hi[s]);
        for (int i = 0; i < 16; i++) {
            if (i & d) continue;
            const __m512i a = r[i], b = r[i + d];
            r[i] = _mm512_permutex2var_epi32(a, lo, b);
            r[i + d] = _mm512_permutex2var_epi32(a, hi, b);
        }
    }
}

/* [x0 y0 x1 y1 ... x15 y15] from two rows of 16 bf16 */
static inline __m512i interleave16(__m256i x, __m256i y) {
    static const int16_t idx[32] = {0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23,
                                    8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31};
    const __m512i xy = _mm512_inserti64x4(_mm512_castsi256_si512(x), y, 1);
    return _mm512_permutexvar_epi16(_mm512_loadu_si512(idx), xy);
}

/* 16 bf16 of row `row` (< rows, else zeros) from column c0, lanes past `cols` zero */
static inline __m256i load16(const bf16 *X, int ld, int row, int rows, int c0, int cols) {
    if (row >= rows) return _mm256_setzero_si256();
    return _mm256_maskz_loadu_epi16((__mmask16)lanes(cols - c0, 16), X + (int64_t)row * ld + c0);
}

static inline __m512i load32(const bf16 *X, int ld, int row, int rows, int c0, int cols) {
    if (row >= rows) return _mm512_setzero_si512();
    return _mm512_maskz_loadu_epi16(lanes(cols - c0, 32), X + (int64_t)row * ld + c0);
}

/* op(A) [M, K] into tiles (mb, kb) at out + (mb * KB + kb) * 512, M and K padded to 32 */
static void amx_pack_a(int ta, int M, int K, const bf16 *A, int lda, bf16 *out) {
    const int MB = round32(M) / 16, KB = round32(K) / 32;
    for (int mb = 0; mb < MB; mb++)
        for (int kb = 0; kb < KB; kb++) {
            bf16 *t = out + ((int64_t)mb * KB + kb) * AMX_TILE_BF16;
            if (!ta) {
                for (int r = 0; r < 16; r++)
                    _mm512_store_si512(t + 32 * r, load32(A, lda, mb * 16 + r, M, kb * 32, K));
                continue;
            }
            __m512i v[16];  /* v[p] word m = (A[k0 + 2p][m], A[k0 + 2p + 1][m]), A = [K, M] */
            for (int p = 0; p < 16; p++) {
                const int k = kb * 32 + 2 * p;
                v[p] = interleave16(load16(A, lda, k, K, mb * 16, M),
                                    load16(A, lda, k + 1, K, mb * 16, M));
            }
            transpose32(v);
            for (int r = 0; r < 16; r++) _mm512_store_si512(t + 32 * r, v[r]);
        }
}

/* op(B) [K, N] into VNNI tiles (nb, kb) at out + (nb * KB + kb) * 512, K and N padded to 32 */
static void amx_pack_b(int tb, int K, int N, const bf16 *B, int ldb, bf16 *out) {
    const int NB = round32(N) / 16, KB = round32(K) / 32;
    for (int nb = 0; nb < NB; nb++)
        for (int kb = 0; kb < KB; kb++) {
            bf16 *t = out + ((int64_t)nb * KB + kb) * AMX_TILE_BF16;
            if (!tb) {
                for (int p = 0; p < 16; p++) {
                    const int k = kb * 32 + 2 * p;
                    _mm512_store_si512(t + 32 * p,
                                       interleave16(load16(B, ldb, k, K, nb * 16, N),
                                                    load16(B, ldb, k + 1, K, nb * 16, N)));
                }
                continue;
            }
            __m512i v[16];  /* v[n] word p = (B[k0 + 2p][n], B[k0 + 2p + 1][n]), B = [N, K] */
            for (int r = 0; r < 16; r++) v[r] = load32(B, ldb, nb * 16 + r, N, kb * 32, K);
            transpose32(v);
            for (int p = 0; p < 16; p++) _mm512_store_si512(t + 32 * p, v[p]);
        }
}

/* C tile `tile` (an immediate) to C rows r0.., columns c0..: straight when it lies inside */
#define AMX_STORE(tile, r0, c0)                                                        \
    do {                                                                               \
        if ((r0) < M && (c0) < N) {                                                    \
            if ((r0) + 16 <= M && (c0) + 16 <= N) {                                    \
                _tile_stored(tile, C + (int64_t)(r0) * ldc + (c0), ldc * 4);           \
            } else {                                                                   \
                _tile_stored(tile, edge, 64);                                          \
                for (int r = 0; r < 16 && (r0) + r < M; r++)                           \
                    for (int j = 0; j < 16 && (c0) + j < N; j++)                       \
                        C[(int64_t)((r0) + r) * ldc + (c0) + j] = edge[16 * r + j];    \
            }                                                                          \
        }                                                                              \
    } while (0)

/* C = op(A) op(B) as described above; returns -1 (nothing done) if the buffer cannot grow */
static int amx_gemm(int ta, int tb, int M, int N, int K, const bf16 *A, int lda,
                    const bf16 *B, int ldb, float *C, int ldc) {
    const int Mp = round32(M), Np = round32(N), KB = round32(K) / 32;
    /* A as it is (row-major, whole tiles) needs no packing: tile (mb, kb) is then at
     * A + mb * 16 * lda + kb * 32 with a row stride of lda */
    const int direct = !ta && M % 32 == 0 && K % 32 == 0;
    const int64_t a_count = direct ? 0 : (int64_t)Mp * KB * 32, b_count = (int64_t)Np * KB * 32;
    bf16 *Bp = amx_space((size_t)(a_count + b_count));
    if (!Bp) return -1;
    bf16 *Ap = Bp + b_count;
    if (!direct) amx_pack_a(ta, M, K, A, lda, Ap);
    amx_pack_b(tb, K, N, B, ldb, Bp);
    /* A tile (mb, kb): a_tile + mb * a_row + kb * a_col, rows a_stride bytes apart */
    const bf16 *a_tile = direct ? A : Ap;
    const int64_t a_row = direct ? 16 * (int64_t)lda : (int64_t)KB * AMX_TILE_BF16;
    const int64_t a_col = direct ? 32 : AMX_TILE_BF16, a_stride = direct ? 2 * (int64_t)lda : 64;
    amx_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette = 1;
    for (int t = 0; t < 8; t++) cfg.rows[t] = 16, cfg.colsb[t] = 64;
    _tile_loadconfig(&cfg);
    float edge[256] __attribute__((aligned(64)));
    for (int nb = 0; nb < Np / 16; nb += 2)
        for (int mb = 0; mb < Mp / 16; mb += 2) {
            const bf16 *a0 = a_tile + mb * a_row, *a1 = a0 + a_row;
            const bf16 *b0 = Bp + (int64_t)nb * KB * AMX_TILE_BF16, *b1 = b0 + KB * AMX_TILE_BF16;
            _tile_zero(0);
            _tile_zero(1);
            _tile_zero(2);
            _tile_zero(3);
            for (int kb = 0; kb < KB; kb++) {
                const int64_t o = (int64_t)kb * AMX_TILE_BF16;
                _tile_loadd(4, a0 + kb * a_col, a_stride);
                _tile_loadd(5, a1 + kb * a_col, a_stride);
                _tile_loadd(6, b0 + o, 64);
                _tile_loadd(7, b1 + o, 64);
                _tile_dpbf16ps(0, 4, 6);
                _tile_dpbf16ps(1, 4, 7);
                _tile_dpbf16ps(2, 5, 6);
                _tile_dpbf16ps(3, 5, 7);
            }
            const int r0 = mb * 16, c0 = nb * 16;
            AMX_STORE(0, r0, c0);
            AMX_STORE(1, r0, c0 + 16);
            AMX_STORE(2, r0 + 16, c0);
            AMX_STORE(3, r0 + 16, c0 + 16);
        }
    _tile_release();
    return 0;
}
#else
int upd_amx_available(void) { return 0; }
static int amx_gemm(int ta, int tb, int M, int N, int K, const bf16 *A, int lda,
                    const bf16 *B, int ldb, float *C, int ldc) {
    (void)ta, (void)tb, (void)M, (void)N, (void)K, (void)A, (void)lda, (void)B, (void)ldb;
    (void)C, (void)ldc;
    return -1;
}
#endif

/* The bf16 product C = op(A) op(B) (row-major, as gemm()): on AMX where n->amx (and this
 * process may use the tiles: upd_amx_available() asks Linux once), else (and if AMX cannot
 * get its buffer) MKL's cblas_gemm_bf16bf16f32. */
static void gemm_half(const upd_net *n, int ta, int tb, int M, int N, int K, const bf16 *A,
                      int lda, const bf16 *B, int ldb, float *C, int ldc) {
    if (n->amx && upd_amx_available() && amx_gemm(ta, tb, M, N, K, A, lda, B, ldb, C, ldc) == 0)
        return;
    ((gemm_bf16_fn)n->gemm_bf16)(CBLAS_ROW_MAJOR, ta ? CBLAS_TRANS : CBLAS_NO_TRANS,
                                 tb ? CBLAS_TRANS : CBLAS_NO_TRANS, M, N, K, 1.0f, A, lda, B,
                                 ldb, 0.0f, C, ldc);
}

/* The BLAS call for row-major C[M,N] = op(A)[M,K] op(B)[K,N]: in bf16 from Ah and Bh when
 * both are given, else sgemm_ on A and B (as column-major that is C^T = op(B)^T op(A)^T, so
 * A and B swap places in the call). Recorded in the trace if there is one. */
static void gemm(const upd_net *n, int ta, int tb, int M, int N, int K, const float *A,
                 const bf16 *Ah, int lda, const float *B, const bf16 *Bh, int ldb, float *C,
                 int ldc) {
    const int half = Ah && Bh;
    if (n->trace) {
        if (n->trace[0] < n->trace_cap) {
            int32_t *t = n->trace + 1 + 6 * (int64_t)n->trace[0];
            t[0] = ta, t[1] = tb, t[2] = M, t[3] = N, t[4] = K, t[5] = half;
        }
        n->trace[0]++;
    }
    if (half) {
        gemm_half(n, ta, tb, M, N, K, Ah, lda, Bh, ldb, C, ldc);
        return;
    }
    const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
    const float one = 1.0f, zero = 0.0f;
    ((sgemm_fn)n->sgemm)(&cb, &ca, &N, &M, &K, &one, B, &ldb, A, &lda, &zero, C, &ldc);
}

/* Whether this product runs in bf16: bf16 precision, its part not kept in fp32, the shape. */
static int half_product(const upd_net *n, int M, int N, int K) {
    return n->bf16 && !(n->fp32_parts & part) && use_bf16(M, N, K);
}

/* C = op(A) op(B), in bf16 from A's and B's twins when half_product(), else sgemm_. */
static void mm(const upd_net *n, int ta, int tb, int M, int N, int K, const float *A, int lda,
               const float *B, int ldb, float *C, int ldc) {
    const bf16 *Ah = NULL, *Bh = NULL;
    if (half_product(n, M, N, K)) {
        Ah = twin(n, A);
        Bh = twin(n, B);
    }
    gemm(n, ta, tb, M, N, K, A, Ah, lda, B, Bh, ldb, C, ldc);
}

/* The same in fp32 always (the first layers' forward). */
static void mm32(const upd_net *n, int ta, int tb, int M, int N, int K, const float *A,
                 int lda, const float *B, int ldb, float *C, int ldc) {
    gemm(n, ta, tb, M, N, K, A, NULL, lda, B, NULL, ldb, C, ldc);
}

/* dst[i] = bf16 of src[i] */
static void convert(bf16 *restrict dst, const float *restrict src, int64_t count) {
    for (int64_t i = 0; i < count; i++) dst[i] = to_bf16(src[i]);
}

/* Rebuilds the four shadows from the parameter vectors (after they changed from outside:
 * a checkpoint load, the torch backend). Returns -1 in fp32 precision. */
int upd_sync(const upd_net *n) {
    if (!n->bf16) return -1;
    convert(n->a_flat_h, n->a_flat, n->a_n);
    convert(n->at_flat_h, n->at_flat, n->a_n);
    convert(n->c_flat_h, n->c_flat, n->c_n);
    convert(n->ct_flat_h, n->ct_flat, n->c_n);
    return 0;
}

static int64_t sum_widths(const int32_t *sz, int L) {
    int64_t s = 0;
    for (int l = 0; l < L; l++) s += sz[l + 1];
    return s;
}

static int64_t max_width(const upd_net *n) {
    int64_t m = 0;
    for (int i = 0; i <= n->layers; i++) {
        m = n->csz[i] > m ? n->csz[i] : m;
        m = n->asz[i] > m ? n->asz[i] : m;
    }
    return m;
}

/* Activations of layer l inside a block holding every layer's output for `rows` rows. */
static float *layer_out(const int32_t *sz, int64_t rows, float *acts, int l) {
    for (int i = 0; i < l; i++) acts += rows * sz[i + 1];
    return acts;
}

/* States per chunk of the ranking pass: about RANK_ROWS rows (state, neighbour) at a time,
 * so that a chunk's activations stay in the core's L2 cache instead of streaming B * K rows
 * (10 MB at B = 256, K = 10) through memory, which two runs on one machine would share. */
#define RANK_ROWS 256
static int rank_states(const upd_net *n, int K) {
    const int s = RANK_ROWS / K;
    return s < 1 ? 1 : (s > n->batch ? n->batch : s);
}

typedef struct {
    float *x_next, *x, *cact, *tact, *aact, *g0, *g1, *y, *dq, *dpi, *xr, *ract, *phi_sub, *dphi;
    float *obs, *next_obs, *nbr;  /* bf16: the caller's inputs copied in, to have twins */
    float *rref, *rdelta;         /* bf16 ranking: reference rows; the deltas (as bf16) */
    float *u, *act, *z, *logp, *da;  /* SAC: pre-tanh u, tanh(u), z [B, A]; log pi [B]; [B, A] */
    int32_t *argmin;                 /* SAC: the member of min_i Q_i(s, a) per state [B] */
} work;

/* Carves the scratch buffer (base NULL: only the size). Critic passes run over up to 2B
 * rows ((s, a) and (s, pi(s)) at once for RDE); the ranking pass over B * max_k rows. */
static int64_t carve(const upd_net *n, float *base, work *wk) {
    const int64_t B = n->batch, E = n->members, L = n->layers, I = n->csz[0];
    /* a ranking chunk has at most max(RANK_ROWS, K) rows, and at most B * K */
    int64_t R = n->max_k > RANK_ROWS ? n->max_k : RANK_ROWS;
    R = R < B * n->max_k ? R : B * n->max_k;
    const int64_t H = n->csz[L - 1], A = n->asz[L], O = n->asz[0];
    const int64_t ac = sum_widths(n->csz, L), aa = sum_widths(n->asz, L), w = max_width(n);
    const int64_t in = n->bf16 ? B * O : 0, nb = n->bf16 ? B * (n->max_k > 1 ? n->max_k : 1) * A : 0;
    const int64_t rb = n->bf16 && n->max_k ? 1 : 0;
    const int64_t g = n->gaussian ? 1 : 0, Ag = A / 2;  /* SAC: the head is [mean, log_std] */
    const int64_t sizes[25] = {
        B * I, 2 * B * I,           /* target critics' input; online critics' input */
        E * 2 * B * ac,             /* online critics' activations, every member */
        B * aa, B * aa,             /* target actor's, online actor's activations */
        2 * B * w, 2 * B * w,       /* two gradient blocks */
        B, 2 * B, B * A,            /* y, d loss / d q, d loss / d pi */
        E * B * n->csz[1], E * R * ac,  /* ranking: state part of layer 1, a chunk's activations */
        E * B * H, B * H,           /* target features at a_sub; d RDE / d phi */
        in, in, nb,                 /* bf16 only: s, s', the neighbours */
        rb * 2 * B * w, rb * (R * w + 1) / 2,  /* bf16 ranking: [ns, in + out]; R x w bf16 */
        g * B * Ag, g * B * Ag, g * B * Ag, g * B, g * B * Ag, g * B,  /* SAC only */
    };
    float *argmin;
    float **slots[25] = {&wk->x_next, &wk->x, &wk->cact, &wk->tact, &wk->aact, &wk->g0,
                         &wk->g1, &wk->y, &wk->dq, &wk->dpi, &wk->xr, &wk->ract,
                         &wk->phi_sub, &wk->dphi, &wk->obs, &wk->next_obs, &wk->nbr,
                         &wk->rref, &wk->rdelta, &wk->u, &wk->act, &wk->z, &wk->logp,
                         &wk->da, &argmin};
    int64_t off = 0;
    for (int i = 0; i < 25; i++) {
        *slots[i] = base ? base + off : NULL;
        off += (sizes[i] + 15) & ~(int64_t)15;  /* 64-byte aligned pieces (32 for the twin) */
    }
    wk->argmin = (int32_t *)argmin;
    return off;
}

int64_t upd_scratch_floats(const upd_net *n) {
    work wk;
    return carve(n, NULL, &wk);
}

/* y = relu(y + b) for y [rows, out]; and yh = bf16 of it if yh != NULL */
static void bias_relu(float *y, const float *b, int64_t rows, int out, bf16 *yh) {
    for (int64_t r = 0; r < rows; r++)
        for (int j = 0; j < out; j++) {
            float v = y[r * out + j] + b[j];
            v = v > 0.0f ? v : 0.0f;
            y[r * out + j] = v;
            if (yh) yh[r * out + j] = to_bf16(v);
        }
}

/* d[i] = 0 where x[i] <= 0 (the ReLU backward), and dh = bf16 of it if dh != NULL */
static void relu_mask(float *d, const float *x, int64_t count, bf16 *dh) {
    for (int64_t i = 0; i < count; i++) {
        const float v = x[i] > 0.0f ? d[i] : 0.0f;
        d[i] = v;
        if (dh) dh[i] = to_bf16(v);
    }
}

/* x [B, obs] -> every layer's output into acts (ReLU hidden layers, tanh last; SAC's
 * Gaussian head: linear last). */
static void actor_forward(const upd_net *n, float *const *W, float *const *bias,
                          const float *x, float *acts) {
    const int B = n->batch, L = n->layers;
    for (int l = 0; l < L; l++) {
        const int in = n->asz[l], out = n->asz[l + 1];
        float *y = acts;
        (l == 0 ? mm32 : mm)(n, 0, 1, B, out, in, x, in, W[l], in, y, out);
        if (l < L - 1) {
            bias_relu(y, bias[l], B, out, twin(n, y));
        } else if (n->gaussian) {
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++) y[r * out + j] += bias[l][j];
        } else {
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++)
                    y[r * out + j] = tanhf(y[r * out + j] + bias[l][j]);
        }
        x = y;
        acts += (size_t)B * out;
    }
}

/* Layers first.. L-1 of critic member e on x [rows, width of layer first's input]: every
 * layer's output into acts (from layer first's on); returns q [rows]. */
static float *critic_layers(const upd_net *n, float *const *W, float *const *bias, int e,
                            int first, const float *x, int rows, float *acts) {
    const int L = n->layers;
    for (int l = first; l < L; l++) {
        const int in = n->csz[l], out = n->csz[l + 1];
        const float *w = W[l] + (size_t)e * in * out, *b = bias[l] + (size_t)e * out;
        (l == 0 ? mm32 : mm)(n, 0, 0, rows, out, in, x, in, w, out, acts, out);
        if (l < L - 1) {
            bias_relu(acts, b, rows, out, twin(n, acts));
        } else {
            for (int r = 0; r < rows; r++) acts[r] += b[0];
        }
        x = acts;
        acts += (size_t)rows * out;
    }
    return acts - rows;
}

/* Critic member e on x [rows, obs + act]: every layer's output into acts; returns q [rows]. */
static float *critic_forward(const upd_net *n, float *const *W, float *const *bias, int e,
                             const float *x, int rows, float *acts) {
    return critic_layers(n, W, bias, e, 0, x, rows, acts);
}

static void column_sums(float *db, const float *dy, int64_t rows, int out) {
    for (int j = 0; j < out; j++) db[j] = 0.0f;
    for (int64_t r = 0; r < rows; r++)
        for (int j = 0; j < out; j++) db[j] += dy[r * out + j];
}

/* Backward through critic member e from dq [rows] = d loss / d q. Writes the member's weight
 * and bias gradients when gw != NULL, d loss / d input [rows, obs + act] when dx != NULL.
 * dphi [cnt, H], if given, is added to d loss / d (penultimate features) of rows off.. off +
 * cnt (RDE's term). g0, g1: [rows, max width] work blocks. */
static void critic_backward(const upd_net *n, float *const *W, int e, const float *x,
                            int rows, float *acts, const float *dq, float *const *gw,
                            float *const *gb, float *dx, const float *dphi, int off, int cnt,
                            float *g0, float *g1) {
    const int L = n->layers;
    const float *dy = dq;
    for (int l = L - 1; l >= 0; l--) {
        const int in = n->csz[l], out = n->csz[l + 1];
        const float *xin = l > 0 ? layer_out(n->csz, rows, acts, l - 1) : x;
        const float *w = W[l] + (size_t)e * in * out;
        if (gw) {
            mm(n, 1, 0, in, out, rows, xin, in, dy, out, gw[l] + (size_t)e * in * out, out);
            column_sums(gb[l] + (size_t)e * out, dy, rows, out);
        }
        if (l == 0) {
            if (dx) mm32(n, 0, 1, rows, in, out, dy, out, w, out, dx, in);  /* d loss / d input */
            break;
        }
        float *d = (dy == g0) ? g1 : g0;
        mm(n, 0, 1, rows, in, out, dy, out, w, out, d, in);  /* d loss / d (layer l's input) */
        if (l == L - 1 && dphi)
            for (int64_t i = 0; i < (int64_t)cnt * in; i++) d[(int64_t)off * in + i] += dphi[i];
        relu_mask(d, xin, (int64_t)rows * in, twin(n, d));
        dy = d;
    }
}

/* Backward through the actor from d loss / d pi [B, act] (overwritten; SAC: d loss / d
 * the Gaussian head's output [B, 2 act]). */
static void actor_backward(const upd_net *n, const float *obs, float *acts, float *dpi,
                           float *g0, float *g1) {
    const int B = n->batch, L = n->layers, A = n->asz[L];
    const float *pi = layer_out(n->asz, B, acts, L - 1);
    bf16 *dh = twin(n, dpi);
    for (int i = 0; i < B * A; i++) {
        if (!n->gaussian) dpi[i] *= 1.0f - pi[i] * pi[i];  /* tanh' */
        if (dh) dh[i] = to_bf16(dpi[i]);
    }
    const float *dy = dpi;
    for (int l = L - 1; l >= 0; l--) {
        const int in = n->asz[l], out = n->asz[l + 1];
        const float *xin = l > 0 ? layer_out(n->asz, B, acts, l - 1) : obs;
        mm(n, 1, 0, out, in, B, dy, out, xin, in, n->agw[l], in);
        column_sums(n->agb[l], dy, B, out);
        if (l == 0) break;
        float *d = (dy == g0) ? g1 : g0;
        mm(n, 0, 0, B, in, out, dy, out, n->aw[l], in, d, in);
        relu_mask(d, xin, (int64_t)B * in, twin(n, d));
        dy = d;
    }
}

/* FlatAdam.step: m += (1-b1)(g-m); v = b2 v + (1-b2) g^2; p += step * m / (sqrt(v)/c2 + eps);
 * ph (if given) = bf16 of the new p */
static void adam(float *restrict p, const float *restrict g, float *restrict m,
                 float *restrict v, int64_t count, const upd_call *c, float step, float c2,
                 bf16 *restrict ph) {
    const float w1 = 1.0f - c->beta1, w2 = 1.0f - c->beta2, b2 = c->beta2, eps = c->eps;
    for (int64_t i = 0; i < count; i++) {
        const float gi = g[i];
        const float mi = m[i] + w1 * (gi - m[i]);
        const float vi = v[i] * b2 + w2 * gi * gi;
        m[i] = mi;
        v[i] = vi;
        p[i] += step * (mi / (sqrtf(vi) / c2 + eps));
        if (ph) ph[i] = to_bf16(p[i]);
    }
}

static void polyak(float *restrict target, const float *restrict online, int64_t count,
                   float tau, bf16 *restrict th) {
    for (int64_t i = 0; i < count; i++) {
        target[i] += tau * (online[i] - target[i]);
        if (th) th[i] = to_bf16(target[i]);
    }
}

/* dst [rows, na + nb] = [a[r], b[r]] (and its twin, if it has one) */
static void concat(const upd_net *n, float *dst, const float *a, int na, const float *b,
                   int nb, int rows) {
    for (int r = 0; r < rows; r++) {
        for (int j = 0; j < na; j++) dst[r * (na + nb) + j] = a[r * na + j];
        for (int j = 0; j < nb; j++) dst[r * (na + nb) + na + j] = b[r * nb + j];
    }
    bf16 *h = twin(n, dst);
    if (h) convert(h, dst, (int64_t)rows * (na + nb));
}

/* In bf16 precision: src copied into the scratch slot dst with its twin (returns dst); in
 * fp32, src itself. */
static const float *staged(const upd_net *n, float *dst, const float *src, int64_t count) {
    if (!n->bf16) return src;
    memcpy(dst, src, (size_t)count * sizeof(float));
    convert(twin(n, dst), dst, count);
    return dst;
}

static int ready(const upd_net *n) {
    return n->sgemm && (!n->bf16 || (n->gemm_bf16 && n->scratch_h && n->a_flat_h &&
                                     n->at_flat_h && n->c_flat_h && n->ct_flat_h));
}

/* pi(s) for the batch into pi_out [B, A]; keeps the actor's activations for upd_update's
 * actor step (a guided update calls this first: its retrieval needs pi(s)). -3 for SAC. */
int upd_policy(const upd_net *n, const float *obs, float *pi_out) {
    if (!ready(n)) return -1;
    if (n->gaussian) return -3;
    work wk;
    carve(n, n->scratch, &wk);
    const int B = n->batch, L = n->layers, A = n->asz[L];
    part = PART_POLICY;
    actor_forward(n, n->aw, n->ab, staged(n, wk.obs, obs, (int64_t)B * n->asz[0]), wk.aact);
    const float *pi = layer_out(n->asz, B, wk.aact, L - 1);
    for (int i = 0; i < B * A; i++) pi_out[i] = pi[i];
    return 0;
}

/* Layers 1.. L-1 of target critic member e on a ranking chunk: acts [R, H1] holds the first
 * layer's outputs for rows i * K + j (state i < ns, neighbour j < K); every layer's output
 * follows it as in critic_layers; returns q [R]. In bf16 a hidden layer's product is split
 * ("delta"): x_i0 W for each state's first row (its nearest neighbour) in fp32, and
 * (x_ij - x_i0) W for every row in bf16, added. The bf16 rounding error then scales with
 * |x_ij - x_i0|, small since the neighbours are close, instead of |x_ij|: the differences
 * in Q that the ranking compares keep about fp32's precision (bench/bf16_equivalence.log:
 * a_opt and a_sub agree with fp32 where rounding everything to bf16 reorders a quarter). */
static float *rank_layers(const upd_net *n, int e, int K, int ns, float *acts,
                          const work *wk) {
    const int L = n->layers, R = ns * K;
    const float *x = acts;
    float *y = acts + (int64_t)R * n->csz[1];
    for (int l = 1; l < L; l++) {
        const int in = n->csz[l], out = n->csz[l + 1];
        const float *w = n->ctw[l] + (size_t)e * in * out, *b = n->ctb[l] + (size_t)e * out;
        if (l < L - 1 && !n->rank_plain && half_product(n, R, out, in)) {
            float *xref = wk->rref, *zref = wk->rref + (int64_t)ns * in;
            bf16 *delta = (bf16 *)wk->rdelta;
            for (int i = 0; i < ns; i++)
                memcpy(xref + (int64_t)i * in, x + (int64_t)i * K * in, sizeof(float) * in);
            gemm(n, 0, 0, ns, out, in, xref, NULL, in, w, NULL, out, zref, out);
            for (int r = 0; r < R; r++) {
                const float *row = x + (int64_t)r * in, *ref = x + (int64_t)(r / K) * K * in;
                for (int j = 0; j < in; j++) delta[(int64_t)r * in + j] = to_bf16(row[j] - ref[j]);
            }
            gemm(n, 0, 0, R, out, in, NULL, delta, in, NULL, twin(n, w), out, y, out);
            for (int r = 0; r < R; r++) {
                const float *zr = zref + (int64_t)(r / K) * out;
                for (int j = 0; j < out; j++) {
                    const float v = y[(int64_t)r * out + j] + zr[j] + b[j];
                    y[(int64_t)r * out + j] = v > 0.0f ? v : 0.0f;
                }
            }
        } else {
            mm(n, 0, 0, R, out, in, x, in, w, out, y, out);
            if (l < L - 1) {
                bias_relu(y, b, R, out, twin(n, y));
            } else {
                for (int r = 0; r < R; r++) y[r] += b[0];
            }
        }
        x = y;
        y += (int64_t)R * out;
    }
    return y - R;
}

/* Eq. 7: rank each state's K neighbours by min_i Q'_i(s, a); a_opt, a_sub = best and second
 * best, ties to the lower index (the nearer neighbour), as a stable descending sort. Keeps
 * the target features at a_sub in phi_sub [E, B, H]. obs [B, O], neighbours [B, K, A]. */
static void rank_neighbours(const upd_net *n, const upd_call *c, const work *wk,
                            const float *obs, const float *neighbours) {
    const int B = n->batch, E = n->members, L = n->layers, K = c->k;
    const int O = n->asz[0], A = n->asz[L], I = n->csz[0], H = n->csz[L - 1];
    const int H1 = n->csz[1], S = rank_states(n, K);
    const int64_t ac = sum_widths(n->csz, L);
    /* first layer split by input: [s, a] W = s W_s + a W_a, the state part (+ bias) once per
     * state instead of once per neighbour (fewer FLOPs than the floor counts) */
    for (int e = 0; e < E; e++) {
        const float *w0 = n->ctw[0] + (size_t)e * I * H1, *b0 = n->ctb[0] + (size_t)e * H1;
        float *sp = wk->xr + (int64_t)e * B * H1;
        mm32(n, 0, 0, B, H1, O, obs, O, w0, H1, sp, H1);
        for (int b = 0; b < B; b++)
            for (int j = 0; j < H1; j++) sp[(int64_t)b * H1 + j] += b0[j];
    }
    for (int b0 = 0; b0 < B; b0 += S) {
        const int ns = b0 + S <= B ? S : B - b0, R = ns * K;  /* rows b * K + j of the chunk */
        const float *nb = neighbours + (int64_t)b0 * K * A;
        float *tq = c->target_q + (int64_t)b0 * K;
        for (int e = 0; e < E; e++) {
            const float *w0 = n->ctw[0] + (size_t)e * I * H1;
            const float *sp = wk->xr + ((int64_t)e * B + b0) * H1;
            float *acts = wk->ract + (int64_t)e * R * ac;
            bf16 *ah = twin(n, acts);
            mm32(n, 0, 0, R, H1, A, nb, A, w0 + (size_t)O * H1, H1, acts, H1);
            for (int r = 0; r < R; r++) {
                float *row = acts + (int64_t)r * H1;
                const float *srow = sp + (int64_t)(r / K) * H1;
                for (int j = 0; j < H1; j++) {
                    float v = row[j] + srow[j];
                    v = v > 0.0f ? v : 0.0f;
                    row[j] = v;
                    if (ah) ah[(int64_t)r * H1 + j] = to_bf16(v);
                }
            }
            const float *q = rank_layers(n, e, K, ns, acts, wk);
            for (int r = 0; r < R; r++) tq[r] = (e == 0 || q[r] < tq[r]) ? q[r] : tq[r];
        }
        for (int i = 0; i < ns; i++) {
            const int b = b0 + i;
            const float *t = tq + (int64_t)i * K;
            int best = 0, second = -1;
            for (int j = 1; j < K; j++) {
                if (t[j] > t[best]) {
                    second = best;
                    best = j;
                } else if (second < 0 || t[j] > t[second]) {
                    second = j;
                }
            }
            c->opt[b] = best;
            c->sub[b] = second;
            for (int d = 0; d < A; d++)
                c->a_opt[(int64_t)b * A + d] = nb[((int64_t)i * K + best) * A + d];
            for (int e = 0; e < E && c->rde != RDE_NONE; e++) {
                const float *phi = layer_out(n->csz, R, wk->ract + (int64_t)e * R * ac, L - 2);
                const float *src = phi + ((int64_t)i * K + second) * H;
                float *dst = wk->phi_sub + ((int64_t)e * B + b) * H;
                for (int d = 0; d < H; d++) dst[d] = src[d];
            }
        }
    }
}

/* ------------------------------------------------------------------ the loss terms
 * Each term of ira/losses.py that the kernel computes is one function here, named as there:
 * its value and its gradient with respect to its inputs (the networks' backward passes are
 * critic_backward and actor_backward; SAC's terms, with gaussian_backward, are in the SAC
 * section). Equation numbers as in losses.py: the IRA paper's (Eq. 2, 7, 9, 10, 12), TD3's
 * target from Fujimoto et al. (2018). Values that are only reported (the metrics) are summed
 * in double, in row order; rank_neighbours above is losses.rank_neighbours (Eq. 7). */

/* losses.smoothed_target_action: TD3's target policy smoothing, in place on a [count] (the
 * target actor's pi'(s')): clip(a + clip(noise_std eps, -c, c), -1, 1), eps = noise [count]
 * standard normal draws; noise_std = 0 (DDPG's target) leaves a as it is. */
static void smoothed_target_action(float *a, const float *noise, int64_t count,
                                   float noise_std, float noise_clip) {
    if (noise_std == 0.0f) return;
    for (int64_t i = 0; i < count; i++) {
        float eps = noise[i] * noise_std;
        eps = eps < -noise_clip ? -noise_clip : (eps > noise_clip ? noise_clip : eps);
        const float v = a[i] + eps;
        a[i] = v < -1.0f ? -1.0f : (v > 1.0f ? 1.0f : v);
    }
}

/* The running min over the critics of a target (clipped double Q): y [B] = q on the first
 * member (first != 0), else min(y, q). */
static void min_over_critics(float *y, const float *q, int B, int first) {
    for (int r = 0; r < B; r++) y[r] = (first || q[r] < y[r]) ? q[r] : y[r];
}

/* losses.td_target: y = r + gamma discount min_i Q'_i(s', a') (Eq. 10's y; Eq. 1 for DDPG),
 * in place on y [B], which holds min_i Q'_i(s', a') on entry. Returns sum_b y (for M_Y). */
static double td_target(float *y, const float *reward, const float *discount, float gamma,
                        int B) {
    double ysum = 0.0;
    for (int r = 0; r < B; r++) {
        y[r] = reward[r] + gamma * discount[r] * y[r];
        ysum += y[r];
    }
    return ysum;
}

/* losses.critic_td_loss for one critic i: mean_b (Q_i(s_b, a_b) - y_b)^2, the TD part of
 * Eq. 10 (the loss sums it over the critics), returned; its gradient d/dq [B] =
 * 2 (Q_i - y) / B into dq (y is a constant). */
static double critic_td_loss(const float *q, const float *y, int B, float *dq) {
    double sq = 0.0;
    for (int r = 0; r < B; r++) {
        const float diff = q[r] - y[r];
        dq[r] = 2.0f * diff / (float)B;
        sq += (double)diff * diff;
    }
    return sq / B;
}

/* sum_b q[b] in double (the metrics' means) */
static double row_sum(const float *q, int B) {
    double s = 0.0;
    for (int r = 0; r < B; r++) s += q[r];
    return s;
}

/* mean_b <phi_b, other_b> over B rows of H features, returned; its gradient w.r.t. phi,
 * weight / B * other, into dphi [B, H] (other is a constant: target features). The per-
 * critic part of rde_loss and peer_loss, which weigh the sum over critics by `weight`. */
static double feature_inner(const float *phi, const float *other, int B, int H, float weight,
                            float *dphi) {
    double inner = 0.0;
    for (int64_t i = 0; i < (int64_t)B * H; i++) {
        inner += (double)phi[i] * other[i];
        dphi[i] = weight / (float)B * other[i];
    }
    return inner / B;
}

/* losses.rde_loss for one critic i: representation discrepancy evolution, Eq. 9,
 * alpha sum_i mean_b <phi(s, pi(s); theta_i), phi(s, a_sub; theta'_i)>: returns this
 * critic's mean_b <.,.> (the term's value is alpha times the sum over critics); its gradient
 * w.r.t. phi_policy [B, H], alpha / B * phi_sub_target, into dphi. RDE_REPLAY (the authors'
 * code) passes the features at the replayed (s, a) as phi_policy. */
static double rde_loss(const float *phi_policy, const float *phi_sub_target, int B, int H,
                       float alpha, float *dphi) {
    return feature_inner(phi_policy, phi_sub_target, B, H, alpha, dphi);
}

/* losses.peer_loss for one critic i: PEER (He et al., 2023),
 * beta sum_i mean_b <phi(s, a; theta_i), phi(s', a'; theta'_i)> with a' the smoothed target
 * action: returns this critic's mean_b <.,.> (the value is beta times the sum over critics);
 * its gradient w.r.t. phi_current [B, H], beta / B * phi_next_target, into dphi. */
static double peer_loss(const float *phi_current, const float *phi_next_target, int B, int H,
                        float beta, float *dphi) {
    return feature_inner(phi_current, phi_next_target, B, H, beta, dphi);
}

/* losses.q_scale: 1 / max(mean_b |Q_1(s, pi(s))|, 1e-6), the Q term's weight for
 * ira.gag_scale "q" (TD3+BC's lambda with alpha = 1; a constant: no gradient). */
static float q_scale(const float *q1, int B) {
    double q1abs = 0.0;
    for (int r = 0; r < B; r++) q1abs += fabs((double)q1[r]);
    return (float)(1.0 / fmax(q1abs / B, 1e-6));
}

/* losses.actor_q_loss: -scale mean_b Q_1(s_b, pi(s_b)), the deterministic policy gradient's
 * objective (Eq. 2), returned; its gradient d/dq1 [B] = -scale / B into dq where dq != NULL
 * (scale is a constant: 1 in the paper, q_scale or q_grad_scale for ira.gag_scale). */
static double actor_q_loss(const float *q1, int B, float scale, float *dq) {
    if (dq)
        for (int r = 0; r < B; r++) dq[r] = -scale / (float)B;
    return -scale * row_sum(q1, B) / B;
}

/* losses.q_grad_scale: 1 / max(mean_b ||dQ_1(s_b, a)/da||, 1e-12) at a = pi(s), the Q
 * term's weight for ira.gag_scale "grad" (a constant), from dpi [B, A], the gradient of
 * actor_q_loss at scale 1 w.r.t. pi (dQ_1/da_b = -B dpi_b). */
static float q_grad_scale(const float *dpi, int B, int A) {
    double gq = 0.0;
    for (int r = 0; r < B; r++) {
        double nq = 0.0;
        for (int j = 0; j < A; j++) {
            const double d = (double)B * dpi[r * A + j];
            nq += d * d;
        }
        gq += sqrt(nq);
    }
    return (float)(1.0 / fmax(gq / B, 1e-12));
}

/* losses.gag_penalty: greedy action guidance, the constraint term of Eq. 12,
 * mu E_s ||pi(s) - a_opt||^2 (mean != 0: also averaged over the A action dims, the authors'
 * form), returned; its gradient w.r.t. pi [B, A], mu 2 (pi - a_opt) / (B or B A), added into
 * dpi (a_opt is a constant). */
static double gag_penalty(const float *pi, const float *a_opt, int B, int A, float mu, int mean,
                          float *dpi) {
    const float per = mean ? (float)(B * A) : (float)B;
    double gag = 0.0;
    for (int i = 0; i < B * A; i++) {
        const float diff = pi[i] - a_opt[i];
        gag += (double)diff * diff;
        dpi[i] += mu * 2.0f * diff / per;
    }
    return mu * gag / per;
}

/* One update. Returns 0; -1 without sgemm (or, in bf16, without the bf16 GEMM or the
 * twins); -2 if the call asks for more than the net was built for; -3 for SAC's net. */
int upd_update(const upd_net *n, const upd_call *c) {
    if (!ready(n)) return -1;
    if (n->gaussian) return -3;  /* SAC's net: upd_sac_update */
    if (c->guided && c->rank && (c->k < 2 || c->k > n->max_k)) return -2;
    const int B = n->batch, E = n->members, L = n->layers;
    const int O = n->asz[0], A = n->asz[L], I = n->csz[0], H = n->csz[L - 1];
    const int64_t ac = sum_widths(n->csz, L);
    work wk;
    carve(n, n->scratch, &wk);
    float *y = wk.y, *dq = wk.dq;
    float *m = c->metrics;
    for (int i = 0; i < 8; i++) m[i] = 0.0f;

    /* ---- target: y = r + gamma * discount * min_i Q'_i(s', clip(pi'(s') + eps, -1, 1)) */
    part = PART_TARGET;
    actor_forward(n, n->atw, n->atb, staged(n, wk.next_obs, c->next_obs, (int64_t)B * O),
                  wk.tact);
    float *a_next = layer_out(n->asz, B, wk.tact, L - 1);
    smoothed_target_action(a_next, c->noise, (int64_t)B * A, c->noise_std, c->noise_clip);
    concat(n, wk.x_next, c->next_obs, O, a_next, A, B);
    for (int e = 0; e < E; e++) {
        const float *q = critic_forward(n, n->ctw, n->ctb, e, wk.x_next, B, wk.cact);
        min_over_critics(y, q, B, e == 0);
        if (c->rde == RDE_PEER)  /* keep phi'(s', a') [B, H], read where RDE reads phi_sub */
            memcpy(wk.phi_sub + (int64_t)e * B * H, layer_out(n->csz, B, wk.cact, L - 2),
                   sizeof(float) * B * H);
    }
    m[M_Y] = (float)(td_target(y, c->reward, c->discount, c->gamma, B) / B);
    if (c->td_target)
        for (int r = 0; r < B; r++) c->td_target[r] = y[r];

    /* ---- neighbours: ranked (IRA) or the nearest (NNTD3) as the anchor a_opt */
    const float *pi = layer_out(n->asz, B, wk.aact, L - 1);  /* valid when guided */
    const int rde = c->rde == RDE_PEER ? RDE_PEER : (c->guided ? c->rde : RDE_NONE);
    part = PART_RANK;
    if (c->guided && c->rank) {
        rank_neighbours(n, c, &wk, staged(n, wk.obs, c->obs, (int64_t)B * O),
                        staged(n, wk.nbr, c->neighbours, (int64_t)B * c->k * A));
    } else if (c->guided) {
        for (int b = 0; b < B; b++)
            for (int i = 0; i < A; i++)
                c->a_opt[(int64_t)b * A + i] = c->neighbours[(int64_t)b * c->k * A + i];
    }

    /* ---- critic step: critic_td_loss (Eq. 10) + rde_loss (Eq. 9) or peer_loss (the same
     * inner product at the replayed (s, a), against phi'(s', a') instead of a_sub's) */
    const int rows = rde == RDE_POLICY ? 2 * B : B;  /* rows B.. 2B are (s, pi(s)) */
    const int off = rde == RDE_POLICY ? B : 0;
    concat(n, wk.x, c->obs, O, c->action, A, B);
    if (rde == RDE_POLICY) concat(n, wk.x + (int64_t)B * I, c->obs, O, pi, A, B);
    double td = 0.0, rde_sum = 0.0;
    for (int e = 0; e < E; e++) {
        float *acts = wk.cact + (int64_t)e * 2 * B * ac;
        part = PART_CRITIC_FWD;
        const float *q = critic_forward(n, n->cw, n->cb, e, wk.x, rows, acts);
        td += critic_td_loss(q, y, B, dq);
        for (int r = B; r < rows; r++) dq[r] = 0.0f;
        if (e < 2) m[M_Q1 + e] = (float)(row_sum(q, B) / B);
        const float *dphi = NULL;
        if (rde) {  /* phi_sub: phi'(s, a_sub) (RDE) or phi'(s', a') (PEER) */
            const float *phi = layer_out(n->csz, rows, acts, L - 2) + (int64_t)off * H;
            const float *other = wk.phi_sub + (int64_t)e * B * H;
            rde_sum += rde == RDE_PEER ? peer_loss(phi, other, B, H, c->alpha, wk.dphi)
                                       : rde_loss(phi, other, B, H, c->alpha, wk.dphi);
            dphi = wk.dphi;
        }
        part = PART_CRITIC_BWD;
        critic_backward(n, n->cw, e, wk.x, rows, acts, dq, n->cgw, n->cgb, NULL, dphi, off, B,
                        wk.g0, wk.g1);
    }
    m[M_TD] = (float)td;
    m[M_RDE] = (float)(c->alpha * rde_sum);
    m[M_CRITIC] = (float)(td + c->alpha * rde_sum);
    adam(n->c_flat, n->cg_flat, n->c_m, n->c_v, n->c_n, c, c->c_step, c->c_bias2_sqrt,
         n->bf16 ? n->c_flat_h : NULL);
    if (!c->update_actor) return 0;

    /* ---- actor step: actor_q_loss at weight w_q (Eq. 2) + gag_penalty (Eq. 12). The paper:
     * w_q = 1. ira.gag_scale "q": w_q = q_scale, 1 / mean_b |Q1| (TD3+BC's normalisation);
     * "grad": w_q = q_grad_scale, 1 / mean_b ||dQ1/da||. */
    const float *obs = staged(n, wk.obs, c->obs, (int64_t)B * O);
    part = PART_POLICY;
    if (!c->guided) actor_forward(n, n->aw, n->ab, obs, wk.aact);
    part = PART_Q1;
    concat(n, wk.x, c->obs, O, pi, A, B);
    const float *q1 = critic_forward(n, n->cw, n->cb, 0, wk.x, B, wk.cact);
    const int scale = c->gag_scale;  /* applies guided or not, as agent.py */
    float w_q = scale == GAG_SCALE_Q ? q_scale(q1, B) : 1.0f;
    actor_q_loss(q1, B, w_q, dq);  /* its gradient ("grad" reweighs it below) */
    float *dx = wk.x_next;  /* (s', a') is done with: d loss / d (s, pi(s)) [B, I] */
    part = PART_Q1_BWD;
    critic_backward(n, n->cw, 0, wk.x, B, wk.cact, dq, NULL, NULL, dx, NULL, 0, 0, wk.g0, wk.g1);
    for (int r = 0; r < B; r++)
        for (int j = 0; j < A; j++) wk.dpi[r * A + j] = dx[(int64_t)r * I + O + j];
    if (scale == GAG_SCALE_GRAD) {  /* dpi is actor_q_loss's gradient at w_q = 1 so far */
        w_q = q_grad_scale(wk.dpi, B, A);
        for (int i = 0; i < B * A; i++) wk.dpi[i] *= w_q;
    }
    const float w_g = c->guided ? c->mu : 0.0f;
    const double gag = c->guided ? gag_penalty(pi, c->a_opt, B, A, w_g, c->gag_mean, wk.dpi)
                                 : 0.0;
    m[M_QW] = w_q;
    m[M_GAGW] = w_g;
    m[M_GAG] = (float)gag;
    m[M_ACTOR] = (float)(actor_q_loss(q1, B, w_q, NULL) + gag);
    part = PART_ACTOR_BWD;
    actor_backward(n, obs, wk.aact, wk.dpi, wk.g0, wk.g1);
    adam(n->a_flat, n->ag_flat, n->a_m, n->a_v, n->a_n, c, c->a_step, c->a_bias2_sqrt,
         n->bf16 ? n->a_flat_h : NULL);
    polyak(n->at_flat, n->a_flat, n->a_n, c->tau, n->bf16 ? n->at_flat_h : NULL);
    polyak(n->ct_flat, n->c_flat, n->c_n, c->tau, n->bf16 ? n->ct_flat_h : NULL);
    return 0;
}

/* ---------------------------------------------------------------- SAC (ira/sac.py) */

static const float LOG_2F = 0.69314718055994531f, HALF_LOG_2PIF = 0.91893853320467274f;

/* softplus as torch.nn.functional.softplus (beta 1, threshold 20), and its derivative */
static inline float softplus(float x) { return x > 20.0f ? x : log1pf(expf(x)); }
static inline float softplus_grad(float x) {
    if (x > 20.0f) return 1.0f;
    const float e = expf(x);
    return e / (e + 1.0f);
}

/* log_std = clamp(raw, log_std_min, log_std_max), SquashedGaussianActor's */
static inline float clamp_log_std(const upd_net *n, float raw) {
    return raw < n->log_std_min ? n->log_std_min : (raw > n->log_std_max ? n->log_std_max : raw);
}

/* losses.tanh_gaussian_log_prob for one row: log pi(a|s) of a = tanh(u), u ~ N(mean, std^2)
 * (SAC's Appendix C, Eq. 21), sum_j -z_j^2 / 2 - log_std_j - log(2 pi) / 2
 * - 2 (log 2 - u_j - softplus(-2 u_j)) with z = (u - mean) exp(-log_std) into z [A], in the
 * same float operations as that PyTorch code; u, mean, raw (log_std before the clamp): [A].
 * Its gradient is part of gaussian_backward. */
static float tanh_gaussian_log_prob(const upd_net *n, const float *u, const float *mean,
                                    const float *raw, int A, float *z) {
    float gauss = 0.0f, corr = 0.0f;
    for (int j = 0; j < A; j++) {
        const float ls = clamp_log_std(n, raw[j]);
        const float zi = (u[j] - mean[j]) * expf(-ls);
        z[j] = zi;
        gauss += -0.5f * (zi * zi) - ls - HALF_LOG_2PIF;
        corr += 2.0f * (LOG_2F - u[j] - softplus(-2.0f * u[j]));
    }
    return gauss - corr;
}

/* SquashedGaussianActor.sample from the Gaussian head [B, 2A] (mean, raw log_std) and the
 * draws eps [B, A]: log_std = clamp(raw), u = mean + exp(log_std) eps, a = tanh(u) into act;
 * u, z [B, A] and log pi(a|s) [B] (tanh_gaussian_log_prob). Returns sum_b log pi. */
static double gaussian_sample(const upd_net *n, const float *head, const float *eps, float *u,
                              float *act, float *z, float *logp) {
    const int B = n->batch, A = n->asz[n->layers] / 2;
    double sum = 0.0;
    for (int r = 0; r < B; r++) {
        const float *mean = head + (int64_t)r * 2 * A, *raw = mean + A;
        const int64_t i0 = (int64_t)r * A;
        for (int j = 0; j < A; j++) {
            const float ui = mean[j] + expf(clamp_log_std(n, raw[j])) * eps[i0 + j];
            u[i0 + j] = ui;
            act[i0 + j] = tanhf(ui);
        }
        logp[r] = tanh_gaussian_log_prob(n, u + i0, mean, raw, A, z + i0);
        sum += logp[r];
    }
    return sum;
}

/* losses.sac_td_target: y = r + gamma discount (min_i Q'_i(s', a') - alpha log pi(a'|s')),
 * a' ~ pi(.|s'): the target of the soft Q loss (Eq. 5) with the soft value of Eq. 3 from one
 * sampled a', in place on y [B], which holds min_i Q'_i(s', a') on entry; logp [B] is
 * log pi(a'|s'). Returns sum_b y (for M_Y). */
static double sac_td_target(float *y, const float *logp, const float *reward,
                            const float *discount, float alpha, float gamma, int B) {
    double ysum = 0.0;
    for (int r = 0; r < B; r++) {
        const float soft = y[r] - alpha * logp[r];
        y[r] = reward[r] + gamma * discount[r] * soft;
        ysum += y[r];
    }
    return ysum;
}

/* losses.sac_actor_loss: mean_b (alpha log pi(a_b|s_b) - min_i Q_i(s_b, a_b)) (Eq. 7 in the
 * form of Eq. 9), from logp [B] and qmin [B], returned; its gradient: d/d log pi_b =
 * alpha / B into *dlogp, d/d min_i Q_i(s_b, a_b) = -1 / B into *dqmin (alpha a constant). */
static double sac_actor_loss(const float *logp, const float *qmin, int B, float alpha,
                             float *dlogp, float *dqmin) {
    double loss = 0.0;
    for (int r = 0; r < B; r++) loss += alpha * logp[r] - qmin[r];
    *dlogp = alpha / (float)B;
    *dqmin = -1.0f / (float)B;
    return loss / B;
}

/* losses.sac_temperature_loss: -mean_b log(alpha) (log pi(a_b|s_b) + H_target), Eq. 18's
 * J(alpha) with the temperature parameterised by its log, from mean_lp = mean_b log pi (a
 * constant), returned; its gradient w.r.t. log alpha into *grad. */
static double sac_temperature_loss(float log_alpha, double mean_lp, float target_entropy,
                                   float *grad) {
    *grad = (float)-(mean_lp + target_entropy);
    return -log_alpha * (mean_lp + target_entropy);
}

/* d loss / d head [B, 2A] into dhead for sac_actor_loss, given k = d loss / d log pi_b (its
 * *dlogp), da [B, A] = d loss / d a (through the min) and gaussian_sample's u, act, z:
 * autograd's chain through the tanh, tanh_gaussian_log_prob's Gaussian term and tanh
 * correction, the reparameterisation u = mean + exp(log_std) eps and the clamp (no gradient
 * outside it). */
static void gaussian_backward(const upd_net *n, const float *head, const float *eps,
                              const work *wk, float k, float *dhead) {
    const int B = n->batch, A = n->asz[n->layers] / 2;
    for (int r = 0; r < B; r++) {
        const float *mean = head + (int64_t)r * 2 * A, *raw = mean + A;
        float *dmean = dhead + (int64_t)r * 2 * A, *dls = dmean + A;
        for (int j = 0; j < A; j++) {
            const int64_t i = (int64_t)r * A + j;
            const int inside = raw[j] >= n->log_std_min && raw[j] <= n->log_std_max;
            const float ls = clamp_log_std(n, raw[j]);
            const float w = expf(-ls), a = wk->act[i], ui = wk->u[i];
            const float dz = -k * wk->z[i];          /* from -z^2 / 2 */
            const float dd = dz * w;                 /* z = (u - mean) w */
            float du = k * (2.0f - 4.0f * softplus_grad(-2.0f * ui))  /* -correction */
                       + dd + wk->da[i] * (1.0f - a * a);             /* tanh */
            float g = -k - (dz * (ui - mean[j])) * w;  /* -log_std, and w = exp(-log_std) */
            g += du * eps[i] * expf(ls);             /* u = mean + exp(log_std) eps */
            dmean[j] = du - dd;
            dls[j] = inside ? g : 0.0f;  /* clamp's gradient: 1 inside, ends included */
        }
    }
}

/* One SAC update (SACAgent.update): the critic step on the soft TD target (Eq. 5) with
 * a' ~ pi(.|s') from the noise draws, every d-th update (update_actor) the actor step
 * (Eq. 7, reparameterised with actor_noise, the gradient through min_i Q_i per state and
 * through the log-prob) and the temperature step (Eq. 18), then Polyak on the target
 * critics. The temperature alpha = exp(log_alpha) is read once, at the start. Returns 0;
 * -1 as upd_update; -3 if the net is not SAC's. */
int upd_sac_update(const upd_net *n, const upd_call *c) {
    if (!ready(n)) return -1;
    if (!n->gaussian) return -3;
    const int B = n->batch, E = n->members, L = n->layers;
    const int O = n->asz[0], A = n->asz[L] / 2, I = n->csz[0];
    const int64_t ac = sum_widths(n->csz, L);
    work wk;
    carve(n, n->scratch, &wk);
    float *y = wk.y, *dq = wk.dq, *m = c->metrics;
    for (int i = 0; i < M_COUNT; i++) m[i] = 0.0f;
    const float log_alpha = c->log_alpha[0], alpha = expf(log_alpha);
    m[M_ALPHA] = alpha;

    /* ---- soft target: y = r + gamma d (min_i Q'_i(s', a') - alpha log pi(a'|s')) */
    part = PART_TARGET;
    actor_forward(n, n->aw, n->ab, staged(n, wk.next_obs, c->next_obs, (int64_t)B * O),
                  wk.tact);
    gaussian_sample(n, layer_out(n->asz, B, wk.tact, L - 1), c->noise, wk.u, wk.act, wk.z,
                    wk.logp);
    concat(n, wk.x_next, c->next_obs, O, wk.act, A, B);
    for (int e = 0; e < E; e++)
        min_over_critics(y, critic_forward(n, n->ctw, n->ctb, e, wk.x_next, B, wk.cact), B,
                         e == 0);
    m[M_Y] = (float)(sac_td_target(y, wk.logp, c->reward, c->discount, alpha, c->gamma, B) / B);
    if (c->td_target)
        for (int r = 0; r < B; r++) c->td_target[r] = y[r];

    /* ---- critic step: critic_td_loss on the soft target */
    concat(n, wk.x, c->obs, O, c->action, A, B);
    double td = 0.0;
    for (int e = 0; e < E; e++) {
        float *acts = wk.cact + (int64_t)e * 2 * B * ac;
        part = PART_CRITIC_FWD;
        const float *q = critic_forward(n, n->cw, n->cb, e, wk.x, B, acts);
        td += critic_td_loss(q, y, B, dq);
        if (e < 2) m[M_Q1 + e] = (float)(row_sum(q, B) / B);
        part = PART_CRITIC_BWD;
        critic_backward(n, n->cw, e, wk.x, B, acts, dq, n->cgw, n->cgb, NULL, NULL, 0, 0,
                        wk.g0, wk.g1);
    }
    m[M_TD] = m[M_CRITIC] = (float)td;
    adam(n->c_flat, n->cg_flat, n->c_m, n->c_v, n->c_n, c, c->c_step, c->c_bias2_sqrt,
         n->bf16 ? n->c_flat_h : NULL);

    if (c->update_actor) {
        /* ---- actor step: sac_actor_loss (Eq. 7), a_b = tanh(mean + std eps), at the critics
         * after their step */
        const float *obs = staged(n, wk.obs, c->obs, (int64_t)B * O);
        part = PART_POLICY;
        actor_forward(n, n->aw, n->ab, obs, wk.aact);
        const float *head = layer_out(n->asz, B, wk.aact, L - 1);
        const double lpsum = gaussian_sample(n, head, c->actor_noise, wk.u, wk.act, wk.z,
                                             wk.logp);
        part = PART_Q1;
        concat(n, wk.x, c->obs, O, wk.act, A, B);
        for (int e = 0; e < E; e++) {
            const float *q = critic_forward(n, n->cw, n->cb, e, wk.x, B,
                                            wk.cact + (int64_t)e * 2 * B * ac);
            for (int r = 0; r < B; r++)
                if (e == 0 || q[r] < y[r]) y[r] = q[r], wk.argmin[r] = e;  /* y: min_i Q_i */
        }
        float dlogp, dqmin;
        m[M_ACTOR] = (float)sac_actor_loss(wk.logp, y, B, alpha, &dlogp, &dqmin);
        /* d loss / d a: dqmin through the member that gave each state's min */
        part = PART_Q1_BWD;
        float *dx = wk.x_next;  /* d loss / d (s, a) [B, I] */
        for (int64_t i = 0; i < (int64_t)B * A; i++) wk.da[i] = 0.0f;
        for (int e = 0; e < E; e++) {
            int used = 0;
            for (int r = 0; r < B; r++) {
                dq[r] = wk.argmin[r] == e ? dqmin : 0.0f;
                used |= wk.argmin[r] == e;
            }
            if (!used) continue;
            critic_backward(n, n->cw, e, wk.x, B, wk.cact + (int64_t)e * 2 * B * ac, dq, NULL,
                            NULL, dx, NULL, 0, 0, wk.g0, wk.g1);
            for (int r = 0; r < B; r++)
                for (int j = 0; j < A; j++) wk.da[r * A + j] += dx[(int64_t)r * I + O + j];
        }
        gaussian_backward(n, head, c->actor_noise, &wk, dlogp, wk.dpi);
        part = PART_ACTOR_BWD;
        actor_backward(n, obs, wk.aact, wk.dpi, wk.g0, wk.g1);
        adam(n->a_flat, n->ag_flat, n->a_m, n->a_v, n->a_n, c, c->a_step, c->a_bias2_sqrt,
             n->bf16 ? n->a_flat_h : NULL);

        /* ---- temperature step: sac_temperature_loss (Eq. 18) */
        const double mean_lp = lpsum / B;
        float grad;
        m[M_TEMPERATURE] = (float)sac_temperature_loss(log_alpha, mean_lp, c->target_entropy,
                                                       &grad);
        m[M_ENTROPY] = (float)-mean_lp;
        adam(c->log_alpha, &grad, c->alpha_m, c->alpha_v, 1, c, c->t_step, c->t_bias2_sqrt,
             NULL);
    }
    polyak(n->ct_flat, n->c_flat, n->c_n, c->tau, n->bf16 ? n->ct_flat_h : NULL);
    return 0;
}

/* For tools/bench.py's floors: `reps` times C[M, N] = op(A) op(B) through the BLAS call
 * that mm() makes (bf16: A and B hold bf16, as in mm()'s bf16 branch), nothing else. */
int upd_gemm_loop(const upd_net *n, int bf16, int ta, int tb, int M, int N, int K,
                  const void *A, const void *B, float *C, int reps) {
    if (!n->sgemm || (bf16 && !n->gemm_bf16)) return -1;
    const int lda = ta ? M : K, ldb = tb ? K : N;
    const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
    const float one = 1.0f, zero = 0.0f;
    for (int i = 0; i < reps; i++) {
        if (bf16)
            gemm_half(n, ta, tb, M, N, K, A, lda, B, ldb, C, N);
        else
            ((sgemm_fn)n->sgemm)(&cb, &ca, &N, &M, &K, &one, B, &ldb, A, &lda, &zero, C, &N);
    }
    return 0;
}
