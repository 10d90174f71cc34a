"""Resolving, validating and recording the ml_collections config.

`resolve(config)` fills the fields left at None with the chosen algorithm's defaults and
checks every value, raising `ConfigError` with a one-line message that names the field
and the fix. The binary turns that into a non-zero exit.
"""

from __future__ import annotations

import json
import math
from typing import Any

from ml_collections import config_dict

from ira import algorithms


class ConfigError(ValueError):
    """A config value is invalid; the message names the field and what to do."""


# What each algorithm name means and which learner runs it: ira/algorithms.py (re-exported
# here for the code and tests that read them from configlib).
AlgorithmSpec, ALGORITHMS, LEARNERS = algorithms.AlgorithmSpec, algorithms.ALGORITHMS, \
    algorithms.LEARNERS
PAPER_MU, NOGAG_MU = algorithms.PAPER_MU, algorithms.NOGAG_MU

# Fields a resumed run may change (the budget, what is logged, and whether bf16 may run
# without bf16 instructions: none changes the learning); everything else must match the
# checkpoint.
BUDGET_KEYS = ("num_steps", "checkpoint_minutes", "agent.bf16_emulate")
BUDGET_PREFIXES = ("logging.",)
# Fields whose "auto" resolve() settles for this machine (settle_auto); the checkpoint keeps
# what they became, so a resume on another machine continues on the same path.
AUTO_KEYS = ("agent.backend", "agent.precision")
# The learners ira/_update.c implements (LearnerSpec.native); "auto" picks bf16 only where
# LearnerSpec.auto_bf16 says so (the TD3 learner, whose whole runs were compared with fp32:
# results/bf16-250k/).
NATIVE_LEARNERS = tuple(name for name, entry in LEARNERS.items() if entry.native)
# agent.bf16_fp32_parts's default, native_update.DEFAULT_FP32_PARTS joined by "+"
BF16_FP32_PARTS = "policy+q1"

# Fields added after runs were started, with the value that reproduces the code before
# them: a checkpointed config without one of them reads as having that value.
ADDED_KEYS: dict[str, Any] = {
    "env.suite": "dmc", "agent.backend": "torch", "checkpoint_minutes": 10.0,
    "ira.gag_scale": "none",
    "agent.precision": "fp32", "agent.bf16_fp32_parts": BF16_FP32_PARTS,
    "agent.bf16_emulate": False,
    # The alh.* group (no earlier run used it: its defaults).
    "alh.variant": "g", "alh.hypothesis_dim": 64, "alh.hidden": [256, 256], "alh.lr": 3e-4,
    "alh.train_every": 10, "alh.subset_size": None, "alh.noise": 0.2, "alh.eps": 0.03,
    # The sac.* and ppo.* groups (no earlier run used them: their defaults).
    "sac.init_temperature": 1.0, "sac.temperature_lr": 3e-4, "sac.target_entropy": None,
    "sac.log_std_min": -20.0, "sac.log_std_max": 2.0,
    "ppo.hidden": [64, 64], "ppo.lr": 3e-4, "ppo.adam_eps": 1e-5, "ppo.anneal_lr": True,
    "ppo.anneal_steps": None, "ppo.rollout_steps": 2048, "ppo.epochs": 10,
    "ppo.minibatches": 32, "ppo.gae_lambda": 0.95, "ppo.clip": 0.2, "ppo.clip_value": True,
    "ppo.value_coef": 0.5, "ppo.entropy_coef": 0.0, "ppo.max_grad_norm": 0.5,
    "ppo.normalize_advantages": True, "ppo.target_kl": None, "ppo.init_log_std": 0.0,
    "ppo.normalize_obs": True, "ppo.obs_clip": 10.0, "ppo.scale_rewards": True,
    "ppo.reward_clip": 10.0,
    # The mbpo.* group (no earlier run used it: its defaults).
    "mbpo.ensemble_size": 7, "mbpo.num_elites": 5, "mbpo.model_hidden": [200, 200, 200, 200],
    "mbpo.model_weight_decay": [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4], "mbpo.model_lr": 1e-3,
    "mbpo.model_batch_size": 256, "mbpo.holdout_ratio": 0.2, "mbpo.max_holdout": 5000,
    "mbpo.max_epochs_since_update": 5, "mbpo.model_max_epochs": None,
    "mbpo.log_var_bound_coef": 0.01, "mbpo.model_train_freq": 250,
    "mbpo.rollout_batch_size": 100_000, "mbpo.rollout_schedule": [20, 150, 1, 1],
    "mbpo.epoch_length": 1000, "mbpo.model_retain_epochs": 1, "mbpo.real_ratio": 0.05,
    # The TensorBoard and W&B sinks (off before them).
    "logging.tensorboard.enabled": False, "logging.tensorboard.video": True,
    "logging.wandb.enabled": False, "logging.wandb.project": "ira",
    "logging.wandb.entity": None, "logging.wandb.mode": "online", "logging.wandb.video": True,
}

_CHOICES = {
    "env.suite": ("dmc", "gym"),
    "agent.backend": ("auto", "native", "torch"),
    "agent.precision": ("auto", "fp32", "bf16"),
    "ira.metric": ("linf", "l1", "l2"),
    "ira.retrieval_backend": ("auto", "native", "torch", "scipy"),
    "ira.representation": ("rde", "infonce", "none"),
    "ira.rde_action": ("policy", "replay"),
    "ira.mu_schedule": ("step", "linear", "constant", "geometric"),
    "ira.gag_reduction": ("sum", "mean"),
    "ira.gag_scale": ("none", "q", "grad"),
    "ira.buffer_fill": ("env", "minibatch"),
}

_POSITIVE = (
    "num_steps", "eval_every", "eval_episodes", "score_last_evals", "checkpoint_every",
    "log_every", "updates_per_step", "env.action_repeat", "agent.batch_size",
    "agent.replay_size", "agent.num_critics", "agent.policy_delay", "ira.k",
    "ira.buffer_size", "ira.mu_stages", "ira.mu_decay_steps", "ira.mu_interval",
)
_NON_NEGATIVE = (
    "start_steps", "agent.actor_lr", "agent.critic_lr", "agent.tau", "agent.target_noise",
    "agent.target_noise_clip", "agent.exploration_noise", "ira.alpha", "ira.mu_start",
    "ira.mu_end", "ira.warmup_updates", "peer.beta", "logging.console_every", "ira.mu_rate",
    "checkpoint_minutes",
)


def get(config: config_dict.ConfigDict, path: str) -> Any:
    node = config
    for part in path.split("."):
        node = node[part]
    return node


def _set(config: config_dict.ConfigDict, path: str, value: Any) -> None:
    *parents, leaf = path.split(".")
    node = config
    for part in parents:
        node = node[part]
    with node.unlocked():
        node[leaf] = value


def leaf_paths(config: config_dict.ConfigDict, prefix: str = "") -> list[str]:
    paths = []
    for key, value in config.items():
        path = f"{prefix}{key}"
        if isinstance(value, config_dict.ConfigDict):
            paths.extend(leaf_paths(value, path + "."))
        else:
            paths.append(path)
    return paths


def spec_of(config: config_dict.ConfigDict) -> AlgorithmSpec:
    name = config.algorithm
    if name not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}: set --config.algorithm to one of "
                          f"{', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def learner_of(config: config_dict.ConfigDict) -> algorithms.LearnerSpec:
    """The LearnerSpec (ira/algorithms.py) of the config's algorithm."""
    return LEARNERS[spec_of(config).learner]


def resolve(config: config_dict.ConfigDict, device: str = "cpu",
            notices: list[str] | None = None) -> config_dict.ConfigDict:
    """Returns a validated copy with the algorithm's defaults filled in and the "auto"
    fields settled for `device` (settle_auto; its notices are appended to `notices`)."""
    config = config_dict.ConfigDict(config.to_dict(), type_safe=True)
    spec = spec_of(config)
    if config.updates_per_step is None:  # first: the mu horizon below counts updates
        _set(config, "updates_per_step", spec.updates_per_step)
    defaults = {
        "agent.num_critics": spec.num_critics,
        "agent.policy_delay": spec.policy_delay,
        "agent.target_noise": spec.target_noise,
        "ira.mu_decay_steps": max(config.num_steps - config.start_steps, 1)
        * config.updates_per_step,
        "ppo.anneal_steps": config.num_steps,
    }
    # mu: the algorithm's; a start given alone decays to a tenth of it (the paper's 1 -> 0.1)
    defaults["ira.mu_start"] = spec.mu[0]
    defaults["ira.mu_end"] = (spec.mu[1] if config.ira.mu_start is None
                              else config.ira.mu_start / 10)
    if spec.learner == "alh":  # the authors' default mini_batch_size (None elsewhere)
        defaults["alh.subset_size"] = config.agent.batch_size // 2
    for path, value in defaults.items():
        if get(config, path) is None:
            _set(config, path, value)
    settle_auto(config, device, notices if notices is not None else [])
    validate(config)
    config.lock()
    return config


def settle_auto(config: config_dict.ConfigDict, device: str, notices: list[str]) -> None:
    """Replaces agent.backend = "auto" and agent.precision = "auto" by what runs here.

    backend: "native" (ira/_update.c) where it implements the learner and variant, the
    device is the CPU and the kernel can be built (a cached build, or gcc: the build itself
    comes at the run's start, build_native); else "torch", with a notice when only the
    missing compiler stood in the way. Nothing here compiles, loads a kernel or imports
    torch or dm_control. precision: "bf16" for the TD3
    learner (TD3, DDPG, IRA and its variants, NNTD3, PEER) on the native backend on a CPU
    with bf16 matrix instructions (bf16_unsupported); else "fp32".
    """
    spec, agent = spec_of(config), config.agent
    if agent.backend == "auto":
        agent.backend = _auto_backend(config, spec, device, notices)
    if agent.precision == "auto":
        agent.precision = "fp32"
        if agent.backend == "native" and LEARNERS[spec.learner].auto_bf16:
            from ira import native_update

            if native_update.bf16_unsupported() is None:
                agent.precision = "bf16"


def _auto_backend(config: config_dict.ConfigDict, spec: AlgorithmSpec, device: str,
                  notices: list[str]) -> str:
    """Neither builds nor loads the kernel: where it implements the run, native if it can be
    built (a cached build or gcc, native_update.buildable); the build comes at the run's
    start (build_native)."""
    from ira import native_update

    layers = len(config.agent.hidden) + 1
    if (device != "cpu" or spec.learner not in NATIVE_LEARNERS or _uses_infonce(config, spec)
            or not 2 <= layers <= native_update.MAX_LAYERS):
        return "torch"
    if not native_update.buildable():
        notices.append(_torch_update_notice("gcc was not found"))
        return "torch"
    return "native"


def _torch_update_notice(why: str) -> str:
    return (f"notice: {why}, so the update runs in PyTorch (1.4-2.3x slower than the native "
            "one): install gcc, or set --config.agent.backend=torch to choose this without the "
            "notice")


def build_native(config: config_dict.ConfigDict, raw: config_dict.ConfigDict,
                 device: str = "cpu", notices: list[str] | None = None
                 ) -> config_dict.ConfigDict:
    """At the run's start (ira/main.py), after resolve: builds (or loads the cached build of)
    the native update that `config` (resolved from `raw`) runs on. Where the build fails and
    `raw` left agent.backend at "auto", returns `raw` resolved on the PyTorch update, with a
    notice in `notices` (what resolve did when it built the kernel itself); an explicit
    agent.backend=native is left to fail where the learner loads the kernel."""
    if config.agent.backend != "native" or raw.agent.backend != "auto":
        return config
    from ira import native, native_update

    try:
        native_update.load()
    except native.NativeBuildError as e:
        if notices is not None:
            notices.append(_torch_update_notice(str(e).split(":")[0]))
        torch_raw = config_dict.ConfigDict(raw.to_dict(), type_safe=True)
        torch_raw.agent.backend = "torch"
        return resolve(torch_raw, device)
    return config


def _uses_infonce(config: config_dict.ConfigDict, spec: AlgorithmSpec) -> bool:
    """IRA(CL): the InfoNCE representation term, which ira/_update.c does not implement."""
    return spec.anchor == "best_of_k" and config.ira.representation == "infonce"


def _check_finite(config: config_dict.ConfigDict) -> None:
    """Every float field is a number (NaN and inf are never meaningful settings)."""
    for path in leaf_paths(config):
        value = get(config, path)
        values = value if isinstance(value, (tuple, list)) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ConfigError(f"{path} must be a finite number, got {value}: set "
                              f"--config.{path}")


def ranking_bytes(config: config_dict.ConfigDict) -> int:
    """About the memory one update's ranking needs: the target critics' pass over the B x k
    (state, neighbour) rows holds, per row, a layer's input and output for each of the E
    critics: B x k x E x 2 x max(hidden) float32s (obs and actions of the rows aside)."""
    a = config.agent
    critics = a.num_critics or 2
    return a.batch_size * config.ira.k * critics * 2 * max(a.hidden) * 4


def _check_ranking_memory(config: config_dict.ConfigDict) -> None:
    """Refuses a k whose ranking cannot fit in half of this machine's memory."""
    import psutil

    need, total = ranking_bytes(config), psutil.virtual_memory().total
    if need > total / 2:
        raise ConfigError(
            f"ira.k={config.ira.k} cannot run here: each update ranks agent.batch_size x k = "
            f"{config.agent.batch_size * config.ira.k} (state, neighbour) pairs through the "
            f"target critics, ~{need / 2**30:.0f} GiB (B x k x critics x 2 x max(hidden) x 4 "
            f"bytes), more than half of this machine's {total / 2**30:.0f} GiB: lower "
            "--config.ira.k (the paper's is 10; the time per update grows with k too)")


def validate(config: config_dict.ConfigDict) -> None:
    spec = spec_of(config)
    from ira import envs

    _check_finite(config)

    try:
        envs.check(config.env.suite, config.env.domain, config.env.task)
    except envs.UnknownTaskError as e:
        raise ConfigError(str(e)) from None
    entry = LEARNERS[spec.learner]
    for path in (*_POSITIVE, *entry.positive):
        value = get(config, path)
        if value is None or value <= 0:
            raise ConfigError(f"{path} must be positive, got {value}: set --config.{path}")
    for path in (*_NON_NEGATIVE, *entry.non_negative):
        value = get(config, path)
        if value is None or value < 0:
            raise ConfigError(f"{path} must be >= 0, got {value}: set --config.{path}")
    for path, choices in _CHOICES.items():
        if get(config, path) not in choices:
            raise ConfigError(f"{path} must be one of {', '.join(choices)}, got "
                              f"{get(config, path)!r}: set --config.{path}")
    if not all(isinstance(h, int) and h > 0 for h in config.agent.hidden):
        raise ConfigError(f"agent.hidden must be positive layer widths, got "
                          f"{config.agent.hidden}: e.g. --config.agent.hidden='(256,256)'")
    if config.agent.tau > 1:
        raise ConfigError(f"agent.tau must be in [0, 1], got {config.agent.tau}")
    if not 0 <= config.agent.discount < 1:
        raise ConfigError(f"agent.discount must be in [0, 1), got {config.agent.discount} "
                          "(time limits are bootstrapped, so 1 makes Q unbounded): set "
                          "--config.agent.discount, e.g. 0.99")
    if config.env.time_limit is not None and config.env.time_limit <= 0:
        raise ConfigError(f"env.time_limit must be positive seconds, got "
                          f"{config.env.time_limit}: set --config.env.time_limit, or leave it "
                          "unset for the suite's 1000 frames")
    if config.agent.replay_size < config.agent.batch_size:
        raise ConfigError(f"agent.replay_size ({config.agent.replay_size}) must hold at least "
                          f"one batch (agent.batch_size={config.agent.batch_size}): raise "
                          "--config.agent.replay_size")
    if spec.retrieval:
        k, n = config.ira.k, config.ira.buffer_size
        need = 2 if spec.anchor == "best_of_k" else 1
        if k < need:
            raise ConfigError(f"ira.k must be >= {need} for {config.algorithm} (it needs a_opt "
                              f"and a_sub), got {k}: set --config.ira.k")
        if k + 1 > n:
            raise ConfigError(f"ira.k={k} needs an action buffer of at least k+1 actions, but "
                              f"ira.buffer_size={n}: raise --config.ira.buffer_size")
        _check_ranking_memory(config)
    for check in entry.validators:  # the learner's own fields (LearnerSpec.validators)
        globals()[check](config)
    if config.agent.backend == "native" and spec.learner not in NATIVE_LEARNERS:
        raise ConfigError(f"agent.backend=native implements the off-policy updates (the TD3 "
                          f"family, ALH, SAC, MBPO), not {config.algorithm}: set "
                          f"--config.agent.backend=torch")
    if config.agent.backend == "native":
        if _uses_infonce(config, spec):
            raise ConfigError("agent.backend=native does not implement "
                              "ira.representation=infonce: set --config.agent.backend=torch")
    if config.agent.precision == "bf16" and spec.learner not in NATIVE_LEARNERS:
        raise ConfigError(f"agent.precision=bf16 is the native off-policy updates', "
                          f"not {config.algorithm}'s: set --config.agent.precision=fp32")
    if config.agent.precision == "bf16":
        _check_bf16(config)
    elif config.agent.bf16_fp32_parts != BF16_FP32_PARTS:
        raise ConfigError("agent.bf16_fp32_parts applies to agent.precision=bf16 only: add "
                          "--config.agent.precision=bf16, or leave it out")
    if spec.learner != "ppo" and config.start_steps >= config.num_steps:
        raise ConfigError(f"start_steps ({config.start_steps}) must be below num_steps "
                          f"({config.num_steps}), or nothing is learnt: lower --config.start_steps")


def _check_bf16(config: config_dict.ConfigDict) -> None:
    """agent.precision=bf16 is the native update's, on a CPU with bf16 matrix instructions."""
    if config.agent.backend != "native":
        raise ConfigError("agent.precision=bf16 is implemented by the native update only: add "
                          "--config.agent.backend=native, or set --config.agent.precision=fp32")
    from ira import native_update

    try:
        native_update.parse_parts(config.agent.bf16_fp32_parts)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    why = native_update.bf16_unsupported(config.agent.bf16_emulate)
    if why is not None:
        raise ConfigError(why)


def _validate_alh(config: config_dict.ConfigDict) -> None:
    a = config.alh
    if a.variant not in ("g", "a"):
        raise ConfigError(f"alh.variant must be one of g, a (ALH-g, ALH-a), got {a.variant!r}: "
                          "set --config.alh.variant")
    for path in ("alh.hypothesis_dim", "alh.train_every", "alh.subset_size", "alh.lr",
                 "alh.eps"):
        if get(config, path) <= 0:
            raise ConfigError(f"{path} must be positive, got {get(config, path)}: set "
                              f"--config.{path}")
    if a.noise < 0:
        raise ConfigError(f"alh.noise must be >= 0, got {a.noise}: set --config.alh.noise")
    if not all(isinstance(h, int) and h > 0 for h in a.hidden):
        raise ConfigError(f"alh.hidden must be positive layer widths, got {a.hidden}: e.g. "
                          "--config.alh.hidden='(256,256)'")
    if config.agent.batch_size < 3:
        raise ConfigError(f"alh splits each batch at a random row in [1, batch_size - 2], so "
                          f"agent.batch_size must be >= 3, got {config.agent.batch_size}: "
                          "raise --config.agent.batch_size")


def _validate_sac(config: config_dict.ConfigDict) -> None:
    s = config.sac
    if not s.log_std_min < s.log_std_max:
        raise ConfigError(f"sac.log_std_min ({s.log_std_min}) must be below sac.log_std_max "
                          f"({s.log_std_max}): set --config.sac.log_std_min")


def _validate_mbpo(config: config_dict.ConfigDict) -> None:
    m = config.mbpo
    if config.env.suite == "dmc" and config.env.domain == "lqr":
        raise ConfigError("mbpo's model rollouts have no termination function, and lqr is the "
                          "one suite domain whose episodes terminate: pick another "
                          "--config.env.domain")
    if config.env.suite == "gym":
        from ira import gym_envs

        if gym_envs.terminates(config.env.domain):
            raise ConfigError(f"mbpo's model rollouts have no termination function, and "
                              f"{config.env.domain}'s episodes terminate: use it on "
                              "HalfCheetah or Reacher (configs/gym/), or a DMC task")
    if m.num_elites > m.ensemble_size:
        raise ConfigError(f"mbpo.num_elites ({m.num_elites}) must not exceed "
                          f"mbpo.ensemble_size ({m.ensemble_size}): set --config.mbpo.num_elites")
    if not all(isinstance(h, int) and h > 0 for h in m.model_hidden):
        raise ConfigError(f"mbpo.model_hidden must be positive layer widths, got "
                          f"{m.model_hidden}: e.g. --config.mbpo.model_hidden='(200,200,200,200)'")
    decays = m.model_weight_decay
    if len(decays) != len(m.model_hidden) + 1 or any(d < 0 for d in decays):
        raise ConfigError(f"mbpo.model_weight_decay needs one rate >= 0 per layer (the "
                          f"{len(m.model_hidden)} hidden and the output: "
                          f"{len(m.model_hidden) + 1}), got {decays}: set "
                          "--config.mbpo.model_weight_decay")
    if not 0.0 < m.holdout_ratio < 1.0:
        raise ConfigError(f"mbpo.holdout_ratio must be in (0, 1), got {m.holdout_ratio}: set "
                          "--config.mbpo.holdout_ratio")
    first = config.start_steps + 1  # transitions at the first fit
    held = min(int(first * m.holdout_ratio), m.max_holdout)
    if held < 1 or first - held < 1:
        raise ConfigError(f"the first model fit (after start_steps={config.start_steps}) "
                          f"would hold out {held} of {first} transitions: raise "
                          "--config.start_steps or set --config.mbpo.holdout_ratio")
    if m.model_max_epochs is not None and m.model_max_epochs < 1:
        raise ConfigError(f"mbpo.model_max_epochs must be >= 1 (or None: early stopping "
                          f"alone), got {m.model_max_epochs}: set --config.mbpo.model_max_epochs")
    schedule = m.rollout_schedule
    if (len(schedule) != 4 or not all(isinstance(v, int) for v in schedule)
            or not 0 <= schedule[0] < schedule[1] or min(schedule[2:]) < 1):
        raise ConfigError(f"mbpo.rollout_schedule is (min_epoch, max_epoch, min_length, "
                          f"max_length), integers with 0 <= min_epoch < max_epoch and lengths "
                          f">= 1, got {schedule}: e.g. --config.mbpo.rollout_schedule="
                          "'(20,150,1,1)'")
    if not 0.0 <= m.real_ratio <= 1.0:
        raise ConfigError(f"mbpo.real_ratio must be in [0, 1], got {m.real_ratio}: set "
                          "--config.mbpo.real_ratio")
    per_epoch = m.rollout_batch_size * m.epoch_length / m.model_train_freq  # as ira.mbpo
    if m.model_retain_epochs * int(min(schedule[2:]) * per_epoch) < 1:
        raise ConfigError("mbpo's model buffer would hold no transition (rollout_batch_size "
                          "x epoch_length / model_train_freq x model_retain_epochs < 1): "
                          "raise --config.mbpo.rollout_batch_size")


def _validate_ppo(config: config_dict.ConfigDict) -> None:
    p = config.ppo
    if not all(isinstance(h, int) and h > 0 for h in p.hidden):
        raise ConfigError(f"ppo.hidden must be positive layer widths, got {p.hidden}: e.g. "
                          "--config.ppo.hidden='(64,64)'")
    if not 0.0 <= p.gae_lambda <= 1.0:
        raise ConfigError(f"ppo.gae_lambda must be in [0, 1], got {p.gae_lambda}: set "
                          "--config.ppo.gae_lambda")
    if p.target_kl is not None and p.target_kl <= 0:
        raise ConfigError(f"ppo.target_kl must be positive (or None: no early stop), got "
                          f"{p.target_kl}: set --config.ppo.target_kl")
    if p.rollout_steps % p.minibatches or p.rollout_steps // p.minibatches < 2:
        raise ConfigError(f"ppo.rollout_steps ({p.rollout_steps}) must split into "
                          f"ppo.minibatches ({p.minibatches}) equal minibatches of at least 2: "
                          "set --config.ppo.minibatches to a divisor")


def with_added_keys(saved: dict) -> dict:
    """A checkpointed config dict with the fields added since (ADDED_KEYS) filled in."""
    saved = json.loads(json.dumps(saved))  # a deep copy
    for path, value in ADDED_KEYS.items():
        *parents, leaf = path.split(".")
        node = saved
        for part in parents:
            node = node.setdefault(part, {})
        node.setdefault(leaf, value)
    return saved


def resume_differences(saved_raw: dict, saved: dict, raw: dict) -> list[str]:
    """The fields in which the config `raw` asks for another run than the checkpointed one
    (its config as given, `saved_raw`, and as resolved, `saved`; both with_added_keys).
    An "auto" field (AUTO_KEYS) continues as the checkpoint settled it, so it matches
    whatever the run resolved to, and so does a value naming what it resolved to."""
    saved_raw, raw = json.loads(json.dumps(saved_raw)), json.loads(json.dumps(raw))
    for path in AUTO_KEYS:
        *parents, leaf = path.split(".")
        nodes = [saved_raw, saved, raw]
        for part in parents:
            nodes = [n.get(part, {}) for n in nodes]
        old_raw, old, new = (n.get(leaf) for n in nodes)
        if new == "auto" or new == old:
            nodes[2][leaf] = old_raw
    return differing_keys(saved_raw, raw)


def with_budget(saved: dict, new: config_dict.ConfigDict) -> config_dict.ConfigDict:
    """The checkpointed (resolved) config with the budget keys taken from `new`."""
    merged = config_dict.ConfigDict(with_added_keys(saved), type_safe=True)
    for path in BUDGET_KEYS:
        _set(merged, path, get(new, path))
    with merged.unlocked():
        merged.logging = config_dict.ConfigDict(new.logging.to_dict(), type_safe=True)
    if merged.agent.precision == "bf16":
        from ira import native_update

        flags = native_update.cpu_flags() & set(native_update.BF16_FLAGS)
        if not flags and not merged.agent.bf16_emulate:
            raise ConfigError(
                "this run trains in bf16 (agent.precision in its checkpoint), and this CPU has "
                f"neither {' nor '.join(native_update.BF16_FLAGS)}: resume it on a CPU that "
                "has one, or add --config.agent.bf16_emulate=True (the same rounding, at "
                "about the fp32 speed)")
    validate(merged)
    merged.lock()
    return merged


def to_json(config: config_dict.ConfigDict) -> str:
    return json.dumps(config.to_dict(), indent=2, sort_keys=True)


def differing_keys(a: dict, b: dict, ignore: tuple[str, ...] = BUDGET_KEYS,
                   ignore_prefixes: tuple[str, ...] = BUDGET_PREFIXES) -> list[str]:
    """Leaf paths whose values differ between two config dicts (ignoring budget keys)."""

    def flat(d: dict, prefix: str = "") -> dict[str, Any]:
        out = {}
        for key, value in d.items():
            if isinstance(value, dict):
                out.update(flat(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
        return out

    fa, fb = flat(a), flat(b)
    keys = sorted(set(fa) | set(fb))
    return [k for k in keys if k not in ignore and not k.startswith(ignore_prefixes)
            and fa.get(k) != fb.get(k)]


class AccessRecorder:
    """Wraps a ConfigDict and records every leaf path read through it (for tests)."""

    def __init__(self, config: config_dict.ConfigDict, prefix: str = "",
                 seen: set[str] | None = None):
        object.__setattr__(self, "_config", config)
        object.__setattr__(self, "_prefix", prefix)
        object.__setattr__(self, "seen", set() if seen is None else seen)

    def _wrap(self, key: str, value: Any) -> Any:
        path = self._prefix + key
        if isinstance(value, config_dict.ConfigDict):
            return AccessRecorder(value, path + ".", self.seen)
        self.seen.add(path)
        return value

    def __getattr__(self, key: str) -> Any:
        return self._wrap(key, getattr(self._config, key))

    def __getitem__(self, key: str) -> Any:
        return self._wrap(key, self._config[key])

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("the config is read-only here")

    def items(self):
        return [(k, self[k]) for k in self._config.keys()]

    def keys(self):
        return self._config.keys()

    def to_dict(self) -> dict:
        return self._config.to_dict()

    def unwrap(self) -> config_dict.ConfigDict:
        return self._config
