"""Gymnasium Hopper-v5, the paper's Hopper (3 torques; the episode terminates when it falls); its
DMC stand-in is hopper-hop.

Usage: --config=configs/gym/hopper.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("Hopper", algorithm)
    return c
