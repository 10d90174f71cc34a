"""Gymnasium Walker2d-v5, the paper's Walker2d (6 torques; terminates when it falls); its DMC
stand-in is walker-walk.

Usage: --config=configs/gym/walker2d.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("Walker2d", algorithm)
    return c
