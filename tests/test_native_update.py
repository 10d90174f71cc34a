"""agent.backend = "native" (ira/_update.c) against the PyTorch update it replaces."""

import pytest
import torch

from configs import base
from ira import configlib
from ira.agent import Agent
from ira.buffers import ActionBuffer, Batch
from ira.retrieval import KNNIndex

OBS, ACT = 5, 3


# Shares of ReLU units on (Agent._activity_metrics): the backends' parameters agree to float
# rounding, which can flip the sign of one near-zero pre-activation, i.e. move a share by
# 1/32 at these sizes.
UNIT_SHARES = {"train/q1_active_units": 2 / 32, "train/q1_silent_states": 2 / 64}


def config(algorithm="td3", backend="native", hidden=(32, 32), batch=64, ira=None, **agent):
    c = base.get_config("cheetah", "run", algorithm)
    c.agent.hidden = hidden
    c.agent.batch_size = batch
    c.agent.backend = backend
    for key, value in agent.items():
        c.agent[key] = value
    c.ira.mu_start, c.ira.mu_end = configlib.PAPER_MU  # GAG on (IRA's default)
    for key, value in (ira or {}).items():
        c.ira[key] = value
    c.num_steps = 1000
    c.start_steps = 10
    c.ira.buffer_size = 500
    return configlib.resolve(c)


def make_agent(cfg, seed=3):
    """An agent for `cfg`; retrieval algorithms get a filled action buffer of their own."""
    if not configlib.spec_of(cfg).retrieval:
        return Agent(cfg, OBS, ACT, seed=seed)
    buf = ActionBuffer(cfg.ira.buffer_size, ACT)
    buf.add(torch.rand(300, ACT, generator=torch.Generator().manual_seed(5)) * 2 - 1)
    return Agent(cfg, OBS, ACT, seed=seed, action_buffer=buf, index=KNNIndex(buf))


def batches(count, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [Batch(obs=torch.randn(size, OBS, generator=g),
                  action=torch.rand(size, ACT, generator=g) * 2 - 1,
                  reward=torch.randn(size, generator=g),
                  discount=(torch.rand(size, generator=g) > 0.2).float(),
                  next_obs=torch.randn(size, OBS, generator=g)) for _ in range(count)]


def pair(**kw):
    """A torch-backend and a native-backend agent with the same initial state."""
    return make_agent(config(backend="torch", **kw)), make_agent(config(backend="native", **kw))


def record_gradients(agent, names=("critic", "actor")):
    """Makes `agent`'s optimizers (`<name>_opt`) keep the gradient of each step:
    {"critic": [...], ...}."""
    seen = {name: [] for name in names}
    for name in seen:
        opt = getattr(agent, f"{name}_opt")
        step = opt.step

        def recording(grad, step=step, name=name):
            seen[name].append(grad.clone())
            step(grad)

        opt.step = recording
    return seen


@pytest.mark.parametrize("algorithm,hidden,delay,ira", [
    ("td3", (32, 32), 1, None), ("td3", (16, 24, 8), 1, None), ("ddpg", (32, 32), None, None),
    ("td3", (8,), 1, None),
    ("ira", (32, 32), None, None),  # RDE at (s, pi(s)), GAG summed over dimensions
    ("ira", (16, 24, 8), None, {"k": 4}), ("ira", (8,), None, {"k": 2}),
    ("ira", (32, 32), None, {"rde_action": "replay", "gag_reduction": "mean", "k": 3}),
    ("ira", (32, 32), None, {"representation": "none"}),  # IRA w/o RDE
    ("ira_ddpg", (32, 32), None, None),
    ("nntd3", (32, 32), 1, None),  # anchor = the nearest action, no ranking
    ("ira", (32, 32), None, {"gag_scale": "q"}),  # the scale-free GAGs (issue 16)
    ("ira", (32, 32), None, {"gag_scale": "grad"}),
    ("ira", (32, 32), None, {"gag_scale": "grad", "gag_reduction": "mean"}),
])
def test_each_gradient_matches_autograd(algorithm, hidden, delay, ira):
    extra = {} if delay is None else {"policy_delay": delay}
    ref, nat = pair(algorithm=algorithm, hidden=hidden, ira=ira, **extra)
    grads = record_gradients(ref)
    for b in batches(3, 64):
        ref.update(b)
        nat.update(b)
        # the actor gradient is taken after the critic step, at slightly different critics
        # (float rounding), hence the looser tolerance for it
        for name, rtol in (("critic", 1e-5), ("actor", 1e-4)):
            want, got = grads[name][-1], getattr(nat._native, f"{name}_grad")
            scale = want.abs().max()
            assert scale > 0
            assert torch.allclose(got, want, rtol=rtol, atol=rtol * scale), name
    assert (nat.critic_opt.steps, nat.actor_opt.steps) == (ref.critic_opt.steps,
                                                          ref.actor_opt.steps) == (3, 3)


def test_many_updates_track_the_torch_backend_with_policy_delay():
    ref, nat = pair(algorithm="td3")  # d = 2: the actor and targets move every 2nd update
    for i, b in enumerate(batches(40, 64, seed=1)):
        want = ref.update(b, want_metrics=True)
        got = nat.update(b, want_metrics=True)
        assert set(got) == set(want)
        assert ("train/actor_loss" in got) == (i % 2 == 1)
        for key in want:
            assert got[key].item() == pytest.approx(want[key].item(), rel=1e-3,
                                                    abs=UNIT_SHARES.get(key, 1e-5)), key
    moved = (ref.actor_flat - Agent(config(backend="torch"), OBS, ACT, seed=3).actor_flat)
    for name in ("actor_flat", "critic_flat", "actor_target_flat", "critic_target_flat"):
        diff = (getattr(ref, name) - getattr(nat, name)).abs().max()
        assert diff < 1e-2 * moved.abs().max(), name  # 40 Adam steps moved them ~1e-2
    assert nat.actor_opt.steps == ref.actor_opt.steps == 20
    assert nat.num_updates == 40


def test_the_target_noise_comes_from_the_agent_generator():
    ref, nat = pair(algorithm="td3", policy_delay=1)
    b = batches(1, 64)[0]
    ref.update(b)
    nat.update(b)
    assert torch.equal(ref.generator.get_state(), nat.generator.get_state())


def test_a_checkpoint_moves_between_backends():
    ref, nat = pair(algorithm="td3", policy_delay=1)
    data = batches(4, 64, seed=2)
    for b in data[:2]:
        nat.update(b)
    ref.load_state_dict(nat.state_dict())
    for b in data[2:]:
        ref.update(b)
        nat.update(b)
    diff = (ref.actor_flat - nat.actor_flat).abs().max()
    assert diff < 1e-5


def test_a_wrong_batch_size_is_refused():
    nat = Agent(config(), OBS, ACT, seed=0)
    with pytest.raises(ValueError, match="batches of 64"):
        nat.update(batches(1, 32)[0])


def test_native_is_refused_where_it_does_not_apply():
    with pytest.raises(configlib.ConfigError, match="agent.backend=torch"):
        config(algorithm="ira", ira={"representation": "infonce"})


@pytest.mark.parametrize("beta", [0.5, 5e-4])  # a weight that dominates; PEER's default
def test_peer_gradients_match_autograd_and_its_loss_is_reported(beta):
    """PEER's term, beta sum_i mean_b <phi_i(s, a), phi'_i(s', a')> (losses.peer_loss), in
    the kernel's critic step: the critic gradient and the metrics equal the PyTorch
    update's; with beta = 0.5 the term moves the gradient well beyond the tolerance."""
    def peer(backend, b=beta):
        c = base.get_config("cheetah", "run", "peer")
        c.agent.hidden, c.agent.batch_size, c.agent.backend = (32, 32), 64, backend
        c.num_steps, c.start_steps, c.peer.beta = 1000, 10, b
        return Agent(configlib.resolve(c), OBS, ACT, seed=3)

    ref, nat, plain = peer("torch"), peer("native"), peer("torch", 0.0)
    grads, plain_grads = record_gradients(ref), record_gradients(plain)
    for b in batches(4, 64, seed=6):
        want = ref.update(b, want_metrics=True)
        got = nat.update(b, want_metrics=True)
        plain.update(b)
        assert set(got) == set(want) and "train/peer_loss" in got
        for key in want:
            assert got[key].item() == pytest.approx(want[key].item(), rel=1e-4,
                                                    abs=UNIT_SHARES.get(key, 1e-6)), key
        w, g = grads["critic"][-1], nat._native.critic_grad
        scale = w.abs().max()
        assert torch.allclose(g, w, rtol=1e-5, atol=1e-5 * scale)
    if beta == 0.5:  # the term matters at this weight (last batch)
        assert (w - plain_grads["critic"][-1]).abs().max() > 1e-2 * scale


@pytest.mark.parametrize("ira", [{}, {"warmup_updates": 5, "mu_schedule": "linear",
                                      "buffer_fill": "minibatch"},
                                 {"gag_scale": "q", "warmup_updates": 3},
                                 {"gag_scale": "grad"}])
def test_ira_updates_track_the_torch_backend(ira):
    ref, nat = pair(algorithm="ira", ira=ira)
    for i, b in enumerate(batches(12, 64, seed=4)):
        want = ref.update(b, want_metrics=True)
        got = nat.update(b, want_metrics=True)
        assert set(got) == set(want), i
        for key in want:
            assert got[key].item() == pytest.approx(want[key].item(), rel=1e-3,
                                                    abs=UNIT_SHARES.get(key, 1e-5)), key
    if ira:  # the minibatch actions went into both buffers alike
        assert torch.equal(ref.action_buffer.actions, nat.action_buffer.actions)
    assert "ira/neighbour_q_spread" in got and "train/rde_loss" in got


def test_the_ranking_breaks_ties_towards_the_nearer_neighbour():
    cfg = config(algorithm="ira", ira={"k": 4})
    nat = make_agent(cfg)
    nat.critic_target_flat.zero_()  # every neighbour's target Q is 0: all tied
    b = batches(1, 64)[0]
    nat.update(b)
    assert torch.equal(nat._native.opt, torch.zeros(64, dtype=torch.int64))
    assert torch.equal(nat._native.sub, torch.ones(64, dtype=torch.int64))


def test_a_config_from_before_the_backend_field_resumes_as_torch():
    old = config(backend="torch").to_dict()
    del old["agent"]["backend"]
    filled = configlib.with_added_keys(old)
    assert filled["agent"]["backend"] == "torch"
    assert "backend" not in old["agent"]  # the saved dict itself is left alone
    assert configlib.differing_keys(filled, config(backend="torch").to_dict()) == []
    assert configlib.differing_keys(filled, config(backend="native").to_dict()) == [
        "agent.backend"]


def test_the_ctypes_mirrors_and_constants_match_the_kernel_and_a_mismatch_is_one_line(
        monkeypatch):
    """native_update checks its ctypes structs and named constants against the kernel's own
    sizeof/offsetof and values at load (upd_seam_*), so a stale mirror cannot crash."""
    import ctypes

    from ira import native
    from ira import native_update as nu

    lib = nu.load()
    assert nu.seam_mismatches(lib) == []
    sizes, fields, consts = nu.seam(lib)
    assert sizes["upd_call"] == ctypes.sizeof(nu._Call) and len(fields["upd_net"]) == len(
        nu._Net._fields_)
    assert consts["RDE_PEER"] == 3 and consts["M_COUNT"] == nu.M_COUNT

    # A mirror with two fields in the wrong order (same size), and a constant off by one.
    swapped = [f for f in nu._Call._fields_]
    i, j = [n for n, _ in swapped].index("alpha"), [n for n, _ in swapped].index("mu")
    swapped[i], swapped[j] = swapped[j], swapped[i]
    monkeypatch.setattr(nu, "_Call", type("_Call", (ctypes.Structure,), {"_fields_": swapped}))
    monkeypatch.setattr(nu, "RDE_PEER", 4)
    bad = nu.seam_mismatches(lib)
    assert any(b.startswith("upd_call.alpha at") for b in bad), bad
    assert any(b.startswith("RDE_PEER = 3 vs 4") for b in bad), bad
    with pytest.raises(native.NativeBuildError) as e:
        nu._check_seam(lib)
    assert "\n" not in str(e.value) and "--config.agent.backend=torch" in str(e.value)
