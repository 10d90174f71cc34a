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

    # td3 | ddpg | ira (IRA on TD3) | ira_ddpg | nntd3 | peer.
    c.algorithm = algorithm

    c.env = config_dict.ConfigDict()
    c.env.domain = domain
    c.env.task = task
    c.env.action_repeat = 2  # published DMC results use 2
    c.env.time_limit = placeholder(float)  # seconds; None keeps the suite's (1000 frames)

    # Budget and cadence, in policy steps.
    c.num_steps = 500_000  # 1M simulator frames at action repeat 2
    c.start_steps = 5_000  # uniform random actions before the policy acts and learning starts
    c.eval_every = 5_000  # the paper evaluates every 5000 steps
    c.eval_episodes = 10
    c.score_last_evals = 10  # the run's score: mean of the last 10 evaluations
    c.checkpoint_every = 50_000
    c.log_every = 1_000  # training metrics are recorded every this many updates
    c.updates_per_step = 1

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

    # IRA (also used by nntd3 for its anchor). Ignored by td3, ddpg and peer.
    c.ira = config_dict.ConfigDict()
    c.ira.k = 10
    c.ira.buffer_size = 200_000  # n, the explored-action FIFO
    c.ira.metric = "linf"  # linf (Chebyshev, the paper's) | l1 | l2
    c.ira.retrieval_backend = "auto"  # auto | native | torch
    c.ira.representation = "rde"  # rde | infonce (IRA(CL)) | none (IRA w/o RDE)
    c.ira.alpha = 5e-4  # weight of RDE (Eq. 9) or of InfoNCE
    c.ira.infonce_temperature = 0.1
    c.ira.rde_action = "policy"  # policy: phi(s, pi(s)) as Eq. 9; replay: phi(s, a) (authors' code)
    c.ira.mu_start = 1.0
    c.ira.mu_end = 0.1
    c.ira.mu_schedule = "step"  # step | linear | constant | geometric (authors' code)
    c.ira.mu_stages = 10  # for "step"
    c.ira.mu_decay_steps = placeholder(int)  # horizon of step/linear decay; None: num_steps
    c.ira.mu_interval = 10_000  # for "geometric": updates between decays
    c.ira.mu_rate = 0.01  # for "geometric"
    c.ira.gag_reduction = "sum"  # sum: ||pi - a_opt||^2 (paper); mean: over dims (authors)
    c.ira.warmup_updates = 0  # updates before RDE/GAG switch on (authors' code: 4000)
    c.ira.buffer_fill = "env"  # env: actions taken (paper); minibatch: batch actions (authors)

    # PEER's representation term (only for algorithm=peer).
    c.peer = config_dict.ConfigDict()
    c.peer.beta = 5e-4

    c.logging = config_dict.ConfigDict()
    c.logging.progress = True  # tqdm progress bar on stderr
    c.logging.console_every = 10_000  # a one-line summary every this many steps (0: never)

    return c
