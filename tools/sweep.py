r"""Launches a grid of training runs (tasks x algorithms x seeds x variants): on this machine,
a Ray cluster or Slurm.

  python tools/sweep.py --root=runs/study --tasks=cheetah,walker --algorithms=td3,ira \
      --seeds=0,1,2 --num_steps=125000 --parallel=2
  python tools/sweep.py --root=runs/baselines --tasks=cheetah,walker --algorithms=sac,ppo \
      --seeds=0,1,2 --num_steps=sac:125000,ppo:500000   # 250k and 1M frames
  python tools/sweep.py ... --backend=ray                      # a local Ray (laptop)
  python tools/sweep.py ... --backend=ray --ray_address=auto   # an existing Ray cluster
  python tools/sweep.py ... --backend=slurm --slurm_partition=cpu --slurm_time=1440
  python tools/sweep.py ... -- --device=cuda --config.ira.k=5  # after --: every run's ira.main

Each run is `python -m ira.main` in its own workdir `<root>/<domain>-<task>/<name>/seed<s>`,
with one thread (OMP_NUM_THREADS=1, --threads=1) and its output in `stdout.log` there. A run
whose summary.json shows the full budget is skipped, one whose workdir is locked by a live
process is left alone, and an interrupted one resumes from its checkpoint (the binary does
that itself), so re-running the same sweep command, with any backend, continues where it
stopped. The local backend checks each run again just before starting it, so the same
command in a second terminal adds a worker to the grid. `--variant name:key=value,...` adds
config overrides under a name (e.g. `--variant k5:ira.k=5`). The same command with
`--status` prints where each run of the grid stands (last evaluation, speed since the one
before it, estimated time left) and starts nothing. Ctrl-C stops every run with SIGTERM
(each writes its checkpoint) and exits 130.

Backends (`tools/sweep_backends.py`): `local` runs N subprocesses at once; `ray` one Ray task
per run, retried with a resume when its process or worker dies; `slurm` submitit job arrays,
requeued with a resume at the time limit or on preemption.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import shutil
import signal
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from ira.runinfo import read_jsonl  # noqa: E402
from tools import sweep_backends as backends  # noqa: E402

TASK_FILES = {  # short name -> config file
    "cheetah": "cheetah", "hopper": "hopper", "walker": "walker", "quadruped": "quadruped",
    "humanoid": "humanoid", "reacher": "reacher", "cartpole_two_poles": "cartpole_two_poles",
    "cartpole_balance": "cartpole_balance",
    # Gymnasium's MuJoCo tasks, the paper's benchmark (configs/gym/): gym/halfcheetah, ...
    **{f"gym/{n}": f"gym/{n}" for n in (
        "halfcheetah", "hopper", "walker2d", "ant", "humanoid", "reacher", "inverted_pendulum",
        "inverted_double_pendulum")},
}


@dataclasses.dataclass(frozen=True)
class Job:
    name: str  # e.g. cheetah-run/td3/seed0
    workdir: str
    argv: list[str]
    num_steps: int

    def running(self) -> bool:
        """Another process (e.g. a second sweep) holds the run's workdir lock."""
        return backends.locked(self.workdir)

    def finished(self) -> bool:
        path = os.path.join(self.workdir, "summary.json")
        if not os.path.exists(path):
            return False
        with open(path) as f:
            return json.load(f).get("step", 0) >= self.num_steps

    def progress(self) -> list[dict]:
        """The last two complete rows of the run's evals.jsonl (fewer if it has fewer)."""
        path = os.path.join(self.workdir, "evals.jsonl")
        return read_jsonl(path)[-2:] if os.path.exists(path) else []

    def status_row(self, queue: backends.QueueState | None = None) -> str:
        """One line: state, last evaluation (step, frames, return), speed and time left;
        with `queue` (what squeue/sacct say of its Slurm task) the task's state and node."""
        rows = self.progress()
        if self.finished():
            state = "finished"
        elif self.running():
            state = "running"
        elif queue is not None and queue.live():
            state = queue.live()  # running, pending, requeued, suspended
        else:
            state = "stopped" if rows else "not started"
        line = f"{self.name:40} {state}"
        if rows or queue is not None:
            line = f"{self.name:40} {state:12}"
        if rows:
            last = rows[-1]
            line += (f" {last['step']:>8,} {last['frame']:>9,} "
                     f"{last.get('eval/return', float('nan')):8.1f}")
        elif queue is not None:
            line += f" {'':>8} {'':>9} {'':>8}"
        speed = ""
        if len(rows) == 2 and rows[1]["wall"] > rows[0]["wall"] and state != "finished":
            last = rows[1]
            steps_s = (last["step"] - rows[0]["step"]) / (last["wall"] - rows[0]["wall"])
            left = (max(self.num_steps - last["step"], 0) / steps_s if steps_s > 0
                    else float("inf"))
            speed = f" {steps_s:8.1f} {time_left(left):>9}"
        if queue is not None:
            line += (speed or f" {'':>8} {'':>9}") + f"  {queue.detail()}"
        else:
            line += speed
        return line


def command(job: Job, threads: int, nice: int) -> backends.Command:
    """What a backend runs for `job`: one thread per run unless asked otherwise."""
    argv = [*job.argv, f"--threads={threads}"]
    if nice:
        argv = ["nice", "-n", str(nice), *argv]
    return backends.Command(job.name, argv, {"OMP_NUM_THREADS": str(threads)}, job.workdir,
                            ROOT)


class LocalBackend:
    """Runs up to `parallel` commands at once as subprocesses of this process.

    `skip(cmd)` is asked again just before each start (a reason, or None to run it): a run
    that another sweep of the same grid has started or finished meanwhile is skipped, so a
    second sweep command on the same grid adds workers instead of racing the first.
    """

    def __init__(self, parallel: int, skip=None):
        self.parallel = parallel
        self.skip = skip or (lambda cmd: None)

    def run(self, cmds: list[backends.Command]) -> list[int]:
        pending, running, codes = list(cmds), {}, {}
        try:
            while pending or running:
                while pending and len(running) < self.parallel:
                    cmd = pending.pop(0)
                    if (why := self.skip(cmd)) is not None:
                        codes[cmd.name] = 0
                        print(f"skipped {cmd.name} ({why})", flush=True)
                        continue
                    running[cmd.name] = (backends.start(cmd), time.time())
                    print(f"started {cmd.name}", flush=True)
                time.sleep(backends.POLL_S)
                for name, (proc, t0) in list(running.items()):
                    if proc.poll() is not None:
                        codes[name] = proc.returncode
                        del running[name]
                        print(f"{'finished' if proc.returncode == 0 else 'FAILED'} {name} "
                              f"(exit {proc.returncode}, {time.time() - t0:.0f} s)", flush=True)
        except KeyboardInterrupt:
            print(f"interrupted: stopping {len(running)} runs (each writes its checkpoint)",
                  flush=True)
            # a second Ctrl-C stops waiting: the runs then get a second SIGTERM (PDEATHSIG)
            workdirs = {c.name: c.workdir for c in cmds}
            backends.stop_noted([proc for proc, _ in running.values()],
                                [workdirs[name] for name in running],
                                "the sweep was interrupted (Ctrl-C or SIGTERM)")
            raise
        return [codes[c.name] for c in cmds]


def parse_budgets(text: str, algorithms: list[str]) -> dict[str, int]:
    """`--num_steps`: one budget for every algorithm ("125000") or per algorithm
    ("sac:125000,ppo:500000"; a bare number among them is the default for the others)."""
    default, per = None, {}
    for item in filter(None, text.split(",")):
        alg, sep, value = item.rpartition(":")
        try:
            n = int(value)
        except ValueError:
            raise SystemExit(f"error: --num_steps={text}: {item!r} is not N or ALGORITHM:N "
                             "(e.g. --num_steps=sac:125000,ppo:500000)") from None
        if sep:
            per[alg] = n
        else:
            default = n
    missing = [a for a in algorithms if a not in per and default is None]
    if missing:
        raise SystemExit(f"error: --num_steps={text} gives no budget for {', '.join(missing)}: "
                         "add ALGORITHM:N or a bare default N")
    return {a: per.get(a, default) for a in algorithms}


def make_jobs(root: str, tasks: list[str], algorithms: list[str], seeds: list[int],
              num_steps: int | dict[str, int], variants: dict[str, list[str]],
              extra: list[str]) -> list[Job]:
    budgets = num_steps if isinstance(num_steps, dict) else dict.fromkeys(algorithms, num_steps)
    jobs = []
    for task, alg, (vname, overrides), seed in itertools.product(
            tasks, algorithms, variants.items(), seeds):
        num_steps = budgets[alg]
        if task not in TASK_FILES:
            raise SystemExit(f"error: unknown task {task!r}: choose from {', '.join(TASK_FILES)}")
        cfg_path = os.path.join("configs", f"{TASK_FILES[task]}.py")
        import importlib

        mod = importlib.import_module(f"configs.{TASK_FILES[task].replace('/', '.')}")
        c = mod.get_config(alg)
        name = f"{c.env.domain}-{c.env.task}/{alg}{'-' + vname if vname else ''}/seed{seed}"
        workdir = os.path.join(os.path.abspath(root), name)
        argv = [sys.executable, "-m", "ira.main", f"--config={cfg_path}:{alg}",
                f"--seed={seed}", f"--workdir={workdir}", f"--config.num_steps={num_steps}",
                "--config.logging.progress=False",
                *[f"--config.{o}" for o in overrides], *extra]
        jobs.append(Job(name, workdir, argv, num_steps))
    return jobs


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


BACKEND_FLAGS = {  # flags that only one backend reads
    "ray": ("ray_address", "gpus_per_run", "retries"),
    "slurm": ("slurm_partition", "slurm_time", "slurm_mem", "slurm_array_parallelism",
              "slurm_param", "slurm_timeouts", "slurm_folder", "slurm_cluster", "wait"),
}
INSTALL = "pip install -r requirements-cluster.txt"


def time_left(seconds: float) -> str:
    """200 -> '3 min', 12600 -> '3.5 h' (minutes below an hour, where 0.1 h steps hide it)."""
    if not math.isfinite(seconds):
        return "?"
    if seconds < 3600:
        return f"{max(round(seconds / 60), 1)} min" if seconds > 0 else "0 min"
    return f"{seconds / 3600:.1f} h"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Formatter)
    p.add_argument("--root", default="runs/sweep", help="parent of the run directories")
    p.add_argument("--tasks", default="cheetah", help="comma list of " + ", ".join(TASK_FILES))
    p.add_argument("--algorithms", default="td3,ira", help="comma list of algorithm names")
    p.add_argument("--seeds", default="0,1,2", help="comma list of seeds")
    p.add_argument("--num_steps", default="125000",
                   help="policy steps per run (x action repeat = simulator frames); per "
                   "algorithm as sac:125000,ppo:500000 (a bare N: the others' default)")
    p.add_argument("--variant", action="append", default=[],
                   help="name:key=value,key=value config overrides (repeatable)")
    p.add_argument("--backend", choices=("local", "ray", "slurm"), default="local",
                   help="local: subprocesses of this command; ray: one Ray task per run; "
                   "slurm: submitit job arrays")
    p.add_argument("--parallel", type=int, default=2,
                   help="runs at once with --backend=local, and the CPUs of the Ray that "
                   "--backend=ray starts without --ray_address (2 on a 2-core machine, one "
                   "thread each: see bench/README.md, runs in parallel)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads per run (also OMP_NUM_THREADS and Slurm's CPUs per task)")
    p.add_argument("--nice", type=int, default=0, help="niceness of the runs")
    p.add_argument("--dry_run", action="store_true",
                   help="print each run's command (environment included) and start nothing")
    p.add_argument("--status", action="store_true",
                   help="print each run's state, last evaluation, speed and time left; "
                   "start nothing")
    g = p.add_argument_group("ray (--backend=ray)")
    g.add_argument("--ray_address", default=None,
                   help="'auto' or host:port of a running Ray cluster; without it a local Ray "
                   "with --parallel CPUs starts in this process")
    g.add_argument("--gpus_per_run", type=float, default=0.25,
                   help="GPU fraction Ray reserves for a run with --device=cuda")
    g.add_argument("--retries", type=int, default=3,
                   help="times Ray restarts a run whose process or worker died (it resumes)")
    g = p.add_argument_group("slurm (--backend=slurm, through submitit)")
    g.add_argument("--slurm_partition", default=None,
                   help="partition (None: the cluster's default)")
    g.add_argument("--slurm_time", type=int, default=1440,
                   help="minutes per array task; a run still going then is requeued and resumes")
    g.add_argument("--slurm_mem", type=float, default=4.0, help="GB of memory per run")
    g.add_argument("--slurm_array_parallelism", type=int, default=256,
                   help="array tasks running at once")
    g.add_argument("--slurm_param", action="append", default=[],
                   help="KEY=VALUE, any further sbatch option (account=..., qos=...; repeatable)")
    g.add_argument("--slurm_timeouts", type=int, default=20,
                   help="times a run may hit the time limit and be requeued")
    g.add_argument("--slurm_folder", default=None,
                   help="submitit's pickles and logs (None: <root>/.submitit)")
    g.add_argument("--slurm_cluster", choices=("slurm", "local"), default="slurm",
                   help="local: run the array on this machine (submitit's LocalExecutor), to try "
                   "it without Slurm")
    g.add_argument("--wait", action="store_true",
                   help="wait for the array's tasks and report them (else return after "
                   "submitting)")
    p.add_argument("extra", nargs="*", help="further flags for ira.main, after --")
    a = p.parse_args(argv)
    ours = {s.split("=")[0] for action in p._actions for s in action.option_strings}
    misplaced = [x for x in a.extra if x.split("=")[0] in ours]
    if misplaced:
        fail(f"{misplaced[0]} is a flag of tools/sweep.py, but it comes after --, where every "
             "flag goes to ira.main: put it before the --")
    for backend, flags in BACKEND_FLAGS.items():
        for f in flags:
            if a.backend != backend and getattr(a, f) != p.get_default(f):
                fail(f"--{f} is a flag of --backend={backend}: add --backend={backend} or drop it")
    for f, low in (("parallel", 1), ("threads", 1), ("retries", 0), ("slurm_time", 1),
                   ("slurm_array_parallelism", 1), ("slurm_timeouts", 0)):
        if getattr(a, f) < low:
            fail(f"--{f} must be at least {low} (got {getattr(a, f)})")
    if not 0 < a.gpus_per_run <= 1:
        fail(f"--gpus_per_run must be in (0, 1] (got {a.gpus_per_run})")
    if not a.slurm_mem > 0:
        fail(f"--slurm_mem must be positive (got {a.slurm_mem})")
    a.slurm_params = {}
    for kv in a.slurm_param:
        key, eq, value = kv.partition("=")
        if not key or not eq:
            fail(f"--slurm_param={kv} is not KEY=VALUE (e.g. --slurm_param=account=myproject)")
        a.slurm_params[key] = value
    return a


def fail(message: str):
    raise SystemExit(f"error: {message}")


def describe(a: argparse.Namespace) -> str:
    """One line: what every run gets, and from which backend."""
    line = f"each run from {ROOT} with OMP_NUM_THREADS={a.threads}, --threads={a.threads}"
    line += f", nice {a.nice}" if a.nice else ""
    if a.backend == "local":
        return f"{line}; {a.parallel} at a time on this machine"
    if a.backend == "ray":
        where = (f"the Ray cluster at {a.ray_address}" if a.ray_address
                 else f"a local Ray with {a.parallel} CPUs")
        return (f"{line}; one Ray task each on {where}: 1 CPU ({a.gpus_per_run} GPU with "
                f"--device=cuda), restarted up to {a.retries} times")
    local = " (submitit's local executor)" if a.slurm_cluster == "local" else ""
    return (f"{line}; one Slurm array task each{local}: partition "
            f"{a.slurm_partition or '(default)'}, {a.slurm_time} min, {a.slurm_mem:g} GB, "
            f"{a.threads} CPU, requeued up to {a.slurm_timeouts} times at the time limit")


def make_backend(a: argparse.Namespace, jobs: list[Job] = ()):
    if a.backend == "local":
        by_name = {j.name: j for j in jobs}

        def skip(cmd: backends.Command) -> str | None:
            job = by_name.get(cmd.name)
            if job is None:
                return None
            return ("finished meanwhile" if job.finished() else
                    "running elsewhere" if job.running() else None)

        return LocalBackend(a.parallel, skip)
    import importlib

    module = {"ray": "ray", "slurm": "submitit"}[a.backend]
    try:
        importlib.import_module(module)
    except ImportError:
        fail(f"--backend={a.backend} needs {module}, which is not installed: {INSTALL}")
    if a.backend == "slurm" and a.slurm_cluster == "slurm" and shutil.which("sbatch") is None:
        fail("sbatch was not found: run the sweep on a Slurm login node, or pass "
             "--slurm_cluster=local to run the array on this machine")
    if a.backend == "ray":
        return backends.RayBackend(a.ray_address, a.parallel, a.gpus_per_run, a.retries)
    folder = a.slurm_folder or os.path.join(os.path.abspath(a.root), ".submitit")
    return backends.SlurmBackend(folder, a.slurm_cluster, a.slurm_partition, a.slurm_time,
                                 a.slurm_mem, a.threads, a.slurm_array_parallelism,
                                 a.slurm_params, a.slurm_timeouts, a.wait)


_SIGTERM = []  # the sweep got SIGTERM: stopped as by Ctrl-C, exit status 143


def _terminated(signum, frame):
    _SIGTERM.append(signum)
    raise KeyboardInterrupt


def main(argv=None) -> None:
    a = parse_args(argv)
    variants = {"": []}
    if a.variant:
        variants = {}
        for v in a.variant:
            name, _, rest = v.partition(":")
            variants[name] = [kv for kv in rest.split(",") if kv]
    jobs = make_jobs(a.root, a.tasks.split(","), a.algorithms.split(","),
                     [int(s) for s in a.seeds.split(",")],
                     parse_budgets(a.num_steps, a.algorithms.split(",")), variants, a.extra)
    if a.status:
        queue = backends.slurm_states([j.workdir for j in jobs])  # {} without Slurm
        print(f"{'run':40} {'state':12} {'step':>8} {'frames':>9} {'return':>8} "
              f"{'steps/s':>8} {'left':>9}" + ("  slurm" if queue else ""))
        for j in jobs:
            print(j.status_row(queue.get(j.workdir)))
        return
    finished = [j for j in jobs if j.finished()]
    busy = [j for j in jobs if not j.finished() and j.running()]
    todo = [j for j in jobs if j not in finished and j not in busy]
    print(f"{len(jobs)} runs, {len(finished)} finished, {len(busy)} running elsewhere, "
          f"{len(todo)} to run", flush=True)
    cmds = [command(j, a.threads, a.nice) for j in todo]
    if a.dry_run:
        print(describe(a))
        for c in cmds:
            print(c.shell())
        return
    if not cmds:
        return
    backend = make_backend(a, todo)
    print(describe(a), flush=True)
    signal.signal(signal.SIGTERM, _terminated)  # stop the runs as Ctrl-C does
    try:
        codes = backend.run(cmds)
    except KeyboardInterrupt:
        print("error: interrupted: the runs were stopped with their checkpoints; the same "
              "command resumes them", file=sys.stderr)
        sys.exit(143 if _SIGTERM else 130)
    if codes is None:  # submitted, not waited for
        return
    failed = [c.name for c, code in zip(cmds, codes) if code != 0]
    if failed:
        runs = f"{len(failed)} run{'' if len(failed) == 1 else 's'}"
        fail(f"{runs} failed: {', '.join(failed)} (see their stdout.log; the same command "
             "resumes them)")


if __name__ == "__main__":
    main()
