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


def test_every_metric_key_is_defined_once_and_named_for_its_text():
    from ira import metric_keys as mk

    named = {k: v for k, v in vars(mk).items() if k.isupper() and isinstance(v, str)}
    for name, key in named.items():
        suffix = "PREFIX" if name.endswith("_PREFIX") else ""  # IRA_PREFIX = "ira/"
        assert name == key.upper().replace("/", "_") + suffix, name
    assert len(set(mk.ALL)) == len(mk.ALL)
    assert set(mk.ALL) | set(mk.PREFIXES) == set(named.values())


def test_no_metric_key_is_spelt_out_outside_the_keys_module():
    """The learners, the loop, the sinks and tools/report.py name keys by ira/metric_keys.py's
    constants (the Rerun sink's entity path of the recorded episode aside)."""
    import glob
    import os
    import re

    literal = re.compile(r'"(?:train|ira|alh|mbpo|eval|perf)/[a-z0-9_]*"')
    files = [*glob.glob(os.path.join(ROOT, "ira", "**", "*.py"), recursive=True),
             os.path.join(ROOT, "tools", "report.py")]
    found = {}
    for path in files:
        if path.endswith("metric_keys.py"):
            continue
        hits = [h for h in literal.findall(open(path).read()) if h != '"eval/episode_0"']
        if hits:
            found[os.path.relpath(path, ROOT)] = hits
    assert found == {}


def test_every_key_the_sinks_and_the_report_read_is_a_metric_key():
    from ira import logger
    from ira import metric_keys as mk
    from ira.sinks import rerun_sink
    from tools import report

    plotted = [key for plot in rerun_sink.TRAINING for key, _ in plot.series]
    extras = [plot.extra for plot in rerun_sink.TRAINING if plot.extra]
    read = [key for _, series in report.DIAGNOSTICS for key, _ in series]
    for key in (*plotted, *logger.SUMMARY_KEYS, *read):
        assert mk.known(key), key
    assert set(extras) <= set(mk.PREFIXES)


def _learner(name, backend):
    import torch

    from ira.buffers import ActionBuffer
    from ira.retrieval import KNNIndex

    config = configlib.resolve(tiny_config(name, **{"agent.backend": backend}))
    buf = index = None
    if algorithms.spec(name).retrieval:
        buf = ActionBuffer(config.ira.buffer_size, 1)
        buf.add(torch.rand(300, 1, generator=torch.Generator().manual_seed(5)) * 2 - 1)
        index = KNNIndex(buf)
    return algorithms.build_agent(config, 5, 1, 0, "cpu", buf, index), config


@pytest.mark.parametrize("name", [n for n, s in algorithms.ALGORITHMS.items()
                                  if algorithms.LEARNERS[s.learner].native])
def test_both_update_paths_log_the_same_defined_keys(name):
    """Each learner's metrics come from one table (agent.METRICS, sac.METRICS) on both update
    paths: the same keys at every update (with and without the actor step), all defined."""
    import torch

    from ira import metric_keys as mk
    from ira.buffers import Batch

    if algorithms.spec(name).learner == "mbpo":
        pytest.skip("MBPO's learner is SAC's (sac.METRICS), tested as sac")
    (ref, _), (nat, _) = _learner(name, "torch"), _learner(name, "native")
    g = torch.Generator().manual_seed(0)
    for i in range(4):
        b = Batch(obs=torch.randn(32, 5, generator=g), action=torch.rand(32, 1, generator=g),
                  reward=torch.randn(32, generator=g), discount=torch.ones(32),
                  next_obs=torch.randn(32, 5, generator=g))
        want, got = ref.update(b, want_metrics=True), nat.update(b, want_metrics=True)
        assert list(got) == list(want), (i, set(got) ^ set(want))
        assert all(mk.known(k) for k in want), [k for k in want if not mk.known(k)]
