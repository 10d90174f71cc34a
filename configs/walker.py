"""dm_control walker-walk, standing in for the paper's Walker2d (walker-run is the harder sibling).

Usage: --config=configs/walker.py (IRA) or --config=configs/walker.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("walker", "walk", algorithm=algorithm or "ira")
    return c
