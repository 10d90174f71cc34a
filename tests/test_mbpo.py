"""MBPO: the ensemble's loss and bounds by hand, fitting (early stopping, best weights,
elites), rollout branching and the schedule, the real/model mix, and config refusals."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Normal

from ira import configlib, losses
from ira.buffers import ReplayBuffer
from ira.mbpo import (
    EnsembleDynamics,
    GaussianEnsemble,
    MBPOAgent,
    model_buffer_capacity,
    rollout_length,
)

from .helpers import tiny_config
from .test_config import assert_refused

T = torch.tensor
OBS, ACT = 3, 2
SMALL = {"mbpo.ensemble_size": 4, "mbpo.num_elites": 2, "mbpo.model_hidden": (8, 8),
         "mbpo.model_weight_decay": (1e-3, 2e-3, 3e-3), "mbpo.model_batch_size": 16,
         "mbpo.rollout_batch_size": 40, "mbpo.model_train_freq": 50,
         "mbpo.epoch_length": 100, "mbpo.max_holdout": 30}


def small_config(**overrides):
    return configlib.resolve(tiny_config("mbpo", **{**SMALL, **overrides}))


def softplus(x):
    return math.log1p(math.exp(x))


# ------------------------------------------------------------------ the loss, by hand
def test_gaussian_nll_by_hand_and_against_torch_distributions():
    mean = T([[[1.0, 2.0]], [[0.0, -1.0]]])  # [E=2, B=1, D=2]
    log_var = T([[[0.0, math.log(4.0)]], [[math.log(0.5), 0.0]]])
    target = T([[0.0, 0.0]])  # shared by the members
    got = losses.gaussian_nll(mean, log_var, target)
    # member 0: (1^2 / 1 + 0 + 2^2 / 4 + log 4) / 2; member 1: (0 + log 0.5 + 1 / 1 + 0) / 2
    want = [(1.0 + 1.0 + math.log(4.0)) / 2, (math.log(0.5) + 1.0) / 2]
    assert got.tolist() == pytest.approx(want, rel=1e-6)
    # = 2 x the per-dimension NLL minus log(2 pi)
    nll = -Normal(mean, (0.5 * log_var).exp()).log_prob(target).mean(dim=(1, 2))
    assert got.tolist() == pytest.approx((2 * nll - math.log(2 * math.pi)).tolist(), rel=1e-6)
    assert losses.ensemble_mse(mean, target).tolist() == pytest.approx([2.5, 0.5])


def test_ensemble_output_and_training_loss_by_hand():
    """A 1-unit ensemble with hand-set weights: mean, bounded log-variance and the whole
    training loss (NLL summed over members + weight decay + bound term) by hand."""
    net = GaussianEnsemble(1, 1, num_members=2, hidden=(1,))
    with torch.no_grad():
        net.weights[0].copy_(T([[[1.0]], [[2.0]]]))  # h = silu(w0 x)
        net.biases[0].zero_()
        net.weights[1].copy_(T([[[3.0, 0.0]], [[-1.0, 1.0]]]))  # [mean, raw log-var]
        net.biases[1].copy_(T([[[0.5, 0.0]], [[0.0, -2.0]]]))
    x, y = T([[1.0]]), T([[2.0]])
    mean, log_var = net(x)
    h = [1.0 / (1.0 + math.exp(-1.0)), 2.0 / (1.0 + math.exp(-2.0))]  # silu(1), silu(2)
    want_mean = [3.0 * h[0] + 0.5, -h[1]]
    raw = [0.0, h[1] - 2.0]

    def bounded(r, lo=-10.0, hi=0.5):
        v = hi - softplus(hi - r)
        return lo + softplus(v - lo)

    want_lv = [bounded(r) for r in raw]
    assert mean[:, 0, 0].tolist() == pytest.approx(want_mean, rel=1e-6)
    assert log_var[:, 0, 0].tolist() == pytest.approx(want_lv, abs=1e-5)  # float32

    cfg = small_config(**{"mbpo.ensemble_size": 2, "mbpo.num_elites": 1,
                          "mbpo.model_hidden": (1,), "mbpo.model_weight_decay": (0.1, 0.2)})
    model = EnsembleDynamics(0, 1, cfg.mbpo, seed=0)  # in = 0 + 1, out = 1 + 0
    with torch.no_grad():
        for mine, theirs in zip([*model.net.weights, *model.net.biases],
                                [*net.weights, *net.biases]):
            mine.copy_(theirs)
    total, nll = model.loss(x.expand(2, 1, 1), y.expand(2, 1, 1))
    want_nll = [(y.item() - m) ** 2 * math.exp(-lv) + lv for m, lv in zip(want_mean, want_lv)]
    decay = 0.1 * (1.0 + 4.0) / 2 + 0.2 * (9.0 + 1.0 + 1.0) / 2  # sum d ||W||^2 / 2
    bound = 0.01 * (0.5 - (-10.0))  # coef (sum max - sum min), D = 1
    assert nll.tolist() == pytest.approx(want_nll, rel=1e-5)
    assert total.item() == pytest.approx(sum(want_nll) + decay + bound, rel=1e-5)


def test_log_variance_soft_bounds_hold_and_the_gradient_reaches_them():
    lo = T([-10.0, -3.0], requires_grad=True)
    hi = T([0.5, 2.0], requires_grad=True)
    raw = torch.linspace(-200, 200, 4001)[:, None].expand(-1, 2)
    lv = losses.soft_bounded_log_var(raw, lo, hi)
    slack = F.softplus(lo - hi).detach()  # the second softplus's possible overshoot of max
    assert (lv >= lo.detach()).all() and (lv <= hi.detach() + slack + 1e-6).all()
    assert (lv.diff(dim=0) >= 0).all()  # monotone in the raw output
    assert lv[0].tolist() == pytest.approx(lo.tolist(), abs=1e-5)  # raw -> -inf: min
    # raw -> +inf: max, lifted by softplus(min - max) (2.8e-5 for (-10, 0.5), 6.7e-3 here)
    assert lv[-1].tolist() == pytest.approx((hi + slack).tolist(), abs=1e-5)
    # Far above, the output follows max; far below, min: the gradient reaches both bounds.
    g_hi = torch.autograd.grad(lv[-1].sum(), hi, retain_graph=True)[0]
    g_lo = torch.autograd.grad(lv[0].sum(), lo, retain_graph=True)[0]
    # (above: lv = min + softplus(max - min), so d lv / d max = sigmoid(max - min))
    assert g_hi.tolist() == pytest.approx(torch.sigmoid(hi - lo).tolist(), abs=1e-6)
    assert g_lo.tolist() == pytest.approx([1.0, 1.0], abs=1e-6)
    # The bound term pulls them together: d/dmax = coef, d/dmin = -coef.
    pen = losses.log_var_bound_penalty(lo, hi, 0.01)
    assert pen.item() == pytest.approx(0.01 * (2.5 - (-13.0)))
    g_lo, g_hi = torch.autograd.grad(pen, (lo, hi))
    assert g_hi.tolist() == pytest.approx([0.01, 0.01]) and g_lo.tolist() == pytest.approx(
        [-0.01, -0.01])
    # A network whose outputs are pushed far out still predicts within the bounds.
    net = GaussianEnsemble(OBS + ACT, 1 + OBS, 3, (8,), torch.Generator().manual_seed(0))
    _, log_var = net(torch.randn(64, OBS + ACT) * 1e4)
    assert (log_var >= -10).all() and (log_var <= 0.5 + softplus(-10.5) + 1e-6).all()
    assert log_var.min() < -9 and log_var.max() > 0  # it did push both ways


def test_batched_ensemble_equals_each_member_alone():
    net = GaussianEnsemble(OBS + ACT, 1 + OBS, 3, (8, 8), torch.Generator().manual_seed(1))
    net.fit_normaliser(torch.randn(100, OBS + ACT) * 3 + 1)
    x = torch.randn(10, OBS + ACT)
    mean, log_var = net(x)
    per = torch.randn(3, 10, OBS + ACT)
    mean_per, _ = net(per)
    for e in range(3):
        m, lv = net.member(x, e)
        assert torch.allclose(mean[e], m, atol=1e-6) and torch.allclose(log_var[e], lv, atol=1e-6)
        assert torch.allclose(mean_per[e], net.member(per[e], e)[0], atol=1e-6)


def test_normaliser_uses_population_statistics_and_guards_constant_inputs():
    net = GaussianEnsemble(2, 1, 1, (4,))
    x = T([[1.0, 5.0], [3.0, 5.0]])
    net.fit_normaliser(x)
    assert net.input_mean.tolist() == [2.0, 5.0]
    assert net.input_std.tolist() == [1.0, 1.0]  # std of (1, 3) is 1; a constant column 1


# ------------------------------------------------------------------ fitting
def data(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, OBS + ACT, generator=g)
    y = torch.cat((x[:, :1] * 0.5, torch.sin(x[:, 1:1 + OBS])), dim=1)  # [r, ds]
    return x, y


def test_early_stopping_counts_epochs_without_improvement():
    cfg = small_config(**{"mbpo.model_lr": 1e-300})  # no member can improve after epoch 1
    model = EnsembleDynamics(OBS, ACT, cfg.mbpo, seed=0)
    m = model.fit(*data(200))
    # Epoch 1 improves on nothing (inf); then 5 + 1 epochs without: 7 in all.
    assert m["mbpo/model_epochs"] == cfg.mbpo.max_epochs_since_update + 2
    capped = EnsembleDynamics(OBS, ACT, small_config(**{"mbpo.model_max_epochs": 3}).mbpo, 0)
    assert capped.fit(*data(200))["mbpo/model_epochs"] == 3
    learns = EnsembleDynamics(OBS, ACT, cfg.mbpo, seed=0)
    learns.opt.lr = 1e-2
    before = learns.scores(*data(200, seed=1))[0]
    assert learns.fit(*data(200))["mbpo/model_epochs"] > 7
    assert (learns.scores(*data(200, seed=1))[0] < before).all()  # held-out error fell


def test_each_member_keeps_its_best_weights_and_elites_have_the_lowest_holdout_mse():
    cfg = small_config(**{"mbpo.model_max_epochs": 4})
    x, y = data(300)
    first = EnsembleDynamics(OBS, ACT, small_config(**{"mbpo.model_max_epochs": 1}).mbpo, 3)
    first.fit(x, y)
    model = EnsembleDynamics(OBS, ACT, cfg.mbpo, 3)
    # Sabotage member 2 after the first epoch's steps: each later step adds to its mean
    # outputs, so its held-out MSE only grows and its epoch-1 weights must come back.
    steps_per_epoch = math.ceil((300 - 30) / cfg.mbpo.model_batch_size)
    real_step, calls = model.opt.step, [0]

    def step(grad):
        real_step(grad)
        calls[0] += 1
        if calls[0] > steps_per_epoch:
            with torch.no_grad():
                model.net.biases[-1][2, 0, :1 + OBS] += 1.0

    model.opt.step = step
    m = model.fit(x, y)
    assert m["mbpo/model_epochs"] == 4
    for mine, ref in zip([*model.net.weights, *model.net.biases],
                         [*first.net.weights, *first.net.biases]):
        assert torch.equal(mine[2], ref[2])  # restored to its epoch-1 weights
    assert not torch.equal(model.net.weights[0][0], first.net.weights[0][0])  # others moved
    # Elites: the lowest held-out MSE after the restore, best first, on the same split.
    g = torch.Generator().manual_seed(4)  # EnsembleDynamics(seed=3) draws from seed + 1
    held = torch.randperm(300, generator=g)[:30]
    mse, _ = model.scores(x[held], y[held])
    assert model.elites.tolist() == torch.argsort(mse)[:2].tolist()
    assert [m["mbpo/elite_0"], m["mbpo/elite_1"]] == model.elites.tolist()
    assert m["mbpo/holdout_mse"] == pytest.approx(mse[model.elites].mean().item(), rel=1e-6)


# ------------------------------------------------------------------ rollouts
def test_rollout_length_schedule_by_hand():
    hopper = (20, 150, 1, 15)  # the authors' Hopper
    assert [rollout_length(e, hopper) for e in (0, 20, 21, 85, 149, 150, 1000)] == [
        1, 1, 1, int(1 + 65 / 130 * 14), int(1 + 129 / 130 * 14), 15, 15]
    assert {rollout_length(e, (20, 150, 1, 1)) for e in range(300)} == {1}
    m = small_config().mbpo
    assert model_buffer_capacity(1, base_mbpo()) == 400_000  # 100k x 1000 / 250 x 1 epoch
    assert model_buffer_capacity(3, m) == 3 * 40 * 100 // 50


def base_mbpo():
    from configs import base

    return base.get_config(algorithm="mbpo").mbpo


def filled_replay(n=120, seed=0):
    replay = ReplayBuffer(500, OBS, ACT, seed)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)  # distinct rows (almost surely)
    replay.add_batch(obs, torch.rand(n, ACT, generator=g) * 2 - 1, torch.zeros(n),
                     torch.ones(n), obs + 1)
    return replay


def rigged_agent(elites, **overrides):
    """An agent whose member e predicts reward e and next_obs = obs + e (almost exactly)."""
    agent = MBPOAgent(small_config(**overrides), OBS, ACT, seed=0)
    net = agent.model.net
    with torch.no_grad():
        net.weights[-1].zero_()
        for e in range(net.num_members):
            net.biases[-1][e, 0, :1 + OBS] = float(e)
            net.biases[-1][e, 0, 1 + OBS:] = -100.0  # log-variance at its lower bound
        net.min_log_var.fill_(-40.0)  # std e^-20
    agent.model.elites = T(elites)
    return agent


def test_rollouts_branch_from_real_states_for_k_steps_through_elites_only():
    replay = filled_replay()
    agent = rigged_agent([1, 3])
    agent.model_buffer.resize(model_buffer_capacity(3, agent.mbpo))
    m = agent.branch(replay, length=3)
    buf = agent.model_buffer
    n = agent.rollout_batch
    assert buf.size == 3 * n and m["mbpo/rollout_length"] == 3
    step = [slice(i * n, (i + 1) * n) for i in range(3)]  # added in order, slot 0 first
    real = {tuple(r) for r in replay.obs[:replay.size].tolist()}
    assert all(tuple(r) in real for r in buf.obs[step[0]].tolist())  # start states are real
    for a, b in zip(step, step[1:]):
        assert torch.equal(buf.obs[b], buf.next_obs[a])  # each step continues the last
    reward = buf.reward[:3 * n]
    assert set(reward.round().tolist()) == {1.0, 3.0}  # only elites 1 and 3 predicted
    assert torch.allclose(buf.next_obs[:3 * n] - buf.obs[:3 * n],
                          reward[:, None].expand(-1, OBS), atol=1e-3)
    assert (buf.discount[:3 * n] == 1).all()  # no termination in model rollouts
    assert buf.action[:3 * n].abs().max() <= 1 and buf.action[:n].std() > 0.1
    assert m["mbpo/model_reward_mean"] == pytest.approx(reward.mean().item(), rel=1e-5)


def test_the_model_buffer_is_a_fifo_of_the_schedules_size():
    replay = filled_replay()
    agent = rigged_agent([0])
    cap = agent.model_buffer.capacity
    assert cap == model_buffer_capacity(1, agent.mbpo) == 80  # 40 x 100 / 50
    agent.branch(replay, 1)
    agent.model.elites = T([2])
    agent.branch(replay, 1)
    agent.model.elites = T([3])
    agent.branch(replay, 1)  # the first batch is evicted
    assert agent.model_buffer.size == 80
    assert sorted(set(agent.model_buffer.reward.round().tolist())) == [2.0, 3.0]
    agent.model_buffer.resize(120)  # a longer schedule's buffer keeps what it had
    agent.model.elites = T([1])
    agent.branch(replay, 1)
    rewards = agent.model_buffer.reward[agent.model_buffer.time_order()].round().tolist()
    assert rewards == [2.0] * 40 + [3.0] * 40 + [1.0] * 40  # oldest first


def test_real_and_model_transitions_mix_in_mbpos_proportions():
    replay = filled_replay()
    replay.reward[:replay.size] = 7.0
    agent = rigged_agent([1])
    agent.branch(replay, 1)
    batch = agent.training_batch(replay, 32)  # int(32 x 0.05) = 1 real
    assert batch.reward.tolist() == [7.0] + [pytest.approx(1.0, abs=1e-3)] * 31
    for ratio, real in ((0.5, 16), (1.0, 32), (0.0, 0)):
        a = rigged_agent([1], **{"mbpo.real_ratio": ratio})
        a.branch(replay, 1)
        b = a.training_batch(replay, 32)
        assert b.obs.shape == (32, OBS) and (b.reward == 7.0).sum() == real


def test_agent_state_round_trip_continues_identically():
    cfg = small_config(**{"mbpo.model_max_epochs": 2, "mbpo.rollout_schedule": (0, 2, 1, 3)})
    replay = filled_replay(200)
    a = MBPOAgent(cfg, OBS, ACT, seed=1)
    a.refresh(replay, epoch=0)
    for _ in range(3):
        a.update(a.training_batch(replay, 32))
    b, replay_b = MBPOAgent(cfg, OBS, ACT, seed=2), ReplayBuffer(500, OBS, ACT, seed=5)
    b.load_state_dict(a.state_dict())
    replay_b.load_state_dict(replay.state_dict())
    ma, mb = a.refresh(replay, epoch=1), b.refresh(replay_b, epoch=1)  # k 1 -> 2: resized
    assert ma["mbpo/rollout_length"] == 2
    assert {k: v for k, v in ma.items() if not k.startswith("perf/")} == {
        k: v for k, v in mb.items() if not k.startswith("perf/")}
    ua = a.update(a.training_batch(replay, 32), want_metrics=True)
    ub = b.update(b.training_batch(replay_b, 32), want_metrics=True)
    assert all(torch.equal(ua[k], ub[k]) for k in ua)
    assert torch.equal(a.model.flat, b.model.flat) and torch.equal(a.actor_flat, b.actor_flat)


# ------------------------------------------------------------------ config
@pytest.mark.parametrize("path,value,match", [
    ("mbpo.num_elites", 9, "must not exceed mbpo.ensemble_size"),
    ("mbpo.ensemble_size", 0, "mbpo.ensemble_size must be positive"),
    ("mbpo.model_weight_decay", (1e-4, 1e-4), "one rate >= 0 per layer"),
    ("mbpo.model_hidden", (200, 0), "positive layer widths"),
    ("mbpo.holdout_ratio", 1.0, r"mbpo.holdout_ratio must be in \(0, 1\)"),
    ("mbpo.real_ratio", 1.5, r"mbpo.real_ratio must be in \[0, 1\]"),
    ("mbpo.rollout_schedule", (150, 20, 1, 1), "min_epoch < max_epoch"),
    ("mbpo.rollout_schedule", (20, 150, 0, 1), "lengths >= 1"),
    ("mbpo.rollout_schedule", (20, 150, 1), "mbpo.rollout_schedule is"),
    ("mbpo.model_max_epochs", 0, "mbpo.model_max_epochs must be >= 1"),
    ("mbpo.model_train_freq", 0, "mbpo.model_train_freq must be positive"),
    ("mbpo.max_epochs_since_update", -1, "must be >= 0"),
    ("start_steps", 3, "would hold out 0 of 4 transitions"),
    ("env.domain", "lqr", "lqr is the one suite domain whose episodes terminate"),
    ("sac.log_std_min", 3.0, "must be below sac.log_std_max"),
])
def test_bad_mbpo_values_get_one_line_messages(path, value, match):
    c = tiny_config("mbpo")
    if path == "env.domain":
        c.env.task = "lqr_2_1"
    assert_refused(c, path, value, match)


def test_mbpo_defaults_resolve_and_other_algorithms_ignore_its_fields():
    from configs import cheetah, walker

    c = configlib.resolve(cheetah.get_config("mbpo"))
    assert (c.updates_per_step, c.sac.target_entropy, c.agent.num_critics) == (40, -3.0, 2)
    w = configlib.resolve(walker.get_config("mbpo"))
    assert (w.updates_per_step, w.sac.target_entropy) == (20, -3.0)
    s = configlib.resolve(cheetah.get_config("sac"))
    assert (s.updates_per_step, s.sac.target_entropy) == (1, None)
    td3 = tiny_config("td3", **{"mbpo.num_elites": 99})
    assert configlib.resolve(td3).updates_per_step == 1  # mbpo.* is not read by td3


def test_model_buffer_too_large_is_refused_at_start_up():
    from ira.buffers import BufferTooLargeError

    with pytest.raises(BufferTooLargeError, match="mbpo.rollout_batch_size"):
        MBPOAgent(small_config(**{"mbpo.rollout_batch_size": 10**12}), OBS, ACT, seed=0)


def test_rigged_members_are_what_the_rollout_tests_assume():
    agent = rigged_agent([0, 1, 2, 3])
    r, nxt = agent.model.step(torch.zeros(4, OBS), torch.zeros(4, ACT), T([0, 1, 2, 3]),
                              torch.randn(4, 1 + OBS))
    assert np.allclose(r.numpy(), [0, 1, 2, 3], atol=1e-3)
    assert np.allclose(nxt.numpy(), np.repeat([[0], [1], [2], [3]], OBS, axis=1), atol=1e-3)


def test_the_native_sac_update_runs_mbpos_mixed_batches_as_the_torch_one():
    """agent.backend=native: MBPO's SAC updates (12 real + 244 model rows at the default
    batch) through ira/_update.c track the PyTorch ones from the same state."""
    overrides = {"mbpo.model_max_epochs": 2, "agent.batch_size": 64}
    replays = [filled_replay(200), filled_replay(200)]  # the same rows and sampling stream
    agents = [MBPOAgent(small_config(**overrides, **{"agent.backend": b}), OBS, ACT, seed=1)
              for b in ("torch", "native")]
    for a, replay in zip(agents, replays):
        a.refresh(replay, epoch=0)
    assert torch.equal(agents[0].model_buffer.obs, agents[1].model_buffer.obs)
    for _ in range(5):
        got = [a.update(a.training_batch(r, 64), want_metrics=True)
               for a, r in zip(agents, replays)]
        for key, want in got[0].items():
            assert got[1][key].item() == pytest.approx(want.item(), rel=1e-3, abs=1e-5), key
    assert agents[1]._native is not None and agents[0]._native is None
    moved = (agents[0].actor_flat - MBPOAgent(small_config(**overrides), OBS, ACT,
                                              seed=1).actor_flat).abs().max()
    assert (agents[0].actor_flat - agents[1].actor_flat).abs().max() < 1e-2 * moved
