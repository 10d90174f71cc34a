"""One place per algorithm: what each name means, and which code learns it.

Two tables, read by the binary, the loop, the config resolution and the native update
instead of branching on names:

- `ALGORITHMS`: each algorithm name (`--config=configs/<task>.py:<name>`) as a setting of
  the orthogonal switches (`AlgorithmSpec`: critics, d, target smoothing, the anchor, the
  retrieval, PEER's term, GAG's mu) and the learner that runs it;
- `LEARNERS`: each learner (`LearnerSpec`): the class that learns (built lazily from
  "module:Class", so importing this module imports no learner), the Trainer that drives it
  (the off-policy loop, PPO's or MBPO's), whether `ira/_update.c` implements its update and
  which of the kernel's entry points runs it, whether `agent.precision=auto` picks bf16 for
  it, and its config checks (the fields that must be positive or >= 0, and a validator).

Adding an algorithm that is a new setting of the switches is one `ALGORITHMS` entry; one
with a learner of its own is one module (its class with the `Learner` interface, a validator
if it has fields of its own) plus one `LEARNERS` entry (WORKSPACE.md, "How to add an
algorithm").
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Protocol

import numpy as np

# GAG's mu (Eq. 12) from 1.0 to 0.1: the paper's, for `ira`, `ira_ddpg` and NNTD3's anchor.
# `ira_nogag` is the named variant without GAG (mu = 0), the form issue 16's study made the
# default for a while (results/gag-scale/; issue 40 gave the name `ira` back to the paper).
PAPER_MU = (1.0, 0.1)
NOGAG_MU = (0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class AlgorithmSpec:
    """What an algorithm name means in terms of the orthogonal config switches."""

    num_critics: int  # 2: TD3's clipped double Q; 1: DDPG
    policy_delay: int  # d
    target_noise: float  # target policy smoothing std (0 for DDPG)
    anchor: str  # none | best_of_k (IRA's GAG) | nearest (NNTD3)
    retrieval: bool  # keeps an explored-action buffer and retrieves neighbours
    peer: bool = False
    learner: str = "td3"  # the LEARNERS entry that runs it
    updates_per_step: int = 1  # the default of the top-level updates_per_step
    # The anchor's strength where ira.mu_start and ira.mu_end are left at None: mu at the
    # start and at the end of its decay (the paper's; ira_nogag's: NOGAG_MU).
    mu: tuple[float, float] = PAPER_MU


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "td3": AlgorithmSpec(2, 2, 0.2, "none", False),
    "ddpg": AlgorithmSpec(1, 1, 0.0, "none", False),
    "ira": AlgorithmSpec(2, 1, 0.2, "best_of_k", True),  # the paper's IRA (GAG on)
    # IRA without GAG (mu = 0): RDE, retrieval and d = 1 remain (a named variant).
    "ira_nogag": AlgorithmSpec(2, 1, 0.2, "best_of_k", True, mu=NOGAG_MU),
    "ira_ddpg": AlgorithmSpec(1, 1, 0.0, "best_of_k", True),
    "nntd3": AlgorithmSpec(2, 2, 0.2, "nearest", True),
    "peer": AlgorithmSpec(2, 2, 0.2, "none", False, peer=True),
    # ALH (Quang & Lauw 2024) on TD3, as the authors' memTD3: d = 2, target smoothing.
    "alh": AlgorithmSpec(2, 2, 0.2, "none", False, learner="alh"),
    # SAC: twin critics, actor every update; no target actor, so no target smoothing.
    "sac": AlgorithmSpec(2, 1, 0.0, "none", False, learner="sac"),
    # PPO: none of the off-policy switches apply (its settings are under ppo.*).
    "ppo": AlgorithmSpec(1, 1, 0.0, "none", False, learner="ppo"),
    # MBPO (Janner et al. 2019): SAC's switches; 20 updates per step (their n_train_repeat
    # on Walker2d and Hopper; HalfCheetah's 40 is set in configs/cheetah.py).
    "mbpo": AlgorithmSpec(2, 1, 0.0, "none", False, learner="mbpo", updates_per_step=20),
}


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """Which code learns, how it is driven and checked."""

    agent: str  # "module:Class"; Class(config, obs_dim, act_dim, seed, device[, buffer, index])
    trainer: str = "ira.loop:Trainer"  # "module:Class", a `ira.loop.Trainer`
    # The kernel entry point (ira/_update.c) that runs its update: "td3" (upd_update) or
    # "sac" (upd_sac_update); None: the PyTorch update only.
    native: str | None = None
    # agent.precision=auto picks bf16 for it on a CPU with bf16 matrix units (the learners
    # whose whole runs were compared with fp32: results/bf16-250k/).
    auto_bf16: bool = False
    retrieval_args: bool = False  # its class takes the action buffer and the index
    positive: tuple[str, ...] = ()  # its config fields that must be > 0
    non_negative: tuple[str, ...] = ()  # ... and >= 0
    validators: tuple[str, ...] = ()  # names of `ira.configlib` checks of its own fields


_MBPO_POSITIVE = ("mbpo.ensemble_size", "mbpo.num_elites", "mbpo.model_lr",
                  "mbpo.model_batch_size", "mbpo.max_holdout", "mbpo.model_train_freq",
                  "mbpo.rollout_batch_size", "mbpo.epoch_length", "mbpo.model_retain_epochs")
LEARNERS: dict[str, LearnerSpec] = {
    # TD3 and DDPG, IRA's family, NNTD3, PEER (ira/agent.py)
    "td3": LearnerSpec("ira.agent:Agent", native="td3", auto_bf16=True, retrieval_args=True),
    # TD3 on [s, hypothesis] with the hypothesis model (ira/alh.py)
    "alh": LearnerSpec("ira.alh:ALHAgent", native="td3", validators=("_validate_alh",)),
    "sac": LearnerSpec("ira.sac:SACAgent", native="sac",
                       positive=("sac.init_temperature", "sac.temperature_lr"),
                       validators=("_validate_sac",)),
    # on-policy: its own trainer, no replay buffer
    "ppo": LearnerSpec("ira.ppo:PPOAgent", trainer="ira.ppo:PPOTrainer",
                       positive=("ppo.lr", "ppo.adam_eps", "ppo.anneal_steps",
                                 "ppo.rollout_steps", "ppo.epochs", "ppo.minibatches",
                                 "ppo.clip", "ppo.max_grad_norm", "ppo.obs_clip",
                                 "ppo.reward_clip"),
                       non_negative=("ppo.value_coef", "ppo.entropy_coef"),
                       validators=("_validate_ppo",)),
    # SAC's learner with the dynamics model, its own trainer
    "mbpo": LearnerSpec("ira.mbpo:MBPOAgent", trainer="ira.mbpo:MBPOTrainer", native="sac",
                        positive=("sac.init_temperature", "sac.temperature_lr",
                                  *_MBPO_POSITIVE),
                        non_negative=("mbpo.max_epochs_since_update",
                                      "mbpo.log_var_bound_coef"),
                        validators=("_validate_sac", "_validate_mbpo")),
}


class UnknownAlgorithm(KeyError):
    """The name is not in ALGORITHMS (configlib turns it into a one-line ConfigError)."""


def spec(name: str) -> AlgorithmSpec:
    if name not in ALGORITHMS:
        raise UnknownAlgorithm(name)
    return ALGORITHMS[name]


def learner(name: str) -> LearnerSpec:
    """The LearnerSpec of the algorithm `name`."""
    return LEARNERS[spec(name).learner]


def _resolve(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def trainer_class(config) -> type:
    """The Trainer for the config's algorithm: the off-policy loop, PPO's or MBPO's."""
    return _resolve(learner(config.algorithm).trainer)


def agent_class(config) -> type:
    return _resolve(learner(config.algorithm).agent)


def build_agent(config, obs_dim: int, act_dim: int, seed: int, device, action_buffer=None,
                index=None):
    """The learner of the config's algorithm (the TD3 family also gets IRA's action buffer
    and retrieval index)."""
    entry = learner(config.algorithm)
    cls = _resolve(entry.agent)
    if entry.retrieval_args:
        return cls(config, obs_dim, act_dim, seed, device, action_buffer, index)
    return cls(config, obs_dim, act_dim, seed, device)


class Learner(Protocol):
    """What the loop, the evaluation, the sinks and the native update use of a learner.

    obs [O] float32 and actions [A] in [-1, 1] as numpy; batches of torch tensors ([N, O],
    [N, A]).
    """

    uses_retrieval: bool  # IRA's family: evaluations record its neighbours
    adapts: bool  # ALH: it is told every transition (observe) and starts evaluations afresh
    native_kernel: str | None  # "td3" | "sac": the kernel entry point its update can run on
    num_updates: int

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """An action: with exploration when `rng` is given, else the deterministic one."""

    def update(self, batch, want_metrics: bool = False) -> dict | None: ...
    def q_values(self, obs, action): ...  # [E, N] critics' Q
    def episode_q_values(self, obs, action): ...  # Q with what the policy acted on
    def observe(self, obs, action, reward: float, last: bool, evaluating: bool) -> None: ...
    def begin_evaluation(self) -> None: ...
    def parameters_finite(self) -> bool: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


class LearnerDefaults:
    """The parts of `Learner` most learners do not need (mixed into each learner class)."""

    uses_retrieval = False
    adapts = False
    native_kernel: str | None = None

    def observe(self, obs, action, reward: float, last: bool, evaluating: bool) -> None:
        """Only a learner that adapts while it acts uses the transitions it is shown."""

    def begin_evaluation(self) -> None:
        """Only a learner that adapts while it acts resets anything here."""

    def episode_q_values(self, obs, action):
        return self.q_values(obs, action)
