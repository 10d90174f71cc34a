"""dm_control humanoid-run, standing in for the paper's Humanoid.

Usage: --config=configs/humanoid.py (IRA) or --config=configs/humanoid.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("humanoid", "run", algorithm=algorithm or "ira")
    return c
