"""The paper's protocol on Gymnasium's MuJoCo tasks (its Table: Gym MuJoCo, here v5).

Every gym config is `common.get_config(<Gymnasium name>, algorithm)`. What differs from the
DMC defaults (configs/base.py), and where each value comes from:
- action repeat 1: Gym's tasks are stepped as they are (their frame_skip is built in), so
  policy steps = frames = Gymnasium steps;
- 1M steps, an evaluation every 5000 steps over 10 episodes, the score the mean of the last
  10 evaluations: the paper's protocol (its "Setup for Empirical Evaluation");
- 25,000 uniformly random start steps and Gaussian exploration noise 0.1: Fujimoto's TD3
  code (github.com/sfujim/TD3, main.py: --start_timesteps 25e3, --expl_noise 0.1), on which
  the paper builds; its other TD3 values (batch 256, 256-256 networks, lr 3e-4, tau 0.005,
  policy noise 0.2 clipped at 0.5, d 2) are base.py's already;
- IRA's hyperparameters are the paper's Table's (alpha 5e-4, n 2e5, k 10, mu 1.0 -> 0.1,
  d 1): base.py's and configlib's defaults for `ira`;
- rendering with camera -1: Gymnasium's own default view of the task, tracking its body
  (`ira/gym_envs.py`); most of these models have no camera of their own.
"""

from configs import base


def get_config(domain: str, algorithm: str | None = None, version: str = "v5"):
    c = base.get_config(domain, version, algorithm=algorithm or "ira")
    c.env.suite = "gym"
    c.env.action_repeat = 1
    c.num_steps = 1_000_000
    c.start_steps = 25_000
    c.eval_every = 5_000
    c.eval_episodes = 10
    c.score_last_evals = 10
    c.checkpoint_every = 100_000
    c.logging.render.camera = -1
    return c
