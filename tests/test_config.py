"""Config resolution, validation messages, and proof that every field reaches the code."""

import dataclasses

import pytest

from configs import base
from ira import configlib
from ira.configlib import ConfigError

from .helpers import tiny_config


def test_algorithm_defaults_resolve_and_explicit_values_win():
    td3 = configlib.resolve(base.get_config(algorithm="td3"))
    assert (td3.agent.num_critics, td3.agent.policy_delay, td3.agent.target_noise) == (2, 2, 0.2)
    ddpg = configlib.resolve(base.get_config(algorithm="ddpg"))
    assert (ddpg.agent.num_critics, ddpg.agent.policy_delay, ddpg.agent.target_noise) == (1, 1, 0)
    ira = configlib.resolve(base.get_config(algorithm="ira"))
    # mu decays over the updates the run makes: they start after the random steps
    assert ira.agent.policy_delay == 1
    assert ira.ira.mu_decay_steps == ira.num_steps - ira.start_steps
    c = base.get_config(algorithm="ira")
    c.agent.policy_delay = 2
    assert configlib.resolve(c).agent.policy_delay == 2


def test_ira_is_the_papers_gag_nogag_is_its_variant_and_a_mu_start_alone_decays_to_a_tenth():
    def mu(algorithm, **ira):
        c = base.get_config(algorithm=algorithm)
        for key, value in ira.items():
            c.ira[key] = value
        r = configlib.resolve(c)
        return r.ira.mu_start, r.ira.mu_end

    assert mu("ira") == mu("ira_ddpg") == mu("nntd3") == configlib.PAPER_MU == (1.0, 0.1)
    assert mu("ira_nogag") == configlib.NOGAG_MU == (0.0, 0.0)  # the variant without GAG
    assert mu("ira_nogag", mu_start=1.0) == (1.0, 0.1)  # ... which one override turns back
    assert mu("ira", mu_start=1.5) == pytest.approx((1.5, 0.15))
    assert mu("ira", mu_start=0.03, mu_end=0.0) == (0.03, 0.0)  # both given: both win
    assert mu("ira", mu_end=0.2) == (1.0, 0.2)
    assert mu("ira_nogag", mu_end=0.2) == (0.0, 0.2)
    # Every other switch of the variant is IRA's.
    spec, nogag = configlib.ALGORITHMS["ira"], configlib.ALGORITHMS["ira_nogag"]
    assert dataclasses.replace(nogag, mu=spec.mu) == spec


@pytest.mark.parametrize("path,value,match", [
    ("algorithm", "a2c", "set --config.algorithm to one of td3"),
    ("env.domain", "cheeta", "set --config.env.domain"),
    ("env.task", "fly", "set --config.env.task"),
    ("ira.k", 1, "ira.k must be >= 2"),
    ("ira.k", 5000, "raise --config.ira.buffer_size"),
    ("agent.batch_size", 0, "agent.batch_size must be positive"),
    ("ira.buffer_size", -1, "must be positive"),
    ("agent.replay_size", 0, "must be positive"),
    ("ira.metric", "cosine", "ira.metric must be one of linf, l1, l2"),
    ("start_steps", 10**9, "lower --config.start_steps"),
    ("agent.tau", 2.0, "agent.tau must be in"),
    ("agent.discount", 1.5, r"agent.discount must be in \[0, 1\)"),
    ("agent.discount", -1.0, r"agent.discount must be in \[0, 1\)"),
    ("agent.discount", 1.0, "makes Q unbounded"),
    ("env.time_limit", -1.0, "env.time_limit must be positive"),
    ("ira.alpha", float("nan"), "ira.alpha must be a finite number"),
    ("agent.actor_lr", float("inf"), "agent.actor_lr must be a finite number"),
    ("agent.replay_size", 16, "must hold at least one batch"),
    ("checkpoint_minutes", -1.0, "checkpoint_minutes must be >= 0"),
])
def test_bad_values_get_one_line_messages(path, value, match):
    assert_refused(tiny_config("ira"), path, value, match)


@pytest.mark.parametrize("algorithm,path,value,match", [
    ("ppo", "agent.backend", "native", "not ppo: set --config.agent.backend=torch"),
    ("sac", "sac.init_temperature", 0.0, "sac.init_temperature must be positive"),
    ("sac", "sac.log_std_min", 3.0, "must be below sac.log_std_max"),
    ("ppo", "ppo.minibatches", 30, "set --config.ppo.minibatches to a divisor"),
    ("ppo", "ppo.minibatches", 2048, "equal minibatches of at least 2"),
    ("ppo", "ppo.gae_lambda", 1.5, "ppo.gae_lambda must be in"),
    ("ppo", "ppo.target_kl", -0.1, "ppo.target_kl must be positive"),
    ("ppo", "ppo.clip", 0.0, "ppo.clip must be positive"),
    ("ppo", "ppo.entropy_coef", -1.0, "ppo.entropy_coef must be >= 0"),
    ("ppo", "ppo.hidden", (64, 0), "ppo.hidden must be positive layer widths"),
])
def test_sac_and_ppo_values_are_checked(algorithm, path, value, match):
    assert_refused(tiny_config(algorithm), path, value, match)


def test_other_learners_fields_are_not_checked_and_ppo_ignores_start_steps():
    c = tiny_config("td3")
    c.ppo.minibatches = 30  # not read by TD3: no reason to refuse the run
    c.sac.log_std_min = 5.0
    configlib.resolve(c)
    ppo = configlib.resolve(tiny_config("ppo", start_steps=10**6))  # PPO has no random start
    assert ppo.ppo.anneal_steps == ppo.num_steps


def test_added_keys_list_every_sac_ppo_and_mbpo_field_with_its_default():
    """Runs started before these groups resume: their configs read as having the defaults."""
    default = base.get_config()
    for group in ("sac", "ppo", "mbpo"):
        for path in configlib.leaf_paths(default[group], group + "."):
            value = configlib.get(default, path)
            value = list(value) if isinstance(value, tuple) else value
            assert configlib.ADDED_KEYS[path] == value, path


def assert_refused(c, path, value, match):
    *parents, leaf = path.split(".")
    node = c
    for p in parents:
        node = node[p]
    node[leaf] = value
    with pytest.raises(ConfigError, match=match) as e:
        configlib.resolve(c)
    assert "\n" not in str(e.value)


def test_differing_keys_ignores_budget():
    a = base.get_config().to_dict()
    b = base.get_config().to_dict()
    b["num_steps"] = 5
    b["logging"]["render"]["enabled"] = False  # what is logged may change on resume
    assert configlib.differing_keys(a, b) == []
    b["ira"]["k"] = 3
    b["agent"]["hidden"] = (64, 64)
    assert configlib.differing_keys(a, b) == ["agent.hidden", "ira.k"]


def test_every_config_field_is_read_by_the_code(tmp_path):
    """Acme's TD3 had config fields its builder never passed on; this catches that here.

    Fields are recorded only while the real pieces (sinks, trainer, agent, loop) run on
    an already-validated config, so validation reading a field does not count.
    """
    from ira import sinks
    from ira.loop import trainer_class

    seen: set[str] = set()
    small_rollouts = {"ppo.rollout_steps": 50, "ppo.minibatches": 5,
                      "mbpo.ensemble_size": 2, "mbpo.num_elites": 1,
                      "mbpo.model_hidden": (8,), "mbpo.model_weight_decay": (0.0, 0.0),
                      "mbpo.model_max_epochs": 2, "mbpo.rollout_batch_size": 10}
    for algorithm in ("td3", "peer", "ira", "alh", "sac", "ppo", "mbpo"):
        cfg = configlib.resolve(tiny_config(algorithm, num_steps=150, eval_every=150,
                                            **small_rollouts))
        rec = configlib.AccessRecorder(cfg, seen=seen)
        workdir = tmp_path / algorithm
        workdir.mkdir()
        logger, hooks = sinks.build(rec, str(workdir), seed=0)
        trainer = trainer_class(cfg)(rec, str(workdir), 0, "cpu", logger, hooks)
        trainer.run()
        trainer.close()
        logger.close()
    missing = sorted(set(configlib.leaf_paths(base.get_config())) - seen)
    assert not missing, f"config fields never read: {missing}"


def test_a_k_whose_ranking_cannot_fit_is_refused_with_its_estimate(monkeypatch):
    import collections

    import psutil

    memory = collections.namedtuple("memory", "total available")
    monkeypatch.setattr(psutil, "virtual_memory", lambda: memory(16 * 2**30, 8 * 2**30))
    c = base.get_config(algorithm="ira")
    c.ira.k, c.ira.buffer_size = 100_000, 200_000
    # 256 x 100000 pairs x 2 critics x 2 x 256 x 4 bytes = 97.7 GiB
    assert configlib.ranking_bytes(configlib.resolve(base.get_config(algorithm="ira"))) \
        == 256 * 10 * 2 * 2 * 256 * 4
    with pytest.raises(ConfigError, match=r"ira.k=100000 cannot run here: .* ~98 GiB .* "
                                          r"half of this machine's 16 GiB: lower --config.ira.k"):
        configlib.resolve(c)
    c.ira.k = 1000  # 0.98 GiB: runs (slowly)
    configlib.resolve(c)


RESOLVE_ONLY = r"""
import sys
from ira import native
calls = []
native._compile = lambda *a, **k: calls.append(("compile", str(a[0])))  # recorded, not run
native.load = lambda *a, **k: calls.append(("load", str(a[0])))
from configs import cheetah
from configs.gym import halfcheetah
from ira import algorithms, configlib

configs = [cheetah.get_config(name) for name in algorithms.ALGORITHMS]
configs += [halfcheetah.get_config(name) for name in ("td3", "sac", "mbpo", "ppo")]
explicit = cheetah.get_config("td3")
explicit.agent.backend, explicit.agent.precision = "native", "fp32"
configs.append(explicit)
for c in configs:
    r = configlib.resolve(c)
    print(r.algorithm, r.env.suite, r.agent.backend, r.agent.precision)
print("calls", calls, "loaded", sorted(native._loaded))
heavy = ("dm_control", "mujoco", "gymnasium", "torch")
print("imported", sorted({m.split(".")[0] for m in sys.modules} & set(heavy)))
"""


def test_resolving_a_config_neither_builds_the_kernel_nor_imports_the_simulators(tmp_path):
    """configlib.resolve settles agent.backend=auto from a cached build or gcc on PATH
    (native_update.buildable) and checks tasks against envs.DMC_TASKS and
    gym_envs.GYM_TASKS: resolving configs/cheetah.py for every algorithm and Gymnasium's
    HalfCheetah, with an empty kernel cache, neither compiles nor loads a kernel and imports
    none of dm_control, MuJoCo, Gymnasium and torch; the build comes at the run's start
    (configlib.build_native)."""
    import os
    import shutil
    import subprocess
    import sys

    from ira import algorithms

    from .helpers import ROOT

    assert shutil.which("gcc"), "this test needs gcc on PATH (auto then settles to native)"
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "MUJOCO_GL": "disable"}
    p = subprocess.run([sys.executable, "-c", RESOLVE_ONLY], cwd=ROOT, capture_output=True,
                       text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    resolved = [ln.split() for ln in lines[:-2]]
    assert [r[0] for r in resolved] == [*algorithms.ALGORITHMS, "td3", "sac", "mbpo", "ppo", "td3"]
    backends = {(name, suite): backend for name, suite, backend, _ in resolved}
    for name, spec in algorithms.ALGORITHMS.items():  # auto settled without building
        native_kernel = algorithms.LEARNERS[spec.learner].native is not None
        assert backends[name, "dmc"] == ("native" if native_kernel else "torch"), resolved
    assert backends["td3", "gym"] == "native" and resolved[-1][2:] == ["native", "fp32"]
    assert lines[-2] == "calls [] loaded []", lines[-2]
    assert lines[-1] == "imported []", lines[-1]
    assert not list((tmp_path / "cache").rglob("*.so"))


def test_a_failing_build_at_the_start_falls_back_to_torch_only_under_auto(monkeypatch):
    from ira import native, native_update

    def fail():
        raise native.NativeBuildError("compiling the native update failed (gcc ...):\nerr")

    monkeypatch.setattr(native_update, "load", fail)
    raw = tiny_config("td3", **{"agent.backend": "auto", "agent.precision": "auto"})
    monkeypatch.setattr(native_update, "buildable", lambda: True)
    resolved = configlib.resolve(raw)
    assert resolved.agent.backend == "native"
    notices = []
    started = configlib.build_native(resolved, raw, "cpu", notices)
    assert (started.agent.backend, started.agent.precision) == ("torch", "fp32")
    assert notices == ["notice: compiling the native update failed (gcc ...), so the update "
                       "runs in PyTorch (1.4-2.3x slower than the native one): install gcc, "
                       "or set --config.agent.backend=torch to choose this without the notice"]
    explicit = tiny_config("td3", **{"agent.backend": "native"})
    resolved = configlib.resolve(explicit)
    assert configlib.build_native(resolved, explicit, "cpu", notices) is resolved  # fails later
    assert len(notices) == 1
