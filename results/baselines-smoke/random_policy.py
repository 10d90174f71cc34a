
import numpy as np

import ira  # noqa
from ira.envs import DMCEnv

for dom, task in (("cheetah", "run"), ("walker", "walk")):
    env = DMCEnv(dom, task, 10_000, 2)
    rng = np.random.default_rng(0)
    rets = []
    for _ in range(10):
        env.reset()
        total, last = 0.0, False
        while not last:
            s = env.step(rng.uniform(-1, 1, env.act_dim))
            total, last = total + s.reward, s.last
        rets.append(total)
    print(dom, task, "uniform random policy, 10 episodes:", round(float(np.mean(rets)), 1),
          "+-", round(float(np.std(rets)), 1))
