r"""The decisive DMC study's analysis, as PLAN.md fixes it (PLAN.md rules where they differ).

  .venv/bin/python results/dmc-decisive/analyze.py RUNS_ROOT --out results/dmc-decisive/report

RUNS_ROOT holds `<domain>-<task>/<cell>/seed<k>/evals.jsonl` (the sweep's layout; cells ira,
ira_nogag, td3, td3-d1). Writes to --out:
- runs.csv: every run's endpoints (score, return at 250k frames; returns / 1000), its wall
  time and the CPUs it ran on;
- per_task.md: per task every seed's value of both endpoints per cell, mean +- std (ddof 0)
  and median, and per comparison the task's difference of means with its exact
  permutation p-value (exploratory, uncorrected);
- tests.md: per endpoint and comparison T, its 95 % stratified bootstrap interval, the
  Monte-Carlo stratified permutation p, Holm's adjusted p, rejected or not at 0.05, and
  rliable's probability of improvement with its interval;
- aggregates.md: rliable's IQM and mean per cell with 95 % stratified bootstrap intervals;
- reading.md: the decision rule applied in the plan's words (only when all 120 runs are
  complete; otherwise what is complete, labelled);
- curves_<task>.png; compute.md (wall time, machines).
Every number in the study's README comes from these files.
"""

from __future__ import annotations

import argparse
import csv
import functools
import itertools
import json
import math
import os
import sys
import warnings

import numpy as np

TASKS = ("cheetah-run", "walker-walk", "quadruped-run")
CELLS = ("ira", "ira_nogag", "td3", "td3-d1")
CELL_NAMES = {"ira": "the paper's IRA", "ira_nogag": "IRA without GAG", "td3": "TD3",
              "td3-d1": "TD3 with d = 1"}
SEEDS = tuple(range(10))
FINAL_FRAME = 250_000
LAST_EVALS = 10
ENDPOINTS = ("score", "return_250k")
ENDPOINT_NAMES = {"score": "score (mean of the last 10 evaluations) / 1000",
                  "return_250k": "return at 250k frames / 1000"}
PRIMARY = "score"
# (id, A, B): the alternative is A > B.
COMPARISONS = (("C1", "ira", "td3"), ("C2", "ira_nogag", "ira"), ("C3", "ira_nogag", "td3-d1"))
ALPHA = 0.05
PERMUTATIONS = 200_000
PERMUTATION_SEED = 20261222
BOOTSTRAP = 50_000
BOOTSTRAP_SEED = 0
TOL = 1e-12  # T* >= T - TOL counts a relabelling that reproduces T up to float rounding


# --------------------------------------------------------------------------- reading runs
def read_jsonl(path: str) -> list[dict]:
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a torn last line of a killed run
    return rows


def run_endpoints(workdir: str) -> dict | None:
    """The run's endpoints (returns / 1000), or None while it has not reached 250k frames.
    A run that failed twice by the method's own error is recorded by a `FAILED` file in its
    workdir (PLAN.md): its endpoints are 0."""
    if os.path.exists(os.path.join(workdir, "FAILED")):
        return {"score": 0.0, "return_250k": 0.0, "failed": True, "wall": float("nan"),
                "cpus": ""}
    path = os.path.join(workdir, "evals.jsonl")
    if not os.path.exists(path):
        return None
    rows = read_jsonl(path)
    if not rows or rows[-1]["frame"] < FINAL_FRAME:
        return None
    final = [r for r in rows if r["frame"] <= FINAL_FRAME]
    if final[-1]["frame"] != FINAL_FRAME:
        raise SystemExit(f"error: {path} has no evaluation at {FINAL_FRAME} frames")
    last = [r["eval/return"] for r in final[-LAST_EVALS:]]
    cpus, wall = [], float("nan")
    meta = os.path.join(workdir, "meta.json")
    if os.path.exists(meta):
        with open(meta) as f:
            m = json.load(f)
        cpus = [s.get("cpu") or "?" for s in m.get("earlier_starts", [])] + [m.get("cpu", "?")]
    summary = os.path.join(workdir, "summary.json")
    if os.path.exists(summary):
        with open(summary) as f:
            wall = float(json.load(f).get("wall_seconds", float("nan")))
    return {"score": float(np.mean(last)) / 1000.0,
            "return_250k": float(final[-1]["eval/return"]) / 1000.0, "failed": False,
            "wall": wall, "cpus": "; ".join(dict.fromkeys(cpus))}


def collect(root: str) -> dict:
    """{(task, cell, seed): endpoints} for every complete run under root."""
    runs = {}
    for task, cell, seed in itertools.product(TASKS, CELLS, SEEDS):
        r = run_endpoints(os.path.join(root, task, cell, f"seed{seed}"))
        if r is not None:
            runs[(task, cell, seed)] = r
    return runs


def balanced_seeds(runs: dict) -> int:
    """The number of seeds m such that every task and cell has seeds 0..m-1 complete."""
    m = 0
    while m < len(SEEDS) and all((t, c, m) in runs for t in TASKS for c in CELLS):
        m += 1
    return m


def matrix(runs: dict, cell: str, endpoint: str, n: int) -> np.ndarray:
    """[n seeds, 3 tasks] of one cell's endpoint (rliable's layout)."""
    return np.array([[runs[(t, cell, s)][endpoint] for t in TASKS] for s in range(n)])


# --------------------------------------------------------------------------- statistics
def statistic(a: np.ndarray, b: np.ndarray) -> float:
    """T: the mean over tasks of (mean of A's runs - mean of B's runs); a, b [n, tasks]."""
    return float(np.mean(a.mean(axis=0) - b.mean(axis=0)))


def permutation_p(a: np.ndarray, b: np.ndarray, permutations: int = PERMUTATIONS,
                  seed: int = PERMUTATION_SEED) -> float:
    """Monte-Carlo stratified permutation test of A > B (PLAN.md): within each task the 2n
    values are relabelled at random, independently per task; p = (1 + #{T* >= T}) / (1 + B).
    a, b: [n, tasks]."""
    rng = np.random.default_rng(seed)
    n, tasks = a.shape
    observed = np.zeros(1)
    total = np.zeros(permutations)
    for t in range(tasks):
        pool = np.concatenate([a[:, t], b[:, t]])
        observed += pool[:n].mean() - pool[n:].mean()
        perm = rng.permuted(np.tile(pool, (permutations, 1)), axis=1)
        total += perm[:, :n].mean(axis=1) - perm[:, n:].mean(axis=1)
    observed, total = observed / tasks, total / tasks
    return float((1 + np.count_nonzero(total >= observed[0] - TOL)) / (1 + permutations))


@functools.lru_cache(maxsize=4)
def _splits(n: int) -> np.ndarray:
    """[C(2n, n), n]: every choice of n of 2n positions."""
    return np.array(list(itertools.combinations(range(2 * n), n)), dtype=np.int8)


def exact_p(a: np.ndarray, b: np.ndarray) -> float:
    """Exact permutation p of A > B on one task: every split of the 2n values into two
    groups of n; a, b [n]."""
    pool = np.concatenate([a, b])
    n, total = len(a), pool.sum()
    observed = a.mean() - b.mean()
    sums = pool[_splits(n)].sum(axis=1)
    diffs = sums / n - (total - sums) / n
    return float(np.mean(diffs >= observed - TOL))


def holm(p: dict[str, float], alpha: float = ALPHA) -> tuple[dict[str, float], dict[str, bool]]:
    """Holm's step-down: adjusted p-values and rejections at family-wise `alpha`."""
    order = sorted(p, key=lambda k: p[k])
    m, adjusted, running = len(order), {}, 0.0
    for i, key in enumerate(order):
        running = max(running, min(1.0, (m - i) * p[key]))
        adjusted[key] = running
    rejected, go_on = {}, True
    for i, key in enumerate(order):
        go_on = go_on and p[key] <= alpha / (m - i)
        rejected[key] = go_on
    return adjusted, rejected


def bootstrap_ci(a: np.ndarray, b: np.ndarray, reps: int = BOOTSTRAP,
                 seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95 % stratified bootstrap interval of T: runs resampled with replacement within each
    cell and task."""
    rng = np.random.default_rng(seed)
    n, tasks = a.shape
    total = np.zeros(reps)
    for t in range(tasks):
        for x, sign in ((a[:, t], 1.0), (b[:, t], -1.0)):
            total += sign * x[rng.integers(0, len(x), (reps, len(x)))].mean(axis=1)
    total /= tasks
    lo, hi = np.percentile(total, [2.5, 97.5])
    return float(lo), float(hi)


def rliable_cells(scores: dict[str, np.ndarray], reps: int = BOOTSTRAP) -> dict:
    """{cell: (iqm, mean, iqm_ci, mean_ci)} with numpy's global seed 0 before each call."""
    from rliable import library as rly
    from rliable import metrics

    def agg(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    out = {}
    for cell, x in scores.items():
        np.random.seed(BOOTSTRAP_SEED)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            point, ci = rly.get_interval_estimates({cell: x}, agg, reps=reps,
                                                   random_state=np.random.RandomState(0))
        out[cell] = (point[cell][0], point[cell][1], tuple(ci[cell][:, 0]),
                     tuple(ci[cell][:, 1]))
    return out


def improvement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """P(A > B) averaged over tasks, rliable's probability of improvement (the Mann-Whitney
    U over n_a n_b, ties counting a half), vectorised over leading axes: a [..., n, tasks],
    b [..., m, tasks] -> [...]."""
    gt = (a[..., :, None, :] > b[..., None, :, :]).mean(axis=(-3, -2))
    eq = (a[..., :, None, :] == b[..., None, :, :]).mean(axis=(-3, -2))
    return (gt + 0.5 * eq).mean(axis=-1)


def rliable_improvement(a: np.ndarray, b: np.ndarray, reps: int = BOOTSTRAP,
                        seed: int = BOOTSTRAP_SEED) -> tuple:
    """rliable's P(A > B) with a 95 % stratified percentile bootstrap interval (runs
    resampled within each cell and task, as rliable's StratifiedIndependentBootstrap does).
    The point estimate is rliable's own function (checked against `improvement`); the
    bootstrap is vectorised here, since rliable's loops over scipy's mannwhitneyu would take
    ~45 minutes for 50,000 resamples of the three comparisons on this machine."""
    from rliable import metrics

    point = float(metrics.probability_of_improvement(a, b))
    if not math.isclose(point, float(improvement(a, b)), abs_tol=1e-12):
        raise AssertionError("improvement() disagrees with rliable's probability_of_improvement")
    rng = np.random.default_rng(seed)
    n, tasks = a.shape
    m = b.shape[0]
    ia = rng.integers(0, n, (reps, n, tasks))
    ib = rng.integers(0, m, (reps, m, tasks))
    cols = np.arange(tasks)
    boot = improvement(a[ia, cols], b[ib, cols])
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return point, (float(lo), float(hi))


def analyse(runs: dict, n: int, permutations: int = PERMUTATIONS,
            reps: int = BOOTSTRAP) -> dict:
    """Every test, estimate and aggregate of the plan on seeds 0..n-1."""
    out = {"n": n, "tests": {}, "cells": {}, "per_task": {}}
    for endpoint in ENDPOINTS:
        p, rows = {}, {}
        for cid, a_cell, b_cell in COMPARISONS:
            a, b = matrix(runs, a_cell, endpoint, n), matrix(runs, b_cell, endpoint, n)
            p[cid] = permutation_p(a, b, permutations)
            rows[cid] = {"T": statistic(a, b), "ci": bootstrap_ci(a, b, reps), "p": p[cid],
                         "poi": rliable_improvement(a, b, reps)}
        adjusted, rejected = holm(p)
        for cid in rows:
            rows[cid]["p_holm"], rows[cid]["rejected"] = adjusted[cid], rejected[cid]
        out["tests"][endpoint] = rows
        out["cells"][endpoint] = rliable_cells(
            {c: matrix(runs, c, endpoint, n) for c in CELLS}, reps)
        per = {}
        for ti, task in enumerate(TASKS):
            for cid, a_cell, b_cell in COMPARISONS:
                a = matrix(runs, a_cell, endpoint, n)[:, ti]
                b = matrix(runs, b_cell, endpoint, n)[:, ti]
                per[(task, cid)] = (float(a.mean() - b.mean()), exact_p(a, b))
        out["per_task"][endpoint] = per
    return out


# --------------------------------------------------------------------------- the reading
def fmt_t(row: dict) -> str:
    lo, hi = row["ci"]
    return f"T = {row['T']:+.3f} [{lo:+.3f}, {hi:+.3f}], adjusted p = {row['p_holm']:.4f}"


def reading(result: dict) -> list[str]:
    """The decision rule of PLAN.md, applied to the primary endpoint of a complete study."""
    rows = result["tests"][PRIMARY]
    c1, c2, c3 = rows["C1"], rows["C2"], rows["C3"]
    lines = ["# The reading (PLAN.md's decision rule, primary endpoint: the score / 1000)", ""]
    if c1["rejected"]:
        lines.append(f"- C1: On DMC at 250k frames the paper's IRA scores above TD3 ({fmt_t(c1)}).")
    else:
        lines.append("- C1: The paper's IRA was not shown to score above TD3 on DMC at 250k "
                     f"frames ({fmt_t(c1)}).")
    if c2["rejected"]:
        lines.append(f"- C2: GAG lowers IRA's score on DMC at 250k frames ({fmt_t(c2)}).")
    else:
        text = f"- C2: Removing GAG was not shown to raise IRA's score ({fmt_t(c2)})"
        if c2["T"] < 0:
            lo, hi = c2["ci"]
            text += f"; the estimate favours GAG ([{lo:+.3f}, {hi:+.3f}])"
        lines.append(text + ".")
    if c3["rejected"]:
        lines.append("- C3: RDE and retrieval add to updating the actor every step "
                     f"({fmt_t(c3)}).")
    else:
        lines.append("- C3: RDE and retrieval were not shown to add anything beyond d = 1 "
                     f"({fmt_t(c3)}).")
    lines.append("- Scope: three DMC tasks, 250k frames, this implementation; nothing about "
                 "1M frames or the paper's Gym tasks.")
    lines.append("")
    if c2["rejected"]:
        lines.append("**The README recommends `:ira_nogag` on DMC** (rule 1), by "
                     f"T = {c2['T']:+.3f} [{c2['ci'][0]:+.3f}, {c2['ci'][1]:+.3f}].")
    else:
        lines.append("**The README recommends the paper's IRA (`:ira`)** (rule 1): removing "
                     "GAG was not shown to help on DMC at 250k frames "
                     f"(T = {c2['T']:+.3f} [{c2['ci'][0]:+.3f}, {c2['ci'][1]:+.3f}]).")
    lines.append("No default changes because of this study (rule 2).")
    return lines


# --------------------------------------------------------------------------- writing
def write_report(runs: dict, result: dict | None, n: int, out: str,
                 root: str | None = None) -> None:
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "runs.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "cell", "seed", "score", "return_250k", "failed", "wall_seconds",
                    "cpus"])
        for (task, cell, seed), r in sorted(runs.items(), key=lambda kv: (
                TASKS.index(kv[0][0]), CELLS.index(kv[0][1]), kv[0][2])):
            w.writerow([task, cell, seed, f"{r['score']:.6f}", f"{r['return_250k']:.6f}",
                        r["failed"], f"{r['wall']:.0f}", r["cpus"]])
    total = len(TASKS) * len(CELLS) * len(SEEDS)
    status = (f"{len(runs)} of {total} runs complete; seeds 0..{n - 1} complete in every cell "
              f"and task" if n else f"{len(runs)} of {total} runs complete; no seed complete in "
              "every cell and task")
    head = [f"Generated by `results/dmc-decisive/analyze.py` ({status}).", ""]
    if n < len(SEEDS):
        head.insert(1, f"**Cut short at {n} seeds: PLAN.md's decision rule is not applied.**"
                    if n else "**Nothing to analyse yet.**")
    write_compute(runs, out, head)
    if result is None:
        with open(os.path.join(out, "reading.md"), "w") as f:
            f.write("\n".join(["# The reading", "", *head]) + "\n")
        return
    write_per_task(runs, result, n, out, head)
    write_tests(result, out, head)
    write_aggregates(result, out, head)
    with open(os.path.join(out, "reading.md"), "w") as f:
        lines = reading(result) if n == len(SEEDS) else ["# The reading", ""]
        f.write("\n".join([*lines, "", *head]) + "\n")
    if root is not None:
        plot_curves(root, out)


def write_per_task(runs, result, n, out, head) -> None:
    lines = ["# Per task: every seed (returns / 1000)", "", *head]
    for endpoint in ENDPOINTS:
        lines += ["", f"## {ENDPOINT_NAMES[endpoint]}"]
        for task in TASKS:
            lines += ["", f"### {task}", "",
                      "| cell | " + " | ".join(f"s{s}" for s in range(n))
                      + " | mean +- std | median |",
                      "|---|" + "---|" * n + "---|---|"]
            for cell in CELLS:
                v = np.array([runs[(task, cell, s)][endpoint] for s in range(n)])
                flags = ["*" if runs[(task, cell, s)]["failed"] else "" for s in range(n)]
                lines.append(f"| {cell} | " + " | ".join(f"{x:.3f}{fl}" for x, fl in
                                                          zip(v, flags))
                             + f" | {v.mean():.3f} +- {v.std():.3f} | {np.median(v):.3f} |")
            lines += ["", "| comparison | difference of means | exact permutation p "
                      "(exploratory) |", "|---|---|---|"]
            for cid, a, b in COMPARISONS:
                d, p = result["per_task"][endpoint][(task, cid)]
                lines.append(f"| {cid}: {a} > {b} | {d:+.3f} | {p:.4f} |")
    lines += ["", "`*`: a run that failed twice by the method's own error (PLAN.md): 0."]
    with open(os.path.join(out, "per_task.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def write_tests(result, out, head) -> None:
    lines = ["# The comparisons (PLAN.md)", "", *head, "",
             f"T: the mean over the three tasks of the difference of cell means (returns / "
             f"1000); 95 % stratified bootstrap interval ({BOOTSTRAP:,} resamples); "
             f"Monte-Carlo stratified permutation p ({PERMUTATIONS:,} relabellings, "
             f"seed {PERMUTATION_SEED}); Holm over C1-C3 at {ALPHA} per endpoint; rliable's "
             "probability of improvement P(A > B) with its 95 % interval."]
    for endpoint in ENDPOINTS:
        label = "primary" if endpoint == PRIMARY else "secondary: decides nothing"
        lines += ["", f"## {ENDPOINT_NAMES[endpoint]} ({label})", "",
                  "| comparison | T | 95 % interval | p | Holm p | rejected | P(A > B) |",
                  "|---|---|---|---|---|---|---|"]
        for cid, a, b in COMPARISONS:
            r = result["tests"][endpoint][cid]
            poi, (plo, phi) = r["poi"]
            lines.append(f"| {cid}: {CELL_NAMES[a]} > {CELL_NAMES[b]} | {r['T']:+.3f} | "
                         f"[{r['ci'][0]:+.3f}, {r['ci'][1]:+.3f}] | {r['p']:.4f} | "
                         f"{r['p_holm']:.4f} | {'yes' if r['rejected'] else 'no'} | "
                         f"{poi:.2f} [{plo:.2f}, {phi:.2f}] |")
    with open(os.path.join(out, "tests.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def write_aggregates(result, out, head) -> None:
    lines = ["# rliable aggregates per cell (30 runs: 3 tasks x 10 seeds; returns / 1000)",
             "", *head]
    for endpoint in ENDPOINTS:
        lines += ["", f"## {ENDPOINT_NAMES[endpoint]}", "", "| cell | IQM | mean |",
                  "|---|---|---|"]
        for cell in CELLS:
            iqm, mean, ci_iqm, ci_mean = result["cells"][endpoint][cell]
            lines.append(f"| {CELL_NAMES[cell]} (`{cell}`) | {iqm:.3f} [{ci_iqm[0]:.3f}, "
                         f"{ci_iqm[1]:.3f}] | {mean:.3f} [{ci_mean[0]:.3f}, {ci_mean[1]:.3f}] |")
    with open(os.path.join(out, "aggregates.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def write_compute(runs, out, head) -> None:
    walls = [r["wall"] for r in runs.values() if math.isfinite(r["wall"])]
    lines = ["# Compute", "", *head, "",
             f"Wall time of the complete runs (one thread each): {sum(walls) / 3600:.1f} "
             f"core-hours over {len(walls)} runs.", "",
             "| cell | task | runs | hours per run (mean) | CPUs |", "|---|---|---|---|---|"]
    for cell in CELLS:
        for task in TASKS:
            rs = [r for (t, c, _), r in runs.items() if t == task and c == cell]
            w = [r["wall"] for r in rs if math.isfinite(r["wall"])]
            cpus = sorted({x for r in rs for x in r["cpus"].split("; ") if x})
            if rs:
                lines.append(f"| {cell} | {task} | {len(rs)} | "
                             f"{(np.mean(w) / 3600 if w else float('nan')):.2f} | "
                             f"{', '.join(cpus)} |")
    with open(os.path.join(out, "compute.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def plot_curves(root: str, out: str) -> None:
    """Evaluation return against frames per task and cell: mean with a 95 % bootstrap band
    of the mean over seeds, from the complete runs' evals.jsonl under root."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(BOOTSTRAP_SEED)
    for task in TASKS:
        fig, ax = plt.subplots(figsize=(6, 4))
        for cell in CELLS:
            curves = []
            for s in SEEDS:
                path = os.path.join(root, task, cell, f"seed{s}", "evals.jsonl")
                if os.path.exists(path):
                    rows = [r for r in read_jsonl(path) if r["frame"] <= FINAL_FRAME]
                    if rows and rows[-1]["frame"] == FINAL_FRAME:
                        curves.append(([r["frame"] for r in rows],
                                       [r["eval/return"] for r in rows]))
            if not curves:
                continue
            frames = curves[0][0]
            y = np.array([c[1] for c in curves if c[0] == frames])
            boot = y[rng.integers(0, len(y), (2000, len(y)))].mean(axis=1)
            lo, hi = np.percentile(boot, [2.5, 97.5], axis=0)
            ax.plot(frames, y.mean(axis=0), label=f"{CELL_NAMES[cell]} ({len(y)})")
            ax.fill_between(frames, lo, hi, alpha=0.2)
        ax.set_xlabel("simulator frames")
        ax.set_ylabel("evaluation return")
        ax.set_title(task)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"curves_{task}.png"), dpi=110)
        plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="the study's runs (<task>/<cell>/seed<k>)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                 "report"))
    a = p.parse_args(argv)
    if not os.path.isdir(a.root):
        print(f"error: {a.root} is not a directory of runs: give the study's runs root",
              file=sys.stderr)
        return 2
    runs = collect(a.root)
    n = balanced_seeds(runs)
    result = analyse(runs, n) if n >= 2 else None
    write_report(runs, result, n, a.out, a.root)
    print(f"{len(runs)} runs complete, {n} balanced seeds; report in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
