r"""Whole short runs give the same bits as at an earlier commit, for every algorithm and both
update paths (issue 41: a refactor "must not change a single bit of learning").

  python bench/bitcheck_runs.py --base 9be8827 [--algorithms td3,ira] [--backends torch,native]

For each algorithm and update path (`agent.backend` torch and, where the kernel implements
the learner, native in fp32), runs the binary on a tiny cartpole-balance config (the test
suite's `flag_overrides`: 25-step episodes, 32-32 networks, 300 steps, a checkpoint every
100) in this tree and in `git archive BASE` (each in its own temporary directory and
process, one thread), and compares the final checkpoint's learner state (every tensor and
number), the evaluation returns and every logged metric (metrics.jsonl and evals.jsonl rows,
keys in order, but for wall times: `wall`, perf/*, eval/seconds) bit for bit. Prints one
line per case and exits 1 if any differs. A case that does not run at BASE (an algorithm
it does not have) is reported as such, not as a difference.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALGORITHMS = ("td3", "ddpg", "ira", "ira_nogag", "ira_ddpg", "nntd3", "peer", "alh", "sac",
              "ppo", "mbpo")
NATIVE = {"td3", "ddpg", "ira", "ira_nogag", "ira_ddpg", "nntd3", "peer", "alh", "sac", "mbpo"}
TINY = ["--config.env.time_limit=0.5", "--config.num_steps=300", "--config.start_steps=100",
        "--config.eval_every=100", "--config.eval_episodes=2", "--config.checkpoint_every=100",
        "--config.log_every=50", "--config.agent.hidden=(32,32,)",
        "--config.agent.batch_size=32", "--config.agent.replay_size=10000",
        "--config.ira.buffer_size=1000", "--config.ira.k=4", "--config.logging.progress=False",
        "--config.logging.render.enabled=False", "--config.logging.rerun.enabled=False",
        "--config.logging.mcap.enabled=False"]
EXTRA = {"ppo": ["--config.ppo.rollout_steps=64", "--config.ppo.minibatches=4"],
         "mbpo": ["--config.mbpo.ensemble_size=3", "--config.mbpo.num_elites=2",
                  "--config.mbpo.model_hidden=(16,16,)",
                  "--config.mbpo.model_weight_decay=(0,0,0,)",
                  "--config.mbpo.model_batch_size=32", "--config.mbpo.model_max_epochs=5",
                  "--config.mbpo.rollout_batch_size=16", "--config.mbpo.model_train_freq=50",
                  "--config.mbpo.epoch_length=50", "--config.updates_per_step=2"]}


def run(tree: str, workdir: str, algorithm: str, backend: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "ira.main", f"--config=configs/cartpole_balance.py:{algorithm}",
            "--seed=3", f"--workdir={workdir}", "--threads=1", *TINY, *EXTRA.get(algorithm, []),
            f"--config.agent.backend={backend}", "--config.agent.precision=fp32"]
    return subprocess.run(args, cwd=tree, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def differences(a, b, path: str = "agent") -> list[str]:
    """Paths at which two checkpointed states differ (tensors bit for bit)."""
    import torch

    if type(a) is not type(b):
        return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
    if isinstance(a, dict):
        out = [f"{path}.{k}: only in one" for k in set(a) ^ set(b)]
        for k in sorted(set(a) & set(b), key=str):
            out += differences(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    if isinstance(a, torch.Tensor):
        same = a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
        return [] if same else [path]
    return [] if a == b else [path]


def logged(workdir: str, name: str) -> list[list]:
    """A JSONL file's rows as [key, value] lists in order, without the wall times."""
    with open(os.path.join(workdir, name)) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    return [[[k, v] for k, v in r.items()
             if k != "wall" and not k.startswith("perf/") and k != "eval/seconds"] for r in rows]


def outcome(workdir: str) -> tuple[dict, list[float], list[list]]:
    import torch

    state = torch.load(os.path.join(workdir, "checkpoint.pt"), weights_only=True)
    with open(os.path.join(workdir, "evals.jsonl")) as f:
        returns = [json.loads(line)["eval/return"] for line in f if line.strip()]
    return state["agent"], returns, logged(workdir, "metrics.jsonl") + logged(workdir,
                                                                             "evals.jsonl")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="the commit to compare with")
    p.add_argument("--algorithms", default=",".join(ALGORITHMS))
    p.add_argument("--backends", default="torch,native")
    a = p.parse_args()
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    print(f"# python bench/bitcheck_runs.py --base {a.base}: this tree {head}"
          f"{' (with uncommitted changes)' if dirty else ''} against {a.base}")
    failed = False
    with tempfile.TemporaryDirectory(prefix="ira-bitcheck-") as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        archive = subprocess.run(["git", "-C", ROOT, "archive", a.base], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", base], input=archive, check=True)
        for alg in a.algorithms.split(","):
            for backend in a.backends.split(","):
                if backend == "native" and alg not in NATIVE:
                    continue
                name = f"{alg} {backend}"
                work = {t: os.path.join(tmp, f"{alg}-{backend}-{t}") for t in ("base", "head")}
                old = run(base, work["base"], alg, backend)
                if old.returncode != 0:
                    print(f"{name:20} does not run at {a.base}: "
                          f"{old.stderr.strip().splitlines()[-1][:100]}")
                    continue
                new = run(ROOT, work["head"], alg, backend)
                if new.returncode != 0:
                    failed = True
                    print(f"{name:20} FAILED in this tree: {new.stderr.strip()[-300:]}")
                    continue
                (sa, ra, la), (sb, rb, lb) = outcome(work["base"]), outcome(work["head"])
                diff = differences(sa, sb) + ([] if ra == rb else ["evaluation returns"])
                diff += [] if la == lb else [f"logged metrics ({len(la)} vs {len(lb)} rows)"]
                failed |= bool(diff)
                print(f"{name:20} " + ("bit-identical (learner state, evaluation returns, "
                                       f"{len(la)} logged rows)"
                                       if not diff else "DIFFERS: " + ", ".join(diff[:6])))
    print("every case bit-identical" if not failed else "some cases differ")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
