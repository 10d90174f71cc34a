r"""How many training runs 2 cores hold: steps/s of 1 run alone vs N runs at once.

  python tools/bench_parallel.py --out bench/parallel.json
  python tools/bench_parallel.py --out bench/parallel_native.json --backend native

Runs the real binary (TD3 and IRA on cheetah-run, one torch thread each, logging sinks
off) for a fixed number of learning steps, first alone and then N copies at the same time,
and reports each run's learning-phase steps/s. The sweep launcher's default `--parallel`
comes from this.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def launch(workdir: str, algorithm: str, steps: int, threads: int,
           backend: str = "torch") -> subprocess.Popen:
    args = [sys.executable, "-m", "ira.main", f"--config=configs/cheetah.py:{algorithm}",
            f"--config.agent.backend={backend}",
            f"--workdir={workdir}", f"--threads={threads}", f"--config.num_steps={steps}",
            "--config.start_steps=1000", f"--config.eval_every={steps}",
            "--config.eval_episodes=1", f"--config.checkpoint_every={steps}",
            "--config.log_every=250", "--config.logging.progress=False",
            "--config.logging.rerun.enabled=False", "--config.logging.mcap.enabled=False",
            "--config.logging.render.enabled=False", "--config.logging.scene.enabled=False"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def learning_rate(workdir: str) -> float:
    """Updates per second between the first and last logged training rows."""
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(x) for x in f if '"train/critic_loss"' in x]
    first, last = rows[1], rows[-1]
    return (last["update"] - first["update"]) / (last["wall"] - first["wall"])


def trial(n: int, algorithm: str, steps: int, threads: int, backend: str) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        procs = [launch(os.path.join(tmp, str(i)), algorithm, steps, threads, backend)
                 for i in range(n)]
        for p in procs:
            _, err = p.communicate()
            if p.returncode != 0:
                raise SystemExit(f"error: a benchmark run failed: {err.strip()[-500:]}")
        return [learning_rate(os.path.join(tmp, str(i))) for i in range(n)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench/parallel.json")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--algorithms", default="td3,ira")
    p.add_argument("--backend", default="torch", choices=("torch", "native"),
                   help="agent.backend of the runs")
    a = p.parse_args()
    rows = []
    for alg in a.algorithms.split(","):
        for n, threads in ((1, 1), (1, 2), (2, 1), (3, 1)):
            t0 = time.time()
            rates = trial(n, alg, a.steps, threads, a.backend)
            row = {"algorithm": alg, "backend": a.backend, "runs": n, "threads_each": threads,
                   "updates_per_s_each": rates, "total_updates_per_s": sum(rates),
                   "seconds": time.time() - t0}
            rows.append(row)
            print(f"{alg:5} ({a.backend}) {n} run(s) x {threads} thread(s): "
                  f"{', '.join(f'{r:.0f}' for r in rates)} updates/s each, "
                  f"{sum(rates):.0f} in total", flush=True)
    with open(a.out, "w") as f:
        json.dump({"command": " ".join(["python", *sys.argv]), "load_before": os.getloadavg(),
                   "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
