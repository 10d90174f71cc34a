"""dm_control reacher-hard, standing in for the paper's Reacher.

Usage: --config=configs/reacher.py (IRA) or --config=configs/reacher.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("reacher", "hard", algorithm=algorithm or "ira")
    c.start_steps = 1000  # TD3's choice for the small tasks
    return c
