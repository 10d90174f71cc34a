"""The dm_control wrapper over every task config: specs, dtypes, seeding, truncation."""

import glob
import importlib.util
import os

import numpy as np
import pytest

from ira.envs import DMCEnv, UnknownTaskError, check_task

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASK_CONFIGS = sorted(p for p in glob.glob(os.path.join(ROOT, "configs", "*.py"))
                      if os.path.basename(p) not in ("base.py", "__init__.py"))


def load_config(path, arg=None):
    spec = importlib.util.spec_from_file_location("cfg", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(arg)


def test_there_are_eight_task_configs():
    assert len(TASK_CONFIGS) == 8


@pytest.mark.parametrize("path", TASK_CONFIGS, ids=os.path.basename)
def test_env_over_task_config(path):
    c = load_config(path)
    env = DMCEnv(c.env.domain, c.env.task, seed=3, action_repeat=c.env.action_repeat)
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (env.obs_dim,)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (20, env.act_dim)).astype(np.float32)
    traj = []
    for a in actions:
        s = env.step(a)
        assert s.obs.dtype == np.float32 and s.obs.shape == (env.obs_dim,)
        assert s.frames == c.env.action_repeat and s.discount == 1.0
        traj.append((s.obs, s.reward))
    # Same seed, same actions -> the same episode.
    twin = DMCEnv(c.env.domain, c.env.task, seed=3, action_repeat=c.env.action_repeat)
    assert np.array_equal(twin.reset(), obs)
    for a, (o, r) in zip(actions, traj):
        s = twin.step(a)
        assert np.array_equal(s.obs, o) and s.reward == r
    other = DMCEnv(c.env.domain, c.env.task, seed=4, action_repeat=c.env.action_repeat)
    assert not np.array_equal(other.reset(), obs) or c.env.domain == "cheetah"
    for e in (env, twin, other):
        e.close()


def test_action_repeat_sums_rewards_of_repeated_frames():
    one = DMCEnv("cartpole", "balance", seed=0, action_repeat=1)
    three = DMCEnv("cartpole", "balance", seed=0, action_repeat=3)
    one.reset(), three.reset()
    a = np.array([0.3], np.float32)
    singles = [one.step(a) for _ in range(3)]
    s = three.step(a)
    assert s.frames == 3 and s.reward == pytest.approx(sum(x.reward for x in singles))
    assert np.array_equal(s.obs, singles[-1].obs)


def test_time_limit_is_a_truncation_not_a_termination():
    env = DMCEnv("cartpole", "balance", seed=0, action_repeat=2, time_limit=0.1)  # 10 frames
    env.reset()
    steps = []
    while True:
        s = env.step(np.zeros(1, np.float32))
        steps.append(s)
        if s.last:
            break
    assert len(steps) == 5 and sum(s.frames for s in steps) == 10
    assert steps[-1].discount == 1.0  # bootstrap through the time limit


def test_unknown_task_messages_name_the_fix():
    with pytest.raises(UnknownTaskError, match="set --config.env.domain"):
        check_task("cheeta", "run")
    with pytest.raises(UnknownTaskError, match="set --config.env.task to one of .*run"):
        check_task("cheetah", "walk")


def test_the_task_list_is_the_installed_suites():
    """envs.DMC_TASKS (what config validation checks without importing dm_control) is the
    installed dm_control's suite.ALL_TASKS, in its order."""
    from dm_control import suite

    from ira import envs

    assert envs.known_tasks() == list(suite.ALL_TASKS)
