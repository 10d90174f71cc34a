"""ALH (ira/alh.py): its terms by hand, the memory step against a plain transcription of the
authors' step with torch.optim.Adam, the acting hypotheses of both variants, checkpoints,
config validation, and the binary end to end, resumed bit-identically."""

import math
import os
import signal

import numpy as np
import pytest
import torch

from ira import alh, configlib
from ira.alh import ALHAgent
from ira.buffers import ReplayBuffer
from ira.configlib import ConfigError

from .helpers import flag_overrides, run_binary, tiny_config
from .test_resume import evals, final_agent, metric_rows

SMALL = {"alh.hidden": (16, 16), "alh.hypothesis_dim": 4}
OBS, ACT = 5, 2


def make_agent(seed=0, **overrides):
    c = configlib.resolve(tiny_config("alh", **{**SMALL, **overrides}))
    return ALHAgent(c, OBS, ACT, seed), c


def filled_replay(n=200, seed=0):
    rng = np.random.default_rng(seed)
    replay = ReplayBuffer(1000, OBS, ACT, seed)
    for _ in range(n):
        replay.add(rng.normal(size=OBS).astype(np.float32),
                   rng.uniform(-1, 1, ACT).astype(np.float32), float(rng.uniform()), 1.0,
                   rng.normal(size=OBS).astype(np.float32))
    return replay


# ---------------------------------------------------------------- the terms by hand
def test_normalise_and_its_floor():
    v = torch.tensor([[3.0, 4.0], [0.01, 0.0]])
    out = alh.normalise(v, eps=0.03)
    # ||(3, 4)|| = 5; ||(0.01, 0)|| = 0.01 < eps, so it is divided by 0.03, not its norm
    assert torch.allclose(out, torch.tensor([[0.6, 0.8], [1 / 3, 0.0]]))


def test_set_hypothesis_and_extend_by_hand():
    e = alh.normalise(torch.tensor([[3.0, 4.0], [0.0, 2.0]]), 0.03)  # (.6, .8), (0, 1)
    h_set = alh.set_hypothesis(e)
    assert torch.allclose(h_set, torch.tensor([0.3, 0.9]))  # a mean: not renormalised
    prev = torch.tensor([1.0, 0.0], requires_grad=True)
    h = alh.extend(h_set, prev, 0.03)
    # (1.3, 0.9) / sqrt(1.69 + 0.81)
    assert torch.allclose(h, torch.tensor([1.3, 0.9]) / math.sqrt(2.5))
    assert not h.requires_grad  # the previous hypothesis is a constant


def test_subset_indices_by_hand():
    offsets = torch.tensor([[3, 1, 2], [0, 0, 1], [0, 3, 3], [2, 2, 2]])
    # row i: offsets - min(row) + i, mod 4
    expected = torch.tensor([[2, 0, 1], [1, 1, 2], [2, 1, 1], [3, 3, 3]])
    assert torch.equal(alh.subset_indices(offsets), expected)
    g = torch.Generator().manual_seed(0)
    idx = alh.subset_indices(torch.randint(0, 64, (64, 32), generator=g))
    assert ((idx == torch.arange(64).unsqueeze(1)).any(dim=1)).all()  # each row holds i
    assert idx.min() >= 0 and idx.max() < 64


def test_batch_hypotheses_by_hand():
    e = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    idx = torch.tensor([[0, 0], [1, 2], [2, 0]])  # a row may repeat within a subset
    assert torch.allclose(alh.batch_hypotheses(e, idx),
                          torch.tensor([[1.0, 0.0], [0.5, 1.0], [1.0, 0.5]]))


def test_batch_hypotheses_equal_encoding_the_gathered_rows():
    """The authors encode all B x m gathered rows; one encoding per batch row is the same."""
    model = alh.HypothesisModel(7, 4, (16, 16), 0.2, 0.03, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(2)
    x = torch.randn(32, 7, generator=g)
    idx = alh.subset_indices(torch.randint(0, 32, (32, 16), generator=g))
    with torch.no_grad():
        ours = alh.batch_hypotheses(model.encode(x), idx)
        theirs = alh.normalise(model.encoder(x[idx]), 0.03).mean(dim=1)
    assert ours.shape == (32, 4)
    assert torch.allclose(ours, theirs, atol=1e-6)


def test_denoising_noise_and_reconstruction_loss_by_hand():
    x = torch.tensor([[0.0, 1.0], [2.0, 5.0]])  # feature ranges 2 and 4
    z = torch.tensor([[1.0, -1.0], [0.5, 2.0]])
    assert torch.allclose(alh.denoising_noise(x, z, 0.2),
                          torch.tensor([[0.4, -0.8], [0.2, 1.6]]))
    # ((1 - 0)^2 + (2 - 4)^2) / 2
    assert alh.reconstruction_loss(torch.tensor([[1.0, 2.0]]),
                                   torch.tensor([[0.0, 4.0]])).item() == pytest.approx(2.5)


def test_diversity_loss_by_hand():
    h_1, h = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    h_0 = torch.tensor([0.5, 0.0], requires_grad=True)
    # -(mean((.5, 0)^2) + mean((-.5, 1)^2)) = -(0.125 + 0.625)
    loss = alh.diversity_loss(h_1, h, h_0)
    assert loss.item() == pytest.approx(-0.75)
    assert not loss.requires_grad  # h_0 is a constant here


def test_transitions_concatenate_state_action_reward():
    x = alh.transitions(torch.ones(3, 2), torch.zeros(3, 1), torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(x[:, 3], torch.tensor([1.0, 2.0, 3.0])) and x.shape == (3, 4)


# ---------------------------------------------------------------- the memory step
def test_memory_step_matches_a_plain_transcription_with_torch_adam():
    """memTD3's train_mem_step written out with separate encoder passes for o_1 and o_2,
    F.normalize/F.mse_loss and torch.optim.Adam: the same weights and h_0 after a step."""
    import torch.nn.functional as F

    agent, c = make_agent(seed=3)
    eps, noise = c.alh.eps, c.alh.noise
    ref = alh.HypothesisModel(OBS + ACT + 1, 4, (16, 16), noise, eps)
    ref.load_state_dict(agent.model.state_dict())
    h0 = agent.h0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam(ref.parameters(), lr=c.alh.lr)
    opt0 = torch.optim.Adam([h0], lr=c.alh.lr)
    batch = filled_replay().sample(32)
    x = torch.cat((batch.obs, batch.action, batch.reward[:, None]), 1)

    def decode(rows, h, z):
        rng = rows.max(0).values - rows.min(0).values
        out = ref.decoder(torch.cat((rows + z * rng * noise, h.expand(len(rows), -1)), 1))
        return F.mse_loss(rows, out)

    for _ in range(2):  # two steps, so Adam's moments matter too
        g = torch.Generator().set_state(agent.generator.get_state())
        split = int(torch.randint(1, 31, (1,), generator=g))
        z_1 = torch.randn(split, x.shape[1], generator=g)
        z = torch.randn(x.shape, generator=g)
        z_0 = torch.randn(x.shape, generator=g)
        h_1 = F.normalize(ref.encoder(x[:split]), eps=eps, dim=-1).mean(0)
        h = F.normalize(F.normalize(ref.encoder(x[split:]), eps=eps, dim=-1).mean(0)
                        + h_1.detach(), eps=eps, dim=-1)
        loss = (decode(x[:split], h_1, z_1) + decode(x, h, z)
                - F.mse_loss(h_1, h0.detach()) - F.mse_loss(h, h0.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
        opt0.zero_grad()
        decode(x, h0, z_0).backward()
        opt0.step()
        m = agent.memory_step(batch)
        assert m["alh/memory_loss"].item() == pytest.approx(loss.item(), rel=1e-5)
    flat = torch.cat([p.detach().reshape(-1) for p in ref.parameters()])
    assert torch.allclose(agent.model_flat, flat, atol=1e-6)
    assert torch.allclose(agent.h0.detach(), h0.detach(), atol=1e-7)
    assert not torch.equal(h0.detach(), torch.zeros(4))  # h_0 did learn


def test_memory_step_every_train_every_updates_and_td3_every_update():
    agent, _ = make_agent(**{"alh.train_every": 3})
    replay = filled_replay()
    h0, critic = agent.h0.detach().clone(), agent.td3.critic_flat.clone()
    for i in range(1, 7):
        m = agent.update(replay.sample(32), want_metrics=True)
        assert ("alh/memory_loss" in m) == (i % 3 == 0), i
        assert torch.equal(agent.h0.detach(), h0) == (i < 3), i
        assert not torch.equal(agent.td3.critic_flat, critic)
        critic = agent.td3.critic_flat.clone()
    assert agent.num_updates == 6
    assert m["alh/hypothesis_norm"].item() <= 1.0 + 1e-6  # means of unit vectors


def test_native_backend_tracks_the_torch_one():
    """agent.backend=native runs ALH's TD3 part (on [s, h]) through ira/_update.c: over 24
    updates that cross memory steps, the same metrics and nearly the same weights as torch;
    the hypothesis model (torch in both) sees the same batches and generator draws."""
    ref, _ = make_agent(seed=2, **{"alh.train_every": 5})
    nat, _ = make_agent(seed=2, **{"alh.train_every": 5, "agent.backend": "native"})
    assert nat.td3._native is not None and ref.td3._native is None
    replay_a, replay_b = filled_replay(seed=3), filled_replay(seed=3)
    start = ref.td3.actor_flat.clone()
    for i in range(24):
        want = ref.update(replay_a.sample(32), want_metrics=True)
        got = nat.update(replay_b.sample(32), want_metrics=True)
        assert set(got) == set(want), i
        for key in want:
            assert got[key].item() == pytest.approx(want[key].item(), rel=1e-3, abs=1e-5), key
    moved = (ref.td3.actor_flat - start).abs().max()
    for name in ("actor_flat", "critic_flat", "actor_target_flat", "critic_target_flat"):
        diff = (getattr(ref.td3, name) - getattr(nat.td3, name)).abs().max()
        assert diff < 1e-2 * moved, name
    assert torch.allclose(ref.model_flat, nat.model_flat, atol=1e-4)
    assert torch.equal(ref.generator.get_state(), nat.generator.get_state())


def test_reconstruction_improves_over_memory_steps():
    agent, _ = make_agent(**{"alh.lr": 3e-3})
    batch = filled_replay().sample(32)
    losses = [agent.memory_step(batch)["alh/recon_h"].item() for _ in range(200)]
    assert np.mean(losses[-10:]) < 0.7 * losses[0]  # measured: 0.92 -> 0.51


# ---------------------------------------------------------------- acting
def test_alh_a_adapts_to_each_training_episode_and_evaluation_does_not_touch_it():
    agent, _ = make_agent(**{"alh.variant": "a"})
    obs = np.full(OBS, 0.5, np.float32)
    a = np.array([0.1, -0.2], np.float32)
    h0 = agent.current("train")
    assert torch.equal(h0, agent.h0.detach())
    agent.observe(obs, a, 0.7, last=False, evaluating=False)
    x = alh.transitions(torch.from_numpy(obs)[None], torch.from_numpy(a)[None],
                        torch.tensor([0.7]))
    with torch.no_grad():
        expected = alh.normalise(agent.model.encode(x)[0] + h0, agent.eps)
    h_train = agent.current("train")
    assert torch.allclose(h_train, expected)
    # exploring acts on the training hypothesis (same noise draws: a copy of the generator)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    assert np.array_equal(agent.act(obs, r1),
                          agent.td3.act(torch.cat((torch.from_numpy(obs), h_train)), r2))
    agent.begin_evaluation()  # an evaluation has its own hypothesis
    agent.observe(obs, a, 0.1, last=True, evaluating=True)
    assert torch.equal(agent.current("train"), h_train)
    agent.observe(obs, a, 0.7, last=True, evaluating=False)  # the episode ends
    assert agent.hypothesis["train"] is None and torch.equal(agent.current("train"), h0)


def test_alh_g_explores_with_the_last_evaluations_hypothesis():
    agent, _ = make_agent(**{"alh.variant": "g"})
    obs = np.zeros(OBS, np.float32)
    a = np.zeros(ACT, np.float32)
    agent.observe(obs, a, 1.0, last=False, evaluating=False)  # ALH-g does not adapt here
    assert agent.hypothesis == {"train": None, "eval": None}
    agent.begin_evaluation()
    for t in range(3):
        agent.observe(obs + t, a, 1.0, last=t == 2, evaluating=True)
    h_eval = agent.current("eval")
    assert not torch.equal(h_eval, agent.h0.detach())
    r1, r2 = np.random.default_rng(1), np.random.default_rng(1)
    assert np.array_equal(agent.act(obs, r1),
                          agent.td3.act(torch.cat((torch.from_numpy(obs), h_eval)), r2))
    agent.begin_evaluation()  # the next evaluation starts from h_0 again
    assert torch.equal(agent.current("eval"), agent.h0.detach())


def test_episode_q_values_use_each_steps_hypothesis():
    agent, _ = make_agent()
    agent.begin_evaluation()
    obs = torch.randn(4, OBS)
    act = torch.rand(4, ACT)
    used = []
    for t in range(4):
        used.append(agent.current("eval"))
        agent.observe(obs[t].numpy(), act[t].numpy(), 0.5, last=t == 3, evaluating=True)
    q = agent.episode_q_values(obs, act)
    for t in range(4):
        expected = agent.td3.q_values(torch.cat((obs[t], used[t]))[None], act[t][None])
        assert torch.allclose(q[:, t], expected[:, 0])
    assert not torch.allclose(q, agent.q_values(obs, act))  # not one hypothesis for all
    with pytest.raises(ValueError, match="evaluation episode that just ended"):
        agent.episode_q_values(obs[:3], act[:3])


# ---------------------------------------------------------------- checkpoints
def test_state_dict_round_trip_continues_bit_identically():
    replay_a, replay_b = filled_replay(seed=1), filled_replay(seed=1)
    a, _ = make_agent(seed=0, **{"alh.variant": "a"})
    for _ in range(12):
        a.update(replay_a.sample(32))
    obs = np.ones(OBS, np.float32)
    a.observe(obs, np.zeros(ACT, np.float32), 0.3, last=False, evaluating=False)  # mid-episode
    b, _ = make_agent(seed=9, **{"alh.variant": "a"})
    b.load_state_dict(a.state_dict())
    replay_b.generator.set_state(replay_a.generator.get_state())
    for _ in range(15):  # crosses a memory step (update 20)
        a.update(replay_a.sample(32))
        b.update(replay_b.sample(32))
    sa, sb = a.state_dict(), b.state_dict()
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(sa[name], sb[name]), name
    assert torch.equal(sa["alh"]["model"], sb["alh"]["model"])
    assert torch.equal(sa["alh"]["h0"], sb["alh"]["h0"])
    r1, r2 = np.random.default_rng(0), np.random.default_rng(0)
    assert np.array_equal(a.act(obs, r1), b.act(obs, r2))


def test_checkpoint_from_another_hypothesis_size_is_refused():
    a, _ = make_agent()
    b, _ = make_agent(**{"alh.hypothesis_dim": 6})
    with pytest.raises(ValueError, match="hypothesis model"):
        b.load_state_dict(a.state_dict())


# ---------------------------------------------------------------- config
def test_config_defaults_are_the_authors():
    c = configlib.resolve(tiny_config("alh"))
    assert (c.agent.num_critics, c.agent.policy_delay, c.agent.target_noise) == (2, 2, 0.2)
    assert c.alh.subset_size == c.agent.batch_size // 2  # --mini_batch_size None
    c2 = tiny_config("alh", **{"alh.subset_size": 5})
    assert configlib.resolve(c2).alh.subset_size == 5
    assert configlib.resolve(tiny_config("td3")).alh.subset_size is None  # alh only


@pytest.mark.parametrize("path,value,match", [
    ("alh.variant", "b", "alh.variant must be one of g, a"),
    ("alh.hypothesis_dim", 0, "alh.hypothesis_dim must be positive"),
    ("alh.train_every", 0, "alh.train_every must be positive"),
    ("alh.subset_size", -1, "alh.subset_size must be positive"),
    ("alh.eps", 0.0, "alh.eps must be positive"),
    ("alh.noise", -0.1, "alh.noise must be >= 0"),
    ("alh.hidden", (16, 0), "alh.hidden must be positive layer widths"),
    ("agent.batch_size", 2, "agent.batch_size must be >= 3"),
])
def test_bad_alh_values_get_one_line_messages(path, value, match):
    c = tiny_config("alh", **{path: value, "agent.replay_size": 10_000})
    with pytest.raises(ConfigError, match=match) as e:
        configlib.resolve(c)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------- the binary
ARGS = ["--config=configs/cartpole_balance.py:alh", "--seed=5",
        "--config.logging.rerun.enabled=False", "--config.logging.mcap.enabled=False",
        *flag_overrides(**SMALL, **{"alh.variant": "a", "alh.train_every": 5})]


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_binary_runs_alh_and_resumes_bit_identically(tmp_path, backend):
    """A tiny ALH-a run end to end; then the same run stopped by Ctrl-C mid-episode (the
    training hypothesis mid-way) and SIGKILLed after a later checkpoint, resumed twice:
    the same weights, evaluations and metric rows as the uninterrupted run."""
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    args = [*ARGS, f"--config.agent.backend={backend}"]
    done = run_binary([*args, f"--workdir={ref}"])
    assert done.returncode == 0, done.stderr[-2000:]
    rows = metric_rows(ref)
    assert any("alh/memory_loss" in r and "alh/hypothesis_norm" in r for r in rows)
    assert [s for s, _ in evals(ref)] == [100, 200, 300]
    with open(os.path.join(ref, "evals.jsonl")) as f:
        assert all("eval/q_mean" in line for line in f)

    p = run_binary([*args, f"--workdir={run}"], env={"IRA_FAULT": "sigint_update:37"})
    assert p.returncode == 130, p.stderr[-2000:]
    state = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=True)
    assert state["mid_episode"] and state["agent"]["alh"]["hypothesis"]["train"] is not None
    p = run_binary([*args, f"--workdir={run}"], env={"IRA_FAULT": "update:100"})
    assert p.returncode == -signal.SIGKILL and "resuming" in p.stderr  # after step 200's
    p = run_binary([*args, f"--workdir={run}"])
    assert p.returncode == 0, p.stderr[-2000:]
    a, b = final_agent(ref), final_agent(run)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(a[name], b[name]), name
    for name in ("model", "h0"):
        assert torch.equal(a["alh"][name], b["alh"][name]), name
    assert evals(ref) == evals(run)
    assert metric_rows(ref) == metric_rows(run)
