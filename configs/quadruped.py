"""dm_control quadruped-run, standing in for the paper's Ant.

Usage: --config=configs/quadruped.py (IRA) or --config=configs/quadruped.py:td3 (any algorithm).
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("quadruped", "run", algorithm=algorithm or "ira")
    return c
