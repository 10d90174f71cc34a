"""dm_control hopper-hop, standing in for the paper's Hopper (hopper-stand is the easier sibling).

Usage: --config=configs/hopper.py (IRA) or --config=configs/hopper.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("hopper", "hop", algorithm=algorithm or "ira")
    return c
