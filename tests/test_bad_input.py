"""The bad-input table (docs/bad-input.md): each failure is one line, a non-zero exit, and the
data written before it is intact. (Config mistakes are in test_main.py / test_config.py.)"""

import os

import pytest
import torch

from .helpers import flag_overrides, run_binary

TD3 = ["--config=configs/cartpole_balance.py:td3"]


def one_error_line(proc):
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith("error: "), proc.stderr[-2000:]
    assert sum(ln.startswith(("error", "Traceback")) for ln in lines) == 1, proc.stderr[-2000:]
    return lines[-1]


@pytest.fixture
def finished_run(tmp_path):
    workdir = tmp_path / "run"
    p = run_binary([*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=200)])
    assert p.returncode == 0, p.stderr[-2000:]
    return workdir


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_checkpoint(finished_run, damage):
    path = finished_run / "checkpoint.pt"
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"not a checkpoint" * 9,
                      "empty": b""}[damage])
    evals_before = (finished_run / "evals.jsonl").read_bytes()
    p = run_binary([*TD3, f"--workdir={finished_run}", *flag_overrides(num_steps=300)])
    assert p.returncode == 2
    line = one_error_line(p)
    assert "corrupt or truncated" in line and "mv " in line and "checkpoint.prev.pt" in line
    assert (finished_run / "evals.jsonl").read_bytes() == evals_before
    # The suggested fix works: the previous checkpoint resumes.
    os.replace(finished_run / "checkpoint.prev.pt", path)
    p = run_binary([*TD3, f"--workdir={finished_run}", *flag_overrides(num_steps=300)])
    assert p.returncode == 0, p.stderr[-2000:]


def test_full_disk_keeps_last_checkpoint(tmp_path):
    workdir = tmp_path / "run"
    p = run_binary([*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=300)],
                   env={"IRA_FAULT": "disk_full:2"})
    assert p.returncode == 4
    assert "disk" in one_error_line(p) and "resume" in p.stderr
    state = torch.load(workdir / "checkpoint.pt", weights_only=True)
    assert state["run"]["step"] == 100  # the first checkpoint, intact


def test_nan_in_loss_stops_with_last_checkpoint_intact(tmp_path):
    workdir = tmp_path / "run"
    p = run_binary([*TD3, f"--workdir={workdir}",
                    *flag_overrides(num_steps=2000, **{"agent.critic_lr": 1e12,
                                                       "checkpoint_every": 25})])
    assert p.returncode == 3
    assert "non-finite" in one_error_line(p)
    state = torch.load(workdir / "checkpoint.pt", weights_only=True)
    assert torch.isfinite(state["agent"]["critic"]).all()


def test_nan_before_the_first_checkpoint_says_there_is_none(tmp_path):
    p = run_binary([*TD3, f"--workdir={tmp_path / 'run'}",
                    *flag_overrides(num_steps=2000, **{"agent.critic_lr": 1e12,
                                                       "checkpoint_every": 1000})])
    assert p.returncode == 3
    line = one_error_line(p)
    assert "non-finite" in line and "no checkpoint was written yet" in line
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("content", ["empty dict", "tensor", "state dict", "zero values"])
def test_a_torch_file_that_is_not_a_checkpoint(finished_run, content):
    from ira.checkpoint import REQUIRED_KEYS

    obj = {"empty dict": {}, "tensor": torch.zeros(3),
           "state dict": torch.nn.Linear(2, 2).state_dict(),
           "zero values": dict.fromkeys(REQUIRED_KEYS, 0)}[content]
    torch.save(obj, finished_run / "checkpoint.pt")
    p = run_binary([*TD3, f"--workdir={finished_run}", *flag_overrides(num_steps=300)])
    assert p.returncode == 2
    line = one_error_line(p)
    assert "not an ira checkpoint" in line and "mv " in line and "checkpoint.prev.pt" in line


def test_a_checkpoint_whose_learner_does_not_fit_is_one_line(finished_run):
    """The fields' types are right, but the agent's state is not this learner's."""
    path = finished_run / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    state["agent"] = {"actor": torch.zeros(3)}
    torch.save(state, path)
    evals_before = (finished_run / "evals.jsonl").read_bytes()
    p = run_binary([*TD3, f"--workdir={finished_run}", *flag_overrides(num_steps=300)])
    assert p.returncode == 2
    line = one_error_line(p)
    assert "does not match this run's learner" in line and "--fresh" in line
    assert (finished_run / "evals.jsonl").read_bytes() == evals_before


def test_both_checkpoints_corrupt_advises_fresh(finished_run):
    (finished_run / "checkpoint.pt").write_bytes(b"garbage" * 10)
    (finished_run / "checkpoint.prev.pt").write_bytes(b"")
    p = run_binary([*TD3, f"--workdir={finished_run}", *flag_overrides(num_steps=300)])
    assert p.returncode == 2
    line = one_error_line(p)
    assert "unusable too" in line and "--fresh" in line and "mv " not in line


def test_nonsense_mujoco_gl_is_harmless_when_nothing_renders(tmp_path):
    p = run_binary([*TD3, f"--workdir={tmp_path / 'run'}", *flag_overrides(num_steps=150)],
                   env={"MUJOCO_GL": "nonsense"})
    assert p.returncode == 0, p.stderr[-2000:]


def test_nonsense_mujoco_gl_with_rendering_is_one_line(tmp_path):
    p = run_binary([*TD3, f"--workdir={tmp_path / 'run'}",
                    *flag_overrides(num_steps=150, **{"logging.render.enabled": True})],
                   env={"MUJOCO_GL": "nonsense"})
    assert p.returncode == 2
    assert "MUJOCO_GL=nonsense" in one_error_line(p)


def test_nan_observation_stops_cleanly(tmp_path):
    workdir = tmp_path / "run"
    p = run_binary([*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=300)],
                   env={"IRA_FAULT": "obs_nan:150"})
    assert p.returncode == 3
    assert "non-finite observation" in one_error_line(p)
    assert torch.load(workdir / "checkpoint.pt", weights_only=True)["run"]["step"] == 100


def test_too_large_buffer_fails_at_start_up(tmp_path):
    p = run_binary([*TD3, f"--workdir={tmp_path / 'r'}",
                    *flag_overrides(**{"agent.replay_size": 10**11})])
    assert p.returncode == 2
    assert "lower its size" in one_error_line(p)


def test_second_process_on_the_same_workdir_is_refused(tmp_path):
    import subprocess
    import sys
    import time

    from .helpers import ROOT

    workdir = tmp_path / "run"
    args = [*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=3000)]
    first = subprocess.Popen([sys.executable, "-m", "ira.main", *args], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not (workdir / "metrics.jsonl").exists():
            assert time.time() < deadline and first.poll() is None
            time.sleep(0.1)
        second = run_binary(args)
        assert second.returncode == 2
        assert "another process is training" in one_error_line(second)
    finally:
        first.kill()
        first.wait()


def test_files_that_cannot_be_moved_aside_are_one_error(tmp_path, monkeypatch):
    """A fresh start moves the old run's files aside; if that fails (a read-only mount, a
    directory owned by someone else), the user gets a UsageError main prints as one line,
    and whatever was moved already goes back: no file lost, no empty previous-<time>/."""
    from ira import main

    (tmp_path / "mcap").mkdir()  # empty: no earlier run's files, so it stays where it is
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\n')
    real_rename, calls = os.rename, []

    def refuse_second(src, dst):  # the first file moves, the second cannot
        calls.append(src)
        if len(calls) == 2:
            raise PermissionError(13, "Permission denied", src)
        real_rename(src, dst)

    monkeypatch.setattr(os, "rename", refuse_second)
    with pytest.raises(main.UsageError, match="cannot move the previous run's") as e:
        main._move_aside(str(tmp_path))
    assert "\n" not in str(e.value) and "--workdir" in str(e.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "mcap", "metrics.jsonl"]
    assert (tmp_path / "metrics.jsonl").read_text() == '{"step": 1}\n'


def test_full_disk_before_the_first_checkpoint_says_a_rerun_starts_over(tmp_path):
    workdir = tmp_path / "run"
    p = run_binary([*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=300)],
                   env={"IRA_FAULT": "disk_full:1"})
    assert p.returncode == 4
    line = one_error_line(p)
    assert "no checkpoint was written yet" in line and "starts the run over" in line
    assert "resume from the last checkpoint" not in line
    assert not (workdir / "checkpoint.pt").exists()


def _ro_mount(path):
    """A read-only bind mount of `path` (root ignores permission bits); False if refused."""
    import subprocess

    return subprocess.run(["mount", "--bind", "-o", "ro", str(path), str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.parametrize("earlier", [False, True])
def test_read_only_mcap_in_a_fresh_workdir(tmp_path, earlier):
    """An empty read-only mcap/ is no earlier run's file: the MCAP sink's own line, nothing
    written; one holding an earlier run's episode cannot be moved aside: that line, and
    nothing is moved (no empty previous-<time>/)."""
    import subprocess

    workdir = tmp_path / "run"
    mcap = workdir / "mcap"
    mcap.mkdir(parents=True)
    if earlier:
        (mcap / "eval-000000100-00.mcap").write_bytes(b"an earlier episode")
        (workdir / "metrics.jsonl").write_text('{"step": 1}\n')
    if not _ro_mount(mcap):
        pytest.skip("cannot make a read-only bind mount here (needs root and mount)")
    try:
        p = run_binary([*TD3, f"--workdir={workdir}", *flag_overrides(num_steps=200)])
    finally:
        subprocess.run(["umount", str(mcap)], check=True)
    assert p.returncode == 2
    line = one_error_line(p)
    if earlier:
        assert "cannot move the previous run's mcap" in line and "nothing was moved" in line
        assert (workdir / "metrics.jsonl").read_text() == '{"step": 1}\n'
        assert (mcap / "eval-000000100-00.mcap").exists()
    else:
        assert "cannot write MCAP episodes" in line and "Read-only file system" in line
        assert not (workdir / "metrics.jsonl").exists()
    assert not [n for n in os.listdir(workdir) if n.startswith("previous-")]


@pytest.mark.parametrize("seed", ["-5", str(2**32), str(2**32 - 10_000)])
def test_a_seed_out_of_range_is_refused_before_anything_is_written(tmp_path, seed):
    p = run_binary([*TD3, f"--workdir={tmp_path / 'run'}", f"--seed={seed}",
                    *flag_overrides(num_steps=200)])
    assert p.returncode == 2
    assert f"--seed={seed} is out of range" in one_error_line(p)
    assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_the_largest_seed_runs():
    from ira import envs, main

    from .helpers import resolved, tiny_config

    assert main.MAX_SEED + 10_000 == 2**32 - 1
    envs.make(resolved(tiny_config("td3")).env, main.MAX_SEED + 10_000).reset()
