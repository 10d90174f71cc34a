"""SAC with agent.backend = "native" (ira/_update.c's upd_sac_update) against the PyTorch
SACAgent.update it replaces: each gradient against autograd, many updates, checkpoints
across backends, the log-std bounds, bf16 against fp32, and a run of the binary."""

import json

import pytest
import torch

from configs import base
from ira import configlib, losses
from ira import native_update as nu
from ira.buffers import Batch
from ira.sac import SACAgent

from .helpers import flag_overrides, run_binary
from .test_native_update import record_gradients as _record_gradients

OBS, ACT = 5, 3


def config(backend="native", hidden=(32, 32), batch=64, policy_delay=1, critics=2,
           precision="fp32", **sac):
    c = base.get_config("cheetah", "run", "sac")
    c.agent.hidden = hidden
    c.agent.batch_size = batch
    c.agent.backend = backend
    c.agent.precision = precision
    c.agent.bf16_emulate = True  # MKL's generic bf16 code on a CPU without bf16 instructions
    c.agent.policy_delay = policy_delay
    c.agent.num_critics = critics
    for key, value in sac.items():
        c.sac[key] = value
    c.num_steps, c.start_steps = 1000, 10
    return configlib.resolve(c)


def pair(seed=3, **kw):
    """A torch-backend and a native-backend SACAgent with the same initial state."""
    return (SACAgent(config(backend="torch", **kw), OBS, ACT, seed),
            SACAgent(config(backend="native", **kw), OBS, ACT, seed))


def batches(count, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [Batch(obs=torch.randn(size, OBS, generator=g),
                  action=torch.rand(size, ACT, generator=g) * 2 - 1,
                  reward=torch.randn(size, generator=g),
                  discount=(torch.rand(size, generator=g) > 0.2).float(),
                  next_obs=torch.randn(size, OBS, generator=g)) for _ in range(count)]


def record_gradients(agent):
    """The torch agent's critic, actor and temperature gradients of each step."""
    return _record_gradients(agent, ("critic", "actor", "alpha"))


def assert_close(got, want, rtol, what):
    scale = want.abs().max()
    assert scale > 0, what
    assert torch.allclose(got, want, rtol=rtol, atol=rtol * scale), what


def spread_log_std(agent, scale, centre):
    """Scales the log-std head's weights by `scale` (wider raw log-stds) around `centre`."""
    with torch.no_grad():
        agent.actor.layers[-1].weight[ACT:] *= scale
        agent.actor.layers[-1].bias[ACT:] = centre


def head(agent, obs):
    """The actor's Gaussian head before the clamp: (mean, raw log_std), [B, A] each."""
    x = obs
    for layer in agent.actor.layers[:-1]:
        x = torch.relu(layer(x))
    return agent.actor.layers[-1](x).split(ACT, dim=-1)


@pytest.mark.parametrize("hidden,delay,critics", [
    ((32, 32), 1, 2), ((32, 32), 2, 2), ((16, 24, 8), 1, 2), ((8,), 2, 2), ((32, 32), 1, 3),
    ((32, 32), 1, 1),
])
def test_each_gradient_matches_autograd(hidden, delay, critics):
    ref, nat = pair(hidden=hidden, policy_delay=delay, critics=critics)
    grads = record_gradients(ref)
    for i, b in enumerate(batches(4, 64)):
        ref.update(b)
        got = nat.update(b, want_metrics=True)
        assert_close(nat._native.critic_grad, grads["critic"][-1], 1e-5, "critic")
        if (i + 1) % delay:
            assert "train/entropy" not in got
            continue
        # the actor gradient is taken after the critic step, at slightly different critics
        # (float rounding), hence the looser tolerance for it
        assert_close(nat._native.actor_grad, grads["actor"][-1], 1e-4, "actor")
        # the temperature gradient (Eq. 18) is -(mean log pi + H_target) = entropy - H_target
        want = grads["alpha"][-1]
        assert got["train/entropy"] - nat.target_entropy == pytest.approx(want.item(), rel=1e-5)
        assert torch.allclose(nat.log_alpha, ref.log_alpha, rtol=1e-6, atol=1e-7)
    steps = (nat.critic_opt.steps, nat.actor_opt.steps, nat.alpha_opt.steps)
    assert steps == (ref.critic_opt.steps, ref.actor_opt.steps, ref.alpha_opt.steps)
    assert steps == (4, 4 // delay, 4 // delay)


def test_many_updates_track_the_torch_backend():
    ref, nat = pair(policy_delay=2)
    start = ref.actor_flat.clone()
    for i, b in enumerate(batches(40, 64, seed=1)):
        want = ref.update(b, want_metrics=True)
        got = nat.update(b, want_metrics=True)
        assert set(got) == set(want)
        assert ("train/temperature_loss" in got) == (i % 2 == 1)
        for key in want:
            assert got[key].item() == pytest.approx(want[key].item(), rel=1e-3, abs=1e-5), key
    moved = (ref.actor_flat - start).abs().max()
    for name in ("actor_flat", "critic_flat", "critic_target_flat"):
        diff = (getattr(ref, name) - getattr(nat, name)).abs().max()
        assert diff < 1e-2 * moved, name
    assert nat.log_alpha.item() == pytest.approx(ref.log_alpha.item(), rel=1e-4)
    assert nat.log_alpha.item() < -1e-3  # the temperature did move (20 steps of 3e-4)
    assert torch.equal(ref.generator.get_state(), nat.generator.get_state())
    assert nat.num_updates == 40 and nat.alpha_opt.steps == ref.alpha_opt.steps == 20


def test_a_checkpoint_moves_between_backends():
    ref, nat = pair()
    data = batches(6, 64, seed=2)
    for b in data[:2]:
        nat.update(b)
    state = nat.state_dict()
    assert {k: getattr(v, "shape", None) for k, v in state.items()} == {
        k: getattr(v, "shape", None) for k, v in ref.state_dict().items()}
    ref.load_state_dict(state)  # native -> torch
    for b in data[2:4]:
        ref.update(b)
        nat.update(b)
    assert (ref.actor_flat - nat.actor_flat).abs().max() < 1e-5
    back = SACAgent(config(backend="native"), OBS, ACT, seed=11)  # torch -> native
    back.load_state_dict(ref.state_dict())
    for b in data[4:]:
        ref.update(b)
        back.update(b)
    for name in ("actor_flat", "critic_flat", "critic_target_flat", "log_alpha"):
        assert (getattr(ref, name) - getattr(back, name)).abs().max() < 1e-5, name
    assert torch.equal(ref.generator.get_state(), back.generator.get_state())


def test_a_native_checkpoint_resumes_bit_identically():
    data = batches(5, 64, seed=6)
    first = SACAgent(config(policy_delay=2), OBS, ACT, 3)
    for b in data[:3]:
        first.update(b)
    second = SACAgent(config(policy_delay=2), OBS, ACT, 12)  # nothing of its own survives
    second.load_state_dict(first.state_dict())
    for b in data[3:]:
        want = first.update(b, want_metrics=True)
        got = second.update(b, want_metrics=True)
        assert {k: v.item() for k, v in got.items()} == {k: v.item() for k, v in want.items()}
    a, b = first.state_dict(), second.state_dict()
    for key in a:
        if isinstance(a[key], dict):
            assert all(torch.equal(torch.as_tensor(a[key][k]), torch.as_tensor(b[key][k]))
                       for k in a[key]), key
        else:
            assert torch.equal(torch.as_tensor(a[key]), torch.as_tensor(b[key])), key


def test_the_log_std_bounds_are_respected():
    low, high = -0.3, 0.2
    ref, nat = pair(log_std_min=low, log_std_max=high)
    for agent in (ref, nat):
        spread_log_std(agent, 5.0, low)  # 1/4 below, 1/3 above
    b = batches(1, 64, seed=4)[0]
    with torch.no_grad():
        mean, raw = head(nat, b.obs)
    inside = ((raw >= low) & (raw <= high)).float().mean()
    assert (raw < low).float().mean() > 0.2 and (raw > high).float().mean() > 0.2
    assert inside > 0.1
    g = torch.Generator()
    g.set_state(nat.generator.get_state())
    torch.randn(64, ACT, generator=g)  # a' ~ pi(.|s') of the critic step
    eps = torch.randn(64, ACT, generator=g)  # the actor step's draws

    def entropy(log_std):
        u = mean + log_std.exp() * eps
        return -losses.tanh_gaussian_log_prob(u, mean, log_std).mean().item()

    grads = record_gradients(ref)
    want = ref.update(b, want_metrics=True)
    got = nat.update(b, want_metrics=True)["train/entropy"].item()
    # the entropy estimate is the clamped std's: the torch backend's, and not the raw std's
    assert got == pytest.approx(want["train/entropy"].item(), rel=1e-5)
    assert got == pytest.approx(entropy(raw.clamp(low, high)), rel=1e-5)
    assert abs(got - entropy(raw)) > 0.5
    # no gradient reaches the log-std outputs outside the bounds (clamp's mask), and the
    # rest matches autograd
    assert_close(nat._native.actor_grad, grads["actor"][-1], 1e-4, "actor")
    assert_close(nat._native.critic_grad, grads["critic"][-1], 1e-5, "critic")


@pytest.mark.skipif(nu.bf16_unsupported(emulate=True) is not None,
                    reason=str(nu.bf16_unsupported(emulate=True)))
def test_bf16_gradients_are_close_to_fp32_and_follow_a_checkpoint():
    fp32 = SACAgent(config(hidden=(64, 64)), OBS, ACT, 3)
    bf16 = SACAgent(config(hidden=(64, 64), precision="bf16"), OBS, ACT, 3)
    other = SACAgent(config(hidden=(64, 64)), OBS, ACT, 9)
    other.update(batches(1, 64, seed=8)[0])
    data = batches(3, 64, seed=5)
    for i, b in enumerate(data):
        if i == 2:  # the parameters change from outside: the bf16 shadows must follow
            bf16.load_state_dict(other.state_dict())
            fp32.load_state_dict(other.state_dict())
        fp32.update(b)
        bf16.update(b)
        for name in ("critic_grad", "actor_grad"):
            g32, g16 = getattr(fp32._native, name), getattr(bf16._native, name)
            assert not torch.equal(g32, g16), name  # bf16 products did run
            assert torch.cosine_similarity(g32, g16, dim=0) > 0.99, name
        # the two agents stay close (the same update in another precision)
        diff = (fp32.actor_flat - bf16.actor_flat).abs().max()
        assert diff < 1e-3, i


def test_the_native_sac_refuses_what_it_does_not_run():
    nat = SACAgent(config(), OBS, ACT, 0)
    with pytest.raises(ValueError, match="batches of 64"):
        nat.update(batches(1, 32)[0])
    with pytest.raises(TypeError, match="update_sac"):
        nat._native.policy(batches(1, 64)[0].obs)


def test_a_native_sac_run_through_the_binary(tmp_path):
    proc = run_binary(["--config=configs/cartpole_balance.py:sac", f"--workdir={tmp_path}",
                       *flag_overrides(num_steps=200), "--config.agent.backend=native"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["agent"]["backend"] == "native"
    with open(tmp_path / "metrics.jsonl") as f:
        logged = set().union(*map(json.loads, f))
    assert {"train/alpha", "train/entropy", "train/temperature_loss"} <= logged
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["agent"]
    assert state["num_updates"] == 100 and state["alpha_opt"]["steps"] == 100
