"""agent.precision = "bf16": the native update's products in bf16, checked against exact math.

Two checks, both with bounds derived from the unit roundoffs alone (nothing fitted):
u = 2^-8 for rounding a float32 to bf16 (8 significant bits, round to nearest even),
u32 = 2^-24 for float32 arithmetic.

1. Each product against the exact product of the same float32 inputs. A K-long dot product
   of bf16-rounded inputs a_i(1 + d_i), b_i(1 + e_i), |d_i|, |e_i| <= u, accumulated in
   float32: the product of two 8-bit significands is exact in float32, and the K additions
   round at most K times, in any order, so
       |fl(a . b) - a . b| <= gamma_K sum_i |a_i b_i|,  gamma_K = (1 + u)^2 (1 + u32)^K - 1
   (~2^-7 for K <= 256; with float32 inputs, u = 0: ~K u32).

2. Whole updates (every gradient, the TD targets, the ranking) against the same update
   written out in float64 with bf16 rounding at the same points as ira/_update.c (the
   products that use_bf16() picks get bf16 copies of their inputs: the shadows of the
   weights, the activations, the backward's dY). Composing (1)'s worst case through six
   layers forward and backward says nothing (the bound grows ~7x per layer against the
   values, ~100x the gradient at the end), so instead every value carries a worst-case
   bound on its distance from the kernel's:
   - a product of inputs A, B with bounds eA, eB: eA (|B| + eB) + |A| eB + the float32
     accumulation, ((1 + u32)^K - 1)(|A| + eA)(|B| + eB);
   - each float32 elementwise operation adds u32 (|value| + bound); ReLU, tanh, clip and
     min are 1-Lipschitz (and a ReLU whose input is below 0 by more than its bound gives
     exactly 0); tanhf is within 4 ulp;
   - rounding a value v with bound e to bf16 gives exactly the reference's bf16(v) when
     bf16(v - e) = bf16(v + e) (rounding is monotone), else it may be the neighbouring bf16
     (bound: the gap);
   - where a ReLU's input is within its bound of 0 the masks may differ, and there the
     gradient is bounded by its whole magnitude.
   The ranking (Eq. 7) is checked where the bounds decide it (the best, and second best,
   neighbour's target Q separated from the others' by more than their bounds); elsewhere
   the reference uses the kernel's choice. The actor step runs on the critics after their
   Adam step: the reference evaluates it at the kernel's post-step critics, so that it
   checks the actor gradient, not two Adam steps' difference.
   With no rounding (the fp32 kernel) the same reference is the exact update, held to
   float32 roundoff: that checks the reference's algebra, and the bf16 kernel fails it.

How far bf16's gradients are from fp32's on trained networks (cosine similarity, TD-target
error, a_opt / a_sub agreement) is measured in bench/bf16_equivalence.py.
"""

import json
import math
import os
import signal

import pytest
import torch

from configs import base
from ira import configlib
from ira import native_update as nu
from ira.agent import Agent
from ira.buffers import ActionBuffer, Batch
from ira.retrieval import KNNIndex

from .helpers import flag_overrides, run_binary

# Every test but the refusals runs with agent.bf16_emulate=True: on a CPU with bf16
# instructions they are used either way; on one without, MKL's generic code gives the same
# rounding (test_emulated_bf16_is_mkls_bf16_path), so the numerics are checked on any CPU.
pytestmark = pytest.mark.skipif(nu.bf16_unsupported(emulate=True) is not None,
                                reason=str(nu.bf16_unsupported(emulate=True)))

U_BF16, U32 = 2.0 ** -8, 2.0 ** -24
D = torch.float64


def gamma(k: int, u: float) -> float:
    """(1)'s relative bound of a k-long dot product with inputs rounded by u."""
    return (1 + u) ** 2 * (1 + U32) ** k - 1


def use_bf16(m: int, n: int, k: int) -> bool:
    """ira/_update.c's use_bf16(): which products the bf16 kernel runs in bf16."""
    return m >= 16 and k >= 16 and n >= 2


def to_bf16(v, e):
    """v (with bound e) rounded to bf16 as the kernel rounds its float32 value: the
    rounded reference value and the bound of the kernel's rounded value from it."""
    r = v.to(torch.bfloat16).to(D)
    lo, hi = (v - e).to(torch.bfloat16).to(D), (v + e).to(torch.bfloat16).to(D)
    gap = torch.maximum(hi - r, r - lo)
    return r, torch.where(lo == hi, torch.zeros_like(v), gap)


class Bounded:
    """Float64 reference values with worst-case bounds on the kernel's distance from them.
    bf16_parts: the parts of the update (native_update.PARTS) whose products the kernel
    runs in bf16 (where use_bf16() allows); `part` is set as the reference goes."""

    def __init__(self, bf16_parts):
        self.bf16_parts = set(bf16_parts)
        self.part = None

    def mm(self, a, ea, b, eb, mnk=None, fp32=False):
        """a [M, K] @ b [K, N] and its bound (ea, eb: the inputs' bounds); mnk: the
        (M, N, K) the kernel calls this product with, if not a's and b's; fp32: a product
        the kernel always runs in fp32 (the first layers' forward, d loss / d input)."""
        m, k = a.shape
        mnk = mnk or (m, b.shape[1], k)
        if not fp32 and self.part in self.bf16_parts and use_bf16(*mnk):
            a, ea = to_bf16(a, ea)
            b, eb = to_bf16(b, eb)
        aa, ab = a.abs() + ea, b.abs() + eb
        err = ea @ ab + a.abs() @ eb + ((1 + U32) ** k - 1) * aa @ ab
        return a @ b, err

    @staticmethod
    def rnd(v, e, ops: int = 1):
        """The bound after `ops` float32 roundings of an elementwise result v."""
        for _ in range(ops):
            e = e + U32 * (v.abs() + e)
        return e

    @staticmethod
    def colsum(d, e):
        """Column sums (bias gradients) in float32 over the rows."""
        g32 = (1 + U32) ** d.shape[0] - 1
        return d.sum(0), e.sum(0) + g32 * (d.abs() + e).sum(0)

    @staticmethod
    def mask(pre, epre, d, ed):
        """ReLU backward: d where pre > 0; where |pre| <= its bound either mask may hold."""
        on = (pre > 0).to(D)
        unsure = pre.abs() <= epre
        return on * d, torch.where(unsure, d.abs() + ed, on * ed)

    # ---------------------------------------------------------------- networks
    def mlp_forward(self, ws, bs, x, ex, out_act, first=True):
        """Layers y = act(h W + b) from x [N, in]; ws[l] [in, out], bs[l] [out]; first: ws[0]
        is a network's first layer (fp32). Returns the output and its bound, and per hidden
        layer (pre, e_pre, h, e_h)."""
        hidden, h, eh = [], x, ex
        for li, (w, b) in enumerate(zip(ws, bs)):
            z, ez = self.mm(h, eh, w, torch.zeros_like(w), fp32=li == 0 and first)
            z = z + b
            ez = self.rnd(z, ez)
            if li < len(ws) - 1:  # ReLU: exactly 0 (no error) where z + ez <= 0
                h, eh = z.clamp_min(0), torch.where(z + ez <= 0, 0.0, ez)
                hidden.append((z, ez, h, eh))
        if out_act == "tanh":
            t = torch.tanh(z)
            return t, ez + 4 * U32 * t.abs(), hidden
        return z, ez, hidden

    def mlp_backward(self, ws, x, ex, hidden, dz, edz, dphi=None, edphi=None,
                     out_in=False):
        """Backward from d loss / d (last layer's pre-activation) dz [N, out]. Returns the
        weight and bias gradients (value, bound) per layer in ws's layout [in, out] and
        d loss / d x [N, in] with its bound. dphi is added at the penultimate features.
        out_in: the kernel computes the weight gradient as [out, in] (the actor's)."""
        grads = [None] * len(ws)
        d, ed = dz, edz
        for li in reversed(range(len(ws))):
            h, eh = (hidden[li - 1][2], hidden[li - 1][3]) if li > 0 else (x, ex)
            fan_in, fan_out = ws[li].shape
            mnk = (fan_out, fan_in, d.shape[0]) if out_in else None
            grads[li] = (self.mm(h.T, eh.T, d, ed, mnk), self.colsum(d, ed))
            dh, edh = self.mm(d, ed, ws[li].T, torch.zeros_like(ws[li].T), fp32=li == 0)
            if li == len(ws) - 1 and dphi is not None:
                dh = dh + dphi
                edh = self.rnd(dh, edh + edphi)
            if li == 0:
                return grads, (dh, edh)
            pre, epre = hidden[li - 1][0], hidden[li - 1][1]
            d, ed = self.mask(pre, epre, dh, edh)


def _critic_layers(critic_params, e):
    """Member e's float64 weights [in, out] and biases [out]."""
    ws, bs = critic_params
    return [w[e].to(D) for w in ws], [b[e, 0].to(D) for b in bs]


def net_params(agent, actor_flat, critic_flat):
    """Per-layer float64 weights of an actor flat vector ([in, out] layout) and of the
    critics' flat vector, read through the agent's views at the same offsets."""
    def view(like, flat, p):
        off = (p.data_ptr() - like.data_ptr()) // 4
        return flat[off:off + p.numel()].view_as(p)

    a = agent.actor
    aw = [view(agent.actor_flat, actor_flat, m.weight).to(D).T for m in a.layers]
    ab = [view(agent.actor_flat, actor_flat, m.bias).to(D) for m in a.layers]
    c = agent.critic
    cw = [view(agent.critic_flat, critic_flat, w) for w in c.weights]
    cb = [view(agent.critic_flat, critic_flat, b) for b in c.biases]
    return (aw, ab), (cw, cb)


def to_flat(like, params_grads):
    """Puts per-parameter (value, bound) pairs into flat vectors of `like`'s layout."""
    val, err = torch.zeros(like.numel(), dtype=D), torch.zeros(like.numel(), dtype=D)
    for p, (g, e) in params_grads:
        off = (p.data_ptr() - like.data_ptr()) // 4
        val[off:off + p.numel()] = g.reshape(-1)
        err[off:off + p.numel()] = e.reshape(-1)
    return val, err


def reference(agent, before, call, got, bf16_parts):
    """The update's critic and actor gradients, TD target and ranking, with bounds.

    before: the agent's flats before the update; call: the native update's arguments;
    got: the kernel's outputs (ranking, post-step critic). Returns name -> (value, bound).
    """
    r = Bounded(bf16_parts)
    batch, noise, update_actor, neighbours, mu = call
    s, a = batch.obs.to(D), batch.action.to(D)
    s2 = batch.next_obs.to(D)
    B, n_obs = s.shape
    E = agent.critic.num_members
    (aw, ab), (cw, cb) = net_params(agent, before["actor"], before["critic"])
    (taw, tab), (tcw, tcb) = net_params(agent, before["actor_target"], before["critic_target"])
    z0 = torch.zeros_like
    out = {}

    # target (Eq. 10's y)
    r.part = "target"
    pi2, epi2, _ = r.mlp_forward(taw, tab, s2, z0(s2), "tanh")
    if agent.target_noise > 0:
        eps = (noise.to(D) * agent.target_noise).clamp(-agent.target_noise_clip,
                                                       agent.target_noise_clip)
        a2 = (pi2 + eps).clamp(-1, 1)
        ea2 = r.rnd(a2, epi2 + U32 * eps.abs(), ops=2)
    else:
        a2, ea2 = pi2, epi2
    x2, ex2 = torch.cat((s2, a2), 1), torch.cat((z0(s2), ea2), 1)
    qs = [r.mlp_forward(*_critic_layers((tcw, tcb), e), x2, ex2, "none")[:2] for e in range(E)]
    qmin = torch.stack([q for q, _ in qs]).min(0).values[:, 0]
    eqmin = torch.stack([e for _, e in qs]).max(0).values[:, 0]
    disc = batch.discount.to(D)
    y = batch.reward.to(D) + agent.gamma * disc * qmin
    ey = r.rnd(y, agent.gamma * disc.abs() * eqmin, ops=3)
    out["td_target"] = (y, ey)

    guided = neighbours is not None
    r.part = "policy"
    pi, epi, ahidden = r.mlp_forward(aw, ab, s, z0(s), "tanh")
    r.part = "rank"
    phi_sub = ephi_sub = a_opt = None
    if guided:
        nb = neighbours.to(D)
        K, A = nb.shape[1], nb.shape[2]
        if agent.k > 1:  # Eq. 7: min over target critics of Q'(s, a_j), first layer split
            tq, etq, phis = [], [], []
            flat_nb = nb.reshape(B * K, A)
            for e in range(E):
                ws, bs = _critic_layers((tcw, tcb), e)
                zs, ezs = r.mm(s, z0(s), ws[0][:n_obs], z0(ws[0][:n_obs]), fp32=True)
                za, eza = r.mm(flat_nb, z0(flat_nb), ws[0][n_obs:], z0(ws[0][n_obs:]), fp32=True)
                zs = zs + bs[0]
                ezs = r.rnd(zs, ezs)
                z = za + zs.repeat_interleave(K, 0)
                ez = r.rnd(z, eza + ezs.repeat_interleave(K, 0))
                h, eh = z.clamp_min(0), torch.where(z + ez <= 0, 0.0, ez)
                q, eq, hid = rank_layers(r, ws[1:], bs[1:], h, eh, K)
                phis.append((hid[-1][2], hid[-1][3]) if hid else (h, eh))
                tq.append(q[:, 0].view(B, K))
                etq.append(eq[:, 0].view(B, K))
            tqv = torch.stack(tq).min(0).values
            etqv = torch.stack(etq).max(0).values
            out["target_q"] = (tqv, etqv)
            out["decided_opt"], out["decided_sub"] = decided(tqv, etqv)
            rows = torch.arange(B)
            a_opt = nb[rows, got["opt"]]
            if agent.representation == "rde":
                sel = rows * K + got["sub"]
                phi_sub = [p[sel] for p, _ in phis]
                ephi_sub = [ep[sel] for _, ep in phis]
        else:
            a_opt = nb[:, 0]

    # critic step: TD (Eq. 10) + RDE (Eq. 9)
    r.part = "critic_fwd"
    rde = phi_sub is not None
    at_pi = rde and agent.rde_action == "policy"
    x = torch.cat((s, a), 1)
    ex = z0(x)
    if at_pi:
        x = torch.cat((x, torch.cat((s, pi), 1)))
        ex = torch.cat((ex, torch.cat((z0(s), epi), 1)))
    n = x.shape[0]
    critic_grads = []
    for e in range(E):
        ws, bs = _critic_layers((cw, cb), e)
        q, eq, hid = r.mlp_forward(ws, bs, x, ex, "none")
        diff = q[:B, 0] - y
        ediff = r.rnd(diff, eq[:B, 0] + ey)
        dq, edq = torch.zeros(n, 1, dtype=D), torch.zeros(n, 1, dtype=D)
        dq[:B, 0] = 2 * diff / B
        edq[:B, 0] = r.rnd(dq[:B, 0], 2 * ediff / B)
        dphi = edphi = None
        if rde:
            off = B if at_pi else 0
            dphi, edphi = z0(hid[-1][2]), z0(hid[-1][2])
            dphi[off:off + B] = agent.alpha / B * phi_sub[e]
            edphi[off:off + B] = r.rnd(dphi[off:off + B], agent.alpha / B * ephi_sub[e],
                                       ops=2)
        r.part = "critic_bwd"
        grads, _ = r.mlp_backward(ws, x, ex, hid, dq, edq, dphi, edphi)
        r.part = "critic_fwd"
        critic_grads.append(grads)
    pairs = []
    for li, (w, b) in enumerate(zip(agent.critic.weights, agent.critic.biases)):
        for i, p in ((0, w), (1, b)):  # weight, bias
            val = torch.stack([critic_grads[e][li][i][0] for e in range(E)])
            err = torch.stack([critic_grads[e][li][i][1] for e in range(E)])
            pairs.append((p, (val, err)))
    out["critic"] = to_flat(agent.critic_flat, pairs)
    if not update_actor:
        return out

    # actor step: -Q1(s, pi(s)) (Eq. 2) + GAG (Eq. 12), at the kernel's post-step critics
    _, (cw1, cb1) = net_params(agent, before["actor"], got["critic_after"])
    ws, bs = _critic_layers((cw1, cb1), 0)
    r.part = "q1"
    xp, exp_ = torch.cat((s, pi), 1), torch.cat((z0(s), epi), 1)
    _, _, hid = r.mlp_forward(ws, bs, xp, exp_, "none")
    dq = torch.full((B, 1), -1.0 / B, dtype=D)
    r.part = "q1_bwd"
    _, (dx, edx) = r.mlp_backward(ws, xp, exp_, hid, dq, r.rnd(dq, z0(dq)))
    dpi, edpi = dx[:, n_obs:], edx[:, n_obs:]
    if guided:
        per = B * pi.shape[1] if agent.gag_reduction == "mean" else B
        g = mu * 2 * (pi - a_opt) / per
        dpi = dpi + g
        edpi = r.rnd(dpi, edpi + mu * 2 * epi / per + 4 * U32 * g.abs())
    tp = 1 - pi * pi  # tanh'
    etp = r.rnd(tp, epi * (2 * pi.abs() + epi), ops=2)
    dz = dpi * tp
    edz = r.rnd(dz, edpi * (tp.abs() + etp) + dpi.abs() * etp)
    r.part = "actor_bwd"
    grads, _ = r.mlp_backward(aw, s, z0(s), ahidden, dz, edz, out_in=True)
    pairs = []
    for li, m in enumerate(agent.actor.layers):
        (gw, egw), (gb, egb) = grads[li]
        pairs += [(m.weight, (gw.T, egw.T)), (m.bias, (gb, egb))]
    out["actor"] = to_flat(agent.actor_flat, pairs)
    return out


def rank_layers(r, ws, bs, h, eh, K):
    """The ranking's layers after the first on h [B * K, H1] (rows b * K + j), as
    rank_layers() in _update.c: in bf16, a hidden layer's product is h_b0 W in fp32 plus
    (h_bj - h_b0) W with the difference and W rounded to bf16."""
    hidden = []
    for li, (w, b) in enumerate(zip(ws, bs)):
        last = li == len(ws) - 1
        if not last and r.part in r.bf16_parts and use_bf16(h.shape[0], w.shape[1],
                                                            w.shape[0]):
            ref, eref = h[::K], eh[::K]
            zref, ezref = r.mm(ref, eref, w, torch.zeros_like(w), fp32=True)
            delta = h - ref.repeat_interleave(K, 0)
            edelta = r.rnd(delta, eh + eref.repeat_interleave(K, 0))
            dr, edr = to_bf16(delta, edelta)
            wr = w.to(torch.bfloat16).to(D)
            aa = dr.abs() + edr
            zd = dr @ wr
            ezd = edr @ wr.abs() + ((1 + U32) ** w.shape[0] - 1) * aa @ wr.abs()
            z = zd + zref.repeat_interleave(K, 0) + b
            ez = r.rnd(z, ezd + ezref.repeat_interleave(K, 0), ops=2)
        else:
            z, ez = r.mm(h, eh, w, torch.zeros_like(w))
            z = z + b
            ez = r.rnd(z, ez)
        if last:
            return z, ez, hidden
        h, eh = z.clamp_min(0), torch.where(z + ez <= 0, 0.0, ez)
        hidden.append((z, ez, h, eh))


def decided(tq, etq):
    """Where the reference ranking is decided despite the bounds: (best index or -1,
    second index or -1) per state, for target Q tq [B, K] with bounds etq."""
    lo, hi = tq - etq, tq + etq
    order = tq.argsort(dim=1, descending=True, stable=True)
    best, second = order[:, 0], order[:, 1]
    rows = torch.arange(tq.shape[0])
    others_hi = hi.clone()
    others_hi[rows, best] = -math.inf
    opt_ok = lo[rows, best] > others_hi.max(1).values
    rest_hi = others_hi.clone()
    rest_hi[rows, second] = -math.inf
    sub_ok = opt_ok & (lo[rows, second] > rest_hi.max(1).values)
    return torch.where(opt_ok, best, -1), torch.where(sub_ok, second, -1)


# ---------------------------------------------------------------- the tests
def config(algorithm="td3", precision="bf16", hidden=(64, 64), batch=64, ira=None, **agent):
    c = base.get_config("cheetah", "run", algorithm)
    c.agent.hidden, c.agent.batch_size = hidden, batch
    c.agent.backend, c.agent.precision, c.agent.bf16_emulate = "native", precision, True
    for key, value in agent.items():
        c.agent[key] = value
    c.ira.mu_start, c.ira.mu_end = configlib.PAPER_MU  # GAG on (IRA's default)
    for key, value in (ira or {}).items():
        c.ira[key] = value
    c.num_steps, c.start_steps, c.ira.buffer_size = 1000, 10, 500
    return configlib.resolve(c)


def make_agent(cfg, obs, act, seed=3):
    if not configlib.spec_of(cfg).retrieval:
        return Agent(cfg, obs, act, seed=seed)
    buf = ActionBuffer(cfg.ira.buffer_size, act)
    buf.add(torch.rand(300, act, generator=torch.Generator().manual_seed(5)) * 2 - 1)
    return Agent(cfg, obs, act, seed=seed, action_buffer=buf, index=KNNIndex(buf))


def batches(count, size, obs, act, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [Batch(obs=torch.randn(size, obs, generator=g),
                  action=torch.rand(size, act, generator=g) * 2 - 1,
                  reward=torch.randn(size, generator=g),
                  discount=(torch.rand(size, generator=g) > 0.2).float(),
                  next_obs=torch.randn(size, obs, generator=g)) for _ in range(count)]


def run_and_check(agent, data, bf16_parts):
    """Updates `agent` on each batch and checks every output against the bounded
    reference; returns {"critic": ..., "actor": ...}: the largest bound's norm relative to
    its gradient's (to show how far from vacuous the bounds are)."""
    native = agent._native
    captured = {}
    update = native.update

    def capture(batch, noise, update_actor, neighbours=None, mu=0.0):
        captured["call"] = (batch, noise.clone(), update_actor,
                            None if neighbours is None else neighbours.clone(), mu)
        return update(batch, noise, update_actor, neighbours, mu)

    native.update = capture
    size = {"critic": 0.0, "actor": 0.0}
    try:
        for b in data:
            before = {n: getattr(agent, f"{n}_flat").clone()
                      for n in ("actor", "critic", "actor_target", "critic_target")}
            agent.update(b)
            got = {"opt": native.opt.clone(), "sub": native.sub.clone(),
                   "critic_after": agent.critic_flat.clone()}
            ref = reference(agent, before, captured["call"], got, bf16_parts)
            checks = [("td_target", native.td_target), ("critic", native.critic_grad)]
            if captured["call"][2]:
                checks.append(("actor", native.actor_grad))
            if "target_q" in ref:
                checks.append(("target_q", native.target_q))
                for name, mine in (("decided_opt", got["opt"]), ("decided_sub", got["sub"])):
                    ok = ref[name] >= 0
                    assert ok.float().mean() > 0.5, name  # most of the ranking is decided
                    assert torch.equal(mine[ok], ref[name][ok]), name
            for name, tensor in checks:
                want, bound = ref[name]
                diff = (tensor.to(D).reshape(want.shape) - want).abs()
                assert (diff <= bound).all(), (name, (diff / bound).max().item())
                if name in size:
                    size[name] = max(size[name], (bound.norm() / want.norm()).item())
    finally:
        native.update = update
    return size


CASES = [
    ("td3", (64, 64), {"policy_delay": 1}, None),
    ("td3", (32, 48, 32), {"policy_delay": 1}, None),
    ("ddpg", (64, 64), {}, None),
    ("ira", (64, 64), {}, None),  # RDE at (s, pi(s)), GAG summed
    ("ira", (32, 48, 32), {}, {"rde_action": "replay", "gag_reduction": "mean", "k": 3}),
    ("ira", (64, 64), {}, {"representation": "none"}),
    ("nntd3", (64, 64), {"policy_delay": 1}, None),
]


ALL = tuple(nu.PARTS)


def with_fp32_parts(agent, fp32_parts):
    """agent's native update rebuilt to keep `fp32_parts` in fp32; returns the parts the
    reference must round (all the others)."""
    agent._native = nu.NativeUpdate(agent, agent.precision, fp32_parts, emulate=True)
    return tuple(p for p in ALL if p not in fp32_parts)


@pytest.mark.parametrize("algorithm,hidden,agent_kw,ira", CASES)
@pytest.mark.parametrize("obs,act", [(20, 3), (20, 18)])
@pytest.mark.parametrize("fp32_parts", [(), nu.DEFAULT_FP32_PARTS], ids=["all", "default"])
def test_bf16_updates_match_bf16_arithmetic(algorithm, hidden, agent_kw, ira, obs, act,
                                            fp32_parts):
    agent = make_agent(config(algorithm, "bf16", hidden, ira=ira, **agent_kw), obs, act)
    bf16_parts = with_fp32_parts(agent, fp32_parts)
    agent._native.start_trace(4096)
    size = run_and_check(agent, batches(3, 64, obs, act), bf16_parts)
    products = agent._native.stop_trace()
    flops = [2 * m * n * k for _, _, m, n, k, _ in products]
    in_bf16 = sum(f for f, p in zip(flops, products) if p[5]) / sum(flops)
    assert in_bf16 > (0.7 if not fp32_parts else 0.4)  # the wide products ran in bf16
    assert all(use_bf16(*p[2:5]) for p in products if p[5])
    assert size["critic"] < 0.2  # the bounds are informative (see the tightness test)


@pytest.mark.parametrize("algorithm", ["td3", "ira"])
def test_the_bounds_are_tight_enough_to_catch_errors(algorithm):
    """How far from vacuous the bounds are, where they are most informative (two hidden
    layers, a small action, everything in bf16): the critics' gradient is 3-4 products from
    the inputs, the actor's 9 (actor, Q1, Q1's backward, the actor's backward), and worst
    cases compound per product. (Measured: critic ~1 % of the gradient's norm at act 3, up
    to ~20 % at act 18 with three hidden layers; TD3's actor ~20 % at act 3 and not
    informative (> 1x) with act 18 or three hidden layers, where only (1) and the exact
    shadows test speak for the actor step; IRA's actor gradient, dominated by GAG, ~2 %.)"""
    agent = make_agent(config(algorithm, "bf16", policy_delay=1), 20, 3)
    size = run_and_check(agent, batches(3, 64, 20, 3), with_fp32_parts(agent, ()))
    assert size["critic"] < 0.02
    assert size["actor"] < 0.3


@pytest.mark.parametrize("algorithm,hidden,agent_kw,ira", CASES[:1] + CASES[3:5])
def test_the_reference_holds_the_fp32_kernel_to_float32_roundoff(algorithm, hidden, agent_kw,
                                                                   ira):
    agent = make_agent(config(algorithm, "fp32", hidden, ira=ira, **agent_kw), 20, 3)
    size = run_and_check(agent, batches(3, 64, 20, 3), bf16_parts=())
    assert size["critic"] < 0.02


def test_the_bf16_kernel_fails_the_fp32_bound():
    """The bf16 kernel does round: held to the exact update's float32 bound it fails."""
    agent = make_agent(config("td3", "bf16", policy_delay=1), 20, 3)
    with pytest.raises(AssertionError):
        run_and_check(agent, batches(1, 64, 20, 3), bf16_parts=())


@pytest.mark.parametrize("ta,tb,m,n,k", [(0, 0, 256, 256, 256), (0, 1, 64, 48, 23),
                                         (1, 0, 23, 256, 512), (1, 0, 16, 3, 64),
                                         (0, 1, 250, 18, 256)])
def test_each_bf16_product_is_within_the_dot_product_bound(ta, tb, m, n, k):
    """(1): the kernel's bf16 GEMM call against the exact product of its float32 inputs."""
    agent = make_agent(config("td3"), 20, 3)
    g = torch.Generator().manual_seed(m * n + k)
    a = torch.randn(k, m, generator=g) if ta else torch.randn(m, k, generator=g)
    b = torch.randn(n, k, generator=g) if tb else torch.randn(k, n, generator=g)
    exact = (a.T if ta else a).to(D) @ (b.T if tb else b).to(D)
    scale = (a.T if ta else a).to(D).abs() @ (b.T if tb else b).to(D).abs()
    c = torch.zeros(m, n)
    args = (agent._native.net, 1, ta, tb, m, n, k)
    ha, hb = a.bfloat16(), b.bfloat16()  # held while the kernel reads them
    assert agent._native.lib.upd_gemm_loop(
        nu.ctypes.byref(args[0]), *args[1:], ha.data_ptr(), hb.data_ptr(), nu._ptr(c), 1) == 0
    err = (c.to(D) - exact).abs()
    assert (err <= gamma(k, U_BF16) * scale).all()
    assert (err > gamma(k, 0.0) * scale).any()  # it did round to bf16


def test_the_shadows_follow_the_parameters():
    """The bf16 copies of the four parameter vectors equal torch's rounding of them after
    every update, and after the parameters were written from outside (a checkpoint load)."""
    agent = make_agent(config("ira"), 20, 3)
    native = agent._native
    data = batches(3, 64, 20, 3)

    def check():
        for flat, shadow in zip(native._flats, native.shadows):
            assert torch.equal(shadow, flat.bfloat16())

    for b in data[:2]:
        agent.update(b)
        check()
    other = make_agent(config("ira"), 20, 3, seed=9)
    agent.load_state_dict(other.state_dict())  # in-place copies into the flats
    agent.update(data[2])  # must run on the loaded weights' shadows
    check()
    fresh = make_agent(config("ira"), 20, 3, seed=9)
    fresh.update(data[2])
    assert torch.equal(fresh.critic_flat, agent.critic_flat)


def test_bf16_updates_are_deterministic():
    """Same state, same batches: the same bits (what a bit-identical resume needs)."""
    runs = []
    for _ in range(2):
        agent = make_agent(config("ira"), 20, 18)
        for b in batches(4, 64, 20, 18):
            agent.update(b)
        runs.append([f.clone() for f in agent._native._flats])
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def test_bf16_is_refused_without_the_cpu_feature(tmp_path, monkeypatch):
    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f\n")
    monkeypatch.setenv("IRA_CPUINFO", str(fake))
    with pytest.raises(configlib.ConfigError,
                       match="amx_bf16 nor avx512_bf16.*precision=fp32.*bf16_emulate=True"):
        config("td3", bf16_emulate=False)
    config("td3", "fp32", bf16_emulate=False)  # fp32 is unaffected
    config("td3")  # agent.bf16_emulate=True lets it run
    fake.write_text("flags\t\t: fpu avx512f avx512_bf16\n")  # AVX512-BF16 without AMX is enough
    config("td3", bf16_emulate=False)


def test_emulated_bf16_is_mkls_bf16_path(tmp_path, monkeypatch):
    """agent.bf16_emulate=True on a CPU without bf16 instructions (simulated through
    $IRA_CPUINFO) runs MKL's bf16 GEMM: the same bits as amx=False on this CPU, and not
    fp32's."""
    data = batches(3, 64, 20, 3)
    mkl = make_agent(config("ira"), 20, 3)
    mkl._native = nu.NativeUpdate(mkl, "bf16", amx=False, emulate=True)
    fake = tmp_path / "cpuinfo"
    fake.write_text("flags\t\t: fpu sse2 avx2\n")
    monkeypatch.setenv("IRA_CPUINFO", str(fake))
    emulated = make_agent(config("ira"), 20, 3)
    assert emulated._native.net.amx == 0 and emulated._native.net.bf16 == 1
    fp32 = make_agent(config("ira", "fp32"), 20, 3)
    for agent in (mkl, emulated, fp32):
        for b in data:
            agent.update(b)
    for a, b, c in zip(mkl._native._flats, emulated._native._flats, fp32._native._flats):
        assert torch.equal(a, b)
        assert not torch.equal(a, c)


@pytest.mark.parametrize("text,parts", [
    ("policy+q1", ("policy", "q1")), ("", ()),
    ("critic_fwd + critic_bwd+policy+q1", ("critic_fwd", "critic_bwd", "policy", "q1"))])
def test_the_fp32_parts_switch_reaches_the_kernel(text, parts):
    """agent.bf16_fp32_parts: the kernel gets those parts' bits, and an agent built from
    the config updates bit for bit as one whose update was built with the parts directly."""
    agent = make_agent(config("ira", bf16_fp32_parts=text), 20, 3)
    assert agent._native.fp32_parts == parts
    assert agent._native.net.fp32_parts == sum(nu.PARTS[p] for p in parts)
    direct = make_agent(config("ira"), 20, 3)
    with_fp32_parts(direct, parts)
    for b in batches(2, 64, 20, 3):
        agent.update(b)
        direct.update(b)
    for a, b in zip(agent._native._flats, direct._native._flats):
        assert torch.equal(a, b)


def test_the_fp32_parts_switch_changes_the_update():
    """Keeping the critic step in fp32 gives different critic parameters from the default
    (the switch is not ignored), and closer to the fp32 update's."""
    data = batches(3, 64, 20, 3)
    runs = {}
    for name, precision, parts in (("default", "bf16", "policy+q1"),
                                   ("critic", "bf16", "policy+q1+critic_fwd+critic_bwd+target"),
                                   ("fp32", "fp32", "policy+q1")):
        agent = make_agent(config("td3", precision, policy_delay=1, bf16_fp32_parts=parts),
                           20, 3)
        for b in data:
            agent.update(b)
        runs[name] = agent.critic_flat.clone()
    far = (runs["default"] - runs["fp32"]).norm()
    near = (runs["critic"] - runs["fp32"]).norm()
    assert near < 0.5 * far


@pytest.mark.parametrize("text,precision,match", [
    ("policy+critic", "bf16", "one of target, rank"), ("q1+q1", "bf16", "once"),
    ("policy", "fp32", "applies to agent.precision=bf16 only")])
def test_a_wrong_fp32_parts_switch_is_refused(text, precision, match):
    with pytest.raises(configlib.ConfigError, match=match):
        config("td3", precision, bf16_fp32_parts=text)


def test_bf16_needs_the_native_backend():
    c = base.get_config("cheetah", "run", "td3")
    c.agent.backend, c.agent.precision = "torch", "bf16"
    with pytest.raises(configlib.ConfigError, match="agent.backend=native"):
        configlib.resolve(c)


def test_a_config_from_before_the_precision_field_resumes_as_fp32():
    old = config("td3", "fp32", bf16_emulate=False).to_dict()
    for key in ("precision", "bf16_fp32_parts", "bf16_emulate"):
        del old["agent"][key]
    filled = configlib.with_added_keys(old)
    assert filled["agent"]["precision"] == "fp32"
    assert filled["agent"]["bf16_fp32_parts"] == "+".join(nu.DEFAULT_FP32_PARTS)
    assert configlib.BF16_FP32_PARTS == base.get_config().agent.bf16_fp32_parts
    # agent.bf16_emulate may change on a resume (it changes no number, only the CPUs allowed)
    assert configlib.differing_keys(filled, config("td3", "bf16").to_dict()) == [
        "agent.precision"]
    assert configlib.differing_keys(
        filled, config("td3", "bf16", bf16_fp32_parts="policy").to_dict()) == [
        "agent.bf16_fp32_parts", "agent.precision"]


# ---------------------------------------------------------------- end to end
def _final(workdir):
    return torch.load(os.path.join(workdir, "checkpoint.pt"), weights_only=True)["agent"]


def _evals(workdir):
    with open(os.path.join(workdir, "evals.jsonl")) as f:
        return [(r["step"], r["eval/return"]) for r in map(json.loads, f)]


def test_a_bf16_run_resumes_bit_identically(tmp_path):
    args = ["--config=configs/cartpole_balance.py:ira", "--seed=2",
            "--config.agent.backend=native", "--config.agent.precision=bf16",
            "--config.agent.bf16_emulate=True", "--config.logging.rerun.enabled=False",
            *flag_overrides(num_steps=300)]
    ref, killed = str(tmp_path / "ref"), str(tmp_path / "killed")
    done = run_binary([*args, f"--workdir={ref}"])
    assert done.returncode == 0, done.stderr[-2000:]
    with open(os.path.join(ref, "config.json")) as f:
        assert json.load(f)["agent"]["precision"] == "bf16"
    p = run_binary([*args, f"--workdir={killed}"], env={"IRA_FAULT": "update:150"})
    assert p.returncode == -signal.SIGKILL  # after the checkpoint at step 200
    p = run_binary([*args, f"--workdir={killed}"])
    assert p.returncode == 0 and "resuming" in p.stderr, p.stderr[-2000:]
    a, b = _final(ref), _final(killed)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(a[name], b[name]), name
    assert _evals(ref) == _evals(killed)


def test_bf16_is_refused_at_start_up_on_a_cpu_without_it(tmp_path):
    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2\n")
    workdir = tmp_path / "run"
    p = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                    "--config.agent.backend=native", "--config.agent.precision=bf16",
                    *flag_overrides()], env={"IRA_CPUINFO": str(fake)})
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert "amx_bf16 nor avx512_bf16" in lines[0] and "--config.agent.precision=fp32" in lines[0]
    assert not workdir.exists()  # refused before anything was written
    p = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                    "--config.agent.backend=native", "--config.agent.precision=bf16",
                    "--config.agent.bf16_emulate=True",
                    "--config.agent.bf16_fp32_parts=policy+q1+critc_fwd", *flag_overrides()])
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert "agent.bf16_fp32_parts='policy+q1+critc_fwd'" in lines[0], p.stderr
    assert "one of target, rank, critic_fwd" in lines[0], p.stderr
    assert not workdir.exists()


@pytest.mark.parametrize("gag_scale", ["q", "grad"])
def test_the_scale_free_gag_weights_agree_between_precisions(gag_scale):
    """ira.gag_scale's Q-term weight (computed in float32 after the products) and the
    actor gradient it shapes: bf16 against fp32 from the same state and batches."""
    from .test_native_update import batches, config, make_agent
    ira = {"gag_scale": gag_scale}
    fp32 = make_agent(config(algorithm="ira", ira=ira))
    bf16 = make_agent(config(algorithm="ira", ira=ira, precision="bf16", bf16_emulate=True))
    for b in batches(2, 64, seed=7):
        want, got = fp32.update(b, want_metrics=True), bf16.update(b, want_metrics=True)
    weight = want["ira/q_weight"].item()
    assert weight != pytest.approx(1.0)  # the scaling is on
    assert got["ira/q_weight"].item() == pytest.approx(weight, rel=2e-2)
    assert got["ira/gag_weight"].item() == want["ira/gag_weight"].item() == pytest.approx(
        want["train/mu"].item())
    g32, g16 = fp32._native.actor_grad, bf16._native.actor_grad
    assert torch.nn.functional.cosine_similarity(g32, g16, dim=0) > 0.99
    # the Q term's weight shows in the actor loss
    assert got["train/actor_loss"].item() == pytest.approx(
        want["train/actor_loss"].item(), rel=2e-2, abs=1e-3)


def test_peers_term_agrees_between_precisions():
    """PEER's critic term (the kernel's RDE slot against phi'(s', a')) in bf16 against fp32,
    from the same state and batches, at a weight where it dominates the critic gradient."""
    from .test_native_update import ACT, OBS, batches

    def peer(precision, beta):
        c = base.get_config("cheetah", "run", "peer")
        c.agent.hidden, c.agent.batch_size, c.agent.backend = (64, 64), 64, "native"
        c.agent.precision, c.num_steps, c.start_steps, c.peer.beta = precision, 1000, 10, beta
        c.agent.bf16_emulate = True
        return Agent(configlib.resolve(c), OBS, ACT, seed=3)

    fp32, bf16, plain = peer("fp32", 0.5), peer("bf16", 0.5), peer("fp32", 0.0)
    b = batches(1, 64, seed=8)[0]
    want, got = fp32.update(b, want_metrics=True), bf16.update(b, want_metrics=True)
    plain.update(b)
    assert got["train/peer_loss"].item() == pytest.approx(want["train/peer_loss"].item(),
                                                          rel=2e-2)
    cos = torch.nn.functional.cosine_similarity
    g32, g16 = fp32._native.critic_grad, bf16._native.critic_grad
    assert cos(g32, g16, dim=0) > 0.999
    assert cos(g32, plain._native.critic_grad, dim=0) < 0.99  # the term is what they share
