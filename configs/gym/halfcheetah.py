"""Gymnasium HalfCheetah-v5, the paper's HalfCheetah (its 6 torques, 17 observations, no
termination); its DMC stand-in is cheetah-run.

Usage: --config=configs/gym/halfcheetah.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("HalfCheetah", algorithm)
    if c.algorithm == "mbpo":  # the authors' HalfCheetah (examples/config/halfcheetah/0.py)
        c.updates_per_step = 40  # n_train_repeat
        c.sac.target_entropy = -3.0  # -|A| / 2
    return c
