"""IRA's update (and NNTD3's, PEER's, IRA(CL)'s) against a plain re-implementation.

The reference below follows the paper's equations literally with separate nn.Linear
critics; it shares nothing with the agent but the initial weights and the noise draws.
"""

import copy
import dataclasses

import pytest
import torch
from torch import nn

from ira import configlib
from ira.agent import Agent
from ira.buffers import ActionBuffer, Batch

from .helpers import tiny_config
from .test_agent import reference_from

OBS, ACT, B, H = 5, 3, 16, 8


@dataclasses.dataclass
class Result:
    distances: torch.Tensor
    slots: torch.Tensor


class BruteIndex:
    """Exact L-inf k-NN by brute force, ties broken by slot (the engine's documented rule)."""

    def __init__(self, buffer):
        self.buffer = buffer

    def search(self, queries, k):
        data = self.buffer.actions
        d = (queries[:, None, :] - data[None]).abs().amax(-1)  # [B, n]
        order = torch.sort(d, dim=1, stable=True).indices[:, :k]
        return Result(torch.gather(d, 1, order), order)

    def gather(self, slots):
        return self.buffer.data[slots]


def make(algorithm, **overrides):
    cfg = configlib.resolve(tiny_config(algorithm, **{"agent.hidden": (H, H),
                                                      "agent.batch_size": B, **overrides}))
    buf = ActionBuffer(cfg.ira.buffer_size, ACT)
    g = torch.Generator().manual_seed(3)
    buf.add(torch.rand(200, ACT, generator=g) * 2 - 1)
    agent = Agent(cfg, OBS, ACT, seed=0, action_buffer=buf, index=BruteIndex(buf))
    return cfg, agent, buf


def features(net, x):
    """Penultimate ReLU output and Q of an nn.Sequential critic."""
    h = net[:-1](x)
    return h, net[-1](h).squeeze(-1)


def batch(g):
    return Batch(obs=torch.randn(B, OBS, generator=g),
                 action=torch.rand(B, ACT, generator=g) * 2 - 1,
                 reward=torch.randn(B, generator=g), discount=torch.ones(B),
                 next_obs=torch.randn(B, OBS, generator=g))


def reference_step(cfg, nets, opts, b, noise, buf, it):
    actor, critics, actor_t, critics_t = nets
    a_opt_, c_opt_ = opts
    alg = configlib.spec_of(cfg)
    k = cfg.ira.k if alg.anchor == "best_of_k" else 1
    pi = actor(b.obs)
    with torch.no_grad():  # Eq. 5-6: k nearest explored actions under L-inf
        d = (pi[:, None, :] - buf.actions[None]).abs().amax(-1)
        idx = torch.sort(d, dim=1, stable=True).indices[:, :k]
        nb = buf.actions[idx]  # [B, k, A]
        x = torch.cat([b.obs[:, None].expand(B, k, OBS), nb], -1)
        feats = [features(c, x) for c in critics_t]
        qmin = torch.min(torch.stack([q for _, q in feats]), 0).values  # Eq. 7
        order = torch.sort(qmin, dim=1, descending=True, stable=True).indices
        rows = torch.arange(B)
        a_opt = nb[rows, order[:, 0]]
        phi_sub = [f[rows, order[:, 1]] for f, _ in feats] if k > 1 else None
        eps = (noise * cfg.agent.target_noise).clamp(-0.5, 0.5)
        a2 = (actor_t(b.next_obs) + eps).clamp(-1, 1)
        x2 = torch.cat([b.next_obs, a2], 1)
        y = b.reward + 0.99 * b.discount * torch.min(
            torch.stack([c(x2).squeeze(-1) for c in critics_t]), 0).values
    xa = torch.cat([b.obs, b.action], 1)
    loss = sum(nn.functional.mse_loss(c(xa).squeeze(-1), y) for c in critics)
    if k > 1 and cfg.ira.representation == "rde":  # Eq. 9 at (s, pi(s))
        xp = torch.cat([b.obs, pi.detach()], 1)
        loss = loss + cfg.ira.alpha * sum(
            (features(c, xp)[0] * ps).sum(-1).mean() for c, ps in zip(critics, phi_sub))
    c_opt_.zero_grad()
    loss.backward()
    c_opt_.step()
    if (it + 1) % cfg.agent.policy_delay == 0:
        stage = min(it * 10 // cfg.ira.mu_decay_steps, 9)
        mu = 1.0 - 0.1 * stage
        q1 = critics[0](torch.cat([b.obs, pi], 1)).squeeze(-1)
        scale = cfg.ira.gag_scale
        q_term = -q1.mean() / (q1.detach().abs().mean() if scale == "q" else 1.0)
        if scale == "grad":  # the Q term over the mean norm of dQ1/da
            a = pi.detach().requires_grad_(True)
            dq = torch.autograd.grad(critics[0](torch.cat([b.obs, a], 1)).sum(), a)[0]
            q_term = -q1.mean() / dq.norm(dim=1).mean()
        a_loss = q_term + mu * (pi - a_opt).pow(2).sum(-1).mean()  # Eq. 12
        a_opt_.zero_grad()
        a_loss.backward()
        a_opt_.step()
        with torch.no_grad():
            for net, tgt in [(actor, actor_t)] + list(zip(critics, critics_t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.lerp_(p, 0.005)


def test_ira_nogag_updates_its_actor_without_gag():
    """IRA without GAG (configlib.NOGAG_MU): mu = 0, so the actor's loss is the Q term alone,
    while the neighbours are still retrieved for RDE."""
    cfg, agent, _ = make("ira_nogag", **{"ira.mu_start": None, "ira.mu_end": None})
    assert (cfg.ira.mu_start, cfg.ira.mu_end) == (0.0, 0.0)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        m = agent.update(batch(g), want_metrics=True)
        assert m["train/mu"].item() == 0.0 and m["train/gag_loss"].item() == 0.0
        assert m["train/rde_loss"].item() != 0.0 and "ira/distance_mean" in m


@pytest.mark.parametrize("algorithm,overrides", [
    ("ira", {}), ("ira", {"ira.representation": "none"}), ("nntd3", {}),
    ("ira_ddpg", {}), ("ira", {"ira.mu_decay_steps": 20}),
    ("ira", {"ira.gag_scale": "q"}), ("ira", {"ira.gag_scale": "grad"}),
])
def test_ira_update_matches_reference(algorithm, overrides):
    cfg, agent, buf = make(algorithm, **overrides)
    actor, critics = reference_from(agent)
    nets = (actor, critics, copy.deepcopy(actor), copy.deepcopy(critics))
    opts = (torch.optim.Adam(actor.parameters(), lr=3e-4),
            torch.optim.Adam([p for c in critics for p in c.parameters()], lr=3e-4))
    g = torch.Generator().manual_seed(1)
    for it in range(6):
        b = batch(g)
        noise = torch.randn(B, ACT, generator=torch.Generator().set_state(
            agent.generator.get_state()))
        m = agent.update(b, want_metrics=True)
        reference_step(cfg, nets, opts, b, noise, buf, it)
        assert "train/mu" in m and "ira/distance_mean" in m
        assert ("ira/gag_grad_ratio" in m) == ("train/actor_loss" in m)  # the actor's steps
    for lin, ours in zip([m for m in actor if isinstance(m, nn.Linear)], agent.actor.layers):
        assert torch.allclose(lin.weight, ours.weight, atol=1e-5)
    for e, net in enumerate(critics):
        for lin, w in zip([m for m in net if isinstance(m, nn.Linear)], agent.critic.weights):
            assert torch.allclose(lin.weight.T, w[e], atol=1e-5)


def test_rde_changes_the_critic_and_warmup_makes_it_td3_with_d1():
    _, with_rde, _ = make("ira")
    _, without, _ = make("ira", **{"ira.representation": "none"})
    _, warm, _ = make("ira", **{"ira.warmup_updates": 100})
    cfg = configlib.resolve(tiny_config("td3", **{"agent.hidden": (H, H), "agent.batch_size": B,
                                                  "agent.policy_delay": 1}))
    td3 = Agent(cfg, OBS, ACT, seed=0)
    gens = [torch.Generator().manual_seed(1) for _ in range(4)]
    for _ in range(3):
        with_rde.update(batch(gens[0]))
        without.update(batch(gens[1]))
        m = warm.update(batch(gens[2]), want_metrics=True)
        td3.update(batch(gens[3]))
    assert not torch.equal(with_rde.critic_flat, without.critic_flat)
    assert "ira/distance_mean" not in m  # no retrieval during the warm-up
    assert torch.equal(warm.critic_flat, td3.critic_flat)
    assert torch.equal(warm.actor_flat, td3.actor_flat)


def test_infonce_and_peer_terms_are_reported_and_finite():
    _, cl, _ = make("ira", **{"ira.representation": "infonce"})
    g = torch.Generator().manual_seed(1)
    m = cl.update(batch(g), want_metrics=True)
    assert torch.isfinite(m["train/infonce_loss"]) and m["train/infonce_loss"] > 0
    cfg = configlib.resolve(tiny_config("peer", **{"agent.hidden": (H, H),
                                                   "agent.batch_size": B}))
    peer = Agent(cfg, OBS, ACT, seed=0)
    m = peer.update(batch(g), want_metrics=True)
    assert "train/peer_loss" in m and torch.isfinite(m["train/peer_loss"])


def test_minibatch_fill_puts_batch_actions_in_the_buffer():
    _, agent, buf = make("ira", **{"ira.buffer_fill": "minibatch"})
    g = torch.Generator().manual_seed(1)
    b = batch(g)
    before = buf.count
    agent.update(b)
    assert buf.count == before + B
    assert torch.equal(buf.data[buf.slots_since(before)], b.action)


def test_retrieved_a_opt_is_the_neighbour_with_the_best_target_q():
    _, agent, buf = make("ira")
    obs = torch.randn(4, OBS)
    pi = agent.actor(obs).detach()
    out = agent.retrieve(obs, pi)
    assert out["neighbours"].shape == (4, agent.k, ACT)
    assert torch.all(out["distances"][:, 1:] >= out["distances"][:, :-1])
    q = torch.stack([agent.critic_target(obs, out["neighbours"][:, j]).min(0).values
                     for j in range(agent.k)], 1)
    assert torch.allclose(q, out["target_q"], atol=1e-6)
    best = out["target_q"].argmax(1)
    assert torch.equal(out["a_opt"], out["neighbours"][torch.arange(4), best])


def test_the_log_says_once_when_retrieval_starts(tmp_path):
    """IRA's terms act once the explored-action buffer holds more than k actions: one log
    line at the first learning step (here 101: k = 4 is reached in the random phase), and
    none again after a resume."""
    from ira import configlib, sinks
    from ira.logger import Sink
    from ira.loop import Trainer

    from .helpers import tiny_config

    class Lines(Sink):
        def __init__(self):
            self.lines = []

        def text(self, clock, message):
            self.lines.append((clock.step, message))

    def run(num_steps):
        cfg = configlib.resolve(tiny_config("ira", num_steps=num_steps, **{
            "logging.rerun.enabled": False, "logging.mcap.enabled": False}))
        logger, hooks = sinks.build(cfg, str(tmp_path), seed=0)
        lines = Lines()
        logger.sinks.append(lines)
        trainer = Trainer(cfg, str(tmp_path), 0, "cpu", logger, hooks)
        from ira import checkpoint

        if checkpoint.exists(str(tmp_path)):
            trainer.load_checkpoint(checkpoint.load(str(tmp_path)))
        trainer.run()
        trainer.close()
        logger.close()
        return [(s, m) for s, m in lines.lines if m.startswith("retrieval starts")]

    assert run(150) == [(101, "retrieval starts at step 101: the action buffer holds 101 > "
                              "k = 4 actions")]
    assert run(200) == []  # resumed at 150
