"""Every metric key a run logs, defined once: the learners and the loop write these, the
sinks (ira/logger.py, ira/sinks/) and tools/report.py read them. Each constant is its key
upper-cased with "/" as "_" (`TRAIN_CRITIC_LOSS = "train/critic_loss"`), so a key found in
a metrics file greps to its constant; `ALL` lists them (tests/test_algorithms.py checks
that every learner's metrics and every key a sink or the report reads is one of them).
Keys with a running index (`MBPO_ELITE_PREFIX`, `EVAL_HEAD_PREFIX`) are built from their
prefixes. Changing a key's text renames it in every metrics file written after: the
studies' reports read the old files too, so keys are added, not renamed.
"""

from __future__ import annotations

# ---- training rows (metrics.jsonl): the off-policy learners' update
TRAIN_CRITIC_LOSS = "train/critic_loss"
TRAIN_TD_LOSS = "train/td_loss"
TRAIN_Q1 = "train/q1"
TRAIN_Q2 = "train/q2"
TRAIN_TARGET_Q = "train/target_q"
TRAIN_RDE_LOSS = "train/rde_loss"
TRAIN_INFONCE_LOSS = "train/infonce_loss"
TRAIN_PEER_LOSS = "train/peer_loss"
TRAIN_ACTOR_LOSS = "train/actor_loss"
TRAIN_ACTOR_Q_LOSS = "train/actor_q_loss"  # actor loss - GAG (the Rerun sink derives it)
TRAIN_GAG_LOSS = "train/gag_loss"
TRAIN_MU = "train/mu"
TRAIN_Q1_ACTIVE_UNITS = "train/q1_active_units"
TRAIN_Q1_SILENT_STATES = "train/q1_silent_states"
# SAC (and MBPO's SAC)
TRAIN_ALPHA = "train/alpha"
TRAIN_TEMPERATURE_LOSS = "train/temperature_loss"
TRAIN_ENTROPY = "train/entropy"  # PPO's too
# PPO
TRAIN_POLICY_LOSS = "train/policy_loss"
TRAIN_VALUE_LOSS = "train/value_loss"
TRAIN_APPROX_KL = "train/approx_kl"
TRAIN_CLIP_FRACTION = "train/clip_fraction"
TRAIN_LR = "train/lr"
TRAIN_STD = "train/std"
TRAIN_EPOCHS = "train/epochs"
TRAIN_VALUE_MEAN = "train/value_mean"
TRAIN_RETURN_SCALE = "train/return_scale"
TRAIN_EXPLAINED_VARIANCE = "train/explained_variance"
# the loop's
TRAIN_EPISODE_RETURN = "train/episode_return"
TRAIN_EPISODE = "train/episode"
PERF_UPDATES_PER_S = "perf/updates_per_s"

# ---- IRA's retrieval and GAG diagnostics (NNTD3's retrieval too)
IRA_PREFIX = "ira/"
IRA_DISTANCE_MEAN = "ira/distance_mean"
IRA_DISTANCE_KTH = "ira/distance_kth"
IRA_PI_MINUS_OPT = "ira/pi_minus_opt"
IRA_NEIGHBOUR_Q_MEAN = "ira/neighbour_q_mean"
IRA_NEIGHBOUR_Q_SPREAD = "ira/neighbour_q_spread"
IRA_OPT_IS_NEAREST = "ira/opt_is_nearest"
IRA_GAG_WEIGHT = "ira/gag_weight"
IRA_Q_WEIGHT = "ira/q_weight"
IRA_GAG_GRAD_RATIO = "ira/gag_grad_ratio"
IRA_GAG_COSINE = "ira/gag_cosine"
IRA_OPT_GAIN = "ira/opt_gain"

# ---- ALH's hypothesis model
ALH_PREFIX = "alh/"
ALH_MEMORY_LOSS = "alh/memory_loss"
ALH_RECON_H1 = "alh/recon_h1"
ALH_RECON_H = "alh/recon_h"
ALH_RECON_H0 = "alh/recon_h0"
ALH_DIVERSITY = "alh/diversity"
ALH_HYPOTHESIS_NORM = "alh/hypothesis_norm"
ALH_H0_NORM = "alh/h0_norm"

# ---- MBPO's dynamics model and rollouts
MBPO_HOLDOUT_MSE = "mbpo/holdout_mse"
MBPO_HOLDOUT_NLL = "mbpo/holdout_nll"
MBPO_TRAIN_MSE = "mbpo/train_mse"
MBPO_TRAIN_NLL = "mbpo/train_nll"
MBPO_MODEL_EPOCHS = "mbpo/model_epochs"
MBPO_TRANSITIONS = "mbpo/transitions"
MBPO_MAX_LOG_VAR = "mbpo/max_log_var"
MBPO_MIN_LOG_VAR = "mbpo/min_log_var"
MBPO_ELITE_PREFIX = "mbpo/elite_"  # + the rank: mbpo/elite_0 is the best member's index
MBPO_ROLLOUT_LENGTH = "mbpo/rollout_length"
MBPO_MODEL_BUFFER_SIZE = "mbpo/model_buffer_size"
MBPO_MODEL_REWARD_MEAN = "mbpo/model_reward_mean"
PERF_MODEL_FIT_S = "perf/model_fit_s"
PERF_ROLLOUT_S = "perf/rollout_s"

# ---- evaluation rows (evals.jsonl: every row with an eval/ key)
EVAL_PREFIX = "eval/"
EVAL_RETURN = "eval/return"
EVAL_RETURN_STD = "eval/return_std"
EVAL_LENGTH = "eval/length"
EVAL_SECONDS = "eval/seconds"
EVAL_Q_MEAN = "eval/q_mean"
EVAL_MC_RETURN_MEAN = "eval/mc_return_mean"
EVAL_OVERESTIMATION = "eval/overestimation"
EVAL_HEAD_PREFIX = "eval/head_"  # + each key of evaluation.value_gap
EVAL_HEAD_Q = "eval/head_q"
EVAL_HEAD_MC_RETURN = "eval/head_mc_return"
EVAL_HEAD_GAP = "eval/head_gap"
EVAL_HEAD_STEPS = "eval/head_steps"
EVAL_VIDEO = "eval/video"  # the TensorBoard and W&B sinks' recorded episode

ALL = tuple(v for k, v in sorted(globals().items())
            if k.isupper() and isinstance(v, str) and not k.endswith("_PREFIX"))
PREFIXES = (IRA_PREFIX, ALH_PREFIX, MBPO_ELITE_PREFIX, EVAL_PREFIX, EVAL_HEAD_PREFIX)


def known(key: str) -> bool:
    """Whether `key` is one of ALL or an indexed key (mbpo/elite_<i>)."""
    return key in ALL or (key.startswith(MBPO_ELITE_PREFIX)
                          and key[len(MBPO_ELITE_PREFIX):].isdigit())


def from_slots(table, values, parts) -> dict:
    """A learner's metrics from its table (`agent.METRICS`, `sac.METRICS`): for each
    (key, slot, part) whose part is None or in `parts`, key -> values[slot]. `values` is
    the kernel's metrics vector (slots native_update.M_*) or the PyTorch update's dict of
    the same slots, so both update paths log the same keys from one table."""
    return {key: values[slot] for key, slot, part in table if part is None or part in parts}
