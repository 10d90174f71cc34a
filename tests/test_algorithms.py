"""The algorithm registry (ira/algorithms.py): every name resolves to a learner and a Trainer
with the Learner interface, the loop does not import the learners it does not run, and a
new setting of the switches is one entry."""

import subprocess
import sys

import pytest

from configs import base
from ira import algorithms, configlib
from ira.loop import Trainer

from .helpers import ROOT, tiny_config

INTERFACE = ("act", "update", "q_values", "episode_q_values", "observe", "begin_evaluation",
             "parameters_finite", "state_dict", "load_state_dict")


@pytest.mark.parametrize("name", list(algorithms.ALGORITHMS))
def test_every_algorithm_resolves_to_a_learner_with_the_interface(name):
    spec = algorithms.spec(name)
    entry = algorithms.LEARNERS[spec.learner]
    config = configlib.resolve(base.get_config(algorithm=name))
    cls, trainer = algorithms.agent_class(config), algorithms.trainer_class(config)
    assert issubclass(trainer, Trainer)
    for attr in (*INTERFACE, "uses_retrieval", "adapts", "native_kernel"):
        assert hasattr(cls, attr), (name, attr)
    assert cls.native_kernel == entry.native or entry.native is None
    assert entry.native in (None, "td3", "sac")
    for check in entry.validators:
        assert callable(getattr(configlib, check)), check
    for path in (*entry.positive, *entry.non_negative):
        configlib.get(config, path)  # a field that exists


def test_the_loop_imports_no_learner_it_does_not_run():
    code = ("import sys, ira.loop, ira.native_update, ira.configlib; "
            "print(sorted(m for m in ('ira.ppo', 'ira.mbpo', 'ira.sac', 'ira.alh') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]"


def imported_modules(path: str) -> set[str]:
    """Every module a source file imports, at the top or inside functions."""
    import ast

    tree = ast.parse(open(path).read())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_no_import_circles_between_the_sinks_the_loop_and_the_learners():
    """The circles issue 41 found: the MCAP and Rerun sinks share ira/sinks/media.py instead of
    importing each other; the loop asks the registry instead of importing PPO's and MBPO's
    trainers (which import it); the native update asks the learner for its kernel instead of
    importing SAC (which imports it)."""
    import os

    def imports(name):
        return imported_modules(os.path.join(ROOT, *name.split(".")) + ".py")

    assert not any("rerun_sink" in m for m in imports("ira.sinks.mcap_sink"))
    assert not any("mcap_sink" in m for m in imports("ira.sinks.rerun_sink"))
    assert not any(m.startswith(("ira.ppo", "ira.mbpo")) for m in imports("ira.loop"))
    assert not any(m.startswith("ira.sac") for m in imports("ira.native_update"))


def test_a_new_setting_of_the_switches_is_one_entry(monkeypatch, tmp_path):
    monkeypatch.setitem(algorithms.ALGORITHMS, "td3_every_step",
                        algorithms.AlgorithmSpec(2, 1, 0.2, "none", False))
    config = configlib.resolve(tiny_config("td3_every_step"))
    assert config.agent.policy_delay == 1 and config.agent.num_critics == 2
    assert algorithms.trainer_class(config) is Trainer
    agent = algorithms.build_agent(config, 5, 1, 0, "cpu")
    assert agent.policy_delay == 1 and not agent.uses_retrieval
    with pytest.raises(configlib.ConfigError, match="unknown algorithm 'td3_every_stepp'"):
        configlib.resolve(tiny_config("td3_every_stepp"))
