"""Gymnasium's MuJoCo tasks (the paper's benchmark): the wrapper's semantics, every gym config
training through the binary, recordings, and an exact resume mid-episode."""

import io
import json
import os

import numpy as np
import pytest
import torch

from configs.gym import common
from ira import configlib
from ira.envs import UnknownTaskError, make
from ira.gym_envs import PAPER_TASKS, GymEnv, check_task, terminates

from .helpers import flag_overrides, run_binary

GYM_CONFIGS = ["halfcheetah", "hopper", "walker2d", "ant", "humanoid", "reacher",
               "inverted_pendulum", "inverted_double_pendulum"]


def rollout(env, actions):
    """(observations, rewards, discounts, lasts) of one episode from reset()."""
    obs, rewards, discounts, lasts = [env.reset()], [], [], []
    for a in actions:
        s = env.step(a)
        obs.append(s.obs)
        rewards.append(s.reward)
        discounts.append(s.discount)
        lasts.append(s.last)
        if s.last:
            break
    return np.stack(obs), np.array(rewards), np.array(discounts), np.array(lasts)


def test_a_falling_hopper_terminates_without_bootstrap():
    env = GymEnv("Hopper", "v5", seed=0)
    assert env.reset().dtype == np.float32 and env.obs_dim == 11 and env.act_dim == 3
    # A constant full torque throws the hopper over within a few dozen steps.
    obs, rewards, discounts, lasts = rollout(env, [np.ones(3)] * 1000)
    assert len(rewards) < 200 and lasts[-1] and not lasts[:-1].any()
    assert discounts[-1] == 0.0 and (discounts[:-1] == 1.0).all()
    assert obs.dtype == np.float32
    env.close()


def test_halfcheetah_is_cut_by_its_time_limit_and_bootstraps_through_it():
    env = GymEnv("HalfCheetah", "v5", seed=0)
    assert env.episode_steps == 1000 and env.control_timestep == pytest.approx(0.05)
    _, rewards, discounts, lasts = rollout(env, [np.zeros(6)] * 2000)
    assert len(rewards) == 1000 and lasts[-1] and (discounts == 1.0).all()
    # env.time_limit in seconds, as for dm_control: 0.5 s at dt 0.05 is 10 steps.
    short = GymEnv("HalfCheetah", "v5", seed=0, time_limit=0.5)
    _, rewards, discounts, _ = rollout(short, [np.zeros(6)] * 100)
    assert len(rewards) == 10 and discounts[-1] == 1.0 and short.episode_steps == 10
    # Action repeat: frames per step, the rewards summed.
    rep = GymEnv("HalfCheetah", "v5", seed=0, action_repeat=4)
    rep.reset()
    s = rep.step(np.zeros(6))
    assert s.frames == 4 and rep.episode_steps == 250
    for e in (env, short, rep):
        e.close()


def test_actions_are_scaled_to_each_tasks_bounds():
    humanoid = GymEnv("Humanoid", "v5", seed=0)
    humanoid.reset()
    a = np.linspace(-1, 1, humanoid.act_dim)
    humanoid.step(np.concatenate([a[:-1], [7.0]]))  # out of range: clipped to 1 first
    np.testing.assert_allclose(humanoid.unwrapped.data.ctrl[:-1], 0.4 * a[:-1])
    assert humanoid.unwrapped.data.ctrl[-1] == pytest.approx(0.4)
    pendulum = GymEnv("InvertedPendulum", "v5", seed=0)
    pendulum.reset()
    pendulum.step(np.array([-0.5]))
    assert pendulum.unwrapped.data.ctrl[0] == pytest.approx(-1.5)  # of +-3
    humanoid.close()
    pendulum.close()


def test_same_seed_same_episode_and_the_rng_state_replays_an_episode():
    g = np.random.default_rng(0)
    actions = list(g.uniform(-1, 1, (50, 6)))
    a, b, c = (GymEnv("HalfCheetah", "v5", seed=s) for s in (3, 3, 4))
    first, again, other = rollout(a, actions), rollout(b, actions), rollout(c, actions)
    for x, y in zip(first, again):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(first[0][0], other[0][0])  # another seed: another start
    # The generator's state at an episode's start, through a checkpoint's torch.save/load,
    # starts the same episode again after others have been played.
    buf = io.BytesIO()
    torch.save({"rng": a.rng_state()}, buf)
    second = rollout(a, actions)
    a.set_rng_state(torch.load(io.BytesIO(buf.getvalue()), weights_only=True)["rng"])
    replayed = rollout(a, actions)
    for x, y in zip(second, replayed):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(rollout(a, actions)[0][0], second[0][0])
    for e in (a, b, c):
        e.close()


def test_unknown_gym_tasks_get_one_line_naming_the_fix():
    with pytest.raises(UnknownTaskError, match="set --config.env.domain to one of .*HalfCheetah"):
        check_task("HalfCheeta", "v5")
    with pytest.raises(UnknownTaskError, match="set --config.env.task to one of .*v5"):
        check_task("HalfCheetah", "v9")
    c = common.get_config("Hopper", "mbpo")
    with pytest.raises(configlib.ConfigError, match="Hopper's episodes terminate"):
        configlib.resolve(c)
    assert terminates("Hopper") and not terminates("HalfCheetah")


def test_the_task_list_is_the_installed_registrys():
    """gym_envs.GYM_TASKS (what config validation checks without importing Gymnasium) is the
    installed registry's MuJoCo tasks of version 4 and up."""
    import gymnasium

    from ira import gym_envs

    installed = sorted(i for i, spec in gymnasium.envs.registry.items()
                       if isinstance(spec.entry_point, str) and ".mujoco." in spec.entry_point
                       and spec.version is not None and spec.version >= 4)
    assert gym_envs.known_tasks() == installed


def test_every_paper_task_has_a_config_with_the_papers_protocol():
    import importlib

    seen = set()
    for name in GYM_CONFIGS:
        mod = importlib.import_module(f"configs.gym.{name}")
        for algorithm, d in (("ira", 1), ("td3", 2)):
            c = configlib.resolve(mod.get_config(algorithm))
            assert (c.env.suite, c.env.task, c.env.action_repeat) == ("gym", "v5", 1)
            assert (c.num_steps, c.eval_every, c.eval_episodes, c.score_last_evals) == (
                1_000_000, 5000, 10, 10)
            assert (c.start_steps, c.agent.exploration_noise) == (25_000, 0.1)  # Fujimoto's
            assert c.agent.policy_delay == d
        ira = configlib.resolve(mod.get_config("ira"))
        assert (ira.ira.mu_start, ira.ira.mu_end, ira.ira.k, ira.ira.buffer_size,
                ira.ira.alpha) == (1.0, 0.1, 10, 200_000, 5e-4)  # the paper's Table
        seen.add(ira.env.domain)
        env = make(ira.env, 0)
        assert env.obs_dim > 0 and env.reset().shape == (env.obs_dim,)
        env.close()
    assert seen == set(PAPER_TASKS)


def gym_args(name, workdir, steps=2000, **overrides):
    base = {"num_steps": steps, "start_steps": 1000, "eval_every": 1000, "eval_episodes": 1,
            "checkpoint_every": 1000, "log_every": 200, "ira.buffer_size": 5000,
            "logging.mcap.enabled": False, "logging.rerun.enabled": False,
            "env.time_limit": None, **overrides}
    flags = [f for f in flag_overrides(**{k: v for k, v in base.items() if v is not None})]
    flags = [f for f in flags if not f.startswith("--config.env.time_limit")]
    if overrides.get("env.time_limit") is not None:
        flags.append(f"--config.env.time_limit={overrides['env.time_limit']}")
    return [f"--config=configs/gym/{name}.py", f"--workdir={workdir}", *flags]


@pytest.mark.parametrize("name", GYM_CONFIGS)
def test_each_gym_config_trains_ira_for_2k_steps(tmp_path, name):
    p = run_binary(gym_args(name, tmp_path / "run"))
    assert p.returncode == 0, p.stderr[-2000:]
    with open(tmp_path / "run" / "summary.json") as f:
        summary = json.load(f)
    assert summary["step"] == 2000 and summary["frame"] == 2000  # action repeat 1
    assert summary["updates"] == 1000 and np.isfinite(summary["score"])
    with open(tmp_path / "run" / "config.json") as f:
        assert json.load(f)["env"]["suite"] == "gym"


def test_a_gym_run_records_its_scene_camera_and_mcap_episodes(tmp_path):
    from ira.sinks import mcap_sink

    run = tmp_path / "run"
    p = run_binary(gym_args("halfcheetah", run, steps=1200, start_steps=1100, eval_every=600,
                            **{"logging.mcap.enabled": True, "logging.rerun.enabled": True,
                               "logging.render.enabled": True,
                               "logging.render.every_evals": 1,
                               "logging.render.max_frames": 3}))
    assert p.returncode == 0, p.stderr[-2000:]
    files = sorted(os.listdir(run / "mcap"))
    assert files == ["eval-000000600-00.mcap", "eval-000001200-00.mcap"]
    ep = mcap_sink.read_file(str(run / "mcap" / files[-1]))
    counts = {t: len(m) for t, m in ep.messages.items()}
    assert counts["/obs"] == counts["/tf"] == 1000  # HalfCheetah's whole episode
    assert counts["/scene"] == 1 and counts["/camera"] == 3
    _, _, img = ep.messages["/camera"][0]
    assert img["format"] == "jpeg" and img["data"][:2] == b"\xff\xd8"
    # Rerun: the model's geoms (static) and a pose per moving body and step, from the
    # env's own MjModel / MjData; the camera frames.
    from rerun.chunk import RrdReader

    rows, static = {}, set()
    for rrd in sorted(run.glob("recording-*.rrd")):
        for chunk in RrdReader(str(rrd)).stream().to_chunks():
            if chunk.is_static:
                static.add(chunk.entity_path)
            else:
                rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/eval/episode_0/camera"] == 6 and rows["/world/torso"] == 2000
    # the body's geoms; the 40 m floor is left out of Rerun's scene (the grid stands in for it,
    # so that the 3D view frames the body: ira/sinks/framing.py)
    assert any(p.startswith("/world/torso/") for p in static) and "/world/floor" not in static


def test_a_gym_run_killed_mid_episode_resumes_bit_identically(tmp_path):
    """Hopper (episodes terminate): a run stopped by Ctrl-C inside an update, mid-episode,
    resumes from the checkpoint by replaying the episode, and ends as an uninterrupted one."""
    args = ["--config=configs/gym/hopper.py", "--seed=5",
            *flag_overrides(num_steps=400, start_steps=100, eval_every=100,
                            checkpoint_every=100)]
    ref, stopped = str(tmp_path / "ref"), str(tmp_path / "stopped")
    done = run_binary([*args, f"--workdir={ref}"])
    assert done.returncode == 0, done.stderr[-2000:]
    p = run_binary([*args, f"--workdir={stopped}"], env={"IRA_FAULT": "sigint_update:137"})
    assert p.returncode == 130, p.stderr[-2000:]
    state = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=True)
    assert state["mid_episode"] and len(state["episode"]["actions"]) > 0
    p = run_binary([*args, f"--workdir={stopped}"])
    assert p.returncode == 0 and "resuming" in p.stderr, p.stderr[-2000:]
    a, b = (torch.load(os.path.join(w, "checkpoint.pt"), weights_only=True) for w in (ref, stopped))
    for name in ("actor", "critic"):
        assert torch.equal(a["agent"][name], b["agent"][name]), name
    with open(os.path.join(ref, "evals.jsonl")) as f, open(
            os.path.join(stopped, "evals.jsonl")) as g:
        assert [json.loads(x)["eval/return"] for x in f] == [json.loads(x)["eval/return"]
                                                             for x in g]


def test_report_prints_the_papers_table_form_for_gym_runs_with_published_rows():
    from tools import gym_table
    from tools.report import Run

    def run(method, seed, returns):
        r = np.array(returns, float)
        return Run(path=f"/x/{method}/seed{seed}", task="HalfCheetah-v5", method=method,
                   seed=seed, frames=np.arange(1, len(r) + 1) * 5000.0, returns=r,
                   q_mean=r * np.nan, mc_return=r * np.nan, wall=r * 0, last_evals=2)

    groups = {"HalfCheetah-v5": {"td3": [run("td3", 0, [100, 300, 500]),
                                         run("td3", 1, [200, 700, 300])]},
              "cheetah-run": {"td3": [run("td3", 0, [1, 2, 3])]}}
    text = gym_table.table(groups)
    row = next(line for line in text.splitlines() if line.startswith("| HalfCheetah-v5 | td3"))
    # scores 400 and 500 (last 2 evaluations), best 500 and 700
    assert "| 450 +- 50 (n=2, 15,000 steps) | 600 +- 100 |" in row
    assert "7442 +- 477" in row and "9637 +- 859" in row  # the paper's TD3, Fujimoto's
    assert "cheetah-run" not in text  # dm_control tasks are not the paper's table
    assert gym_table.table({"cheetah-run": groups["cheetah-run"]}) is None
