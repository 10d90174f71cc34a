"""Gymnasium InvertedPendulum-v5, the paper's InvertedPendulum (1 force in +-3; terminates when the
pole passes 0.2 rad); its DMC stand-in is cartpole-balance.

Usage: --config=configs/gym/inverted_pendulum.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("InvertedPendulum", algorithm)
    return c
