"""SAC: its losses against hand-computed values, and the learner against a textbook SAC."""

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import Normal
from torch.distributions.transforms import TanhTransform

from configs import base
from ira import configlib, losses
from ira.buffers import Batch
from ira.sac import SACAgent

T = torch.tensor
OBS, ACT, B, H = 5, 2, 16, 8


def naive_tanh_log_prob(u, mean, std):
    """log N(u; mean, std) - log(1 - tanh(u)^2), one dimension, straight from the formula."""
    normal = -0.5 * ((u - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
    return normal - math.log(1.0 - math.tanh(u) ** 2)


def test_tanh_log_prob_matches_the_change_of_variables_by_hand():
    u, mean, std = T([[0.5, -1.2]]), T([[0.2, -1.0]]), T([[0.5, 0.8]])
    got = losses.tanh_gaussian_log_prob(u, mean, std.log())
    want = sum(naive_tanh_log_prob(*(float(x[0, i]) for x in (u, mean, std))) for i in range(2))
    assert got.item() == pytest.approx(want, rel=1e-5)
    # 0.5 / 0.2 / 0.5 alone by hand: -0.18 + 0.693147 - 0.918939 - log(1 - tanh(0.5)^2)
    one = losses.tanh_gaussian_log_prob(T([[0.5]]), T([[0.2]]), T([[math.log(0.5)]]))
    assert one.item() == pytest.approx(-0.405792 + 0.240229, abs=1e-5)


def test_tanh_log_prob_stays_finite_where_one_minus_tanh_squared_underflows():
    u = T([[20.0]])
    got = losses.tanh_gaussian_log_prob(u, T([[20.0]]), T([[0.0]]))
    # log(1 - tanh(u)^2) = log(4) - 2u + O(e^-2u): the float32 formula would give log(0)
    assert got.item() == pytest.approx(-0.5 * math.log(2 * math.pi) - (math.log(4) - 40.0),
                                       rel=1e-6)
    assert torch.isinf(torch.log(1 - torch.tanh(u) ** 2)).all()  # what it avoids


def test_sac_td_target_subtracts_the_entropy_term_and_masks_terminations():
    reward, discount = T([1.0, 2.0]), T([1.0, 0.0])
    next_q = T([[3.0, 5.0], [4.0, 1.0]])  # min over critics: [3, 1]
    y = losses.sac_td_target(reward, discount, next_q, T([0.5, -1.0]), alpha=0.2, gamma=0.99)
    assert torch.allclose(y, T([1 + 0.99 * (3 - 0.2 * 0.5), 2.0]))


def test_sac_actor_loss_uses_the_min_over_critics():
    q_pi = T([[1.0, 4.0], [2.0, 3.0]])  # min: [1, 3]
    loss = losses.sac_actor_loss(q_pi, T([0.5, -0.5]), alpha=0.1)
    assert loss.item() == pytest.approx(((0.05 - 1) + (-0.05 - 3)) / 2)


def test_temperature_loss_value_and_its_gradient_direction():
    log_alpha = T([math.log(0.5)], requires_grad=True)
    log_prob = T([-1.0, -3.0], requires_grad=True)  # entropy 2 > target 1: alpha must fall
    loss = losses.sac_temperature_loss(log_alpha, log_prob, target_entropy=-1.0)
    # -log(0.5) * mean([-1 - 1, -3 - 1]) = 0.693147 * -3
    assert loss.item() == pytest.approx(-3 * math.log(2.0), rel=1e-6)
    loss.backward()
    assert log_alpha.grad.item() == pytest.approx(3.0)  # descent lowers alpha
    assert log_prob.grad is None  # the log-probs are constants here
    low = losses.sac_temperature_loss(log_alpha, T([2.0, 2.0]), target_entropy=-1.0)
    assert torch.autograd.grad(low, log_alpha)[0].item() < 0  # entropy -2 < -1: alpha rises


# ------------------------------------------------------------------ the learner
def tiny_config(**sac):
    c = base.get_config("cheetah", "run", "sac")
    c.agent.backend = "torch"  # the PyTorch update (default: auto)
    c.agent.hidden = (H, H)
    c.agent.batch_size = B
    c.num_steps, c.start_steps = 1000, 10
    for k, v in sac.items():
        c.sac[k] = v
    return configlib.resolve(c)


def batch(g):
    return Batch(obs=torch.randn(B, OBS, generator=g),
                 action=torch.rand(B, ACT, generator=g) * 2 - 1,
                 reward=torch.randn(B, generator=g),
                 discount=(torch.rand(B, generator=g) > 0.2).float(),
                 next_obs=torch.randn(B, OBS, generator=g))


class TextbookSAC:
    """SAC written plainly: nn.Sequential networks, torch.optim.Adam, torch.distributions."""

    def __init__(self, agent, cfg):
        layers = [m for m in agent.actor.layers]
        self.actor = nn.Sequential(*[copy.deepcopy(m) for m in layers])
        self.critics = []
        for e in range(2):
            net = nn.Sequential(nn.Linear(OBS + ACT, H), nn.ReLU(), nn.Linear(H, H), nn.ReLU(),
                                nn.Linear(H, 1))
            lins = [m for m in net if isinstance(m, nn.Linear)]
            for lin, w, b in zip(lins, agent.critic.weights, agent.critic.biases):
                lin.weight.data.copy_(w.data[e].T)
                lin.bias.data.copy_(b.data[e, 0])
            self.critics.append(net)
        self.targets = copy.deepcopy(self.critics)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.agent.actor_lr)
        self.critic_opt = torch.optim.Adam([p for c in self.critics for p in c.parameters()],
                                           lr=cfg.agent.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.sac.temperature_lr)
        self.gamma, self.tau, self.target_entropy = cfg.agent.discount, cfg.agent.tau, -ACT

    def policy(self, obs, eps):
        h = obs
        for m in self.actor[:-1]:
            h = torch.relu(m(h))
        mean, log_std = self.actor[-1](h).chunk(2, dim=-1)
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * eps
        a = torch.tanh(u)
        logp = (Normal(mean, std).log_prob(u) - TanhTransform().log_abs_det_jacobian(u, a))
        return a, logp.sum(-1)

    def update(self, b, eps_next, eps_pi):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.policy(b.next_obs, eps_next)
            x2 = torch.cat([b.next_obs, a2], -1)
            q2 = torch.min(*[t(x2).squeeze(-1) for t in self.targets])
            y = b.reward + self.gamma * b.discount * (q2 - alpha * logp2)
        x = torch.cat([b.obs, b.action], -1)
        critic_loss = sum(((c(x).squeeze(-1) - y) ** 2).mean() for c in self.critics)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        a, logp = self.policy(b.obs, eps_pi)
        xa = torch.cat([b.obs, a], -1)
        q = torch.min(*[c(xa).squeeze(-1) for c in self.critics])
        actor_loss = (alpha * logp - q).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for c, t in zip(self.critics, self.targets):
                for p, tp in zip(c.parameters(), t.parameters()):
                    tp.mul_(1 - self.tau).add_(self.tau * p)


def test_sac_agent_matches_a_textbook_sac_over_several_updates():
    cfg = tiny_config()
    agent = SACAgent(cfg, OBS, ACT, seed=0)
    ref = TextbookSAC(agent, cfg)
    noise = torch.Generator().set_state(agent.generator.get_state())
    g = torch.Generator().manual_seed(5)
    for _ in range(4):
        b = batch(g)
        agent.update(b)
        ref.update(b, torch.randn(B, ACT, generator=noise), torch.randn(B, ACT, generator=noise))
    for ours, theirs in zip(agent.actor.layers, [m for m in ref.actor]):
        assert torch.allclose(ours.weight, theirs.weight, atol=1e-6)
        assert torch.allclose(ours.bias, theirs.bias, atol=1e-6)
    for e in range(2):
        lins = [m for m in ref.critics[e] if isinstance(m, nn.Linear)]
        tlins = [m for m in ref.targets[e] if isinstance(m, nn.Linear)]
        for i, (lin, tlin) in enumerate(zip(lins, tlins)):
            assert torch.allclose(agent.critic.weights[i][e].T, lin.weight, atol=1e-6)
            assert torch.allclose(agent.critic_target.weights[i][e].T, tlin.weight, atol=1e-6)
    assert agent.log_alpha.item() == pytest.approx(ref.log_alpha.item(), abs=1e-7)
    assert agent.log_alpha.item() != 0.0  # the temperature moved


def test_metrics_only_when_asked_and_acting_is_bounded():
    cfg = tiny_config()
    agent = SACAgent(cfg, OBS, ACT, seed=1)
    g = torch.Generator().manual_seed(0)
    assert agent.update(batch(g)) is None
    m = agent.update(batch(g), want_metrics=True)
    assert {"train/critic_loss", "train/q1", "train/q2", "train/actor_loss", "train/alpha",
            "train/entropy", "train/temperature_loss"} <= set(m)
    obs = np.random.default_rng(0).normal(size=OBS).astype(np.float32)
    greedy = agent.act(obs)
    assert np.array_equal(greedy, agent.act(obs))  # deterministic: tanh(mean)
    assert np.allclose(greedy, agent.actor(torch.from_numpy(obs)[None])[0].detach().numpy())
    sampled = agent.act(obs, np.random.default_rng(1))
    assert sampled.shape == (ACT,) and np.all(np.abs(sampled) <= 1) and \
        not np.array_equal(sampled, greedy)


def test_target_entropy_override_and_state_round_trip():
    cfg = tiny_config(target_entropy=-0.5, init_temperature=0.1)
    agent = SACAgent(cfg, OBS, ACT, seed=2)
    assert agent.target_entropy == -0.5 and agent.alpha.item() == pytest.approx(0.1)
    g = torch.Generator().manual_seed(1)
    agent.update(batch(g))
    other = SACAgent(cfg, OBS, ACT, seed=3)
    other.load_state_dict(agent.state_dict())
    b = batch(g)
    a, o = agent.update(b, True), other.update(b, True)
    assert all(torch.equal(a[k], o[k]) for k in a)
    assert torch.equal(agent.actor_flat, other.actor_flat)
