r"""Where a whole training run's time goes besides the update (the README command's path).

  python bench/loop_overhead.py --config=configs/cheetah.py --threads=1 \
      --config.num_steps=15000 [any ira.main flag]

Runs `ira.main` in this process, exactly as the README command does (default logging:
Rerun, MCAP, the rendered evaluation episode), into a temporary --workdir unless one is
given, with timers around the loop's parts. Prints, in seconds and per policy step, the
run's wall time split into: the learner's update (`update` of the TD3 family's `Agent`,
`SACAgent`, `ALHAgent` or `PPOAgent`, the native kernel and IRA's retrieval included), the minibatch
draw, acting (`act` with exploration), the environment (`DMCEnv.step` / `reset`),
the buffer writes, logging, the progress line, evaluation (whole, and its acting, stepping and
recording), checkpoints, and the rest (the loop itself, start-up after the imports).

A run of `num_steps` steps has `num_steps - start_steps` updates but `num_steps /
eval_every * eval_episodes * episode length` evaluation steps (5000 per 5000 training
steps at the defaults), so everything but the update costs a whole run about twice its
per-step cost; the per-call costs are what carries to a 125k-step run.
"""

import collections
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TOTALS: dict[str, float] = collections.defaultdict(float)
CALLS: dict[str, int] = collections.defaultdict(int)
_STACK: list[str] = []


def timed(name: str, fn):
    """fn, with its inclusive wall time added to TOTALS[name] and, while inside an
    evaluation, to TOTALS['eval: ' + name]."""

    def wrapper(*args, **kwargs):
        if name in _STACK:  # a subclass's method calling its parent's: count it once
            return fn(*args, **kwargs)
        key = f"eval: {name}" if _STACK and _STACK[-1] == "evaluation" else name
        _STACK.append(name)
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TOTALS[key] += time.perf_counter() - t
            CALLS[key] += 1
            _STACK.pop()

    return wrapper


def install() -> None:
    from ira import agent, alh, buffers, envs, logger, loop, ppo, sac

    learners = [(cls, name, name) for cls in (agent.Agent, sac.SACAgent, alh.ALHAgent)
                for name in ("update", "act")]
    learners += [(ppo.PPOAgent, "update", "update"), (ppo.PPOAgent, "act", "act"),
                 (ppo.PPOAgent, "explore", "act")]  # PPO explores with `explore`
    for cls, name, label in [
        *learners,
        (buffers.ReplayBuffer, "sample", "minibatch draw"),
        (envs.DMCEnv, "step", "env step"),
        (envs.DMCEnv, "reset", "env reset"),
        (loop.Trainer, "run_evaluation", "evaluation"),
        (loop.Trainer, "save_checkpoint", "checkpoint"),
        (loop.Trainer, "_store", "buffer writes"),
        (logger.Logger, "scalars", "logging"),
        (logger.Logger, "progress", "progress line"),
        (logger.Logger, "episode", "recording"),
        (loop.Trainer, "run", "run"),
    ]:
        setattr(cls, name, timed(label, getattr(cls, name)))


def report() -> None:
    wall = TOTALS["run"]
    steps = CALLS["env step"]
    print(f"\nrun wall {wall:.1f} s, {steps} training steps "
          f"({CALLS['eval: env step']} evaluation steps)")
    print(f"{'part':34} {'s':>8} {'share':>6} {'us per call':>12} {'calls':>8}")
    inner = ["eval: act", "eval: env step", "eval: env reset", "eval: recording"]
    parts = ["update", "minibatch draw", "act", "env step", "env reset", "buffer writes",
             "logging", "progress line", "evaluation", *inner, "checkpoint"]
    for name in parts:
        s, n = TOTALS[name], CALLS[name]
        label = ("  " + name) if name in inner else name
        print(f"{label:34} {s:8.2f} {s / wall:6.1%} {s / max(n, 1) * 1e6:12.1f} {n:8d}")
    rest = wall - sum(TOTALS[n] for n in parts if n not in inner)
    print(f"{'rest (the loop itself, start-up)':34} {rest:8.2f} {rest / wall:6.1%}")
    other = wall - TOTALS["update"]
    print(f"\nall but the update: {other:.1f} s, {other / steps * 1e3:.2f} ms per training step")


def main() -> None:
    argv = sys.argv[1:]
    if not any(a.startswith("--workdir") for a in argv):
        argv.append("--workdir=" + os.path.join(tempfile.mkdtemp(prefix="loop-bench-"), "run"))
    sys.argv = [sys.argv[0], *argv]
    from absl import app

    from ira import main as ira_main

    install()
    try:
        app.run(ira_main.main, flags_parser=ira_main._parse_flags)
    except SystemExit as e:
        if e.code not in (0, None):
            raise
    report()


if __name__ == "__main__":
    main()
