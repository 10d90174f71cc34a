"""dm_control cartpole-two_poles, standing in for the paper's InvertedDoublePendulum.

The same body (a cart with two poles), but the suite's task swings the poles up, which is
harder than the gym task's balancing from upright; the suite has no two-pole balance task.

Usage: --config=configs/cartpole_two_poles.py (IRA), or
--config=configs/cartpole_two_poles.py:td3 for another algorithm.
"""

from configs import base


def get_config(algorithm: str | None = None):
    c = base.get_config("cartpole", "two_poles", algorithm=algorithm or "ira")
    c.start_steps = 1000  # TD3's choice for the small tasks
    return c
