/* The learner's update (agent.py) as native calls, for the CPU: TD3 / DDPG, and IRA's terms.
 *
 * The same arithmetic as `Agent.update` with the torch backend: target policy smoothing
 * and the clipped double-Q target (Eq. 10's y), the critics' squared TD error, the
 * deterministic policy gradient through Q1 (Eq. 2), Adam (ira/optim.py's FlatAdam) and the
 * Polyak average of the targets; with neighbours from the retrieval (IRA, NNTD3): their
 * ranking by min_i Q'_i in one target-critic pass (Eq. 7), RDE (Eq. 9) and GAG (Eq. 12).
 * The matrix products call the BLAS sgemm_ that PyTorch itself uses (its address comes
 * from ira/native_update.py); the rest is done in a few fused loops with no per-operation
 * dispatch: bias + ReLU after each product, bias gradients accumulated in the ReLU backward,
 * one loop per Adam step and per Polyak average. Backward passes are written out by hand;
 * tests/test_native_update.py checks every gradient against autograd.
 *
 * Layouts (float32, row-major, as the PyTorch modules hold them):
 *   actor layer l:  W [out, in], b [out]             (nn.Linear)
 *   critic layer l: W [E, in, out], b [E, out]       (EnsembleCritic, E members)
 * The caller owns every buffer; `scratch` holds upd_scratch_floats() floats, 64-byte aligned.
 */

#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define UPD_ABI 1
#define MAXL 8

typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *,
                         const float *, const float *, const int *, const float *, const int *,
                         const float *, float *, const int *);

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
} upd_net;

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
    int32_t rde;                      /* 0: none; 1: at (s, pi(s)) (Eq. 9); 2: at the replayed (s, a) */
    float alpha, mu;
    int32_t gag_mean;                 /* 1: GAG averages over action dimensions too */
    const float *neighbours;          /* [B, K, A] */
    float *target_q;                  /* out [B, K] (rank) */
    int64_t *opt, *sub;               /* out [B] (rank) */
    float *a_opt;                     /* out [B, A] (guided) */
    float *metrics;                   /* out [8]: see M_* */
} upd_call;

enum { M_CRITIC, M_TD, M_Q1, M_Q2, M_Y, M_ACTOR, M_RDE, M_GAG };

int upd_abi_version(void) { return UPD_ABI; }
int upd_max_layers(void) { return MAXL; }

static sgemm_fn sgemm;

/* Row-major C[M,N] = op(A)[M,K] op(B)[K,N]. As column-major that is C^T = op(B)^T op(A)^T,
 * so A and B swap places in the BLAS call. */
static void mm(int ta, int tb, int M, int N, int K, const float *A, int lda, const float *B,
               int ldb, float *C, int ldc) {
    const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
    const float one = 1.0f, zero = 0.0f;
    sgemm(&cb, &ca, &N, &M, &K, &one, B, &ldb, A, &lda, &zero, C, &ldc);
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
} work;

/* Carves the scratch buffer (base NULL: only the size). Critic passes run over up to 2B
 * rows ((s, a) and (s, pi(s)) at once for RDE); the ranking pass over B * max_k rows. */
static int64_t carve(const upd_net *n, float *base, work *wk) {
    const int64_t B = n->batch, E = n->members, L = n->layers, I = n->csz[0];
    /* a ranking chunk has at most max(RANK_ROWS, K) rows, and at most B * K */
    int64_t R = n->max_k > RANK_ROWS ? n->max_k : RANK_ROWS;
    R = R < B * n->max_k ? R : B * n->max_k;
    const int64_t H = n->csz[L - 1], A = n->asz[L];
    const int64_t ac = sum_widths(n->csz, L), aa = sum_widths(n->asz, L), w = max_width(n);
    const int64_t sizes[14] = {
        B * I, 2 * B * I,           /* target critics' input; online critics' input */
        E * 2 * B * ac,             /* online critics' activations, every member */
        B * aa, B * aa,             /* target actor's, online actor's activations */
        2 * B * w, 2 * B * w,       /* two gradient blocks */
        B, 2 * B, B * A,            /* y, d loss / d q, d loss / d pi */
        E * B * n->csz[1], E * R * ac,  /* ranking: state part of layer 1, a chunk's activations */
        E * B * H, B * H,           /* target features at a_sub; d RDE / d phi */
    };
    float **slots[14] = {&wk->x_next, &wk->x, &wk->cact, &wk->tact, &wk->aact, &wk->g0,
                         &wk->g1, &wk->y, &wk->dq, &wk->dpi, &wk->xr, &wk->ract,
                         &wk->phi_sub, &wk->dphi};
    int64_t off = 0;
    for (int i = 0; i < 14; i++) {
        *slots[i] = base ? base + off : NULL;
        off += (sizes[i] + 15) & ~(int64_t)15;  /* 64-byte aligned pieces */
    }
    return off;
}

int64_t upd_scratch_floats(const upd_net *n) {
    work wk;
    return carve(n, NULL, &wk);
}

static void bias_relu(float *y, const float *b, int64_t rows, int out) {
    for (int64_t r = 0; r < rows; r++)
        for (int j = 0; j < out; j++) {
            const float v = y[r * out + j] + b[j];
            y[r * out + j] = v > 0.0f ? v : 0.0f;
        }
}

/* x [B, obs] -> every layer's output into acts (ReLU hidden layers, tanh last). */
static void actor_forward(const upd_net *n, float *const *W, float *const *bias,
                          const float *x, float *acts) {
    const int B = n->batch, L = n->layers;
    for (int l = 0; l < L; l++) {
        const int in = n->asz[l], out = n->asz[l + 1];
        float *y = acts;
        mm(0, 1, B, out, in, x, in, W[l], in, y, out);
        if (l < L - 1) {
            bias_relu(y, bias[l], B, out);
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
        mm(0, 0, rows, out, in, x, in, w, out, acts, out);
        if (l < L - 1) {
            bias_relu(acts, b, rows, out);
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
            mm(1, 0, in, out, rows, xin, in, dy, out, gw[l] + (size_t)e * in * out, out);
            column_sums(gb[l] + (size_t)e * out, dy, rows, out);
        }
        if (l == 0) {
            if (dx) mm(0, 1, rows, in, out, dy, out, w, out, dx, in);
            break;
        }
        float *d = (dy == g0) ? g1 : g0;
        mm(0, 1, rows, in, out, dy, out, w, out, d, in);  /* d loss / d (layer l's input) */
        if (l == L - 1 && dphi)
            for (int64_t i = 0; i < (int64_t)cnt * in; i++) d[(int64_t)off * in + i] += dphi[i];
        for (int64_t i = 0; i < (int64_t)rows * in; i++) d[i] = xin[i] > 0.0f ? d[i] : 0.0f;
        dy = d;
    }
}

/* Backward through the actor from d loss / d pi [B, act] (overwritten). */
static void actor_backward(const upd_net *n, const float *obs, float *acts, float *dpi,
                           float *g0, float *g1) {
    const int B = n->batch, L = n->layers, A = n->asz[L];
    const float *pi = layer_out(n->asz, B, acts, L - 1);
    for (int i = 0; i < B * A; i++) dpi[i] *= 1.0f - pi[i] * pi[i];  /* tanh' */
    const float *dy = dpi;
    for (int l = L - 1; l >= 0; l--) {
        const int in = n->asz[l], out = n->asz[l + 1];
        const float *xin = l > 0 ? layer_out(n->asz, B, acts, l - 1) : obs;
        mm(1, 0, out, in, B, dy, out, xin, in, n->agw[l], in);
        column_sums(n->agb[l], dy, B, out);
        if (l == 0) break;
        float *d = (dy == g0) ? g1 : g0;
        mm(0, 0, B, in, out, dy, out, n->aw[l], in, d, in);
        for (int64_t i = 0; i < (int64_t)B * in; i++) d[i] = xin[i] > 0.0f ? d[i] : 0.0f;
        dy = d;
    }
}

/* FlatAdam.step: m += (1-b1)(g-m); v = b2 v + (1-b2) g^2; p += step * m / (sqrt(v)/c2 + eps) */
static void adam(float *restrict p, const float *restrict g, float *restrict m,
                 float *restrict v, int64_t count, const upd_call *c, float step, float c2) {
    const float w1 = 1.0f - c->beta1, w2 = 1.0f - c->beta2, b2 = c->beta2, eps = c->eps;
    for (int64_t i = 0; i < count; i++) {
        const float gi = g[i];
        const float mi = m[i] + w1 * (gi - m[i]);
        const float vi = v[i] * b2 + w2 * gi * gi;
        m[i] = mi;
        v[i] = vi;
        p[i] += step * (mi / (sqrtf(vi) / c2 + eps));
    }
}

static void polyak(float *restrict target, const float *restrict online, int64_t count,
                   float tau) {
    for (int64_t i = 0; i < count; i++) target[i] += tau * (online[i] - target[i]);
}

/* dst [rows, na + nb] = [a[r], b[r]] */
static void concat(float *dst, const float *a, int na, const float *b, int nb, int rows) {
    for (int r = 0; r < rows; r++) {
        for (int j = 0; j < na; j++) dst[r * (na + nb) + j] = a[r * na + j];
        for (int j = 0; j < nb; j++) dst[r * (na + nb) + na + j] = b[r * nb + j];
    }
}

/* pi(s) for the batch into pi_out [B, A]; keeps the actor's activations for upd_update's
 * actor step (a guided update calls this first: its retrieval needs pi(s)). */
int upd_policy(const upd_net *n, const float *obs, float *pi_out) {
    if (!n->sgemm) return -1;
    sgemm = (sgemm_fn)n->sgemm;
    work wk;
    carve(n, n->scratch, &wk);
    actor_forward(n, n->aw, n->ab, obs, wk.aact);
    const int B = n->batch, L = n->layers, A = n->asz[L];
    const float *pi = layer_out(n->asz, B, wk.aact, L - 1);
    for (int i = 0; i < B * A; i++) pi_out[i] = pi[i];
    return 0;
}

/* Eq. 7: rank each state's K neighbours by min_i Q'_i(s, a); a_opt, a_sub = best and second
 * best, ties to the lower index (the nearer neighbour), as a stable descending sort. Keeps
 * the target features at a_sub in phi_sub [E, B, H]. */
static void rank_neighbours(const upd_net *n, const upd_call *c, const work *wk) {
    const int B = n->batch, E = n->members, L = n->layers, K = c->k;
    const int O = n->asz[0], A = n->asz[L], I = n->csz[0], H = n->csz[L - 1];
    const int H1 = n->csz[1], S = rank_states(n, K);
    const int64_t ac = sum_widths(n->csz, L);
    /* first layer split by input: [s, a] W = s W_s + a W_a, the state part (+ bias) once per
     * state instead of once per neighbour (fewer FLOPs than the floor counts) */
    for (int e = 0; e < E; e++) {
        const float *w0 = n->ctw[0] + (size_t)e * I * H1, *b0 = n->ctb[0] + (size_t)e * H1;
        float *sp = wk->xr + (int64_t)e * B * H1;
        mm(0, 0, B, H1, O, c->obs, O, w0, H1, sp, H1);
        for (int b = 0; b < B; b++)
            for (int j = 0; j < H1; j++) sp[(int64_t)b * H1 + j] += b0[j];
    }
    for (int b0 = 0; b0 < B; b0 += S) {
        const int ns = b0 + S <= B ? S : B - b0, R = ns * K;  /* rows b * K + j of the chunk */
        const float *nb = c->neighbours + (int64_t)b0 * K * A;
        float *tq = c->target_q + (int64_t)b0 * K;
        for (int e = 0; e < E; e++) {
            const float *w0 = n->ctw[0] + (size_t)e * I * H1;
            const float *sp = wk->xr + ((int64_t)e * B + b0) * H1;
            float *acts = wk->ract + (int64_t)e * R * ac;
            mm(0, 0, R, H1, A, nb, A, w0 + (size_t)O * H1, H1, acts, H1);
            for (int r = 0; r < R; r++) {
                float *row = acts + (int64_t)r * H1;
                const float *srow = sp + (int64_t)(r / K) * H1;
                for (int j = 0; j < H1; j++) {
                    const float v = row[j] + srow[j];
                    row[j] = v > 0.0f ? v : 0.0f;
                }
            }
            const float *q = critic_layers(n, n->ctw, n->ctb, e, 1, acts, R,
                                           acts + (int64_t)R * H1);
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
            for (int e = 0; e < E && c->rde; e++) {
                const float *phi = layer_out(n->csz, R, wk->ract + (int64_t)e * R * ac, L - 2);
                const float *src = phi + ((int64_t)i * K + second) * H;
                float *dst = wk->phi_sub + ((int64_t)e * B + b) * H;
                for (int d = 0; d < H; d++) dst[d] = src[d];
            }
        }
    }
}

/* One update. Returns 0; -1 without sgemm; -2 if the call asks for more than the net was
 * built for. */
int upd_update(const upd_net *n, const upd_call *c) {
    if (!n->sgemm) return -1;
    if (c->guided && c->rank && (c->k < 2 || c->k > n->max_k)) return -2;
    sgemm = (sgemm_fn)n->sgemm;
    const int B = n->batch, E = n->members, L = n->layers;
    const int O = n->asz[0], A = n->asz[L], I = n->csz[0], H = n->csz[L - 1];
    const int64_t ac = sum_widths(n->csz, L);
    work wk;
    carve(n, n->scratch, &wk);
    float *y = wk.y, *dq = wk.dq;
    float *m = c->metrics;
    for (int i = 0; i < 8; i++) m[i] = 0.0f;

    /* ---- target: y = r + gamma * discount * min_i Q'_i(s', clip(pi'(s') + eps, -1, 1)) */
    actor_forward(n, n->atw, n->atb, c->next_obs, wk.tact);
    float *a_next = layer_out(n->asz, B, wk.tact, L - 1);
    if (c->noise_std != 0.0f) {
        for (int i = 0; i < B * A; i++) {
            float eps = c->noise[i] * c->noise_std;
            eps = eps < -c->noise_clip ? -c->noise_clip : (eps > c->noise_clip ? c->noise_clip : eps);
            const float v = a_next[i] + eps;
            a_next[i] = v < -1.0f ? -1.0f : (v > 1.0f ? 1.0f : v);
        }
    }
    concat(wk.x_next, c->next_obs, O, a_next, A, B);
    for (int e = 0; e < E; e++) {
        const float *q = critic_forward(n, n->ctw, n->ctb, e, wk.x_next, B, wk.cact);
        for (int r = 0; r < B; r++) y[r] = (e == 0 || q[r] < y[r]) ? q[r] : y[r];
    }
    double ysum = 0.0;
    for (int r = 0; r < B; r++) {
        y[r] = c->reward[r] + c->gamma * c->discount[r] * y[r];
        ysum += y[r];
    }
    m[M_Y] = (float)(ysum / B);

    /* ---- neighbours: ranked (IRA) or the nearest (NNTD3) as the anchor a_opt */
    const float *pi = layer_out(n->asz, B, wk.aact, L - 1);  /* valid when guided */
    const int rde = c->guided ? c->rde : 0;
    if (c->guided && c->rank) {
        rank_neighbours(n, c, &wk);
    } else if (c->guided) {
        for (int b = 0; b < B; b++)
            for (int i = 0; i < A; i++)
                c->a_opt[(int64_t)b * A + i] = c->neighbours[(int64_t)b * c->k * A + i];
    }

    /* ---- critic step: sum_i mean_b (Q_i(s, a) - y)^2 (Eq. 10) + RDE (Eq. 9) */
    const int rows = rde == 1 ? 2 * B : B;  /* RDE at pi(s): rows B.. 2B are (s, pi(s)) */
    const int off = rde == 1 ? B : 0;
    concat(wk.x, c->obs, O, c->action, A, B);
    if (rde == 1) concat(wk.x + (int64_t)B * I, c->obs, O, pi, A, B);
    double td = 0.0, rde_sum = 0.0;
    for (int e = 0; e < E; e++) {
        float *acts = wk.cact + (int64_t)e * 2 * B * ac;
        const float *q = critic_forward(n, n->cw, n->cb, e, wk.x, rows, acts);
        double qsum = 0.0, sq = 0.0;
        for (int r = 0; r < B; r++) {
            const float diff = q[r] - y[r];
            dq[r] = 2.0f * diff / (float)B;
            sq += (double)diff * diff;
            qsum += q[r];
        }
        for (int r = B; r < rows; r++) dq[r] = 0.0f;
        td += sq / B;
        if (e < 2) m[M_Q1 + e] = (float)(qsum / B);
        const float *dphi = NULL;
        if (rde) {
            const float *phi = layer_out(n->csz, rows, acts, L - 2) + (int64_t)off * H;
            const float *sub = wk.phi_sub + (int64_t)e * B * H;
            double inner = 0.0;
            for (int64_t i = 0; i < (int64_t)B * H; i++) {
                inner += (double)phi[i] * sub[i];
                wk.dphi[i] = c->alpha / (float)B * sub[i];
            }
            rde_sum += inner / B;
            dphi = wk.dphi;
        }
        critic_backward(n, n->cw, e, wk.x, rows, acts, dq, n->cgw, n->cgb, NULL, dphi, off, B,
                        wk.g0, wk.g1);
    }
    m[M_TD] = (float)td;
    m[M_RDE] = (float)(c->alpha * rde_sum);
    m[M_CRITIC] = (float)(td + c->alpha * rde_sum);
    adam(n->c_flat, n->cg_flat, n->c_m, n->c_v, n->c_n, c, c->c_step, c->c_bias2_sqrt);
    if (!c->update_actor) return 0;

    /* ---- actor step: -mean_b Q1(s, pi(s)) (Eq. 2) + mu E_s ||pi(s) - a_opt||^2 (Eq. 12) */
    if (!c->guided) actor_forward(n, n->aw, n->ab, c->obs, wk.aact);
    concat(wk.x, c->obs, O, pi, A, B);
    const float *q1 = critic_forward(n, n->cw, n->cb, 0, wk.x, B, wk.cact);
    double q1sum = 0.0;
    for (int r = 0; r < B; r++) { q1sum += q1[r]; dq[r] = -1.0f / (float)B; }
    float *dx = wk.x_next;  /* (s', a') is done with: d loss / d (s, pi(s)) [B, I] */
    critic_backward(n, n->cw, 0, wk.x, B, wk.cact, dq, NULL, NULL, dx, NULL, 0, 0, wk.g0, wk.g1);
    for (int r = 0; r < B; r++)
        for (int j = 0; j < A; j++) wk.dpi[r * A + j] = dx[(int64_t)r * I + O + j];
    double gag = 0.0;
    if (c->guided) {
        const float per = c->gag_mean ? (float)(B * A) : (float)B;
        for (int i = 0; i < B * A; i++) {
            const float diff = pi[i] - c->a_opt[i];
            gag += (double)diff * diff;
            wk.dpi[i] += c->mu * 2.0f * diff / per;
        }
        gag = c->mu * gag / per;
    }
    m[M_GAG] = (float)gag;
    m[M_ACTOR] = (float)(-q1sum / B + gag);
    actor_backward(n, c->obs, wk.aact, wk.dpi, wk.g0, wk.g1);
    adam(n->a_flat, n->ag_flat, n->a_m, n->a_v, n->a_n, c, c->a_step, c->a_bias2_sqrt);
    polyak(n->at_flat, n->a_flat, n->a_n, c->tau);
    polyak(n->ct_flat, n->c_flat, n->c_n, c->tau);
    return 0;
}
