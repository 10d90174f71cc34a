"""The environment interface, a leaf module: what an environment returns (`Step`), what the
loop, the evaluation and the sinks use of one (`Env`), and the error for a task no suite has.
`ira/envs.py` (dm_control, and `make`) and `ira/gym_envs.py` (Gymnasium) both build on it,
so neither imports the other at module level or lazily for its types.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np


class UnknownTaskError(ValueError):
    """The (domain, task) pair is not a task of the chosen suite."""


@dataclasses.dataclass(frozen=True)
class Step:
    """What one policy step returns.

    obs: [obs_dim] float32; reward: summed over the repeated frames; discount: 0.0 at a
    termination, else 1.0; last: the episode ended (termination or time limit);
    frames: simulator frames consumed by this step.
    """

    obs: np.ndarray
    reward: float
    discount: float
    last: bool
    frames: int


class Env(Protocol):
    """What the training loop, the evaluation and the sinks use of an environment."""

    domain: str
    task: str
    action_repeat: int
    obs_dim: int
    act_dim: int

    def reset(self) -> np.ndarray: ...  # [obs_dim] float32
    def step(self, action: np.ndarray) -> Step: ...  # action [act_dim] in [-1, 1]
    def rng_state(self) -> Any: ...  # the task RNG's state, plain data (checkpoints)
    def set_rng_state(self, plain: Any) -> None: ...
    def render(self, height: int, width: int, camera_id: int | str = 0) -> np.ndarray: ...
    def close(self) -> None: ...

    @property
    def physics(self) -> Any: ...  # .model (MjModel) and .data (MjData), for the sinks

    @property
    def episode_steps(self) -> int | None: ...  # policy steps per episode at most

    @property
    def control_timestep(self) -> float: ...  # simulated seconds per frame
