"""The fused learner against a plain, per-network TD3 / DDPG written the textbook way."""

import copy

import pytest
import torch
from torch import nn

from configs import base
from ira import configlib
from ira.agent import Agent
from ira.buffers import Batch

OBS, ACT, B = 5, 3, 16


def tiny_config(algorithm):
    c = base.get_config("cheetah", "run", algorithm)
    c.agent.backend, c.agent.precision = "torch", "fp32"  # the PyTorch update (default: auto)
    c.agent.hidden = (8, 8)
    c.agent.batch_size = B
    c.num_steps = 1000
    c.start_steps = 10
    c.ira.mu_start, c.ira.mu_end = configlib.PAPER_MU  # GAG on (IRA's default)
    return configlib.resolve(c)


def mlp(sizes, out_act=None):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act:
        layers.append(out_act)
    return nn.Sequential(*layers)


def reference_from(agent):
    """Separate nn.Linear networks holding copies of the agent's initial weights."""
    actor = mlp([OBS, 8, 8, ACT], nn.Tanh())
    for lin, ours in zip([m for m in actor if isinstance(m, nn.Linear)], agent.actor.layers):
        lin.weight.data.copy_(ours.weight.data)
        lin.bias.data.copy_(ours.bias.data)
    critics = []
    for e in range(agent.critic.num_members):
        net = mlp([OBS + ACT, 8, 8, 1])
        for lin, w, b in zip([m for m in net if isinstance(m, nn.Linear)], agent.critic.weights,
                             agent.critic.biases):
            lin.weight.data.copy_(w.data[e].T)
            lin.bias.data.copy_(b.data[e, 0])
        critics.append(net)
    return actor, critics


def batch(g):
    return Batch(obs=torch.randn(B, OBS, generator=g),
                 action=torch.rand(B, ACT, generator=g) * 2 - 1,
                 reward=torch.randn(B, generator=g),
                 discount=(torch.rand(B, generator=g) > 0.2).float(),
                 next_obs=torch.randn(B, OBS, generator=g))


@pytest.mark.parametrize("algorithm", ["td3", "ddpg"])
def test_agent_matches_textbook_update(algorithm):
    cfg = tiny_config(algorithm)
    agent = Agent(cfg, OBS, ACT, seed=0)
    actor, critics = reference_from(agent)
    actor_t, critics_t = copy.deepcopy(actor), copy.deepcopy(critics)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    c_opt = torch.optim.Adam([p for c in critics for p in c.parameters()], lr=3e-4)
    gen = torch.Generator().manual_seed(0)
    noise_std = 0.2 if algorithm == "td3" else 0.0
    delay = 2 if algorithm == "td3" else 1
    assert agent.policy_delay == delay
    assert agent.critic.num_members == (2 if algorithm == "td3" else 1)
    for it in range(6):
        b = batch(gen)
        noise_gen = torch.Generator().set_state(agent.generator.get_state())
        agent.update(b)
        with torch.no_grad():
            eps = (torch.randn(B, ACT, generator=noise_gen) * noise_std).clamp(-0.5, 0.5)
            a2 = (actor_t(b.next_obs) + eps).clamp(-1, 1)
            x2 = torch.cat([b.next_obs, a2], 1)
            q_next = torch.min(torch.stack([c(x2).squeeze(-1) for c in critics_t]), 0).values
            y = b.reward + 0.99 * b.discount * q_next
        x = torch.cat([b.obs, b.action], 1)
        loss = sum(nn.functional.mse_loss(c(x).squeeze(-1), y) for c in critics)
        c_opt.zero_grad()
        loss.backward()
        c_opt.step()
        if (it + 1) % delay == 0:
            a_loss = -critics[0](torch.cat([b.obs, actor(b.obs)], 1)).mean()
            a_opt.zero_grad()
            a_loss.backward()
            a_opt.step()
            with torch.no_grad():
                for net, tgt in [(actor, actor_t)] + list(zip(critics, critics_t)):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.mul_(1 - 0.005).add_(0.005 * p)
    for lin, ours in zip([m for m in actor if isinstance(m, nn.Linear)], agent.actor.layers):
        assert torch.allclose(lin.weight, ours.weight, atol=1e-5)
    for e, net in enumerate(critics):
        for lin, w in zip([m for m in net if isinstance(m, nn.Linear)], agent.critic.weights):
            assert torch.allclose(lin.weight.T, w[e], atol=1e-5)
    for e, net in enumerate(critics_t):
        for lin, w in zip([m for m in net if isinstance(m, nn.Linear)],
                          agent.critic_target.weights):
            assert torch.allclose(lin.weight.T, w[e], atol=1e-5)


def test_agent_state_round_trip_continues_identically():
    cfg = tiny_config("td3")
    a1, a2 = Agent(cfg, OBS, ACT, seed=0), Agent(cfg, OBS, ACT, seed=5)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        a1.update(batch(g))
    a2.load_state_dict(a1.state_dict())
    b = batch(g)
    a1.update(b)
    a2.update(b)
    assert torch.equal(a1.actor_flat, a2.actor_flat) and torch.equal(a1.critic_flat, a2.critic_flat)


def test_metrics_only_when_asked_and_finite():
    agent = Agent(tiny_config("td3"), OBS, ACT, seed=0)
    g = torch.Generator().manual_seed(1)
    assert agent.update(batch(g)) is None
    m = agent.update(batch(g), want_metrics=True)
    assert {"train/critic_loss", "train/q1", "train/q2", "train/actor_loss"} <= set(m)
    assert all(torch.isfinite(v) for v in m.values())
    assert 0.0 < m["train/q1_active_units"].item() <= 1.0
    assert m["train/q1_silent_states"].item() == 0.0


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_a_silent_critic_layer_is_reported(backend):
    """Q1's last hidden layer switched off at every state (a bias far below the inputs'
    reach): the metrics say so, and dQ1/da is 0 there, as the metric's docstring claims."""
    c = base.get_config("cheetah", "run", "td3")
    c.agent.hidden, c.agent.batch_size, c.agent.backend = (8, 8), B, backend
    c.num_steps, c.start_steps = 1000, 10
    agent = Agent(configlib.resolve(c), OBS, ACT, seed=0)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        agent.critic.biases[-2][0].fill_(-1e6)  # member 0 = Q1, its last hidden layer
    b = batch(g)
    m = agent.update(b, want_metrics=True)
    assert m["train/q1_active_units"].item() == 0.0
    assert m["train/q1_silent_states"].item() == 1.0
    assert not agent._dq_da(b.obs, agent.actor(b.obs)).any()
