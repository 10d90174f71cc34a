"""Environments behind a small, flat, float32 interface: dm_control's suite here, Gymnasium's
MuJoCo tasks in `ira/gym_envs.py` (`env.suite`); `make` builds either from the config.

Conventions (see WORKSPACE.md):
- observations are the suite's observation dict flattened in key order, as float32;
- the agent acts in [-1, 1]^act_dim; actions are rescaled to the task's bounds;
- one policy step repeats the action `action_repeat` times, summing the rewards;
- `discount` is the product of the suite's per-frame discounts: 1.0 on ordinary steps and
  at the time limit (a truncation, which must be bootstrapped through), 0.0 only at a real
  termination.
"""

from __future__ import annotations

import numpy as np

from ira.env_api import Env, Step, UnknownTaskError  # noqa: F401 (re-exported: envs.Step, ...)

SUITES = ("dmc", "gym")


def check(suite: str, domain: str, task: str) -> None:
    """Raises UnknownTaskError unless the suite has the task (imports only its registry)."""
    if suite == "gym":
        from ira import gym_envs

        gym_envs.check_task(domain, task)
    elif suite == "dmc":
        check_task(domain, task)
    else:
        raise UnknownTaskError(f"unknown env.suite {suite!r}: set --config.env.suite to one of "
                               f"{', '.join(SUITES)}")


def make(env_config, seed: int):
    """The environment `env_config` (a config's `env` group) names, seeded with `seed`."""
    kind = DMCEnv
    if env_config.suite == "gym":
        from ira.gym_envs import GymEnv as kind
    return kind(env_config.domain, env_config.task, seed, env_config.action_repeat,
                env_config.time_limit)


# dm_control's suite.ALL_TASKS by domain (dm-control 1.0.52, requirements.lock), so that
# checking a config's task (configlib.validate) imports neither dm_control nor MuJoCo
# (2-4 s); tests/test_envs.py checks it against the installed suite.
DMC_TASKS: dict[str, tuple[str, ...]] = {
    "acrobot": ("swingup", "swingup_sparse"),
    "ball_in_cup": ("catch",),
    "cartpole": ("balance", "balance_sparse", "swingup", "swingup_sparse",
                 "two_poles", "three_poles"),
    "cheetah": ("run",),
    "dog": ("stand", "walk", "trot", "run", "fetch"),
    "finger": ("spin", "turn_easy", "turn_hard"),
    "fish": ("upright", "swim"),
    "hopper": ("stand", "hop"),
    "humanoid": ("stand", "walk", "run", "run_pure_state"),
    "humanoid_CMU": ("stand", "walk", "run"),
    "lqr": ("lqr_2_1", "lqr_6_2"),
    "manipulator": ("bring_ball", "bring_peg", "insert_ball", "insert_peg"),
    "pendulum": ("swingup",),
    "point_mass": ("easy", "hard"),
    "quadruped": ("walk", "run", "escape", "fetch"),
    "reacher": ("easy", "hard"),
    "stacker": ("stack_2", "stack_4"),
    "swimmer": ("swimmer6", "swimmer15"),
    "walker": ("stand", "walk", "run"),
}


def known_tasks() -> list[tuple[str, str]]:
    """dm_control's suite tasks, (domain, task) in the suite's order."""
    return [(domain, task) for domain, tasks in DMC_TASKS.items() for task in tasks]


def check_task(domain: str, task: str) -> None:
    tasks = known_tasks()
    if (domain, task) in tasks:
        return
    domains = sorted({d for d, _ in tasks})
    if domain not in domains:
        raise UnknownTaskError(
            f"unknown dm_control domain {domain!r}: set --config.env.domain to one of "
            f"{', '.join(domains)}")
    choices = sorted(t for d, t in tasks if d == domain)
    raise UnknownTaskError(
        f"unknown task {task!r} for domain {domain!r}: set --config.env.task to one of "
        f"{', '.join(choices)}")


class DMCEnv:
    """One dm_control suite task with flat float32 observations and actions in [-1, 1]."""

    def __init__(self, domain: str, task: str, seed: int, action_repeat: int = 1,
                 time_limit: float | None = None):
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        check_task(domain, task)
        from dm_control import suite

        task_kwargs = {"random": seed}
        if time_limit is not None:
            task_kwargs["time_limit"] = time_limit
        self.domain, self.task = domain, task
        self.action_repeat = int(action_repeat)
        self._env = suite.load(domain, task, task_kwargs=task_kwargs)
        spec = self._env.action_spec()
        self._low = spec.minimum.astype(np.float64)
        self._high = spec.maximum.astype(np.float64)
        self.act_dim = int(spec.shape[0])
        self._obs_keys = list(self._env.observation_spec().keys())
        self.obs_dim = int(sum(int(np.prod(s.shape)) for s in
                               self._env.observation_spec().values()))

    @property
    def physics(self):
        return self._env.physics

    def _flat(self, observation) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k], dtype=np.float32).reshape(-1) for k in self._obs_keys])

    def reset(self) -> np.ndarray:
        """Starts an episode; returns the first observation [obs_dim]."""
        return self._flat(self._env.reset().observation)

    def step(self, action: np.ndarray) -> Step:
        """Applies `action` ([act_dim] in [-1, 1]) for `action_repeat` frames."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward, discount, frames = 0.0, 1.0, 0
        for _ in range(self.action_repeat):
            ts = self._env.step(scaled)
            reward += ts.reward or 0.0
            discount *= 1.0 if ts.discount is None else float(ts.discount)
            frames += 1
            if ts.last():
                break
        return Step(self._flat(ts.observation), float(reward), float(discount), ts.last(),
                    frames)

    @property
    def control_timestep(self) -> float:
        """Seconds of simulated time per simulator frame."""
        return float(self._env.control_timestep())

    @property
    def task_random(self) -> np.random.RandomState:
        """The task's RNG: with it restored, the next reset() starts the same episode."""
        return self._env.task.random

    def rng_state(self) -> list:
        """The task RNG's state as plain data (for checkpoints)."""
        from ira import checkpoint

        return checkpoint.random_state_to_plain(self.task_random)

    def set_rng_state(self, plain: list) -> None:
        from ira import checkpoint

        checkpoint.random_state_from_plain(self.task_random, plain)

    @property
    def episode_steps(self) -> int | None:
        """Policy steps in one episode (the suite's step limit in frames over the action
        repeat); None without a time limit."""
        import math

        limit = getattr(self._env, "_step_limit", None)
        if limit is None or not math.isfinite(limit):
            return None
        return math.ceil(limit / self.action_repeat)

    def render(self, height: int, width: int, camera_id: int | str = 0) -> np.ndarray:
        """An RGB frame [height, width, 3] uint8 from the off-screen renderer."""
        return self._env.physics.render(height=height, width=width, camera_id=camera_id)

    def close(self) -> None:
        """Frees the physics (and its GL context) before interpreter shutdown."""
        env, self._env = self._env, None
        if env is not None:
            try:
                env.physics.free()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
            env.close()
