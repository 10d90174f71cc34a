"""The real binary, end to end, on a tiny budget; and its answers to bad input."""

import json
import os

import pytest
import torch

from ira import runinfo

from .helpers import flag_overrides, run_binary


@pytest.fixture(scope="module")
def td3_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("run") / "td3"
    proc = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                       "--seed=1", *flag_overrides(num_steps=400)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return workdir, proc


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


def test_run_directory_contents(td3_run):
    workdir, proc = td3_run
    for name in ("config.json", "meta.json", "metrics.jsonl", "evals.jsonl", "summary.json",
                 "checkpoint.pt"):
        assert (workdir / name).exists(), name
    config = json.loads((workdir / "config.json").read_text())
    assert config["algorithm"] == "td3" and config["agent"]["policy_delay"] == 2
    meta = json.loads((workdir / "meta.json").read_text())
    assert meta["seed"] == 1 and "torch" in meta["packages"] and meta["commit"]
    evals = read_jsonl(workdir / "evals.jsonl")
    assert [e["step"] for e in evals] == [100, 200, 300, 400]
    assert all(e["frame"] == 2 * e["step"] for e in evals)
    assert all(isinstance(e["eval/return"], float) for e in evals)
    metrics = read_jsonl(workdir / "metrics.jsonl")
    train = [m for m in metrics if "train/critic_loss" in m]
    assert train and all("train/actor_loss" in m and "update" in m for m in train)
    episodes = [m for m in metrics if "train/episode_return" in m]
    assert len(episodes) == 400 // 25
    summary = json.loads((workdir / "summary.json").read_text())
    assert summary["step"] == 400 and summary["num_evals"] == 4
    assert summary["score"] == pytest.approx(sum(e["eval/return"] for e in evals) / 4)
    state = torch.load(workdir / "checkpoint.pt", weights_only=True)
    assert state["run"]["step"] == 400 and state["agent"]["num_updates"] == 300
    assert "eval at step 400" in proc.stderr


def test_recorded_command_runs_again(tmp_path):
    """meta.json's command, typed in its cwd, is the same run: it resumes (and is done)."""
    import shlex
    import subprocess
    import sys

    workdir = tmp_path / "run"
    first = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                        *flag_overrides(num_steps=400)])
    assert first.returncode == 0, first.stderr[-2000:]
    meta = json.loads((workdir / "meta.json").read_text())
    argv = shlex.split(meta["command"])
    if os.environ.get("IRA_LAUNCHER"):  # under ./run the command starts with the wrapper
        assert argv[0] == os.environ["IRA_LAUNCHER"]
        argv = argv[1:]
    assert argv[:3] == ["python", "-m", "ira.main"]
    proc = subprocess.run([sys.executable, *argv[1:]], cwd=meta["cwd"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "resuming" in proc.stderr and "from step 400" in proc.stderr


def test_final_evaluation_at_the_end_of_any_budget(tmp_path):
    proc = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={tmp_path}",
                       *flag_overrides(num_steps=250, eval_every=1000)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert [e["step"] for e in read_jsonl(tmp_path / "evals.jsonl")] == [250]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["score"] is not None and summary["num_evals"] == 1


def test_help_exits_zero():
    proc = run_binary(["--help"], timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "--config" in proc.stdout and "--threads" in proc.stdout and "(default: '1')" in \
        proc.stdout
    # The examples run as the README's do (a bare `python -m ira.main` outside .venv fails
    # with "No module named 'absl'").
    examples = [ln.strip() for ln in proc.stdout.splitlines() if "-m ira.main" in ln]
    assert examples and all(ln.startswith("./run python -m ira.main") for ln in examples)


def test_evaluations_log_the_value_gap_over_complete_returns(tmp_path):
    # 25-step episodes at gamma 0.5: the last 5 steps' MC returns are cut short
    proc = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={tmp_path}",
                       *flag_overrides(num_steps=200), "--config.agent.discount=0.5",
                       "--config.logging.rerun.enabled=False"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    evals = read_jsonl(tmp_path / "evals.jsonl")
    assert [e["eval/head_steps"] for e in evals] == [20.0, 20.0]
    for e in evals:
        assert e["eval/head_gap"] == pytest.approx(e["eval/head_q"] - e["eval/head_mc_return"])


def test_rerun_resumes_and_a_changed_config_is_refused(td3_run, tmp_path):
    workdir, _ = td3_run
    more = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                       "--seed=1", *flag_overrides(num_steps=500)])
    assert more.returncode == 0, more.stderr[-2000:]
    assert "resuming" in more.stderr and "from step 400" in more.stderr
    meta = json.loads((workdir / "meta.json").read_text())
    [first] = meta["earlier_starts"]  # the first start's provenance survives the resume
    assert first["commit"] == meta["commit"] and first["next_start_resumed_at_step"] == 400
    assert first["cpu"] == meta["cpu"] == runinfo.cpu() != ""  # where each start ran
    assert "--config.num_steps=400" in first["command"] and first["started"]
    evals = read_jsonl(workdir / "evals.jsonl")
    assert [e["step"] for e in evals] == [100, 200, 300, 400, 500]
    bad = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                      "--seed=1", *flag_overrides(num_steps=600), "--config.agent.tau=0.01"])
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "agent.tau" in bad.stderr and "--fresh" in bad.stderr


@pytest.mark.parametrize("args,match", [
    (["--config=configs/cheetah.py", "--config.env.domain=cheeta"], "set --config.env.domain"),
    (["--config=configs/cheetah.py:a2c"], "set --config.algorithm to one of"),
    (["--config=configs/cheetah.py", "--config.ira.kk=3"], "kk"),
    (["--config=configs/cheetah.py", "--config.ira.k=three"], "ira.k"),
    (["--config=configs/cheetah.py", "--config.ira.k=1"], "ira.k must be >= 2"),
    (["--config=configs/cheetah.py", "--workdir=/etc/hostname/run"], "pass a writable --workdir"),
    (["--config=configs/cheetah.py", "--config.ira.representation=infonce",
      "--config.agent.backend=native"], "agent.backend=torch"),
    (["--config=configs/cheetah.py:ppo", "--config.agent.backend=native"], "agent.backend=torch"),
    (["--config=configs/cheetah.py:ppo", "--config.ppo.minibatches=3"], "ppo.minibatches"),
    (["--config=configs/nope.py"], "nope.py"),
    pytest.param(["--config=configs/cheetah.py", "--device=cuda"], "pass --device=cpu",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="has CUDA")),
])
def test_bad_input_is_one_line_and_nonzero(args, match):
    proc = run_binary(args, timeout=120)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and match in lines[0], lines[0]
    assert proc.stdout == ""


def test_fresh_moves_old_files_aside(td3_run, tmp_path):
    workdir = tmp_path / "again"  # the first run also runs the native update end to end
    first = run_binary(["--config=configs/cartpole_balance.py:ddpg", f"--workdir={workdir}",
                        *flag_overrides(num_steps=200), "--config.agent.backend=native"])
    assert first.returncode == 0, first.stderr[-2000:]
    again = run_binary(["--config=configs/cartpole_balance.py:ddpg", f"--workdir={workdir}",
                        "--fresh", *flag_overrides(num_steps=200)])
    assert again.returncode == 0, again.stderr[-2000:]
    moved = [d for d in os.listdir(workdir) if d.startswith("previous-")]
    assert len(moved) == 1 and (workdir / moved[0] / "evals.jsonl").exists()
    assert len(read_jsonl(workdir / "evals.jsonl")) == 2


def test_algorithm_override_runs_ppo_without_a_replay_buffer(tmp_path):
    proc = run_binary(["--config=configs/cartpole_balance.py", "--config.algorithm=ppo",
                       f"--workdir={tmp_path}", *flag_overrides(num_steps=100),
                       "--config.ppo.rollout_steps=50", "--config.ppo.minibatches=5"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["algorithm"] == "ppo" and config["ppo"]["anneal_steps"] == 100
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["replay"] is None and state["agent"]["iterations"] == 2
    assert state["agent"]["num_updates"] == 2 * 10 * 5  # rollouts x epochs x minibatches
    assert state["agent"]["obs_rms"]["count"] > 100  # every observation, final ones too
    [ev] = read_jsonl(tmp_path / "evals.jsonl")
    assert ev["step"] == 100 and "eval/q_mean" in ev  # V(s) on the recorded episode


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_ira_trains_on_cuda(tmp_path):
    """The CUDA path end to end: networks, buffers' samples and retrieval on the GPU."""
    proc = run_binary(["--config=configs/cheetah.py:ira", f"--workdir={tmp_path}", "--seed=0",
                       "--device=cuda", *flag_overrides()])
    assert proc.returncode == 0, proc.stderr[-3000:]
    evals = read_jsonl(tmp_path / "evals.jsonl")
    assert [e["step"] for e in evals] == [100, 200, 300]
    assert all(abs(e["eval/return"]) < 1e6 for e in evals)
    assert json.loads((tmp_path / "meta.json").read_text())["device"].startswith("cuda")


def test_counts_are_singular_for_one():
    from ira import main

    assert (main._count(1, "evaluation"), main._count(3, "evaluation")) == (
        "1 evaluation", "3 evaluations")
