"""Shared test helpers: tiny configs that run in seconds."""

import os
import subprocess
import sys

from configs import base
from ira import configlib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Short episodes (25 policy steps), small networks and buffers: a run of a few hundred
# steps exercises acting, learning, evaluation and checkpointing in seconds.
TINY_OVERRIDES = {
    "env.time_limit": 0.5, "num_steps": 300, "start_steps": 100, "eval_every": 100,
    "eval_episodes": 2, "checkpoint_every": 100, "log_every": 50, "agent.hidden": (32, 32),
    "agent.batch_size": 32, "agent.replay_size": 10_000, "ira.buffer_size": 1000,
    "ira.k": 4, "logging.progress": False, "logging.render.enabled": False,
    # The paper's GAG (IRA's default, configlib.PAPER_MU), written out so that every IRA
    # test exercises it whatever the defaults become.
    "ira.mu_start": 1.0, "ira.mu_end": 0.1,
}


# In-process tests name the update they test: the PyTorch reference unless they say
# otherwise (the binary's tests, flag_overrides, run the default, auto).
IN_PROCESS = {"agent.backend": "torch", "agent.precision": "fp32"}


def tiny_config(algorithm="td3", domain="cartpole", task="balance", **overrides):
    c = base.get_config(domain, task, algorithm)
    for path, value in {**TINY_OVERRIDES, **IN_PROCESS, **overrides}.items():
        *parents, leaf = path.split(".")
        node = c
        for p in parents:
            node = node[p]
        node[leaf] = value
    return c


def flag_overrides(**overrides) -> list[str]:
    out = []
    for path, value in {**TINY_OVERRIDES, **overrides}.items():
        if isinstance(value, tuple):
            value = "(" + ",".join(map(str, value)) + ",)"
        out.append(f"--config.{path}={value}")
    return out


def run_binary(args: list[str], timeout: float = 300, env: dict | None = None):
    """Runs `python -m ira.main ARGS` from the repo root; returns the CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "ira.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def resolved(c):
    return configlib.resolve(c)
