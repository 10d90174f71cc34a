"""The training loop: act, store, update, evaluate, checkpoint.

A checkpoint can be taken after any step. The environment's state is never snapshotted:
the checkpoint holds the task's RNG as it was before the current episode's reset and the
actions taken since, and resuming resets with that RNG and replays the actions (MuJoCo is
deterministic), which rebuilds the physics, including the solver's warm start, bit for bit;
the replayed observation is checked against the saved one. That makes a resumed run
continue bit-identically whether it was stopped mid-episode (SIGINT, SIGTERM, the
wall-clock checkpoint) or at the episode boundary after `checkpoint_every` steps.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any

import numpy as np
import torch

from ira import algorithms, configlib, envs, faults
from ira import checkpoint as ckpt
from ira import metric_keys as mk
from ira.buffers import ActionBuffer, ReplayBuffer
from ira.evaluation import evaluate, value_gap
from ira.logger import Clock, Logger

EVAL_SEED_OFFSET = 10_000  # the evaluation env's seed is seed + this


class NonFiniteError(FloatingPointError):
    """A loss, a weight or an observation became NaN or infinite."""


class Interrupted(Exception):
    """SIGINT/SIGTERM asked the run to stop; a checkpoint was written at `step`."""

    def __init__(self, signum: int, step: int):
        super().__init__(f"signal {signum} at step {step}")
        self.signum, self.step = signum, step


@dataclasses.dataclass
class RunState:
    """Counters that a checkpoint restores."""

    step: int = 0  # policy steps taken
    frame: int = 0  # simulator frames
    episode: int = 0  # training episodes finished
    evals: list = dataclasses.field(default_factory=list)  # [step, frame, mean, std]
    wall_offset: float = 0.0  # wall seconds spent before this process started


def build_index(config, action_buffer: ActionBuffer, device: torch.device):
    from ira.retrieval import KNNIndex

    return KNNIndex(action_buffer, metric=config.ira.metric, device=device,
                    backend=config.ira.retrieval_backend)


class Trainer:
    def __init__(self, config, workdir: str, seed: int, device: torch.device, logger: Logger,
                 hooks=None, raw_config: dict | None = None):
        self.config, self.workdir, self.seed, self.device = config, workdir, seed, device
        self.raw_config = raw_config if raw_config is not None else config.to_dict()
        self.logger = logger
        self.hooks = hooks  # optional extra evaluation recording (rendering, 3D scene)
        self.spec = configlib.spec_of(config)
        env_cfg = config.env
        self.env = envs.make(env_cfg, seed)
        self.eval_env = envs.make(env_cfg, seed + EVAL_SEED_OFFSET)
        self._build_learner(self.env.obs_dim, self.env.act_dim)
        # A learner that adapts while it acts (ALH's hypothesis) is told every transition.
        self._observes = self.agent.adapts
        self.rng = np.random.default_rng(seed + 3)  # random start actions and exploration
        self.state = RunState()
        self._obs: np.ndarray | None = None  # None: the next step starts with a reset
        self._episode_return = 0.0
        self._episode_start_rng: list | None = None  # the task RNG before this episode's reset
        self._episode_actions: list[np.ndarray] = []  # actions taken in this episode
        self._start_wall = time.time()
        self._last_checkpoint_time = time.monotonic()
        self._stop_signal: int | None = None
        self._last_progress = 0.0
        self._retrieving = False  # the action buffer holds more than k (said once in the log)

    def _build_learner(self, obs_dim: int, act_dim: int) -> None:
        """The replay buffer, IRA's action buffer and index, and the off-policy learner that
        ira/algorithms.py names for the algorithm (`ira.ppo.PPOTrainer` and
        `ira.mbpo.MBPOTrainer` override this)."""
        config, seed, device = self.config, self.seed, self.device
        self.replay = ReplayBuffer(config.agent.replay_size, obs_dim, act_dim, seed + 2)
        self.action_buffer = index = None
        if self.spec.retrieval:
            self.action_buffer = ActionBuffer(config.ira.buffer_size, act_dim)
            index = build_index(config, self.action_buffer, device)
        self.agent = algorithms.build_agent(config, obs_dim, act_dim, seed, device,
                                            self.action_buffer, index)

    # ------------------------------------------------------------------ clock
    def clock(self) -> Clock:
        return Clock(self.state.step, self.state.frame, self.agent.num_updates,
                     self.state.wall_offset + time.time() - self._start_wall)

    # ------------------------------------------------------------------ loop
    def request_stop(self, signum: int) -> None:
        """Called from a signal handler: checkpoint after the current step and stop."""
        self._stop_signal = signum

    def run(self) -> dict[str, Any]:
        """Trains to `num_steps`, evaluating at the end of the budget if the last step was not
        an evaluation step; raises `Interrupted` after checkpointing if asked to stop."""
        c = self.config
        wall_every = c.checkpoint_minutes * 60.0
        while self.state.step < c.num_steps:
            self._stop_if_asked()
            self._env_step()
            self._learn()
            if self.state.step % c.eval_every == 0:
                self.run_evaluation()
            now = time.monotonic()
            if (self._obs is None and self._checkpoint_due()) or (
                    wall_every > 0 and now - self._last_checkpoint_time >= wall_every):
                self.save_checkpoint()
            if now - self._last_progress >= 0.5:
                self._last_progress = now
                self._progress()
        if not self.state.evals or self.state.evals[-1][0] != self.state.step:
            self.run_evaluation()  # the score always covers the end of the budget
        if self._last_checkpoint_step != self.state.step or not ckpt.exists(self.workdir):
            self.save_checkpoint()
        self._progress()
        return self.summary()

    def _progress(self) -> None:
        last = self.state.evals[-1][2] if self.state.evals else None
        self.logger.progress(self.clock(), {"last_eval": last, "score": self.score()})

    def _stop_if_asked(self) -> None:
        if self._stop_signal is not None:
            if self._last_checkpoint_step != self.state.step or not ckpt.exists(self.workdir):
                self.save_checkpoint()
            raise Interrupted(self._stop_signal, self.state.step)

    def _learn(self) -> None:
        """After each policy step: `updates_per_step` updates once past `start_steps`."""
        c = self.config
        if self.state.step <= c.start_steps:
            return
        if self.action_buffer is not None and not self._retrieving:
            self._note_retrieval()
        for _ in range(c.updates_per_step):
            want = (self.agent.num_updates + 1) % c.log_every == 0
            metrics = self.agent.update(self._sample_batch(), want)
            if metrics is not None:
                self._log_train(metrics)
            faults.kill_if("update")
            faults.signal_if("update")

    def _note_retrieval(self) -> None:
        """One log line when the retrieval terms start acting (the explored-action buffer
        holds more than k actions); until then the updates are TD3's."""
        k, size = self.config.ira.k, self.action_buffer.size
        if size <= k or self.agent.num_updates < self.config.ira.warmup_updates:
            return
        self._retrieving = True
        self.logger.text(self.clock(), f"retrieval starts at step {self.state.step}: the "
                         f"action buffer holds {size} > k = {k} actions")

    def _sample_batch(self):
        """The minibatch of one update (MBPO's trainer mixes in model data)."""
        return self.replay.sample(self.config.agent.batch_size, self.device)

    def _choose_action(self, obs: np.ndarray) -> np.ndarray:
        """Uniform random for the first `start_steps` steps, then the learner's exploration."""
        if self.state.step < self.config.start_steps:
            return self.rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
        return self.agent.act(obs, self.rng)

    def _store(self, obs: np.ndarray, action: np.ndarray, step) -> None:
        """Keeps the transition (obs, action, step's reward / discount / next obs)."""
        self.replay.add(obs, action, step.reward, step.discount, step.obs)
        if self.action_buffer is not None and self.config.ira.buffer_fill == "env":
            self.action_buffer.add(action)

    def _env_step(self) -> None:
        if self._obs is None:
            self._episode_start_rng = self.env.rng_state()
            self._episode_actions = []
            self._obs = self.env.reset()
            self._episode_return = 0.0
        obs = self._obs
        action = self._choose_action(obs)
        if not np.all(np.isfinite(action)):
            raise NonFiniteError(
                f"the policy produced a non-finite action at step {self.state.step}: lower "
                f"the learning rates or the loss weights; {self.checkpoint_note()}")
        try:
            step = self.env.step(action)
        except Exception as e:  # dm_control raises PhysicsError on a diverged simulation
            if type(e).__name__ != "PhysicsError":
                raise
            raise NonFiniteError(f"the simulation diverged at step {self.state.step} ({e}); "
                                 f"{self.checkpoint_note()}") from None
        if faults.hit("obs_nan"):
            step = dataclasses.replace(step, obs=np.full_like(step.obs, np.nan))
        if not np.all(np.isfinite(step.obs)) or not np.isfinite(step.reward):
            raise NonFiniteError(
                f"the environment returned a non-finite observation or reward at step "
                f"{self.state.step}: the simulation diverged; {self.checkpoint_note()}")
        self._store(obs, action, step)
        if self._observes:
            self.agent.observe(obs, action, step.reward, step.last, evaluating=False)
        self._episode_actions.append(action.copy())
        self.state.step += 1
        self.state.frame += step.frames
        self._episode_return += step.reward
        self._obs = step.obs
        if step.last:
            self.state.episode += 1
            self.logger.scalars(self.clock(), {mk.TRAIN_EPISODE_RETURN: self._episode_return,
                                               mk.TRAIN_EPISODE: self.state.episode})
            self._obs = None

    def _log_train(self, metrics: dict[str, torch.Tensor]) -> None:
        values = {k: float(v) for k, v in metrics.items()}
        bad = [k for k, v in values.items() if not np.isfinite(v)]
        if bad or not self.agent.parameters_finite():
            raise NonFiniteError(
                f"non-finite {', '.join(bad) or 'network weights'} at update "
                f"{self.agent.num_updates}: lower the learning rates or the loss weights; "
                f"{self.checkpoint_note()}")
        now = time.time()
        if hasattr(self, "_last_rate_t"):
            dt = now - self._last_rate_t
            values[mk.PERF_UPDATES_PER_S] = (self.agent.num_updates - self._last_rate_u) / dt
        self._last_rate_t, self._last_rate_u = now, self.agent.num_updates
        self.logger.scalars(self.clock(), values)

    # ------------------------------------------------------------------ evaluation
    def run_evaluation(self) -> None:
        c = self.config
        t0 = time.time()
        hooks = self.hooks
        result = evaluate(self.agent, self.eval_env, c.eval_episodes, c.agent.discount,
                          record=hooks.episodes_to_record(self) if hooks else 1,
                          render=hooks.render_fn(self) if hooks else None,
                          bodies=hooks.bodies_fn(self) if hooks else None)
        clock = self.clock()
        self.state.evals.append([clock.step, clock.frame, result.mean, result.std])
        values = {mk.EVAL_RETURN: result.mean, mk.EVAL_RETURN_STD: result.std,
                  mk.EVAL_LENGTH: float(np.mean(result.lengths)),
                  mk.EVAL_SECONDS: time.time() - t0}
        rec = result.records[0] if result.records else None
        if rec is not None:  # the overestimation gap on the recorded episode
            min_q = rec.q.min(axis=1)
            values[mk.EVAL_Q_MEAN] = float(min_q.mean())
            values[mk.EVAL_MC_RETURN_MEAN] = float(rec.mc_return.mean())
            values[mk.EVAL_OVERESTIMATION] = float((min_q - rec.mc_return).mean())
            gap = value_gap(min_q, rec.mc_return, rec.discount, c.agent.discount)
            if gap is not None:  # only the steps whose MC return is nearly complete
                values.update({f"{mk.EVAL_HEAD_PREFIX}{k}": v for k, v in gap.items()})
        self.logger.scalars(clock, values)
        for r in result.records:
            self.logger.episode(clock, r)
        if hooks:
            hooks.after_evaluation(self, clock)

    def score(self) -> float | None:
        """Mean of the last `score_last_evals` evaluation returns (the paper's score)."""
        if not self.state.evals:
            return None
        last = self.state.evals[-self.config.score_last_evals:]
        return float(np.mean([e[2] for e in last]))

    def summary(self) -> dict[str, Any]:
        clock = self.clock()
        return {"step": clock.step, "frame": clock.frame, "updates": clock.update,
                "wall_seconds": clock.wall, "score": self.score(),
                "last_eval": self.state.evals[-1][2] if self.state.evals else None,
                "num_evals": len(self.state.evals)}

    # ------------------------------------------------------------------ checkpoints
    _last_checkpoint_step = 0

    def checkpoint_note(self) -> str:
        """What a user can rely on after a failure: the last checkpoint, if there is one."""
        if ckpt.exists(self.workdir):
            return "the last checkpoint is intact (rerun the same command to resume from it)"
        return "no checkpoint was written yet"

    def _checkpoint_due(self) -> bool:
        """A multiple of checkpoint_every was passed since the last checkpoint."""
        every = self.config.checkpoint_every
        return self.state.step // every > self._last_checkpoint_step // every

    def _episode_state(self) -> dict[str, Any] | None:
        """The current episode as the checkpoint keeps it: None at an episode boundary."""
        if self._obs is None:
            return None
        return {"start_rng": self._episode_start_rng,
                "actions": torch.from_numpy(np.stack(self._episode_actions)),
                "obs": torch.from_numpy(self._obs.copy()),
                "return": self._episode_return}

    def _replay_episode(self, episode: dict[str, Any]) -> None:
        """Rebuilds the training env mid-episode: reset with the episode's starting RNG,
        then the same actions (MuJoCo is deterministic), checked against the saved obs."""
        self.env.set_rng_state(episode["start_rng"])
        obs = self.env.reset()
        actions = episode["actions"].numpy()
        for a in actions:
            obs = self.env.step(a).obs
        if not np.array_equal(obs, episode["obs"].numpy()):
            raise ckpt.CheckpointError(
                "the checkpoint's episode could not be replayed to the same state (was "
                "dm_control or MuJoCo upgraded?): resume with the versions in meta.json, or "
                "pass --fresh")
        self._episode_start_rng = episode["start_rng"]
        self._episode_actions = list(actions)
        self._obs = obs
        self._episode_return = float(episode["return"])

    def save_checkpoint(self) -> None:
        if not self.agent.parameters_finite():
            raise NonFiniteError("network weights are not finite; the checkpoint was not "
                                 "overwritten, " + self.checkpoint_note())
        self.logger.flush()
        state = {
            "format": 1,
            "config": configlib.to_json(self.config),
            "config_raw": json.dumps(self.raw_config, sort_keys=True),
            "run": dataclasses.asdict(self.state) | {"wall_offset": self.clock().wall},
            "agent": self.agent.state_dict(),
            "replay": self.replay.state_dict() if self.replay is not None else None,
            "action_buffer": self.action_buffer.state_dict() if self.action_buffer else None,
            "rng": {"loop": ckpt.generator_state(self.rng), "global": ckpt.global_rng_state(),
                    "env": self.env.rng_state(), "eval_env": self.eval_env.rng_state()},
            "mid_episode": self._obs is not None,
            "episode": self._episode_state(),
            "logger": json.dumps(self.logger.positions()),
            "hooks": self.hooks.state_dict() if self.hooks else None,
        }
        ckpt.save(self.workdir, state)
        self._last_checkpoint_step = self.state.step
        self._last_checkpoint_time = time.monotonic()

    def load_checkpoint(self, state: dict[str, Any]) -> None:
        if state.get("format") != 1:
            raise ckpt.CheckpointError("checkpoint format not recognised: pass --fresh to start "
                                       "over in a new workdir")
        if state["mid_episode"] and state.get("episode") is None:
            raise ckpt.CheckpointError("checkpoint was taken mid-episode without the episode's "
                                       "actions, which cannot be resumed exactly: pass --fresh")
        run = state["run"]
        self.state = RunState(step=run["step"], frame=run["frame"], episode=run["episode"],
                              evals=[list(e) for e in run["evals"]],
                              wall_offset=run["wall_offset"])
        self._start_wall = time.time()
        self.agent.load_state_dict(state["agent"])
        if self.replay is not None:
            self.replay.load_state_dict(state["replay"])
        if self.action_buffer is not None:
            self.action_buffer.load_state_dict(state["action_buffer"])
            self._retrieving = self.action_buffer.size > self.config.ira.k
        self._obs = None
        if state.get("episode") is not None:
            self._replay_episode(state["episode"])
        rng = state["rng"]
        ckpt.set_generator_state(self.rng, rng["loop"])
        ckpt.set_global_rng_state(rng["global"])
        self.env.set_rng_state(rng["env"])
        self.eval_env.set_rng_state(rng["eval_env"])
        self.logger.truncate(json.loads(state["logger"]))
        if self.hooks and state.get("hooks") is not None:
            self.hooks.load_state_dict(state["hooks"])
        self._last_checkpoint_step = self.state.step
        self._last_checkpoint_time = time.monotonic()

    def close(self) -> None:
        self.env.close()
        self.eval_env.close()


def trainer_class(config) -> type[Trainer]:
    """The Trainer for the config's algorithm (ira/algorithms.py: this module's off-policy
    loop, PPO's or MBPO's)."""
    return algorithms.trainer_class(config)


def write_json(path: str, data: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)
