"""agent.backend = "auto" and agent.precision = "auto" (the defaults): what they settle to
by learner, device and CPU (the CPU simulated through $IRA_CPUINFO), and that a run
resumes on the path its checkpoint settled, or refuses in one line (issue 15)."""

import json

import pytest

from configs import base
from ira import configlib

from .helpers import flag_overrides, run_binary

AMX = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
NO_BF16 = "processor\t: 0\nflags\t\t: fpu avx2 avx512f\n"


@pytest.fixture
def cpu(tmp_path, monkeypatch):
    """cpu(text): this process sees /proc/cpuinfo as `text`."""
    path = tmp_path / "cpuinfo"
    monkeypatch.setenv("IRA_CPUINFO", str(path))
    return path.write_text


def settled(algorithm, device="cpu", **agent):
    c = base.get_config("cheetah", "run", algorithm)
    for key, value in agent.items():
        c.agent[key] = value
    notices = []
    r = configlib.resolve(c, device=device, notices=notices)
    assert notices == []
    return r.agent.backend, r.agent.precision


@pytest.mark.parametrize("algorithm", ["td3", "ddpg", "ira", "ira_ddpg", "nntd3", "peer"])
def test_the_td3_family_gets_native_and_bf16_where_the_cpu_has_it(cpu, algorithm):
    cpu(AMX)
    assert settled(algorithm) == ("native", "bf16")
    cpu(AMX.replace(" amx_bf16 amx_tile", ""))  # AVX512-BF16 alone is enough
    assert settled(algorithm) == ("native", "bf16")
    cpu(NO_BF16)
    assert settled(algorithm) == ("native", "fp32")
    assert settled(algorithm, device="cuda") == ("torch", "fp32")


def test_auto_is_fp32_where_bf16_was_not_compared_and_torch_where_native_cannot_run(cpu):
    cpu(AMX)
    for algorithm in ("sac", "alh", "mbpo"):  # native, but bf16 not compared over whole runs
        assert settled(algorithm) == ("native", "fp32"), algorithm
    assert settled("ppo") == ("torch", "fp32")
    c = base.get_config("cheetah", "run", "ira")
    c.ira.representation = "infonce"  # IRA(CL): not in the kernel
    assert configlib.resolve(c).agent.backend == "torch"
    assert settled("td3", hidden=(16,) * 8) == ("torch", "fp32")  # deeper than the kernel's
    # an explicit choice is kept, and an auto beside it settles around it
    assert settled("td3", backend="torch") == ("torch", "fp32")
    assert settled("td3", precision="fp32") == ("native", "fp32")
    cpu(NO_BF16)
    with pytest.raises(configlib.ConfigError, match="amx_bf16 nor avx512_bf16"):
        settled("td3", precision="bf16")  # asked for, not settled: refused as before


def test_a_misspelt_choice_is_still_named():
    c = base.get_config("cheetah", "run", "td3")
    c.agent.backend = "natve"
    with pytest.raises(configlib.ConfigError, match="agent.backend must be one of auto, native"):
        configlib.resolve(c)


def _pair(backend, precision):
    c = base.get_config().to_dict()
    c["agent"]["backend"], c["agent"]["precision"] = backend, precision
    return c


def test_resume_matches_auto_against_what_the_checkpoint_settled():
    saved_raw, saved = _pair("auto", "auto"), _pair("native", "bf16")
    diff = configlib.resume_differences
    assert diff(saved_raw, saved, _pair("auto", "auto")) == []
    assert diff(saved_raw, saved, _pair("native", "bf16")) == []  # naming what it became
    assert diff(saved_raw, saved, _pair("torch", "auto")) == ["agent.backend"]
    assert diff(saved_raw, saved, _pair("auto", "fp32")) == ["agent.precision"]
    # a run from before "auto" (ADDED_KEYS: torch, fp32) continues on its path
    legacy = base.get_config().to_dict()
    del legacy["agent"]["backend"], legacy["agent"]["precision"]
    old = configlib.with_added_keys(legacy)
    assert (old["agent"]["backend"], old["agent"]["precision"]) == ("torch", "fp32")
    assert diff(old, old, _pair("auto", "auto")) == []


def _train(workdir, steps, env, *extra):
    return run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
                       *flag_overrides(num_steps=steps), *extra], env=env)


def _update(workdir):
    agent = json.loads((workdir / "config.json").read_text())["agent"]
    return agent["backend"], agent["precision"]


def test_a_bf16_run_resumes_only_where_bf16_runs(tmp_path):
    amx, plain = tmp_path / "amx", tmp_path / "plain"
    amx.write_text(AMX)
    plain.write_text(NO_BF16)
    run = tmp_path / "run"
    p = _train(run, 150, {"IRA_CPUINFO": str(amx)})
    assert p.returncode == 0, p.stderr[-2000:]
    assert _update(run) == ("native", "bf16")
    assert "(native update, bf16)" in p.stderr
    before = (run / "checkpoint.pt").read_bytes()
    p = _train(run, 200, {"IRA_CPUINFO": str(plain)})
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: this run trains in bf16"), p.stderr
    assert "--config.agent.bf16_emulate=True" in lines[0]
    assert (run / "checkpoint.pt").read_bytes() == before  # nothing written was touched
    p = _train(run, 200, {"IRA_CPUINFO": str(plain)}, "--config.agent.bf16_emulate=True")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "resuming" in p.stderr and "native update, bf16" in p.stderr
    assert _update(run) == ("native", "bf16")
    assert json.loads((run / "summary.json").read_text())["step"] == 200


def test_a_run_keeps_its_update_when_resumed_under_the_defaults(tmp_path):
    """A PyTorch run (as every run before "auto" was) resumes on PyTorch under the default
    auto; a native one refuses an explicit other backend."""
    run = tmp_path / "run"
    p = _train(run, 150, {}, "--config.agent.backend=torch", "--config.agent.precision=fp32")
    assert p.returncode == 0, p.stderr[-2000:]
    p = _train(run, 200, {})
    assert p.returncode == 0, p.stderr[-2000:]
    assert "PyTorch update, fp32" in p.stderr and _update(run) == ("torch", "fp32")
    native = tmp_path / "native"
    p = _train(native, 150, {"IRA_CPUINFO": str(tmp_path / "none")})  # no flags: fp32
    assert p.returncode == 0, p.stderr[-2000:]
    assert _update(native) == ("native", "fp32")
    p = _train(native, 200, {}, "--config.agent.backend=torch")
    assert p.returncode == 2 and "different config (agent.backend)" in p.stderr, p.stderr
