"""dm_control cheetah-run, standing in for the paper's HalfCheetah.

Usage: --config=configs/cheetah.py (IRA) or --config=configs/cheetah.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("cheetah", "run", algorithm=algorithm or "ira")
    if c.algorithm == "mbpo":  # the authors' HalfCheetah (examples/config/halfcheetah/0.py)
        c.updates_per_step = 40  # n_train_repeat
        c.sac.target_entropy = -3.0  # -|A| / 2
    return c
