"""tools/evaluate.py: a checkpoint of every algorithm (and a gym task) evaluated to the same
returns as the trained learner itself; the video, MCAP and TorchScript outputs; bad inputs."""

import json
import os
import sys

import numpy as np
import pytest
import torch

from configs.gym import common
from ira import configlib, envs, sinks
from ira.evaluation import evaluate
from ira.loop import trainer_class

from .helpers import IN_PROCESS, ROOT, TINY_OVERRIDES, tiny_config
from .test_alh import SMALL as ALH_SMALL
from .test_mbpo import SMALL as MBPO_SMALL

sys.path.insert(0, os.path.join(ROOT, "tools"))
import evaluate as tool  # noqa: E402

ALGORITHMS = ["td3", "ddpg", "ira", "ira_nogag", "ira_ddpg", "nntd3", "peer", "alh", "sac",
              "ppo", "mbpo"]
EXTRA = {"alh": ALH_SMALL, "mbpo": {**MBPO_SMALL, "updates_per_step": 2},
         "ppo": {"ppo.rollout_steps": 16, "ppo.minibatches": 2, "ppo.epochs": 1}}
QUIET = {"logging.rerun.enabled": False, "logging.mcap.enabled": False}


def train(workdir, config):
    """A tiny in-process run to its end (a checkpoint); returns its trainer."""
    os.makedirs(workdir)
    logger, hooks = sinks.build(config, workdir, seed=0)
    trainer = trainer_class(config)(config, workdir, 0, "cpu", logger, hooks)
    trainer.run()
    logger.close()
    return trainer


def tiny(algorithm, **overrides):
    return configlib.resolve(tiny_config(algorithm, num_steps=80, start_steps=40,
                                         eval_every=80, **QUIET, **EXTRA.get(algorithm, {}),
                                         **overrides))


def expected_returns(trainer, seed, episodes):
    env = envs.make(trainer.config.env, seed)
    result = evaluate(trainer.agent, env, episodes, trainer.config.agent.discount, record=0)
    env.close()
    return result.returns


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_algorithm_evaluates_to_the_learners_own_returns(tmp_path, algorithm, capsys):
    trainer = train(str(tmp_path / "run"), tiny(algorithm))
    out = str(tmp_path / "eval.json")
    assert tool.main([str(tmp_path / "run"), "--episodes=3", "--seed=100",
                      f"--json={out}"]) == 0
    with open(out) as f:
        got = json.load(f)
    assert got["returns"] == expected_returns(trainer, 100, 3)
    assert got["step"] == 80 and got["std"] == pytest.approx(np.std(got["returns"]))
    printed = capsys.readouterr().out
    assert f"return {got['mean']:.1f} +- {got['std']:.1f}" in printed
    assert "episodes: " + ", ".join(f"{r:.1f}" for r in got["returns"]) in printed
    if algorithm != "alh":  # the TorchScript actor acts as the learner does
        actor = str(tmp_path / "actor.pt")
        assert tool.main([str(tmp_path / "run"), "--episodes=1", f"--export={actor}"]) == 0
        policy = torch.jit.load(actor)
        obs = np.stack([envs.make(trainer.config.env, s).reset() for s in range(4)])
        with torch.no_grad():
            acted = policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        want = np.stack([trainer.agent.act(o) for o in obs])
        np.testing.assert_allclose(acted, want, atol=1e-5)
    trainer.close()


def test_a_gym_checkpoint_evaluates_too(tmp_path):
    c = common.get_config("InvertedPendulum", "td3")
    for path, value in {**TINY_OVERRIDES, **IN_PROCESS, **QUIET, "env.time_limit": None,
                        "num_steps": 80, "start_steps": 40, "eval_every": 80}.items():
        *parents, leaf = path.split(".")
        node = c
        for p in parents:
            node = node[p]
        node[leaf] = value
    trainer = train(str(tmp_path / "run"), configlib.resolve(c))
    out = str(tmp_path / "eval.json")
    assert tool.main([str(tmp_path / "run" / "checkpoint.pt"), "--episodes=2", "--seed=5",
                      f"--json={out}"]) == 0
    with open(out) as f:
        assert json.load(f)["returns"] == expected_returns(trainer, 5, 2)
    trainer.close()


def test_video_and_mcap_of_the_evaluation(tmp_path, capsys):
    from ira.sinks import mcap_sink

    from .test_sinks import rendering_unavailable

    no_render = rendering_unavailable()
    trainer = train(str(tmp_path / "run"), tiny("ira"))
    args = [str(tmp_path / "run"), "--episodes=2", f"--mcap={tmp_path / 'mcap'}",
            f"--json={tmp_path / 'eval.json'}"]
    if not no_render:
        args.append(f"--video={tmp_path / 'ep.mp4'}")
    assert tool.main(args) == 0
    with open(tmp_path / "eval.json") as f:
        returns = json.load(f)["returns"]
    files = sorted(os.listdir(tmp_path / "mcap"))
    assert files == ["eval-000000080-00.mcap", "eval-000000080-01.mcap"]
    for name, ret in zip(files, returns):
        ep = mcap_sink.read_file(str(tmp_path / "mcap" / name))
        assert not ep.truncated and ep.length == 25
        assert ep.total_return == pytest.approx(ret, rel=1e-6)
    assert len(ep.messages.get("/camera", [])) == 0  # frames only in the first episode
    if no_render:
        pytest.skip(f"the video part needs off-screen rendering: {no_render}")
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(tmp_path / "ep.mp4"))
    frames = [f for f in reader]
    assert len(frames) == 25 and frames[0].shape == (240, 320, 3)  # every step of episode 1
    assert reader.get_meta_data()["fps"] == pytest.approx(50.0)  # cartpole: 2 x 0.01 s a step
    trainer.close()


def test_bad_inputs_are_one_line(tmp_path, capsys):
    trainer = train(str(tmp_path / "run"), tiny("td3"))
    trainer.close()
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    torch.save({"format": 1}, tmp_path / "foreign.pt")
    capsys.readouterr()  # the training's own lines
    cases = [
        ([str(tmp_path / "nowhere")], "no such file or directory"),
        ([str(tmp_path / "empty")], "holds no checkpoint.pt"),
        ([str(tmp_path / "run" / "metrics.jsonl")], "corrupt or truncated"),
        ([str(tmp_path / "junk.pt")], "corrupt or truncated"),
        ([str(tmp_path / "foreign.pt")], "not an ira checkpoint"),
        ([str(tmp_path / "run"), "--seed=-1"], "give a seed in 0.."),
        ([str(tmp_path / "run"), "--episodes=0"], "give at least 1"),
        ([str(tmp_path / "run"), "--video=out.avi"], "give a .mp4 or .gif"),
    ]
    for args, match in cases:
        assert tool.main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], (args, err)
