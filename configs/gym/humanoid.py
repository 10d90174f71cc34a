"""Gymnasium Humanoid-v5, the paper's Humanoid (17 torques in +-0.4, 348 observations; terminates
when the torso leaves [1, 2] m); its DMC stand-in is humanoid-run.

Usage: --config=configs/gym/humanoid.py (IRA), or with :td3 (any algorithm).
The paper's protocol: configs/gym/common.py.
"""

from configs.gym import common


def get_config(algorithm: str | None = None):
    c = common.get_config("Humanoid", algorithm)
    return c
