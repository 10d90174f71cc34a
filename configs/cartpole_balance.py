"""dm_control cartpole-balance, standing in for the paper's InvertedPendulum.

Usage: --config=configs/cartpole_balance.py (IRA), or
--config=configs/cartpole_balance.py:td3 for another algorithm.
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("cartpole", "balance", algorithm=algorithm or "ira")
    c.start_steps = 1000  # TD3's choice for the small tasks
    return c
