"""Gymnasium's MuJoCo tasks (the paper's own benchmark) behind `ira.envs`' interface.

The paper evaluates on Gym MuJoCo v3 (HalfCheetah, Hopper, Walker2d, Ant, Humanoid, Reacher,
InvertedPendulum, InvertedDoublePendulum). v3 needs mujoco-py, which no longer installs;
Gymnasium's v5 versions run on the `mujoco` bindings this project pins, with the same
models and rewards up to v5's fixes (Gymnasium's changelog). A config names the task as
`env.suite = "gym"`, `env.domain = "HalfCheetah"`, `env.task = "v5"` (the id is
`<domain>-<task>`), so run directories read `HalfCheetah-v5/<algorithm>/seed<k>`.

Semantics (the same `Step` as the dm_control envs; WORKSPACE.md, "Gymnasium tasks"):
- observations float32 (Gymnasium's are float64);
- the agent acts in [-1, 1]^A, rescaled to the task's bounds (Humanoid +-0.4,
  InvertedPendulum +-3, the others +-1);
- `terminated` (the body fell, the pendulum dropped) gives discount 0: no bootstrap;
  `truncated` (the time limit, 1000 steps; Reacher's 50) gives discount 1: the target
  bootstraps through it, as Fujimoto's TD3 does (`done_bool` is 0 at the time limit);
- one `reset(seed=seed)` when the env is built seeds the task's generator
  (`np_random`, PCG64); every episode after that draws its start from it, so the generator's
  state at an episode's start (`rng_state`) reproduces the episode, and a checkpoint taken
  mid-episode resumes bit-identically by replaying its actions (MuJoCo is deterministic).
- `env.time_limit` (seconds, as for dm_control) replaces Gymnasium's step limit by
  ceil(time_limit / dt) steps.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np

from ira.env_api import Step, UnknownTaskError

# The paper's eight tasks, in its Table's order.
PAPER_TASKS = ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid", "Reacher",
               "InvertedPendulum", "InvertedDoublePendulum")


# Gymnasium's MuJoCo tasks that build on the installed `mujoco` (v4 and v5; gymnasium 1.4.0,
# requirements.lock), so that checking a config's task (configlib.validate) imports neither
# Gymnasium nor MuJoCo; tests/test_gym_envs.py checks it against the installed registry.
GYM_TASKS: dict[str, tuple[str, ...]] = {
    domain: ("v4", "v5") for domain in (
        "Ant", "HalfCheetah", "Hopper", "Humanoid", "HumanoidStandup",
        "InvertedDoublePendulum", "InvertedPendulum", "Pusher", "Reacher", "Swimmer",
        "Walker2d")
}


def known_tasks() -> list[str]:
    """Ids of Gymnasium's MuJoCo tasks that build on the installed `mujoco` (v4 and v5)."""
    return sorted(f"{domain}-{v}" for domain, versions in GYM_TASKS.items() for v in versions)


def check_task(domain: str, task: str) -> None:
    """`<domain>-<task>` names a Gymnasium MuJoCo task (e.g. HalfCheetah and v5); finds
    gymnasium without importing it."""
    if importlib.util.find_spec("gymnasium") is None:
        raise UnknownTaskError("env.suite=gym needs gymnasium, which is not installed: "
                               "./run installs requirements.txt (gymnasium[mujoco])")
    tasks = known_tasks()
    if f"{domain}-{task}" in tasks:
        return
    names = sorted({t.rsplit("-", 1)[0] for t in tasks})
    if domain not in names:
        raise UnknownTaskError(f"unknown Gymnasium MuJoCo task {domain!r}: set "
                               f"--config.env.domain to one of {', '.join(names)}")
    versions = sorted(t.rsplit("-", 1)[1] for t in tasks if t.rsplit("-", 1)[0] == domain)
    raise UnknownTaskError(f"unknown version {task!r} of {domain}: set --config.env.task to "
                           f"one of {', '.join(versions)}")


def terminates(domain: str) -> bool:
    """Whether the task's episodes can end before the time limit (a termination)."""
    return domain not in ("HalfCheetah", "Reacher", "Swimmer", "Pusher")


class _Physics:
    """What the sinks read of a dm_control `Physics`: the raw MjModel and MjData."""

    def __init__(self, model, data):
        self.model, self.data = model, data


class GymEnv:
    """One Gymnasium MuJoCo task with float32 observations and actions in [-1, 1]."""

    def __init__(self, domain: str, task: str, seed: int, action_repeat: int = 1,
                 time_limit: float | None = None):
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        check_task(domain, task)
        import gymnasium

        self.domain, self.task = domain, task
        self.action_repeat = int(action_repeat)
        env_id = f"{domain}-{task}"
        spec = gymnasium.spec(env_id)
        limit = spec.max_episode_steps
        if time_limit is not None:
            probe = gymnasium.make(env_id, disable_env_checker=True)
            limit = max(1, math.ceil(time_limit / probe.unwrapped.dt - 1e-9))
            probe.close()
        self._env = gymnasium.make(env_id, max_episode_steps=limit,
                                   disable_env_checker=True)
        self._step_limit = limit  # Gymnasium steps (this project's frames) per episode
        space = self._env.action_space
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        self.act_dim = int(space.shape[0])
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self._env.reset(seed=int(seed))  # seeds np_random; episodes start from reset()
        self._renderers: dict = {}
        self._camera = None

    @property
    def unwrapped(self):
        return self._env.unwrapped

    @property
    def physics(self) -> _Physics:
        return _Physics(self.unwrapped.model, self.unwrapped.data)

    @property
    def episode_steps(self) -> int | None:
        """Policy steps in one episode at most (the step limit over the action repeat)."""
        return math.ceil(self._step_limit / self.action_repeat)

    @property
    def control_timestep(self) -> float:
        """Seconds of simulated time per Gymnasium step (its `dt`: frame_skip MuJoCo steps)."""
        return float(self.unwrapped.dt)

    def reset(self) -> np.ndarray:
        """Starts an episode; returns the first observation [obs_dim] float32."""
        obs, _ = self._env.reset()
        return np.asarray(obs, dtype=np.float32).reshape(-1)

    def step(self, action: np.ndarray) -> Step:
        """Applies `action` ([act_dim] in [-1, 1]) for `action_repeat` Gymnasium steps."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward, frames, terminated, truncated = 0.0, 0, False, False
        for _ in range(self.action_repeat):
            obs, r, terminated, truncated, _ = self._env.step(scaled)
            reward += float(r)
            frames += 1
            if terminated or truncated:
                break
        return Step(np.asarray(obs, dtype=np.float32).reshape(-1), float(reward),
                    0.0 if terminated else 1.0, bool(terminated or truncated), frames)

    def rng_state(self) -> dict:
        """The task generator's state (PCG64's 128-bit words as decimal strings, which
        `torch.load(weights_only=True)` reads back)."""
        state = self.unwrapped.np_random.bit_generator.state
        return {"bit_generator": state["bit_generator"],
                "state": {k: str(v) for k, v in state["state"].items()},
                "has_uint32": int(state["has_uint32"]), "uinteger": int(state["uinteger"])}

    def set_rng_state(self, plain: dict) -> None:
        gen = self.unwrapped.np_random.bit_generator
        if plain["bit_generator"] != gen.state["bit_generator"]:
            raise ValueError(f"the checkpoint's task generator is {plain['bit_generator']}, "
                             f"this env's {gen.state['bit_generator']}")
        gen.state = {"bit_generator": plain["bit_generator"],
                     "state": {k: int(v) for k, v in plain["state"].items()},
                     "has_uint32": int(plain["has_uint32"]),
                     "uinteger": int(plain["uinteger"])}

    def _free_camera(self):
        """Gymnasium's default view of the task (its `default_camera_config`), tracking the
        body it names (else the root body) so that a running body stays in the frame."""
        import mujoco

        if self._camera is None:
            model = self.unwrapped.model
            cam = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(model, cam)
            config = dict(getattr(self.unwrapped.mujoco_renderer, "default_cam_config", None)
                          or {"distance": 4.0})  # InvertedDoublePendulum has none
            for key, value in config.items():
                if isinstance(value, np.ndarray):
                    getattr(cam, key)[:] = value
                else:
                    setattr(cam, key, value)
            track = int(config.get("trackbodyid", 1 if model.nbody > 1 else 0))
            if track > 0:
                cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
                cam.trackbodyid = track
            self._camera = cam
        return self._camera

    def render(self, height: int, width: int, camera_id: int | str = -1) -> np.ndarray:
        """An RGB frame [height, width, 3] uint8 from MuJoCo's off-screen renderer (the GL
        backend `ira.rendering` chose); camera -1: Gymnasium's default view, tracking."""
        import mujoco

        model, data = self.unwrapped.model, self.unwrapped.data
        key = (height, width)
        if key not in self._renderers:
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, height)
            self._renderers[key] = mujoco.Renderer(model, height=height, width=width)
        renderer = self._renderers[key]
        camera = self._free_camera() if camera_id in (-1, None) else camera_id
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()

    def close(self) -> None:
        """Frees the renderers (and their GL contexts) and the env."""
        for renderer in self._renderers.values():
            try:
                renderer.close()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        self._renderers = {}
        env, self._env = self._env, None
        if env is not None:
            env.close()
