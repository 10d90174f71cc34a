"""Gymnasium InvertedDoublePendulum-v5, the paper's InvertedDoublePendulum (1 force; terminates
when the tip drops below 1 m); its DMC stand-in is cartpole-two_poles.

Usage: --config=configs/gym/inverted_double_pendulum.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("InvertedDoublePendulum", algorithm)
    return c
