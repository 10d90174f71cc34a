"""Gymnasium Ant-v5, the paper's Ant (8 torques, 105 observations (v5 keeps the contact forces);
terminates when the torso leaves [0.2, 1] m); its DMC stand-in is quadruped-run.

Usage: --config=configs/gym/ant.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("Ant", algorithm)
    return c
