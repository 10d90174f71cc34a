"""The same 4-run grid through `tools/sweep.py --backend=local` and `--backend=ray` (a local
Ray), side by side in one session: start-up overhead per run and the grid's throughput.

  python bench/archive/sweep/sweep_backends.py --out bench/archive/sweep/sweep_backends.json \
      --install \
      | tee bench/archive/sweep/sweep_backends.log

Rounds alternate the backends (local, ray, local, ray, ...), each on a fresh root. A sampler
records, for each run, when its `python -m ira.main` process started (from /proc, to 10 ms)
and when it exited (polled every 20 ms). From those:
- `first_start_s`: sweep launched -> first run started (the driver's own start-up: imports,
  for Ray also `ray.init`);
- `dispatch_s`: a run of the second wave started this long after the run whose slot it took
  exited (the backend's latency per run between two runs);
- `exit_s`: last run ended -> sweep exited (for Ray: `ray.shutdown`);
- `run_s`: one run's process lifetime (the binary's start-up and its training; the same
  command under both backends);
- `helper_cpu_s`: CPU seconds used by the sweep's own processes (the driver; for Ray also
  its services and workers), which compete with the runs for the cores;
- `wall_s`, and `steps_per_s` = 4 runs x num_steps / wall_s.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import psutil

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
TINY = ["--config.env.time_limit=0.5", "--config.start_steps=100", "--config.eval_every=500",
        "--config.eval_episodes=2", "--config.checkpoint_every=500", "--config.log_every=100",
        "--config.agent.hidden=(64,64,)", "--config.agent.batch_size=64",
        "--config.agent.replay_size=10000", "--config.logging.render.enabled=False",
        "--config.logging.rerun.enabled=False", "--config.logging.mcap.enabled=False"]


def started(pid: int) -> float:
    """The process's start as a wall time, to 10 ms (psutil's create_time is off by up to a
    second: it counts from the boot time in whole seconds)."""
    with open(f"/proc/{pid}/stat") as f:
        ticks = int(f.read().rsplit(")", 1)[1].split()[19])
    with open("/proc/uptime") as f:
        uptime = float(f.read().split()[0])
    return time.time() - uptime + ticks / os.sysconf("SC_CLK_TCK")


def gone(p: psutil.Process) -> bool:
    try:
        return p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def sample(root: str, driver: psutil.Process, runs: dict, helpers: dict,
           stop: threading.Event) -> None:
    """runs[workdir] = [process, start, end] of the ira.main run there (runs under root);
    helpers[pid] = CPU seconds so far of the driver and its other descendants (Ray's
    services and workers). Known runs are checked every 20 ms, new processes looked for
    every 200 ms (a scan of all processes costs ~3 ms of CPU)."""
    trainers, tick = set(), 0
    while not stop.is_set():
        now = time.time()
        for r in runs.values():
            if r[2] is None and gone(r[0]):
                r[2] = now
        if tick % 10 == 0:
            for p in psutil.process_iter(["cmdline"]):
                cmd = p.info["cmdline"] or []
                if "ira.main" not in cmd:
                    continue
                trainers.add(p.pid)
                wd = next((a.split("=", 1)[1] for a in cmd if a.startswith("--workdir=")), "")
                if wd.startswith(root) and wd not in runs:
                    try:
                        runs[wd] = [p, started(p.pid), None]
                    except (FileNotFoundError, ProcessLookupError):
                        pass
            try:
                family = [driver, *driver.children(recursive=True)]
            except psutil.NoSuchProcess:
                family = []
            for p in family:
                if p.pid not in trainers:
                    try:
                        t = p.cpu_times()
                        helpers[p.pid] = t.user + t.system
                    except psutil.Error:
                        pass
        tick += 1
        time.sleep(0.02)


def one_round(backend: str, num_steps: int, parallel: int) -> dict:
    root = tempfile.mkdtemp(prefix=f"sweep-{backend}-")
    cmd = [sys.executable, "tools/sweep.py", f"--root={root}", "--tasks=cartpole_balance",
           "--algorithms=td3", "--seeds=0,1,2,3", f"--num_steps={num_steps}",
           f"--backend={backend}", f"--parallel={parallel}", "--", *TINY]
    seen, helpers, stop = {}, {}, threading.Event()
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    sampler = threading.Thread(target=sample, args=(root, psutil.Process(p.pid), seen,
                                                    helpers, stop))
    sampler.start()
    out = p.communicate()[0]
    t1 = time.time()
    stop.set()
    sampler.join()
    if p.returncode != 0 or len(seen) != 4 or any(r[2] is None for r in seen.values()):
        raise SystemExit(f"error: the {backend} round failed (exit {p.returncode}, {len(seen)} "
                         f"runs seen):\n{out[-3000:]}")
    shutil.rmtree(root)
    runs = sorted((start, end) for _, start, end in seen.values())
    ends = sorted(e for _, e in runs)
    # the i-th run of the second wave takes the slot of the i-th run to end
    dispatch = [runs[parallel + i][0] - ends[i] for i in range(len(runs) - parallel)]
    return {"backend": backend, "wall_s": t1 - t0, "first_start_s": runs[0][0] - t0,
            "dispatch_s": statistics.mean(dispatch), "exit_s": t1 - ends[-1],
            "run_s": statistics.mean(e - s for s, e in runs),
            "helper_cpu_s": sum(helpers.values()),
            "steps_per_s": 4 * num_steps / (t1 - t0)}


def install_cost(packages: list[str]) -> dict:
    """A fresh venv: its size before and after `pip install PACKAGES`, and the install time
    (no pip cache, so downloads are included)."""
    def size(path):
        return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path)
                   for f in fs if not os.path.islink(os.path.join(d, f)))

    venv = tempfile.mkdtemp(prefix="rayvenv-")
    subprocess.run(["python3.11", "-m", "venv", venv], check=True)
    before = size(venv)
    t0 = time.time()
    subprocess.run([f"{venv}/bin/pip", "install", "--no-cache-dir", "--quiet", *packages],
                   check=True)
    seconds = time.time() - t0
    after = size(venv)
    shutil.rmtree(venv)
    return {"packages": packages, "venv_mb_before": before / 1e6, "venv_mb_after": after / 1e6,
            "added_mb": (after - before) / 1e6, "install_s": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", type=int, default=2, help="rounds per backend")
    ap.add_argument("--num_steps", type=int, default=3000)
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--install", action="store_true",
                    help="also measure installing ray and submitit into a fresh venv")
    a = ap.parse_args()
    rows = []
    for r in range(a.rounds):
        for backend in ("local", "ray"):
            rows.append(one_round(backend, a.num_steps, a.parallel))
            print(json.dumps({"round": r, **rows[-1]}), flush=True)
    out = {"command": " ".join(["python", "bench/archive/sweep/sweep_backends.py", *sys.argv[1:]]),
           "num_steps": a.num_steps, "parallel": a.parallel, "rounds": rows,
           "machine": f"{os.cpu_count()} cpus, load average at the end "
                      f"{os.getloadavg()[0]:.1f}"}
    if a.install:
        out["install"] = [install_cost(["ray==2.61.0"]), install_cost(["submitit==1.5.4"])]
        print(json.dumps(out["install"]), flush=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=2)
    keys = ("wall_s", "steps_per_s", "first_start_s", "dispatch_s", "exit_s", "run_s",
            "helper_cpu_s")
    print(f"medians over {a.rounds} rounds:")
    print("| backend | " + " | ".join(keys) + " |\n|---|" + "---:|" * len(keys))
    for backend in ("local", "ray"):
        mine = [r for r in rows if r["backend"] == backend]
        cells = [f"{statistics.median(r[k] for r in mine):.2f}" for k in keys]
        print(f"| {backend} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
