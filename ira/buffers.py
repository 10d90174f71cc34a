"""Preallocated replay buffer and the explored-action FIFO.

Both buffers allocate their full capacity up front, so the memory a run needs is known
(and checked) at start-up instead of growing until the machine runs out.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch


class BufferTooLargeError(MemoryError):
    """A buffer would not fit in the memory that is available."""


def check_fits(nbytes: int, what: str) -> None:
    """Fails early, with a message, when `nbytes` exceed the memory available now."""
    import psutil

    available = psutil.virtual_memory().available
    if nbytes > 0.9 * available:
        raise BufferTooLargeError(
            f"{what} needs {nbytes / 2**30:.2f} GiB but only {available / 2**30:.2f} GiB is "
            "available: lower its size in the config"
        )


@dataclasses.dataclass(frozen=True)
class Batch:
    """A minibatch of transitions; B is the batch size.

    obs: [B, obs_dim]; action: [B, act_dim]; reward: [B]; discount: [B] (0 at a true
    termination, 1 otherwise, including time-limit truncations); next_obs: [B, obs_dim].
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    discount: torch.Tensor
    next_obs: torch.Tensor

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The fields in order, uncopied (dataclasses.astuple deep-copies every tensor)."""
        return (self.obs, self.action, self.reward, self.discount, self.next_obs)


class ReplayBuffer:
    """Ring buffer of transitions (s, a, r, discount, s'), preallocated as float32 tensors."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int):
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity = int(capacity)
        self.nbytes = 4 * self.capacity * (2 * obs_dim + act_dim + 2)
        check_fits(self.nbytes, f"the replay buffer ({self.capacity} transitions)")
        # zeros, not empty: the pages are committed now, so the peak memory is reached (and a
        # shortfall shows) at start-up rather than hours into a run.
        self.obs = torch.zeros(self.capacity, obs_dim)
        self.next_obs = torch.zeros(self.capacity, obs_dim)
        self.action = torch.zeros(self.capacity, act_dim)
        self.reward = torch.zeros(self.capacity)
        self.discount = torch.zeros(self.capacity)
        self.ptr = 0
        self.size = 0
        self.generator = torch.Generator().manual_seed(seed)
        self._bind_views()

    def _bind_views(self) -> None:
        """numpy views of the storage for `add` and `sample`: a numpy row write costs ~1 us, a
        torch one ~5-25 us, and `add` runs once per environment step (`bench/loop_overhead.py`)."""
        self._views = tuple(getattr(self, name).numpy()
                            for name in ("obs", "action", "reward", "discount", "next_obs"))

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, discount: float,
            next_obs: np.ndarray) -> None:
        i = self.ptr
        v_obs, v_action, v_reward, v_discount, v_next_obs = self._views
        v_obs[i] = obs
        v_action[i] = action
        v_reward[i] = reward
        v_discount[i] = discount
        v_next_obs[i] = next_obs
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_batch(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
                  discount: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Appends m transitions at once (obs [m, O], action [m, A], reward [m], discount [m],
        next_obs [m, O]), in order; only the newest `capacity` survive when m exceeds it."""
        m = obs.shape[0]
        fields = (obs, action, reward, discount, next_obs)
        if m > self.capacity:
            fields = tuple(f[m - self.capacity:] for f in fields)
            self.ptr = (self.ptr + m - self.capacity) % self.capacity
            m = self.capacity
        first = min(m, self.capacity - self.ptr)
        for name, value in zip(("obs", "action", "reward", "discount", "next_obs"), fields):
            dest = getattr(self, name)
            value = value.to(dest.device)
            dest[self.ptr:self.ptr + first] = value[:first]
            if first < m:
                dest[:m - first] = value[first:]
        self.ptr = (self.ptr + m) % self.capacity
        self.size = min(self.size + m, self.capacity)

    def time_order(self) -> torch.Tensor:
        """Slots of the stored transitions, oldest first: [size]."""
        if self.size < self.capacity:
            return torch.arange(self.size)
        return (torch.arange(self.capacity) + self.ptr) % self.capacity

    def resize(self, capacity: int) -> None:
        """A new capacity, keeping the newest min(size, capacity) transitions (in time order
        from slot 0) and the sampling generator."""
        keep = self.time_order()[max(self.size - capacity, 0):]
        old = {name: getattr(self, name)[keep]
               for name in ("obs", "action", "reward", "discount", "next_obs")}
        check_fits(self.nbytes // self.capacity * capacity,
                   f"the replay buffer ({capacity} transitions)")
        self.nbytes = self.nbytes // self.capacity * capacity
        self.capacity = int(capacity)
        for name, value in old.items():
            full = torch.zeros((self.capacity, *value.shape[1:]))
            full[:len(keep)] = value
            setattr(self, name, full)
        self._bind_views()
        self.size = len(keep)
        self.ptr = self.size % self.capacity

    def sample(self, batch_size: int, device: torch.device | str = "cpu") -> Batch:
        """Uniform sample with replacement from the filled part of the buffer."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = torch.randint(0, self.size, (batch_size,), generator=self.generator).numpy()
        # np.take of the rows: the same copies as tensor[idx] at ~0.4x its time
        # (`bench/loop_overhead.py`).
        batch = Batch(*(torch.from_numpy(view.take(idx, axis=0)) for view in self._views))
        if torch.device(device).type != "cpu":
            batch = Batch(*(t.to(device, non_blocking=True)
                            for t in batch.tensors()))
        return batch

    def state_dict(self) -> dict:
        n = self.size
        return {
            "obs": self.obs[:n].clone(), "next_obs": self.next_obs[:n].clone(),
            "action": self.action[:n].clone(), "reward": self.reward[:n].clone(),
            "discount": self.discount[:n].clone(),
            "ptr": self.ptr, "size": self.size, "capacity": self.capacity,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"checkpointed replay capacity {state['capacity']} != configured {self.capacity}")
        n = state["size"]
        for name in ("obs", "next_obs", "action", "reward", "discount"):
            getattr(self, name)[:n] = state[name]
        self.ptr, self.size = state["ptr"], n
        self.generator.set_state(state["generator"])


class ActionBuffer:
    """FIFO of the last `capacity` actions taken in the environment (IRA's buffer A).

    `data[:size]` holds the actions in slot order, not time order: slot `i` was last written
    by insertion number `count - 1 - ((ptr - 1 - i) mod capacity)`. `count` is the total
    number of insertions ever made, which lets a retrieval index catch up incrementally
    (the slots written since it last looked are those of insertions `seen..count-1`).
    """

    def __init__(self, capacity: int, act_dim: int):
        if capacity <= 0:
            raise ValueError(f"action buffer size must be positive, got {capacity}")
        self.capacity = int(capacity)
        self.act_dim = int(act_dim)
        check_fits(4 * self.capacity * self.act_dim,
                   f"the explored-action buffer ({self.capacity} actions)")
        self.data = torch.zeros(self.capacity, self.act_dim)
        self._view = self.data.numpy()  # one action per environment step: a numpy row write
        self.ptr = 0
        self.size = 0
        self.count = 0

    def add(self, actions: torch.Tensor | np.ndarray) -> None:
        """Appends actions [m, act_dim] (or one action [act_dim]), evicting the oldest."""
        if isinstance(actions, np.ndarray) and actions.shape == (self.act_dim,):
            self._view[self.ptr] = actions
            self.ptr = (self.ptr + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
            self.count += 1
            return
        actions = torch.as_tensor(actions, dtype=torch.float32).reshape(-1, self.act_dim)
        m = actions.shape[0]
        if m > self.capacity:  # only the newest `capacity` survive
            self.count += m - self.capacity
            self.ptr = (self.ptr + m - self.capacity) % self.capacity
            actions, m = actions[-self.capacity:], self.capacity
        first = min(m, self.capacity - self.ptr)
        self.data[self.ptr:self.ptr + first] = actions[:first]
        if first < m:
            self.data[:m - first] = actions[first:]
        self.ptr = (self.ptr + m) % self.capacity
        self.size = min(self.size + m, self.capacity)
        self.count += m

    def slots_since(self, seen: int) -> torch.Tensor:
        """Slot indices written by insertions `seen..count-1` (only the surviving ones)."""
        new = min(self.count - seen, self.capacity)
        start = (self.ptr - new) % self.capacity
        return (torch.arange(new) + start) % self.capacity

    @property
    def actions(self) -> torch.Tensor:
        """The filled part, [size, act_dim] (a view, slot order)."""
        return self.data[:self.size]

    def state_dict(self) -> dict:
        return {"data": self.data[:self.size].clone(), "ptr": self.ptr, "size": self.size,
                "count": self.count, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"checkpointed action-buffer size {state['capacity']} != configured "
                f"{self.capacity}")
        self.data[:state["size"]] = state["data"]
        self.ptr, self.size, self.count = state["ptr"], state["size"], state["count"]


class DeviceMirror:
    """A copy of an ActionBuffer's `data` on another device (a GPU), kept current by copying
    only the slots written since the last `sync()` (O(new inserts) per call, not O(n)).

    Like a retrieval index it follows `buffer.add`; after `buffer.load_state_dict` (or any
    other write to `buffer.data`) call `reset()`, and the next `sync()` copies everything.
    """

    def __init__(self, buffer: ActionBuffer, device: str | torch.device):
        self.buffer = buffer
        self.device = torch.device(device)
        self.data: torch.Tensor | None = None  # [capacity, act_dim] on `device`
        self._seen = 0  # buffer.count at the last sync

    def reset(self) -> None:
        self.data = None

    def sync(self) -> torch.Tensor:
        """Brings the copy up to date; returns its filled part [size, act_dim] on `device`."""
        buf = self.buffer
        if self.data is None or buf.count < self._seen:  # first use, reset, or a new buffer
            self.data = buf.data.to(self.device, copy=True)
        elif buf.count > self._seen:
            slots = buf.slots_since(self._seen)
            self.data[slots.to(self.device)] = buf.data[slots].to(self.device)
        self._seen = buf.count
        return self.data[:buf.size]
