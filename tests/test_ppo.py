"""PPO: GAE and the losses against direct implementations of the formulas, the normalisers,
and one update against a CleanRL-style reference (torch.optim.Adam, clip_grad_norm_)."""

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal

from configs import base
from ira import configlib, losses
from ira.ppo import PPOAgent, RunningMeanStd

T = torch.tensor


# ------------------------------------------------------------------ GAE
def direct_gae(r, d, last, v, nv, gamma, lam):
    """A_t = sum_l (gamma lam)^l delta_{t+l}, the sum running to the end of t's episode (or of
    the rollout), delta_t = r_t + gamma d_t V(s_{t+1}) - V(s_t): Eq. 11-12 as written."""
    n = len(r)
    delta = [r[t] + gamma * d[t] * nv[t] - v[t] for t in range(n)]
    out = []
    for t in range(n):
        total, k = 0.0, t
        while True:
            total += (gamma * lam) ** (k - t) * delta[k]
            if last[k] or k == n - 1:
                break
            k += 1
        out.append(total)
    return out


def rollout(n=12, seed=0):
    g = np.random.default_rng(seed)
    r, v, nv = g.normal(size=n), g.normal(size=n), g.normal(size=n)
    d, last = np.ones(n), np.zeros(n)
    last[4] = 1.0  # a time limit: discount 1, V(s_5') bootstrapped, the sum stops
    d[8] = last[8] = 1.0
    d[8] = 0.0  # a termination: discount 0, nothing bootstrapped
    for t in range(n - 1):  # inside an episode V(s_{t+1}) is the next row's V
        if not last[t]:
            nv[t] = v[t + 1]
    return r, d, last, v, nv  # the rollout ends mid-episode at t = 11


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_the_direct_sum(lam):
    r, d, last, v, nv = rollout()
    adv, ret = losses.gae(*(T(x, dtype=torch.float32) for x in (r, d, last, v, nv)), 0.99, lam)
    r32, v32, nv32 = (T(x, dtype=torch.float32).tolist() for x in (r, v, nv))
    want = direct_gae(r32, d, last, v32, nv32, 0.99, lam)
    assert np.allclose(adv.numpy(), want, atol=1e-6)
    assert torch.allclose(ret, adv + T(v, dtype=torch.float32))


def test_gae_truncation_bootstraps_and_termination_does_not():
    r, d, last, v, nv = rollout()
    adv, ret = losses.gae(*(T(x, dtype=torch.float64) for x in (r, d, last, v, nv)), 0.9, 1.0)
    # lambda = 1: the value target is the discounted reward sum to the episode's end, plus
    # gamma^k V(final obs) after a time limit (t = 4) or after the rollout's end (t = 11),
    # and nothing after the termination (t = 8).
    g = 0.9
    assert ret[4].item() == pytest.approx(r[4] + g * nv[4], rel=1e-6)
    assert ret[3].item() == pytest.approx(r[3] + g * r[4] + g ** 2 * nv[4], rel=1e-6)
    assert ret[8].item() == pytest.approx(r[8], rel=1e-6)
    assert ret[7].item() == pytest.approx(r[7] + g * r[8], rel=1e-6)
    assert ret[11].item() == pytest.approx(r[11] + g * nv[11], rel=1e-6)
    assert ret[9].item() == pytest.approx(r[9] + g * r[10] + g ** 2 * r[11] + g ** 3 * nv[11],
                                          rel=1e-6)
    assert adv[8].item() == pytest.approx(r[8] - v[8], rel=1e-6)


# ------------------------------------------------------------------ losses
def test_clipped_objective_by_hand():
    ratio = T([1.5, 0.5, 1.1])
    old = T([0.3, -0.2, 0.1])
    log_prob = (old + ratio.log()).requires_grad_()
    adv = T([1.0, 1.0, -1.0])
    loss, log_ratio = losses.ppo_clip_loss(log_prob, old, adv, clip=0.2)
    # min(r A, clip(r) A): min(1.5, 1.2) = 1.2; min(0.5, 0.8) = 0.5; min(-1.1, -1.1) = -1.1
    assert loss.item() == pytest.approx(-(1.2 + 0.5 - 1.1) / 3, rel=1e-6)
    assert torch.allclose(log_ratio.exp(), ratio)
    loss.backward()
    # d/dlogp of -r A / 3 where the unclipped term is the min; 0 where the clip binds
    assert torch.allclose(log_prob.grad, T([0.0, -0.5 / 3, 1.1 / 3]), atol=1e-6)


def test_value_loss_with_and_without_the_clip():
    value, old, ret = T([2.0, 0.0]), T([1.0, 0.1]), T([3.0, -1.0])
    # unclipped: 0.5 * mean(1, 1) = 0.5
    assert losses.ppo_value_loss(value, old, ret, None).item() == pytest.approx(0.5)
    # clipped values: 1 + 0.2 = 1.2 -> (1.8)^2 = 3.24 > 1; 0.1 - 0.1 = 0 -> 1 = 1
    assert losses.ppo_value_loss(value, old, ret, 0.2).item() == pytest.approx(
        0.5 * (3.24 + 1) / 2)


def test_gaussian_log_prob_and_entropy_match_torch_distributions():
    x, mean, log_std = T([[0.3, -2.0]]), T([[0.0, -1.0]]), T([0.2, -0.7])
    d = Normal(mean, log_std.exp())
    assert losses.gaussian_log_prob(x, mean, log_std).item() == pytest.approx(
        d.log_prob(x).sum().item(), rel=1e-6)
    assert losses.gaussian_entropy(log_std).item() == pytest.approx(d.entropy().sum().item(),
                                                                    rel=1e-6)


# ------------------------------------------------------------------ normalisers
def test_running_mean_std_equals_the_pooled_statistics():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=(50, 3))
    rms = RunningMeanStd((3,), epsilon=1e-4)
    for row in x:  # one at a time, as the agent sees observations
        rms.update(row[None])
    n, eps = len(x), 1e-4  # the prior: mean 0, variance 1, weight eps
    mean = x.sum(0) / (n + eps)
    var = (eps * 1.0 + n * x.var(0) + eps * n / (n + eps) * x.mean(0) ** 2) / (n + eps)
    assert np.allclose(rms.mean, mean) and np.allclose(rms.var, var)
    again = RunningMeanStd((3,))
    again.load_state_dict(rms.state_dict())
    assert np.array_equal(again.mean, rms.mean) and again.count == rms.count


def test_one_sample_update_is_the_general_merge_bit_for_bit():
    rms = RunningMeanStd((3,))
    rms.update(np.array([[1.0, -2.0, 0.5]]))
    row = np.array([[0.3, 7.0, -1.25]])  # the general formula with x.mean / x.var of one row
    total = rms.count + 1
    delta = row.mean(axis=0) - rms.mean
    m2 = rms.var * rms.count + row.var(axis=0) * 1 + delta ** 2 * rms.count * 1 / total
    want_mean, want_var = rms.mean + delta * 1 / total, m2 / total
    rms.update(row)
    assert np.array_equal(rms.mean, want_mean) and np.array_equal(rms.var, want_var)


def tiny_config(**ppo):
    c = base.get_config("cheetah", "run", "ppo")
    c.ppo.hidden = (8, 8)
    c.num_steps = 1000
    for k, v in ppo.items():
        c.ppo[k] = v
    return configlib.resolve(c)


@dataclasses.dataclass
class Step:
    obs: np.ndarray
    reward: float
    discount: float
    last: bool


def test_reward_scaling_divides_by_the_discounted_returns_std_and_restarts_each_episode():
    agent = PPOAgent(tiny_config(), 3, 2, seed=0)
    rewards, lasts = [1.0, 2.0, 0.5, 3.0], [False, True, False, False]
    rms, ret, want = RunningMeanStd(()), 0.0, []
    for r, last in zip(rewards, lasts):
        ret = ret * 0.99 + r
        rms.update(np.array([ret]))
        want.append(min(r / math.sqrt(rms.var + 1e-8), 10.0))  # the first one is clipped
        ret = 0.0 if last else ret
    got = [agent.scale_reward(r, last) for r, last in zip(rewards, lasts)]
    assert np.allclose(got, want) and got[0] == 10.0
    assert agent.discounted_return == pytest.approx(0.5 * 0.99 + 3.0)


def test_observations_are_normalised_and_clipped_and_evaluation_does_not_update():
    agent = PPOAgent(tiny_config(obs_clip=1.5), 3, 2, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        agent.normalize(rng.normal(5.0, 1.0, size=3), update=True)
    count = agent.obs_rms.count
    z = agent.normalize(np.array([5.0, 100.0, -100.0]), update=False)
    assert agent.obs_rms.count == count  # evaluation leaves the statistics alone
    assert z[1] == pytest.approx(1.5) and z[2] == pytest.approx(-1.5) and abs(z[0]) < 1.0


# ------------------------------------------------------------------ the update
def fill(agent, n, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=agent.obs_dim).astype(np.float32)
    for t in range(n):
        action = agent.explore(obs, rng)
        obs = rng.normal(size=agent.obs_dim).astype(np.float32)
        agent.store(action, Step(obs, float(rng.normal()), 1.0, t % 5 == 4))


def reference_update(agent, cfg, perm_gen):
    """One PPO update the way CleanRL writes it, on a copy of the agent's network."""
    net = copy.deepcopy(agent.net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.ppo.lr, eps=cfg.ppo.adam_eps)
    ro = agent.rollout
    t = ro.size
    obs, act = ro.obs[:t], ro.action[:t]
    with torch.no_grad():
        value = net.value(obs).squeeze(-1)
        next_value = net.value(ro.next_obs[:t]).squeeze(-1)
        old_logp = Normal(net.mean(obs), net.log_std.exp()).log_prob(act).sum(-1)
    adv = T(direct_gae(ro.reward[:t].tolist(), ro.discount[:t].tolist(), ro.last[:t].tolist(),
                       value.tolist(), next_value.tolist(), cfg.agent.discount,
                       cfg.ppo.gae_lambda), dtype=torch.float32)
    ret = adv + value
    size = t // cfg.ppo.minibatches
    for _ in range(cfg.ppo.epochs):
        order = torch.randperm(t, generator=perm_gen)
        for start in range(0, t, size):
            i = order[start:start + size]
            dist = Normal(net.mean(obs[i]), net.log_std.exp())
            ratio = (dist.log_prob(act[i]).sum(-1) - old_logp[i]).exp()
            a = (adv[i] - adv[i].mean()) / (adv[i].std() + 1e-8)
            pg = torch.max(-a * ratio, -a * ratio.clamp(0.8, 1.2)).mean()
            v = net.value(obs[i]).squeeze(-1)
            vc = value[i] + (v - value[i]).clamp(-0.2, 0.2)
            vl = 0.5 * torch.max((v - ret[i]) ** 2, (vc - ret[i]) ** 2).mean()
            loss = pg - cfg.ppo.entropy_coef * dist.entropy().sum(-1).mean() \
                + cfg.ppo.value_coef * vl
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.ppo.max_grad_norm)
            opt.step()
    return net


def test_one_update_matches_a_cleanrl_style_reference():
    # a large learning rate, so that both clips and the gradient-norm clip bind
    cfg = tiny_config(rollout_steps=16, minibatches=4, epochs=3, entropy_coef=0.01, lr=0.05)
    agent = PPOAgent(cfg, 4, 2, seed=0)
    fill(agent, 16)
    perm = torch.Generator().set_state(agent.generator.get_state())
    ref = reference_update(agent, cfg, perm)
    m = agent.update()
    assert agent.num_updates == 12 and agent.rollout.size == 0 and agent.iterations == 1
    for (name, ours), theirs in zip(agent.net.named_parameters(), ref.parameters()):
        assert torch.allclose(ours, theirs, atol=1e-6), name
    assert not torch.equal(agent.flat, PPOAgent(cfg, 4, 2, seed=0).flat)  # it learnt
    assert {"train/policy_loss", "train/value_loss", "train/clip_fraction", "train/approx_kl",
            "train/explained_variance", "train/entropy"} <= set(m)
    assert agent.opt.lr == pytest.approx(cfg.ppo.lr)  # first rollout: full learning rate
    fill(agent, 16, seed=1)
    agent.update()
    assert agent.opt.lr == pytest.approx(cfg.ppo.lr * (1 - 16 / 1000))


def test_early_stop_on_target_kl():
    cfg = tiny_config(rollout_steps=16, minibatches=4, epochs=5, target_kl=1e-9)
    agent = PPOAgent(cfg, 4, 2, seed=0)
    fill(agent, 16)
    m = agent.update()
    assert agent.num_updates == 4 and m["train/epochs"].item() == 1.0  # stopped after one


def test_value_reads_in_reward_units_and_evaluation_is_the_clipped_mean():
    cfg = tiny_config(rollout_steps=16, minibatches=4)
    agent = PPOAgent(cfg, 4, 2, seed=0)
    fill(agent, 10)
    obs = torch.randn(3, 4)
    v = agent.q_values(obs, torch.zeros(3, 2))
    n = torch.from_numpy(agent.normalize(obs.numpy(), update=False))
    assert v.shape == (1, 3)
    assert torch.allclose(v, agent.net.value(n).T * agent.return_scale())
    a = agent.act(np.full(4, 3.0, np.float32))
    assert np.all(np.abs(a) <= 1.0)
