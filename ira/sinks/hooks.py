"""The evaluation hooks: what the Trainer asks for around each evaluation.

- `episodes_to_record(trainer)`: how many evaluation episodes come back in full; also
  reads, once, what the sinks need from the evaluation environment (its control timestep
  and the 3D scene description);
- `render_fn(trainer)`: a per-step renderer on the evaluations that are due (else None),
  its frames spread over the whole episode (`render.FrameSchedule`);
- `bodies_fn(trainer)`: per-step world poses of every body, when the 3D scene is on;
- `after_evaluation(trainer, clock)`: retrieval probes — a few states drawn once per run
  from the replay buffer; at each probed evaluation pi(s), the critics' Q(s, pi(s)), and
  when the algorithm retrieves, the k neighbours, their distances and target-Q, a_opt and
  a_sub, sent to the logger as `logger.probe(clock, data)`;
- `state_dict()` / `load_state_dict()`: the probe states, so a resumed run keeps them.

Work that no sink consumes is skipped: no rendering or poses without a sink that stores
them, no probes without Rerun.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ira.logger import Clock
from ira.sinks.render import FrameSchedule
from ira.sinks.scene import Scene
from ira.sinks.settings import Settings

PROBE_SEED_OFFSET = 20_000  # the probe draw's RNG is seeded with seed + this


class EvalHooks:
    def __init__(self, settings: Settings, seed: int):
        self.settings = settings
        self.seed = seed
        self.schedule = FrameSchedule(settings.render)
        self.control_timestep: float | None = None  # seconds per simulator frame
        self.scene: Scene | None = None
        self.episode_frames: int | None = None  # an evaluation episode's frames at most
        self.probe_obs: np.ndarray | None = None  # [P, O] float32, drawn once per run

    @property
    def wants_poses(self) -> bool:
        return self.settings.scene and (self.settings.rerun or self.settings.mcap)

    @property
    def wants_probes(self) -> bool:
        return self.settings.probes.num > 0 and self.settings.rerun

    def episodes_to_record(self, trainer) -> int:
        env = trainer.eval_env
        if self.control_timestep is None:
            self.control_timestep = control_timestep(env)
            steps = episode_steps(env)
            self.episode_frames = None if steps is None else steps * env.action_repeat
        if self.scene is None and self.wants_poses:
            self.scene = Scene.from_model(env.physics.model)
        return self.settings.record_episodes

    def render_fn(self, trainer):
        if not self.settings.wants_images:
            return None
        if not self.schedule.evaluation_due(len(trainer.state.evals)):
            return None
        return self.schedule.render_fn(episode_steps(trainer.eval_env))

    def bodies_fn(self, trainer):
        if not self.wants_poses:
            return None

        def bodies(env) -> tuple[np.ndarray, np.ndarray]:
            """World poses now: pos [nbody, 3], quat [nbody, 4] (MuJoCo's wxyz)."""
            data = env.physics.data
            return data.xpos.copy(), data.xquat.copy()

        return bodies

    # ------------------------------------------------------------------ probes
    def after_evaluation(self, trainer, clock: Clock) -> None:
        if not self.wants_probes or trainer.replay is None:  # PPO keeps no replay buffer
            return
        if not self.schedule_probe(len(trainer.state.evals) - 1):
            return
        if self.probe_obs is None:
            self.probe_obs = draw_probes(trainer.replay, self.settings.probes.num,
                                         self.seed + PROBE_SEED_OFFSET)
            if self.probe_obs is None:
                return
        trainer.logger.probe(clock, probe(trainer.agent, self.probe_obs))

    def schedule_probe(self, evaluation: int) -> bool:
        return evaluation % self.settings.probes.every_evals == 0

    def state_dict(self) -> dict[str, Any]:
        return {"probe_obs": None if self.probe_obs is None
                else torch.from_numpy(self.probe_obs.copy())}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        obs = state.get("probe_obs")
        self.probe_obs = None if obs is None else obs.numpy().astype(np.float32)


def episode_steps(env) -> int | None:
    """Policy steps in one episode of an env (`ira.envs`): its step limit over the action
    repeat; None without a time limit."""
    return env.episode_steps


def control_timestep(env) -> float:
    """Seconds per simulator frame of an env (`ira.envs`; dm_control's control timestep)."""
    return env.control_timestep


def draw_probes(replay, num: int, seed: int) -> np.ndarray | None:
    """`num` distinct stored observations [num, O] (fewer if the buffer holds fewer)."""
    if replay.size == 0:
        return None
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(replay.size, size=min(num, replay.size), replace=False))
    return replay.obs[torch.from_numpy(idx)].numpy().astype(np.float32)


@torch.no_grad()
def probe(agent, probe_obs: np.ndarray) -> dict[str, np.ndarray]:
    """Retrieval diagnostics at probe states [P, O].

    Returns obs [P, O], pi [P, A], q_pi [P, E]; when the agent retrieves (and its buffer
    holds more than k actions): neighbours [P, K, A], distances [P, K], a_opt [P, A], and for
    K > 1 target_q [P, K], opt [P], sub [P] (indices into K), a_sub [P, A].
    """
    obs = torch.from_numpy(probe_obs).to(agent.device)
    pi = agent.actor(obs)
    out = {"obs": probe_obs, "pi": pi, "q_pi": agent.q_values(obs, pi).T}
    if agent.uses_retrieval and agent.action_buffer.size > agent.k:
        nb = agent.retrieve(obs, pi)
        for key in ("neighbours", "distances", "a_opt", "target_q", "opt", "sub", "a_sub"):
            if key in nb:
                out[key] = nb[key]
    return {k: v.cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in out.items()}
