"""Exact resume after SIGKILL, crash-safe logs, and determinism (reliability issue)."""

import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest
import torch

from .helpers import ROOT, flag_overrides, run_binary

# Per algorithm: (budget, extra flags). PPO learns from rollouts of 64 steps, so its
# checkpoints (every 100 steps, at episode ends) hold a partial rollout. MBPO: a tiny
# ensemble refit every 50 steps (at steps 101, 151, ...: checkpoints fall between fits),
# two updates per step, and a rollout schedule whose length (1 -> 3) and model buffer grow
# over the run.
MBPO_FLAGS = ["--config.mbpo.ensemble_size=3", "--config.mbpo.num_elites=2",
              "--config.mbpo.model_hidden=(16,16,)", "--config.mbpo.model_weight_decay=(0,0,0,)",
              "--config.mbpo.model_batch_size=32", "--config.mbpo.model_max_epochs=5",
              "--config.mbpo.rollout_batch_size=16", "--config.mbpo.model_train_freq=50",
              "--config.mbpo.epoch_length=50", "--config.mbpo.rollout_schedule=(0,3,1,3,)",
              "--config.updates_per_step=2"]
CASES = {"ira": (600, []), "sac": (300, []),
         "ppo": (300, ["--config.ppo.rollout_steps=64", "--config.ppo.minibatches=4"]),
         "mbpo": (300, MBPO_FLAGS)}


def args_for(algorithm):
    steps, extra = CASES[algorithm]
    return [f"--config=configs/cartpole_balance.py:{algorithm}", "--seed=7",
            *flag_overrides(num_steps=steps, eval_every=100, checkpoint_every=100), *extra]


ARGS = args_for("ira")


def evals(workdir):
    with open(os.path.join(workdir, "evals.jsonl")) as f:
        return [(r["step"], r["eval/return"]) for r in map(json.loads, f)]


def metric_rows(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [{k: v for k, v in r.items() if k != "wall" and not k.startswith("perf/")}
            for r in rows]  # (timings differ between runs)


def final_agent(workdir):
    return torch.load(os.path.join(workdir, "checkpoint.pt"), weights_only=True)["agent"]


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """reference(algorithm): the uninterrupted run that every interrupted one must
    reproduce, made once per algorithm."""
    made = {}

    def reference(algorithm):
        if algorithm not in made:
            ref = str(tmp_path_factory.mktemp("resume") / algorithm)
            done = run_binary([*args_for(algorithm), f"--workdir={ref}"])
            assert done.returncode == 0, done.stderr[-2000:]
            made[algorithm] = ref
        return made[algorithm]

    return reference


@pytest.fixture(scope="module")
def reference(references):
    return references("ira")


def assert_same_state(a, b, path="agent"):
    """Every tensor and number of two checkpointed states is identical."""
    assert type(a) is type(b), path
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    else:
        assert a == b, path


def assert_same_run(ref, other, steps=CASES["ira"][0]):
    assert_same_state(final_agent(ref), final_agent(other))
    assert evals(ref) == evals(other)
    assert [s for s, _ in evals(other)] == list(range(100, steps + 1, 100))
    assert metric_rows(ref) == metric_rows(other)  # no duplicated or missing rows
    assert not any(n.startswith("checkpoint.pt.tmp") for n in os.listdir(other))


@pytest.mark.parametrize("algorithm", list(CASES))
def test_killed_and_resumed_run_is_bit_identical(tmp_path, references, algorithm):
    args = args_for(algorithm)
    ref, killed = references(algorithm), str(tmp_path / "killed")

    # 1: killed in the middle of the second evaluation (its first episode).
    p = run_binary([*args, f"--workdir={killed}"], env={"IRA_FAULT": "eval_episode:3"})
    assert p.returncode == -signal.SIGKILL
    # 2: killed while writing its second checkpoint (the file is left half written).
    p = run_binary([*args, f"--workdir={killed}"], env={"IRA_FAULT": "checkpoint_write:2"})
    assert p.returncode == -signal.SIGKILL and "resuming" in p.stderr
    assert any(n.startswith("checkpoint.pt.tmp") for n in os.listdir(killed))
    if algorithm == "ira":
        # 3: killed from outside at a random moment once it has made progress, with
        # wall-clock checkpoints every ~0.1 s, so it resumes from one taken mid-episode.
        proc = subprocess.Popen([sys.executable, "-m", "ira.main", *args,
                                 f"--workdir={killed}", "--config.checkpoint_minutes=0.002"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        start = os.path.getsize(os.path.join(killed, "metrics.jsonl"))
        deadline = time.time() + 120
        while os.path.getsize(os.path.join(killed, "metrics.jsonl")) <= start + 200:
            assert proc.poll() is None and time.time() < deadline
            time.sleep(0.05)
        time.sleep(random.uniform(0.0, 1.0))
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    else:  # (the random kill once is enough) 3: Ctrl-C mid-episode, inside an update
        # SAC: step 237; PPO: the update at step 256; MBPO (2 per step): step 237
        at = {"sac": 37, "ppo": 5, "mbpo": 73}[algorithm]
        p = run_binary([*args, f"--workdir={killed}"], env={"IRA_FAULT": f"sigint_update:{at}"})
        assert p.returncode == 130, p.stderr[-2000:]
        state = torch.load(os.path.join(killed, "checkpoint.pt"), weights_only=True)
        assert state["mid_episode"] and state["run"]["step"] == {
            "sac": 237, "ppo": 256, "mbpo": 237}[algorithm]
    # 4: the last resume runs to the end.
    p = run_binary([*args, f"--workdir={killed}"])
    assert p.returncode == 0, p.stderr[-2000:]
    assert_same_run(ref, killed, CASES[algorithm][0])

    logged = set().union(*metric_rows(ref))  # what each learner reports
    assert {"sac": {"train/alpha", "train/entropy", "train/q1", "train/temperature_loss"},
            "ppo": {"train/value_loss", "train/policy_loss", "train/clip_fraction",
                    "train/approx_kl", "train/explained_variance", "train/entropy"},
            "ira": {"train/gag_loss", "ira/opt_is_nearest"},
            "mbpo": {"train/alpha", "train/entropy", "mbpo/holdout_mse", "mbpo/holdout_nll",
                     "mbpo/train_mse", "mbpo/elite_0", "mbpo/rollout_length",
                     "mbpo/model_buffer_size", "mbpo/model_reward_mean"}}[algorithm] <= logged
    with open(os.path.join(ref, "evals.jsonl")) as f:
        assert all("eval/q_mean" in json.loads(line) for line in f)  # Q, or V for PPO
    if algorithm == "ppo":  # the boundary checkpoints fell inside rollouts
        state = torch.load(os.path.join(ref, "checkpoint.prev.pt"), weights_only=True)
        assert 0 < state["agent"]["rollout"]["size"] < 64
    if algorithm == "mbpo":  # the schedule grew the rollouts: 16 x 3 x 3 transitions kept
        lengths = [r["mbpo/rollout_length"] for r in metric_rows(ref) if "mbpo/rollout_length" in r]
        assert lengths == [1, 1, 2, 3]  # fits at steps 101, 151, 201, 251 (epochs 0-3)
        assert final_agent(ref)["model_buffer"]["capacity"] == 16 * 3 * 1


def stopped_line(proc):
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    return lines[-1]


def test_interrupted_three_times_is_bit_identical(tmp_path, reference):
    """Ctrl-C and SIGTERM mid-episode checkpoint and exit 130 / 143 with the command that
    resumes; a second Ctrl-C quits at once; the resumed run equals an uninterrupted one."""
    run = str(tmp_path / "interrupted")
    # 1: Ctrl-C after update 37 (step 137, mid-episode: episodes are 25 steps).
    p = run_binary([*ARGS, f"--workdir={run}"], env={"IRA_FAULT": "sigint_update:37"})
    assert p.returncode == 130
    line = stopped_line(p)
    launcher = os.environ.get("IRA_LAUNCHER", "")  # ./run when the suite runs under it
    assert line.startswith("stopped at step 137 ")
    assert f"resume with {launcher + ' ' if launcher else ''}python -m ira.main" in line
    assert torch.load(os.path.join(run, "checkpoint.pt"), weights_only=True)["mid_episode"]
    # 2: SIGTERM from outside at a random moment once it has resumed and made progress.
    proc = subprocess.Popen([sys.executable, "-m", "ira.main", *ARGS, f"--workdir={run}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    start = os.path.getsize(os.path.join(run, "metrics.jsonl"))
    deadline = time.time() + 120
    while os.path.getsize(os.path.join(run, "metrics.jsonl")) <= start:
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.05)
    time.sleep(random.uniform(0.0, 0.5))
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err and "with a checkpoint: resume with" in err.splitlines()[-1]
    # 3: two Ctrl-Cs in a row: out at once, the last checkpoint untouched. (At the first
    # update after the resume: a later one could come after the boundary checkpoint at the
    # next multiple of 100 steps, when the SIGTERM above fell 1-19 steps before it.)
    before = open(os.path.join(run, "checkpoint.pt"), "rb").read()
    p = run_binary([*ARGS, f"--workdir={run}"], env={"IRA_FAULT": "sigint2_update:1"})
    assert p.returncode == 130
    assert stopped_line(p).startswith("stopped at once: the last checkpoint is intact")
    assert open(os.path.join(run, "checkpoint.pt"), "rb").read() == before
    # 4: the same command again runs to the end.
    p = run_binary([*ARGS, f"--workdir={run}"])
    assert p.returncode == 0, p.stderr[-2000:]
    assert_same_run(reference, run)


def test_same_seed_same_returns_other_seed_differs(tmp_path):
    args = ["--config=configs/cartpole_balance.py:td3", *flag_overrides(num_steps=300)]
    runs = [run_binary([*args, f"--seed={s}", f"--workdir={tmp_path / str(i)}"])
            for i, s in enumerate((3, 3, 4))]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr[-2000:]
    first, again, other = (evals(tmp_path / str(i)) for i in range(3))
    assert first == again
    assert first != other


def test_native_ira_is_deterministic_across_a_resume(tmp_path):
    args = ["--config=configs/cartpole_balance.py:ira", "--seed=2",
            "--config.agent.backend=native", "--config.logging.rerun.enabled=False",
            *flag_overrides(num_steps=300)]
    ref, killed = str(tmp_path / "ref"), str(tmp_path / "killed")
    done = run_binary([*args, f"--workdir={ref}"])
    assert done.returncode == 0, done.stderr[-2000:]
    p = run_binary([*args, f"--workdir={killed}"], env={"IRA_FAULT": "update:150"})
    assert p.returncode == -signal.SIGKILL  # after the checkpoint at step 200
    p = run_binary([*args, f"--workdir={killed}"])
    assert p.returncode == 0 and "resuming" in p.stderr, p.stderr[-2000:]
    a, b = final_agent(ref), final_agent(killed)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(a[name], b[name]), name
    assert evals(ref) == evals(killed)
    assert any("ira/neighbour_q_spread" in r for r in metric_rows(ref))
    assert any("ira/gag_grad_ratio" in r and "ira/opt_gain" in r for r in metric_rows(ref))
