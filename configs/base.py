"""Shared defaults for every task config; the paper's hyperparameter table where it has one.

Task files call `base.get_config(domain, task, ...)`. Every field is read by the code (a
test checks it). Fields set to None mean "the algorithm's default", resolved at start-up
(see `ira/configlib.py`) and written, resolved, to the run directory's config.json.

Counts are in policy steps (one action chosen by the agent); with action repeat R a
policy step is R simulator frames. Logs record both.
"""

from ml_collections import config_dict

placeholder = config_dict.placeholder


def get_config(domain: str = "cheetah", task: str = "run",
               algorithm: str = "ira") -> config_dict.ConfigDict:
    c = config_dict.ConfigDict()

    # td3 | ddpg | ira (IRA on TD3) | ira_nogag | ira_ddpg | nntd3 | peer | alh | sac | ppo | mbpo.
    c.algorithm = algorithm

    c.env = config_dict.ConfigDict()
    # dmc: dm_control's suite (domain, task); gym: Gymnasium's MuJoCo tasks, the paper's
    # benchmark, with the id <domain>-<task> (e.g. HalfCheetah, v5; configs/gym/).
    c.env.suite = "dmc"
    c.env.domain = domain
    c.env.task = task
    c.env.action_repeat = 2  # published DMC results use 2
    c.env.time_limit = placeholder(float)  # seconds; None keeps the suite's (1000 frames)

    # Budget and cadence, in policy steps.
    c.num_steps = 500_000  # 1M simulator frames at action repeat 2
    # Uniform random actions before the policy acts and learning starts (off-policy
    # algorithms; PPO acts with its policy from the first step and ignores this).
    c.start_steps = 5_000
    c.eval_every = 5_000  # the paper evaluates every 5000 steps
    c.eval_episodes = 10
    c.score_last_evals = 10  # the run's score: mean of the last 10 evaluations
    c.checkpoint_every = 50_000  # also at the first episode end after each multiple
    # A checkpoint also every this many minutes of wall time (0: off), at any step: a crash
    # loses minutes, not hours. SIGINT/SIGTERM always checkpoint before exiting.
    c.checkpoint_minutes = 10.0
    c.log_every = 1_000  # training metrics are recorded every this many updates
    # Gradient updates per policy step after start_steps; None: the algorithm's default (1;
    # MBPO 20, configs/cheetah.py 40 as the authors' HalfCheetah).
    c.updates_per_step = placeholder(int)

    c.agent = config_dict.ConfigDict()
    c.agent.hidden = (256, 256)
    c.agent.actor_lr = 3e-4
    c.agent.critic_lr = 3e-4
    c.agent.batch_size = 256
    c.agent.discount = 0.99
    c.agent.tau = 0.005
    c.agent.num_critics = placeholder(int)  # td3-like: 2; ddpg-like: 1
    c.agent.policy_delay = placeholder(int)  # d: td3/nntd3/peer 2, ddpg 1, ira 1 (IPU)
    c.agent.target_noise = placeholder(float)  # td3-like: 0.2; ddpg-like: 0.0
    c.agent.target_noise_clip = 0.5
    c.agent.exploration_noise = 0.1  # std of the Gaussian added to pi(s) while acting
    c.agent.replay_size = 1_000_000
    # auto | native | torch. torch: the update in PyTorch (agent.py), the reference that
    # every algorithm and variant runs; native: the same update on the CPU in ira/_update.c
    # (ira/native_update.py; 1.4-2.3x faster by algorithm, README; not for IRA(CL)'s InfoNCE
    # or PPO, which it refuses at start-up). auto: native where it implements the learner and
    # variant, the device is the CPU and gcc (or a cached build) is there; else torch, with a
    # notice when only the compiler is missing. A run's checkpoint keeps what auto chose.
    c.agent.backend = "auto"
    # auto | fp32 | bf16. bf16: the native update's wide matrix products in bf16 with fp32
    # accumulation (AMX; 1.45-2.2x faster per update, bench/update_bf16.log); weights, Adam,
    # losses, targets and the precision-sensitive products stay fp32 (bench/README.md).
    # Refused on a CPU without bf16 matrix instructions; the torch backend is fp32 only.
    # auto: bf16 for the TD3 learner (TD3, DDPG, IRA and its variants, NNTD3, PEER) on the
    # native backend where the CPU has bf16 instructions, the runs compared with fp32 in
    # results/bf16-250k/ (inside fp32's seed-std on every cell); else fp32.
    c.agent.precision = "auto"
    # bf16 only: the parts of the update kept in fp32, names of ira/native_update.py's PARTS
    # joined by "+" (target, rank, critic_fwd, critic_bwd, q1, q1_bwd, actor_bwd, policy).
    # The default keeps the actor step's forward path, where dQ1/da is taken (bench/README.md).
    c.agent.bf16_fp32_parts = "policy+q1"
    # bf16 only: also run on a CPU without bf16 matrix instructions, through MKL's generic
    # code: the same rounding, at about the fp32 speed; for studies of bf16's numerics.
    c.agent.bf16_emulate = False

    # IRA (also used by nntd3 for its anchor). Ignored by td3, ddpg and peer.
    c.ira = config_dict.ConfigDict()
    c.ira.k = 10
    c.ira.buffer_size = 200_000  # n, the explored-action FIFO
    c.ira.metric = "linf"  # linf (Chebyshev, the paper's) | l1 | l2
    # auto (native on the CPU, scipy without a C compiler) | native | torch | scipy
    c.ira.retrieval_backend = "auto"
    c.ira.representation = "rde"  # rde | infonce (IRA(CL)) | none (IRA w/o RDE)
    c.ira.alpha = 5e-4  # weight of RDE (Eq. 9) or of InfoNCE
    c.ira.infonce_temperature = 0.1
    c.ira.rde_action = "policy"  # policy: phi(s, pi(s)) as Eq. 9; replay: phi(s, a) (authors' code)
    # GAG's mu (Eq. 12), decayed from mu_start to mu_end. None: the algorithm's default,
    # written resolved to config.json: the paper's 1.0 -> 0.1 (ira, ira_ddpg, NNTD3's
    # anchor); 0 for ira_nogag (IRA without GAG). A mu_start given alone decays to a tenth
    # of it (--config.ira.mu_start=1.5: 1.5 -> 0.15).
    c.ira.mu_start = placeholder(float)
    c.ira.mu_end = placeholder(float)
    c.ira.mu_schedule = "step"  # step | linear | constant | geometric (authors' code)
    c.ira.mu_stages = 10  # for "step"
    # Horizon of the step/linear decay, in updates; None: the updates the run will make,
    # (num_steps - start_steps) * updates_per_step (before 2026-12-16: num_steps).
    c.ira.mu_decay_steps = placeholder(int)
    c.ira.mu_interval = 10_000  # for "geometric": updates between decays
    c.ira.mu_rate = 0.01  # for "geometric"
    c.ira.gag_reduction = "sum"  # sum: ||pi - a_opt||^2 (paper); mean: over dims (authors)
    # How GAG is weighed against the Q term (WORKSPACE.md, "GAG and the reward scale"):
    # none: -Q1 + mu GAG (the paper; GAG's pull relative to the policy gradient then shrinks
    # as rewards grow); q: -Q1 / mean|Q1| + mu GAG (TD3+BC's normalisation); grad:
    # -Q1 / mean ||dQ1/da|| + mu GAG (the policy gradient's pull normalised to ~1 per state).
    c.ira.gag_scale = "none"
    c.ira.warmup_updates = 0  # updates before RDE/GAG switch on (authors' code: 4000)
    c.ira.buffer_fill = "env"  # env: actions taken (paper); minibatch: batch actions (authors)

    # SAC (algorithm=sac): Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
    # Applications" (arXiv:1812.05905), the version with a learned temperature. It also uses
    # agent.hidden, actor_lr, critic_lr (3e-4, its Table 1), batch_size, discount, tau
    # (0.005), replay_size, num_critics (2) and policy_delay (1: actor and temperature step
    # every update, as in the paper). Ignored by the other algorithms.
    c.sac = config_dict.ConfigDict()
    c.sac.init_temperature = 1.0  # alpha at the start (softlearning's and SB3's default)
    c.sac.temperature_lr = 3e-4  # Table 1: one learning rate for every network and alpha
    c.sac.target_entropy = placeholder(float)  # None: -|A| (the paper's heuristic, Sec. 5)
    c.sac.log_std_min = -20.0  # bounds of the policy's log-std (softlearning, SpinningUp)
    c.sac.log_std_max = 2.0

    # PPO (algorithm=ppo): Schulman et al. 2017 with the continuous-control details of
    # CleanRL's ppo_continuous_action.py ("The 37 Implementation Details of PPO", Huang et
    # al. 2022; the PPO paper's MuJoCo settings, its Table 3, plus openai/baselines' ppo2),
    # whose defaults these are. It also uses agent.discount; no other agent.* field, nor
    # start_steps or updates_per_step. Ignored by the other algorithms.
    c.ppo = config_dict.ConfigDict()
    c.ppo.hidden = (64, 64)  # separate tanh MLPs for the policy mean and the value
    c.ppo.lr = 3e-4  # Adam, one optimiser over the policy, its log-std and the value
    c.ppo.adam_eps = 1e-5  # baselines' ppo2 (not torch's 1e-8)
    c.ppo.anneal_lr = True  # lr decays linearly to 0 over ppo.anneal_steps
    c.ppo.anneal_steps = placeholder(int)  # None: num_steps (fixed at the start of a run)
    c.ppo.rollout_steps = 2048  # policy steps per rollout (one environment)
    c.ppo.epochs = 10  # passes over each rollout
    c.ppo.minibatches = 32  # per pass (2048 / 32 = 64 transitions each)
    c.ppo.gae_lambda = 0.95
    c.ppo.clip = 0.2  # epsilon of the clipped objective (Eq. 7), also the value clip
    c.ppo.clip_value = True  # baselines' clipped value loss
    c.ppo.value_coef = 0.5  # c1 (Eq. 9)
    c.ppo.entropy_coef = 0.0  # c2 (Eq. 9)
    c.ppo.max_grad_norm = 0.5  # global gradient-norm clip
    c.ppo.normalize_advantages = True  # per minibatch
    c.ppo.target_kl = placeholder(float)  # None: no early stop; else stop a pass above it
    c.ppo.init_log_std = 0.0  # the state-independent log-std starts here (std 1)
    c.ppo.normalize_obs = True  # running mean/std of the observations
    c.ppo.obs_clip = 10.0  # normalised observations are clipped to +-this
    c.ppo.scale_rewards = True  # rewards / running std of the discounted return
    c.ppo.reward_clip = 10.0  # scaled rewards are clipped to +-this

    # MBPO (algorithm=mbpo): Janner et al. 2019, "When to Trust Your Model: Model-Based
    # Policy Optimization" (arXiv:1906.08253), as their public code (jannerm/mbpo) runs it:
    # `examples/config/{halfcheetah,walker2d}/0.py` (the per-task settings), `mbpo/models/
    # constructor.py` (the network), `bnn.py` (its training), `mbpo/algorithms/mbpo.py` (the
    # rest). The policy is SAC (sac.*, agent.*: the same learner). Counts are policy steps
    # (theirs: gym steps, no action repeat). Ignored by the other algorithms. ira/mbpo.py.
    c.mbpo = config_dict.ConfigDict()
    c.mbpo.ensemble_size = 7  # num_networks
    c.mbpo.num_elites = 5  # the members with the lowest held-out MSE, used in rollouts
    c.mbpo.model_hidden = (200, 200, 200, 200)  # swish layers (constructor.py, hidden_dim)
    # L2 rates per layer, the output layer's last (constructor.py), added to the loss.
    c.mbpo.model_weight_decay = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    c.mbpo.model_lr = 1e-3  # Adam (constructor.py)
    c.mbpo.model_batch_size = 256  # _train_model(batch_size=256)
    c.mbpo.holdout_ratio = 0.2  # of the replay buffer, held out for early stopping/elites
    c.mbpo.max_holdout = 5000  # held-out transitions at most (bnn.py's max_logging)
    # Early stopping: stop after this + 1 epochs in which no member's held-out MSE fell by
    # more than 1 % (bnn.py's max_epochs_since_update).
    c.mbpo.max_epochs_since_update = 5
    c.mbpo.model_max_epochs = placeholder(int)  # a cap on epochs per fit; None: none (theirs)
    c.mbpo.log_var_bound_coef = 0.01  # weight of sum(max_log_var) - sum(min_log_var) (bnn.py)
    c.mbpo.model_train_freq = 250  # policy steps between model fits (each followed by rollouts)
    c.mbpo.rollout_batch_size = 100_000  # rollouts branched per fit (theirs)
    # (min_epoch, max_epoch, min_length, max_length): the rollout length k grows linearly
    # from min_length after min_epoch to max_length at max_epoch (halfcheetah and walker2d:
    # [20, 150, 1, 1], so k = 1; hopper [20, 150, 1, 15]).
    c.mbpo.rollout_schedule = (20, 150, 1, 1)
    c.mbpo.epoch_length = 1000  # policy steps per epoch (of the schedule and the buffer)
    c.mbpo.model_retain_epochs = 1  # the model buffer keeps this many epochs of rollouts
    c.mbpo.real_ratio = 0.05  # real transitions in each SAC batch (int(256 x 0.05) = 12)

    # PEER's representation term (only for algorithm=peer).
    c.peer = config_dict.ConfigDict()
    c.peer.beta = 5e-4

    # ALH (Quang & Lauw 2024; only for algorithm=alh): TD3 whose actor and critics also see
    # a hypothesis, a learnt embedding of transitions (s, a, r) (ira/alh.py). Defaults: the
    # authors' code/online (memTD3.py; main.py's --hidden_dim 256, --hypo_dim 64).
    c.alh = config_dict.ConfigDict()
    # g: ALH-g (their memTD3) explores with the hypothesis the last evaluation ended with;
    # a: ALH-a (memTD32) adapts it to each training episode as it explores.
    c.alh.variant = "g"
    c.alh.hypothesis_dim = 64  # H (--hypo_dim)
    c.alh.hidden = (256, 256)  # encoder and decoder widths, sigmoid (--hidden_dim)
    c.alh.lr = 3e-4  # Adam for the encoder/decoder and for the prior h_0 (theirs: fixed)
    c.alh.train_every = 10  # updates per encoder/decoder step (theirs: fixed)
    # Transitions in each sample's hypothesis; None: agent.batch_size // 2 (--mini_batch_size).
    c.alh.subset_size = placeholder(int)
    c.alh.noise = 0.2  # decoder input noise std per feature / its range in the set (ae_noise)
    c.alh.eps = 0.03  # normalise(v) = v / max(||v||, eps) (theirs: fixed)

    c.logging = config_dict.ConfigDict()
    c.logging.progress = True  # tqdm progress bar on stderr
    c.logging.console_every = 10_000  # a one-line summary every this many steps (0: never)
    # Evaluation episodes per evaluation kept in full (per-step arrays) for the sinks below;
    # the first one also gives eval/q_mean, eval/mc_return_mean and eval/overestimation.
    c.logging.record_episodes = 1
    # Rerun: <workdir>/recording-<segment>.rrd, a new segment after every checkpoint, all
    # sharing one recording id (open them together: `rerun <workdir>/recording-*.rrd`).
    c.logging.rerun = config_dict.ConfigDict()
    c.logging.rerun.enabled = True
    # MCAP: one file per recorded evaluation episode, <workdir>/mcap/eval-<step>-<index>.mcap.
    c.logging.mcap = config_dict.ConfigDict()
    c.logging.mcap.enabled = True
    c.logging.mcap.chunk_size = 65_536  # bytes; a truncated file loses at most one chunk
    c.logging.mcap.compression = "zstd"  # zstd | lz4 | none
    # The 3D scene in Rerun: the model's geoms once, then per-step body poses (cheap).
    c.logging.scene = config_dict.ConfigDict()
    c.logging.scene.enabled = True
    # Off-screen rendering of the recorded evaluation episodes (~20-100 ms a frame on CPU).
    c.logging.render = config_dict.ConfigDict()
    c.logging.render.enabled = True
    c.logging.render.every_evals = 2  # render at evaluations 0, n, 2n, ... of the run
    c.logging.render.stride = 2  # at least this many policy steps between two frames
    c.logging.render.max_frames = 60  # frames per episode at most, spread over all of it
    c.logging.render.height = 240  # at most 480
    c.logging.render.width = 320  # at most 640
    c.logging.render.camera = 0  # MuJoCo camera id; -1: the free camera
    c.logging.render.jpeg_quality = 80
    # Retrieval probes (Rerun): fixed states drawn once from the replay buffer; at each
    # probed evaluation, pi(s), its k neighbours, their distances and target-Q, a_opt/a_sub.
    c.logging.probes = config_dict.ConfigDict()
    c.logging.probes.num = 4  # 0: off
    c.logging.probes.every_evals = 1
    # TensorBoard (requirements-extras.txt): <workdir>/tensorboard/, the scalars of
    # metrics.jsonl/evals.jsonl on the step axis (clock/frame, clock/update beside them), the
    # config as hyperparameters; a resumed run continues the same logdir.
    c.logging.tensorboard = config_dict.ConfigDict()
    c.logging.tensorboard.enabled = False
    c.logging.tensorboard.video = True  # rendered evaluation frames as an animated GIF
    # Weights & Biases (requirements-extras.txt): the same scalars at step=<policy step>,
    # frame and update beside them, the config; its files in <workdir>/wandb/, the run id in
    # <workdir>/wandb-run-id, so a resumed run continues the same W&B run.
    c.logging.wandb = config_dict.ConfigDict()
    c.logging.wandb.enabled = False
    c.logging.wandb.project = "ira"
    c.logging.wandb.entity = placeholder(str)  # None: your default entity
    # online | offline (no network: `wandb sync <workdir>/wandb/offline-run-*` later) | disabled
    c.logging.wandb.mode = "online"
    c.logging.wandb.video = True  # rendered evaluation frames as an MP4

    return c
