"""Gymnasium Reacher-v5, the paper's Reacher (2 torques; 50-step episodes, no termination); its DMC
stand-in is reacher-hard.

Usage: --config=configs/gym/reacher.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("Reacher", algorithm)
    return c
