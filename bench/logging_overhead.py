r"""Logging overhead: training wall time with every sink on vs off, interleaved.

  python bench/logging_overhead.py --pairs=2 --concurrent --num_steps=10000 \
      --out=bench/logging_concurrent.json

Each run is a fresh process training the default config (configs/cheetah.py: IRA on
cheetah-run, default logging settings) for --num_steps steps, learning from step
--start_steps on. "on" is the default logging (console, metrics files, Rerun, MCAP, the
3D scene, rendering, probes); "off" turns Rerun and MCAP off, which also turns off the
rendering, the scene and the probes, since nothing would store them (the console and the
metrics files stay: the loop always has them). With --concurrent each pair's two runs go at
the same time on one core each, so machine noise hits both alike; without it they run one
after the other, alternating on/off, off/on, ...

Reported per run: the Trainer's wall time, and inside the "on" runs, the seconds spent in
each sink method, in rendering and in reading body poses (timed in place), so the overhead
is measured twice: as the wall-time ratio of the pairs and as time accounted to logging.
File sizes are extrapolated to 100k steps from the measured run (per-evaluation bytes x
evaluations, plus the per-segment fixed cost at the default checkpoint cadence).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def child(mode: str, workdir: str, num_steps: int, start_steps: int, threads: int,
          algorithm: str) -> dict:
    import torch

    import ira  # noqa: F401  (MUJOCO_GL default before dm_control)
    from configs import cheetah
    from ira import configlib, sinks
    from ira.loop import Trainer

    if threads > 0:
        torch.set_num_threads(threads)
    c = cheetah.get_config(algorithm)
    c.num_steps, c.start_steps = num_steps, start_steps
    c.logging.progress = False
    if mode == "off":
        c.logging.rerun.enabled = False
        c.logging.mcap.enabled = False
    cfg = configlib.resolve(c)
    t0 = time.time()
    logger, hooks = sinks.build(cfg, workdir, seed=0)
    build_s = time.time() - t0
    spent: dict[str, float] = {}

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t
        return wrapper

    for s in logger.sinks:
        for method in ("scalars", "episode", "probe", "text", "flush", "position", "close"):
            setattr(s, method, timed(f"{type(s).__name__}.{method}", getattr(s, method)))
    frames = [0]
    render_fn, bodies_fn = hooks.render_fn, hooks.bodies_fn

    def render_hook(trainer):
        fn = render_fn(trainer)
        if fn is None:
            return None

        def render(env, t):
            img = timed("render", fn)(env, t)
            frames[0] += img is not None
            return img
        return render

    def bodies_hook(trainer):
        fn = bodies_fn(trainer)
        return None if fn is None else timed("bodies", fn)

    hooks.render_fn, hooks.bodies_fn = render_hook, bodies_hook
    hooks.after_evaluation = timed("probes", hooks.after_evaluation)
    trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
    t0 = time.time()
    trainer.run()
    wall = time.time() - t0
    trainer.close()
    logger.close()
    files = {}
    for root, _, names in os.walk(workdir):
        for n in names:
            if n.endswith((".rrd", ".mcap")):
                files[os.path.relpath(os.path.join(root, n), workdir)] = \
                    os.path.getsize(os.path.join(root, n))
    return {"mode": mode, "wall_s": wall, "build_s": build_s, "spent_s": spent,
            "frames": frames[0], "evaluations": len(trainer.state.evals), "files": files}


def start_child(mode: str, args, workdir: str) -> subprocess.Popen:
    # One rasterizer thread, so that a concurrent "off" run keeps its core while "on" renders.
    env = dict(os.environ, LP_NUM_THREADS="1") if args.concurrent else None
    return subprocess.Popen(
        [sys.executable, __file__, f"--child={mode}", f"--workdir={workdir}",
         f"--num_steps={args.num_steps}", f"--start_steps={args.start_steps}",
         f"--threads={args.threads}", f"--algorithm={args.algorithm}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def finish_child(mode: str, proc: subprocess.Popen) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"error: the {mode} run failed: {err.strip()[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_pair(i: int, args) -> dict:
    """One on/off pair: one after the other (order alternating with i), or both at once."""
    order = ("on", "off") if i % 2 == 0 else ("off", "on")
    pair = {}
    with tempfile.TemporaryDirectory(prefix="bench-logging-") as tmp:
        dirs = {m: os.path.join(tmp, m) for m in order}
        for d in dirs.values():
            os.makedirs(d)
        if args.concurrent:
            procs = {m: start_child(m, args, dirs[m]) for m in order}
            pair = {m: finish_child(m, procs[m]) for m in order}
        else:
            for m in order:
                pair[m] = finish_child(m, start_child(m, args, dirs[m]))
    for m in order:
        print(f"pair {i} {m}: {pair[m]['wall_s']:.1f} s", file=sys.stderr, flush=True)
    return pair


def sizes(on_runs: list[dict], num_steps: int, checkpoint_every: int = 50_000) -> dict:
    """Bytes per 100k steps, extrapolated from the measured run."""
    files = on_runs[0]["files"]
    evals = on_runs[0]["evaluations"]
    rrd = sum(v for k, v in files.items() if k.endswith(".rrd"))
    mcap = sum(v for k, v in files.items() if k.endswith(".mcap"))
    per_100k = 100_000 / num_steps
    # The measured run is one segment; at the default cadence a 100k-step run has
    # 100k / checkpoint_every segments, each repeating the blueprint and static geometry.
    return {"measured_steps": num_steps, "measured_evaluations": evals,
            "rrd_bytes_measured": rrd, "mcap_bytes_measured": mcap,
            "mcap_files_measured": sum(1 for k in files if k.endswith(".mcap")),
            "rrd_bytes_per_100k_steps": round(rrd * per_100k),
            "mcap_bytes_per_100k_steps": round(mcap * per_100k),
            "segments_per_100k_steps": 100_000 // checkpoint_every}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--pairs", type=int, default=2, help="on/off pairs (alternating order)")
    p.add_argument("--num_steps", type=int, default=10_000)
    p.add_argument("--start_steps", type=int, default=5_000, help="the config's default")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads per run (0: torch's default); 1 keeps a run on one "
                        "core, as tools/sweep.py does, and out of a background run's way")
    p.add_argument("--algorithm", default="ira", help="configs/cheetah.py's algorithm")
    p.add_argument("--concurrent", action="store_true",
                   help="run each pair's on and off runs at the same time (one core each), "
                        "so that machine noise hits both alike")
    p.add_argument("--out", default=None, help="write the results here (JSON)")
    p.add_argument("--child", choices=("on", "off"), help=argparse.SUPPRESS)
    p.add_argument("--workdir", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.workdir, args.num_steps, args.start_steps,
                               args.threads, args.algorithm)))
        return
    runs = [run_pair(i, args) for i in range(args.pairs)]
    ratios = [r["on"]["wall_s"] / r["off"]["wall_s"] for r in runs]
    accounted = []
    for r in runs:
        spent = sum(v for k, v in r["on"]["spent_s"].items()
                    if not k.startswith(("ConsoleSink", "JsonlSink")))
        accounted.append(spent / (r["on"]["wall_s"] - spent))
    result = {
        "command": "python " + " ".join([os.path.relpath(__file__, ROOT), *sys.argv[1:]]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, load average at the end "
                   f"{os.getloadavg()[0]:.2f}",
        "config": f"configs/cheetah.py:{args.algorithm} (cheetah-run), default logging; "
                  f"concurrent pairs: {args.concurrent}; num_steps={args.num_steps}, "
                  f"start_steps={args.start_steps}, torch threads "
                  f"{args.threads}",
        "wall_ratio_on_over_off": ratios,
        "wall_ratio_median": statistics.median(ratios),
        "accounted_overhead": accounted,
        "accounted_overhead_median": statistics.median(accounted),
        "sizes": sizes([r["on"] for r in runs], args.num_steps),
        "runs": runs,
    }
    text = json.dumps(result, indent=2, sort_keys=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
