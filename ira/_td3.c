/* The TD3 / DDPG update (Fujimoto et al., 2018) as one native call, for the CPU.
 *
 * Same arithmetic as `Agent.update` in agent.py with retrieval and PEER off: target policy
 * smoothing, clipped double-Q target (Eq. 10's y), the critics' squared TD error, the
 * deterministic policy gradient through Q1 (Eq. 2), Adam (as ira/optim.py's FlatAdam) and
 * the Polyak average of the targets. The matrix products call the BLAS sgemm_ that PyTorch
 * itself uses (handed over by ira/native_td3.py); what this file adds is doing everything
 * else in a few fused passes without per-operation dispatch: bias + ReLU after each
 * product, the bias gradient inside the ReLU backward, one pass for Adam, one for Polyak.
 * Backward passes are written out by hand; tests/test_native_td3.py checks every gradient
 * against autograd.
 *
 * Layouts (all float32, row-major, as the PyTorch modules hold them):
 *   actor layer l:  W [out, in], b [out]                 (nn.Linear)
 *   critic layer l: W [E, in, out], b [E, out]           (EnsembleCritic, E members)
 * The caller owns every buffer; `scratch` must hold td3_scratch_floats() floats, 64-byte
 * aligned.
 */

#include <math.h>
#include <stdint.h>
#include <stddef.h>

#define TD3_ABI 1
#define MAXL 8

typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *,
                         const float *, const float *, const int *, const float *, const int *,
                         const float *, float *, const int *);

typedef struct {
    int32_t batch, members, layers;  /* B, E, number of linear layers of each network (L) */
    int32_t asz[MAXL + 1];           /* actor widths: obs, hidden..., act */
    int32_t csz[MAXL + 1];           /* critic widths: obs + act, hidden..., 1 */
    float *aw[MAXL], *ab[MAXL];      /* actor */
    float *atw[MAXL], *atb[MAXL];    /* target actor */
    float *agw[MAXL], *agb[MAXL];    /* actor gradient */
    float *cw[MAXL], *cb[MAXL];      /* critics */
    float *ctw[MAXL], *ctb[MAXL];    /* target critics */
    float *cgw[MAXL], *cgb[MAXL];    /* critic gradient */
    float *a_flat, *at_flat, *ag_flat, *a_m, *a_v;  /* flat views for Adam and Polyak */
    float *c_flat, *ct_flat, *cg_flat, *c_m, *c_v;
    int64_t a_n, c_n;
    float *scratch;
    void *sgemm;
} td3_net;

typedef struct {  /* per call */
    const float *obs, *action, *reward, *discount, *next_obs, *noise;  /* [B,O] [B,A] [B] [B] [B,O] [B,A] */
    float gamma, tau, noise_std, noise_clip;
    int32_t update_actor;
    float beta1, beta2, eps;          /* Adam */
    float c_step, c_bias2_sqrt;       /* critic: -lr / (1 - beta1^t), sqrt(1 - beta2^t) */
    float a_step, a_bias2_sqrt;       /* actor, for this step's t */
    float *metrics;                   /* [5]: critic loss, mean Q1, mean Q2, mean y, actor loss */
} td3_call;

int td3_abi_version(void) { return TD3_ABI; }
int td3_max_layers(void) { return MAXL; }

static sgemm_fn sgemm;

/* Row-major C[M,N] = op(A)[M,K] op(B)[K,N] (+ C if accumulate). As column-major that is
 * C^T = op(B)^T op(A)^T, so A and B swap places in the BLAS call. */
static void mm(int ta, int tb, int M, int N, int K, const float *A, int lda, const float *B,
               int ldb, float *C, int ldc) {
    const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
    const float one = 1.0f, zero = 0.0f;
    sgemm(&cb, &ca, &N, &M, &K, &one, B, &ldb, A, &lda, &zero, C, &ldc);
}

static int maxw(const int32_t *sz, int n) {
    int m = 0;
    for (int i = 0; i <= n; i++) m = sz[i] > m ? sz[i] : m;
    return m;
}

typedef struct { float *x_next, *x, *cact, *tact, *aact, *g0, *g1, *y, *dq, *dpi; } work;

/* Carves the scratch buffer (base may be NULL: then only the size is of interest). */
static int64_t carve(const td3_net *n, float *base, work *wk) {
    const int64_t B = n->batch, E = n->members, L = n->layers;
    int64_t acts_c = 0, acts_a = 0;
    for (int l = 0; l < L; l++) { acts_c += n->csz[l + 1]; acts_a += n->asz[l + 1]; }
    const int64_t w = maxw(n->csz, L) > maxw(n->asz, L) ? maxw(n->csz, L) : maxw(n->asz, L);
    const int64_t sizes[10] = {
        B * n->csz[0], B * n->csz[0],  /* critic inputs (s', a'), then (s, a) / (s, pi(s)) */
        B * E * acts_c,                /* critic activations, every member */
        B * acts_a, B * acts_a,        /* target actor, online actor activations */
        B * w, B * w,                  /* two gradient rows */
        B, B, B * n->asz[L],           /* y, dq, d loss / d pi */
    };
    float **slots[10] = {&wk->x_next, &wk->x, &wk->cact, &wk->tact, &wk->aact,
                         &wk->g0, &wk->g1, &wk->y, &wk->dq, &wk->dpi};
    int64_t off = 0;
    for (int i = 0; i < 10; i++) {
        *slots[i] = base ? base + off : NULL;
        off += (sizes[i] + 15) & ~(int64_t)15;  /* 64-byte aligned pieces */
    }
    return off;
}

/* Floats of scratch that td3_update needs for this network. */
int64_t td3_scratch_floats(const td3_net *n) {
    work wk;
    return carve(n, NULL, &wk);
}

/* x [B, in] -> y = relu(x W^T + b) (hidden) or tanh(...) (last), actor layout. */
static void actor_forward(const td3_net *n, float *const *W, float *const *bias,
                          const float *x, float *acts) {
    const int B = n->batch, L = n->layers;
    for (int l = 0; l < L; l++) {
        const int in = n->asz[l], out = n->asz[l + 1];
        float *y = acts;
        mm(0, 1, B, out, in, x, in, W[l], in, y, out);
        const float *b = bias[l];
        if (l < L - 1) {
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++) {
                    const float v = y[r * out + j] + b[j];
                    y[r * out + j] = v > 0.0f ? v : 0.0f;
                }
        } else {
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++) y[r * out + j] = tanhf(y[r * out + j] + b[j]);
        }
        x = y;
        acts += (size_t)B * out;
    }
}

/* Critic member e on x [B, in0]: every layer's output into acts (ReLU'd hidden layers,
 * then q [B]); returns q. */
static float *critic_forward(const td3_net *n, float *const *W, float *const *bias, int e,
                             const float *x, float *acts) {
    const int B = n->batch, L = n->layers;
    for (int l = 0; l < L; l++) {
        const int in = n->csz[l], out = n->csz[l + 1];
        const float *w = W[l] + (size_t)e * in * out, *b = bias[l] + (size_t)e * out;
        float *y = acts;
        mm(0, 0, B, out, in, x, in, w, out, y, out);
        if (l < L - 1) {
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++) {
                    const float v = y[r * out + j] + b[j];
                    y[r * out + j] = v > 0.0f ? v : 0.0f;
                }
        } else {
            for (int r = 0; r < B; r++) y[r] += b[0];
        }
        x = y;
        acts += (size_t)B * out;
    }
    return acts - B;
}

static float *layer_out(const int32_t *sz, int B, float *acts, int l) {
    for (int i = 0; i < l; i++) acts += (size_t)B * sz[i + 1];
    return acts;
}

/* Backward through critic member e from dq [B] (d loss / d q). Writes the weight and bias
 * gradients (when gw != NULL) and, when dx != NULL, d loss / d input [B, in0]. g0, g1 are
 * [B, max width] work rows. */
static void critic_backward(const td3_net *n, float *const *W, int e, const float *x,
                            float *acts, const float *dq, float *const *gw, float *const *gb,
                            float *dx, float *g0, float *g1) {
    const int B = n->batch, L = n->layers;
    const float *dy = dq;
    for (int l = L - 1; l >= 0; l--) {
        const int in = n->csz[l], out = n->csz[l + 1];
        const float *xin = l > 0 ? layer_out(n->csz, B, acts, l - 1) : x;
        const float *w = W[l] + (size_t)e * in * out;
        if (gw) {
            mm(1, 0, in, out, B, xin, in, dy, out, gw[l] + (size_t)e * in * out, out);
            float *db = gb[l] + (size_t)e * out;
            for (int j = 0; j < out; j++) db[j] = 0.0f;
            for (int r = 0; r < B; r++)
                for (int j = 0; j < out; j++) db[j] += dy[r * out + j];
        }
        if (l == 0) {
            if (dx) mm(0, 1, B, in, out, dy, out, w, out, dx, in);
            break;
        }
        float *d = (dy == g0) ? g1 : g0;
        mm(0, 1, B, in, out, dy, out, w, out, d, in);  /* d loss / d (ReLU output) */
        for (size_t i = 0; i < (size_t)B * in; i++) d[i] = xin[i] > 0.0f ? d[i] : 0.0f;
        dy = d;
    }
}

/* Backward through the actor from d loss / d pi [B, act] (overwritten). */
static void actor_backward(const td3_net *n, const float *obs, float *acts, float *dpi,
                           float *g0, float *g1) {
    const int B = n->batch, L = n->layers;
    const float *pi = layer_out(n->asz, B, acts, L - 1);
    const int A = n->asz[L];
    for (int i = 0; i < B * A; i++) dpi[i] *= 1.0f - pi[i] * pi[i];  /* tanh' */
    const float *dy = dpi;
    for (int l = L - 1; l >= 0; l--) {
        const int in = n->asz[l], out = n->asz[l + 1];
        const float *xin = l > 0 ? layer_out(n->asz, B, acts, l - 1) : obs;
        mm(1, 0, out, in, B, dy, out, xin, in, n->agw[l], in);
        float *db = n->agb[l];
        for (int j = 0; j < out; j++) db[j] = 0.0f;
        for (int r = 0; r < B; r++)
            for (int j = 0; j < out; j++) db[j] += dy[r * out + j];
        if (l == 0) break;
        float *d = (dy == g0) ? g1 : g0;
        mm(0, 0, B, in, out, dy, out, n->aw[l], in, d, in);
        for (size_t i = 0; i < (size_t)B * in; i++) d[i] = xin[i] > 0.0f ? d[i] : 0.0f;
        dy = d;
    }
}

/* FlatAdam.step: m += (1-b1)(g-m); v = b2 v + (1-b2) g^2; p += step * m / (sqrt(v)/c2 + eps) */
static void adam(float *restrict p, const float *restrict g, float *restrict m,
                 float *restrict v, int64_t count, const td3_call *c, float step, float c2) {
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

static void concat(float *dst, const float *a, int na, const float *b, int nb, int B) {
    for (int r = 0; r < B; r++) {
        for (int j = 0; j < na; j++) dst[r * (na + nb) + j] = a[r * na + j];
        for (int j = 0; j < nb; j++) dst[r * (na + nb) + na + j] = b[r * nb + j];
    }
}

/* One update. Returns 0, or -1 if no sgemm was given. */
int td3_update(const td3_net *n, const td3_call *c) {
    if (!n->sgemm) return -1;
    sgemm = (sgemm_fn)n->sgemm;
    const int B = n->batch, E = n->members, L = n->layers;
    const int O = n->asz[0], A = n->asz[L], I = n->csz[0];
    int64_t acts_c = 0;
    for (int l = 0; l < L; l++) acts_c += n->csz[l + 1];
    work wk;
    carve(n, n->scratch, &wk);
    float *x_next = wk.x_next, *x = wk.x, *cact = wk.cact, *tact = wk.tact, *aact = wk.aact;
    float *g0 = wk.g0, *g1 = wk.g1, *y = wk.y, *dq = wk.dq, *dpi = wk.dpi;

    /* ---- target: y = r + gamma * discount * min_e Q'_e(s', clip(pi'(s') + eps, -1, 1)) */
    actor_forward(n, n->atw, n->atb, c->next_obs, tact);
    float *a_next = layer_out(n->asz, B, tact, L - 1);
    if (c->noise_std != 0.0f) {
        for (int i = 0; i < B * A; i++) {
            float eps = c->noise[i] * c->noise_std;
            eps = eps < -c->noise_clip ? -c->noise_clip : (eps > c->noise_clip ? c->noise_clip : eps);
            const float v = a_next[i] + eps;
            a_next[i] = v < -1.0f ? -1.0f : (v > 1.0f ? 1.0f : v);
        }
    }
    concat(x_next, c->next_obs, O, a_next, A, B);
    for (int e = 0; e < E; e++) {
        const float *q = critic_forward(n, n->ctw, n->ctb, e, x_next, cact);
        for (int r = 0; r < B; r++) y[r] = (e == 0 || q[r] < y[r]) ? q[r] : y[r];
    }
    double ysum = 0.0;
    for (int r = 0; r < B; r++) {
        y[r] = c->reward[r] + c->gamma * c->discount[r] * y[r];
        ysum += y[r];
    }

    /* ---- critic step: sum_e mean_b (Q_e(s, a) - y)^2 */
    concat(x, c->obs, O, c->action, A, B);
    double loss = 0.0;
    for (int e = 0; e < E; e++) {
        float *acts = cact + (size_t)e * B * acts_c;
        const float *q = critic_forward(n, n->cw, n->cb, e, x, acts);
        double qsum = 0.0, sq = 0.0;
        for (int r = 0; r < B; r++) {
            const float diff = q[r] - y[r];
            dq[r] = 2.0f * diff / (float)B;
            sq += (double)diff * diff;
            qsum += q[r];
        }
        loss += sq / B;
        if (e < 2) c->metrics[1 + e] = (float)(qsum / B);
        critic_backward(n, n->cw, e, x, acts, dq, n->cgw, n->cgb, NULL, g0, g1);
    }
    c->metrics[0] = (float)loss;
    c->metrics[3] = (float)(ysum / B);
    adam(n->c_flat, n->cg_flat, n->c_m, n->c_v, n->c_n, c, c->c_step, c->c_bias2_sqrt);
    if (!c->update_actor) return 0;

    /* ---- actor step: -mean_b Q1(s, pi(s)) with the updated critic */
    actor_forward(n, n->aw, n->ab, c->obs, aact);
    const float *pi = layer_out(n->asz, B, aact, L - 1);
    concat(x, c->obs, O, pi, A, B);
    const float *q1 = critic_forward(n, n->cw, n->cb, 0, x, cact);
    double q1sum = 0.0;
    for (int r = 0; r < B; r++) { q1sum += q1[r]; dq[r] = -1.0f / (float)B; }
    c->metrics[4] = (float)(-q1sum / B);
    float *dx = x_next;  /* (s', a') is no longer needed: d loss / d (s, pi(s)) [B, I] */
    critic_backward(n, n->cw, 0, x, cact, dq, NULL, NULL, dx, g0, g1);
    for (int r = 0; r < B; r++)
        for (int j = 0; j < A; j++) dpi[r * A + j] = dx[r * I + O + j];
    actor_backward(n, c->obs, aact, dpi, g0, g1);
    adam(n->a_flat, n->ag_flat, n->a_m, n->a_v, n->a_n, c, c->a_step, c->a_bias2_sqrt);
    polyak(n->at_flat, n->a_flat, n->a_n, c->tau);
    polyak(n->ct_flat, n->c_flat, n->c_n, c->tau);
    return 0;
}
