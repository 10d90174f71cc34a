"""Replay and explored-action buffers: FIFO order, sampling, state round trips."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ira.buffers import ActionBuffer, BufferTooLargeError, DeviceMirror, ReplayBuffer


def _fill(buf, n, obs_dim=3, act_dim=2):
    for i in range(n):
        o = np.full(obs_dim, i, np.float32)
        buf.add(o, np.full(act_dim, -i, np.float32), float(i), 1.0 if i % 7 else 0.0, o + 0.5)


def test_replay_ring_overwrites_oldest_and_samples_consistent_rows():
    buf = ReplayBuffer(10, 3, 2, seed=0)
    _fill(buf, 25)
    assert buf.size == 10 and buf.ptr == 5
    assert sorted(buf.reward.tolist()) == list(range(15, 25))
    b = buf.sample(64)
    assert b.obs.shape == (64, 3) and b.action.shape == (64, 2) and b.reward.shape == (64,)
    assert torch.equal(b.obs[:, 0], b.reward) and torch.equal(b.action[:, 0], -b.reward)
    assert torch.equal(b.next_obs, b.obs + 0.5)
    assert torch.equal(b.discount, (b.reward % 7 != 0).float())


def test_replay_sampling_is_seeded_and_state_round_trips():
    a, b = ReplayBuffer(50, 3, 2, seed=1), ReplayBuffer(50, 3, 2, seed=1)
    _fill(a, 30)
    _fill(b, 30)
    assert torch.equal(a.sample(8).obs, b.sample(8).obs)
    c = ReplayBuffer(50, 3, 2, seed=99)
    c.load_state_dict(a.state_dict())
    assert torch.equal(c.sample(8).obs, a.sample(8).obs)


def test_replay_refuses_empty_and_impossible_sizes():
    with pytest.raises(RuntimeError):
        ReplayBuffer(5, 1, 1, 0).sample(1)
    with pytest.raises(ValueError):
        ReplayBuffer(0, 1, 1, 0)
    with pytest.raises(BufferTooLargeError, match="lower its size"):
        ReplayBuffer(10**13, 67, 21, 0)


@settings(max_examples=60, deadline=None)
@given(cap=st.integers(1, 20),
       steps=st.lists(st.tuples(st.integers(0, 45), st.booleans()), min_size=1, max_size=10))
def test_device_mirror_follows_the_buffer_incrementally(cap, steps):
    """The GPU copy's update logic, run with a CPU "device" (a real copy: copy=True)."""
    buf = ActionBuffer(cap, 2)
    mirror = DeviceMirror(buf, "cpu")
    total = 0
    for m, sync in steps:  # add m actions (more than cap included), sync only sometimes
        buf.add(torch.arange(total, total + m, dtype=torch.float32)[:, None].expand(m, 2))
        total += m
        if sync:
            got = mirror.sync()
            assert got.data_ptr() != buf.data.data_ptr()  # a copy, not the buffer itself
            assert torch.equal(got, buf.actions)
    state = buf.state_dict()
    other = ActionBuffer(cap, 2)
    other.add(-torch.ones(cap, 2))  # different contents, then the checkpoint is loaded
    other.load_state_dict(state)
    m2 = DeviceMirror(other, "cpu")
    m2.sync()
    other.data.zero_()  # a write that bypasses add(): reset() makes the next sync recopy
    m2.reset()
    assert torch.equal(m2.sync(), other.actions)


@given(cap=st.integers(1, 20), chunks=st.lists(st.integers(1, 30), min_size=1, max_size=8))
def test_action_buffer_keeps_exactly_the_newest(cap, chunks):
    buf = ActionBuffer(cap, 1)
    history, seen = [], 0
    for m in chunks:
        vals = np.arange(len(history), len(history) + m, dtype=np.float32)[:, None]
        buf.add(vals)
        history.extend(vals[:, 0].tolist())
        new_slots = buf.slots_since(seen)
        expect_new = history[max(seen, len(history) - cap):]
        assert buf.data[new_slots, 0].tolist() == expect_new
        seen = buf.count
    assert buf.count == len(history) and buf.size == min(cap, len(history))
    assert sorted(buf.actions[:, 0].tolist()) == history[-cap:]


def test_action_buffer_state_round_trip():
    buf = ActionBuffer(4, 2)
    buf.add(np.arange(12, dtype=np.float32).reshape(6, 2))
    other = ActionBuffer(4, 2)
    other.load_state_dict(buf.state_dict())
    assert torch.equal(other.actions, buf.actions) and other.ptr == buf.ptr
    with pytest.raises(ValueError):
        ActionBuffer(5, 2).load_state_dict(buf.state_dict())


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 25), min_size=1, max_size=6), st.integers(1, 30))
def test_replay_add_batch_equals_one_add_per_row_and_resize_keeps_the_newest(sizes, new_cap):
    one, many = ReplayBuffer(10, 3, 2, seed=0), ReplayBuffer(10, 3, 2, seed=0)
    i = 0
    for m in sizes:
        rows = torch.arange(i, i + m, dtype=torch.float32)
        obs, act = rows[:, None].expand(-1, 3), -rows[:, None].expand(-1, 2)
        many.add_batch(obs, act, rows, torch.ones(m), obs + 0.5)
        for r in range(m):
            one.add(obs[r].numpy(), act[r].numpy(), float(rows[r]), 1.0, obs[r].numpy() + 0.5)
        i += m
    assert (many.ptr, many.size) == (one.ptr, one.size)
    for name in ("obs", "action", "reward", "discount", "next_obs"):
        assert torch.equal(getattr(many, name), getattr(one, name)), name
    newest = many.reward[many.time_order()].tolist()
    assert newest == list(range(i - many.size, i))  # oldest first
    many.resize(new_cap)
    assert many.capacity == new_cap and many.reward[:many.size].tolist() == newest[-new_cap:]
    many.add_batch(obs[:1], act[:1], torch.tensor([99.0]), torch.ones(1), obs[:1])
    assert many.reward[many.time_order()].tolist()[-1] == 99.0  # appended after them


def test_sample_draws_the_rows_tensor_indexing_would_and_add_paths_agree():
    buf = ReplayBuffer(40, 3, 2, seed=5)
    _fill(buf, 55)  # wrapped around
    state = buf.generator.get_state()
    b = buf.sample(16)
    buf.generator.set_state(state)
    idx = torch.randint(0, buf.size, (16,), generator=buf.generator)
    for name, got in zip(("obs", "action", "reward", "discount", "next_obs"), b.tensors()):
        assert torch.equal(got, getattr(buf, name)[idx]), name
        assert got.is_contiguous() and got.dtype == torch.float32
    buf.resize(20)  # new storage: add must write into it, not the old one
    buf.add(np.full(3, 7, np.float32), np.full(2, 8, np.float32), 9.0, 1.0,
            np.full(3, 10, np.float32))
    newest = buf.time_order()[-1]
    assert buf.reward[newest] == 9.0 and buf.next_obs[newest].tolist() == [10.0] * 3
    one, many = ActionBuffer(3, 2), ActionBuffer(3, 2)
    acts = np.arange(10, dtype=np.float32).reshape(5, 2)
    for a in acts:
        one.add(a)  # the single-action path
    many.add(acts)
    assert torch.equal(one.data, many.data)
    assert (one.ptr, one.size, one.count) == (many.ptr, many.size, many.count)
