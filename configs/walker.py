"""dm_control walker-walk, standing in for the paper's Walker2d (walker-run is the harder sibling).

Usage: --config=configs/walker.py (IRA) or --config=configs/walker.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("walker", "walk", algorithm=algorithm or "ira")
    if c.algorithm == "mbpo":  # the authors' Walker2d (examples/config/walker2d/0.py)
        c.sac.target_entropy = -3.0  # -|A| / 2; n_train_repeat 20: MBPO's default
    return c
