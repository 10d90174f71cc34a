r"""Tables, aggregates and plots from run directories, in the paper's forms.

  python tools/report.py runs/study --out results/study/report
  python tools/report.py --manifest results/study-250k/manifest.csv --out results/study-250k/report

Finds every run below the given roots (a directory holding config.json and evals.jsonl) and
every run a study's manifest lists (`--manifest`, tools/manifest.py), groups them by task
(domain-task) and method (below a root: the run directory's parent name, e.g. `td3`, `ira`,
`ira-k5`; from a manifest: the method its row names), keeps only `--methods` / `--tasks`
if given, and writes to --out:

- table.md / table.csv: per task, mean +- std over seeds (np.std, ddof = 0, throughout) of
  each run's score (the mean of its last 10 evaluations, the paper's protocol), and the
  100-scaled min-max normalised average across the methods shown (the paper's
  "Avg (normalized)" row);
- aggregates.md / aggregates.png: rliable's IQM, mean and median with 95% stratified
  bootstrap confidence intervals over tasks and seeds (returns / 1000, dm_control's scale).
  The normalised average and the aggregates use only the tasks that every method has runs
  on (while a study is in progress, a method missing a task would otherwise be compared on
  other tasks); the tasks left out are named. A method with more seeds on some tasks than
  on others counts its first n seeds on each (n = its fewest), and its row says so; with
  one seed per task there is no interval to give;
- curves_<task>.png: evaluation return against simulator frames, mean with a half-std band
  over seeds (as in the paper), with published results from results/anchors overlaid at
  matching frames and labelled as other implementations;
- at_frames.md: per task, the evaluation return at fixed simulator frames (--at), mean +-
  std over the seeds that reached them;
- seeds.md: every run's score and return at those frames (two decimals, with its path): the
  per-seed values behind table.md and at_frames.md;
- anchors_at_frames.md: the published results at those frames (interpolated between
  published frames where needed, and marked so);
- runtime.md: wall time per 1M simulator frames per task, method and update backend
  (agent.backend), from the runs themselves;
- diagnostics.md / diagnostics_<task>.png: for methods with retrieval, the per-update
  metrics over training (neighbours' target-Q spread, how often a_opt is the nearest one,
  distances, GAG/RDE/TD loss terms, mu), from each run's metrics.jsonl;
- overestimation.png / .md: predicted Q (min over critics, on the recorded evaluation
  episode) and its discounted Monte-Carlo return over training, per method, over the
  episode's steps whose MC return is nearly complete (`value_columns`), and the mean
  relative gap late in training (`--overestimation td3-d1,ira` restricts both to the
  paper's TD3 (d=1) vs IRA (d=1)).
`--frames` cuts every run at a frame budget, so runs of different lengths compare fairly;
`--min_frames` leaves out runs still in progress (runs.md lists what was used and left out).
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import os
import sys
import warnings

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from ira import metric_keys as mk  # noqa: E402
from ira.runinfo import read_jsonl  # noqa: E402
from tools import gym_table  # noqa: E402

ANCHORS = [os.path.join(ROOT, "results", "anchors", name)
           for name in ("dmc_published.csv", "td3_informal.csv", "ppo_published.csv")]


@dataclasses.dataclass
class Run:
    path: str
    task: str
    method: str
    seed: int
    frames: np.ndarray  # [n_evals]
    returns: np.ndarray  # [n_evals]
    q_mean: np.ndarray  # [n_evals] predicted Q, nan where not recorded (see value_columns)
    mc_return: np.ndarray  # [n_evals] its discounted MC return
    wall: np.ndarray  # [n_evals] seconds since the run started
    last_evals: int
    backend: str = "torch"  # agent.backend (runs from before the field: torch)

    def score(self) -> float:
        return float(np.mean(self.returns[-self.last_evals:]))


def value_columns(dirpath: str, rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Predicted Q and MC return per evaluation, over the steps of the recorded episode whose
    MC return is nearly complete (ira.evaluation.value_gap): from evals.jsonl's eval/head_*
    keys, else from a values.jsonl written by `tools/replay_mcap.py values RUN --jsonl`
    (runs from before those keys existed), else nan. Whole-episode means are not used: their
    MC returns are cut short near the time limit."""
    if any(mk.EVAL_HEAD_Q in r for r in rows):
        return (np.array([float(r.get(mk.EVAL_HEAD_Q, np.nan)) for r in rows]),
                np.array([float(r.get(mk.EVAL_HEAD_MC_RETURN, np.nan)) for r in rows]))
    path = os.path.join(dirpath, "values.jsonl")
    by_step = {v["step"]: v for v in read_jsonl(path) if v.get("index", 0) == 0} \
        if os.path.exists(path) else {}
    return (np.array([float(by_step.get(r["step"], {}).get("head_q", np.nan)) for r in rows]),
            np.array([float(by_step.get(r["step"], {}).get("head_mc_return", np.nan))
                      for r in rows]))


def find_runs(roots: list[str], max_frames: int | None = None,
              min_frames: int | None = None, skipped: list | None = None,
              methods: list[str] | None = None, tasks: list[str] | None = None,
              manifest: str | None = None) -> list[Run]:
    """Runs below `roots` (each run's method: its directory's parent's name), or those a
    `manifest` lists (tools/manifest.py; the method its row names), cut at `max_frames`; only
    `methods` / `tasks` if given; runs that have not reached `min_frames` are left out (and
    appended to `skipped` as (path, frames reached))."""
    specs: list[tuple[str, str | None]] = []
    if manifest is not None:
        from tools.manifest import read_manifest
        specs += [(e.path, e.method) for e in read_manifest(manifest)]
    for root in roots:
        if not os.path.isdir(root):
            raise SystemExit(f"error: {root} is not a directory: pass run directories or their "
                             "parents")
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if not d.startswith("previous-")]
            if "config.json" in filenames and "evals.jsonl" in filenames:
                specs.append((dirpath, None))
    runs = []
    for dirpath, method in specs:
        with open(os.path.join(dirpath, "config.json")) as f:
            config = json.load(f)
        method = method or os.path.basename(os.path.dirname(dirpath)) or config["algorithm"]
        task = f"{config['env']['domain']}-{config['env']['task']}"
        if (methods is not None and method not in methods) or (
                tasks is not None and task not in tasks):
            continue
        rows = read_jsonl(os.path.join(dirpath, "evals.jsonl"))
        if max_frames is not None:
            rows = [r for r in rows if r["frame"] <= max_frames]
        if not rows:
            continue
        if min_frames is not None and rows[-1]["frame"] < min_frames:
            if skipped is not None:
                skipped.append((dirpath, rows[-1]["frame"]))
            continue
        meta_path = os.path.join(dirpath, "meta.json")
        seed = json.load(open(meta_path))["seed"] if os.path.exists(meta_path) else 0

        def col(key, rows=rows):
            return np.array([float(r.get(key, np.nan)) for r in rows])

        q, mc = value_columns(dirpath, rows)
        runs.append(Run(
            path=dirpath, task=task, method=method,
            seed=seed, frames=col("frame"), returns=col(mk.EVAL_RETURN), q_mean=q,
            mc_return=mc, wall=col("wall"), last_evals=config.get("score_last_evals", 10),
            backend=config.get("agent", {}).get("backend", "torch")))
    if not runs:
        where = ", ".join(([manifest] if manifest else []) + list(roots))
        raise SystemExit(f"error: no runs (config.json + evals.jsonl) under {where}"
                         + (" with those --methods / --tasks" if methods or tasks else ""))
    return runs


def group(runs: list[Run]) -> dict[str, dict[str, list[Run]]]:
    out: dict[str, dict[str, list[Run]]] = collections.defaultdict(
        lambda: collections.defaultdict(list))
    for r in runs:
        out[r.task][r.method].append(r)
    return out


# ---------------------------------------------------------------- the paper's table
def score_span(runs: list[Run]) -> str:
    """How much of the runs the score covers, in words: the paper's last 10 of 200
    evaluations are the last 5 % of a 1M-step run; 10 of 25 are the last 40 % of 250k frames."""
    spans = []
    for r in runs:
        n = min(r.last_evals, len(r.frames))
        if len(r.frames) > n:
            spans.append((r.frames[-1] - r.frames[-n - 1]) / r.frames[-1])
        elif len(r.frames):
            spans.append(1.0)
    if not spans:
        return "no evaluations"
    lo, hi = min(spans), max(spans)
    pct = f"{lo:.0%}" if abs(hi - lo) < 0.005 else f"{lo:.0%}-{hi:.0%}"
    return f"here the last {pct} of each run's frames (the paper's: the last 5 % of 1M steps)"


def aggregate_scope(groups) -> tuple[list[str], list[str]]:
    """(tasks, methods) that an aggregate over methods may use: every method compared on the
    same tasks. Either every method over the tasks they all have, or the methods run on
    every task over all tasks (so that, say, an ablation run on one task leaves out itself,
    not the other tasks): the second when at least two methods have every task and it
    keeps at least as many (task, method) cells."""
    methods = sorted({m for t in groups.values() for m in t})
    tasks = sorted(groups)
    full = [m for m in methods if all(m in groups[t] for t in tasks)]
    common = [t for t in tasks if set(methods) <= set(groups[t])]
    if len(full) >= 2 and len(full) * len(tasks) >= len(methods) * len(common):
        return tasks, full
    return common, methods


def scope_note(groups, tasks: list[str], methods: list[str]) -> str:
    """What an aggregate left out, in words ('' when nothing)."""
    left_m = sorted({m for t in groups.values() for m in t} - set(methods))
    left_t = [t for t in sorted(groups) if t not in tasks]
    parts = []
    if left_m:
        parts.append(f"methods left out (not run on every task): {', '.join(left_m)}")
    if left_t:
        parts.append(f"tasks left out (not every method has runs): {', '.join(left_t)}")
    return "; ".join(parts)


def score_table(groups) -> tuple[list[str], list[list[str]], dict[str, float]]:
    """The paper's table; its last row is the min-max normalised average over the methods
    and tasks of `aggregate_scope` (what it leaves out is said in the row's label)."""
    methods = sorted({m for t in groups.values() for m in t})
    complete, scope = aggregate_scope(groups)
    rows, normalised = [], collections.defaultdict(list)
    for task in sorted(groups):
        means = {m: np.mean([r.score() for r in groups[task][m]]) for m in groups[task]}
        inside = [means[m] for m in scope if m in means]
        lo, hi = (min(inside), max(inside)) if inside else (0.0, 0.0)
        top = max(means.values())  # the best of every method run here, in scope or not
        row = [task]
        for m in methods:
            if m not in groups[task]:
                row.append("-")
                continue
            scores = [r.score() for r in groups[task][m]]
            best = " **" if means[m] == top and len(means) > 1 else ""
            row.append(f"{np.mean(scores):.1f} +- {np.std(scores):.1f} (n={len(scores)})"
                       f"{best}")
            if task in complete and m in scope:
                normalised[m].append(100.0 * (means[m] - lo) / (hi - lo) if hi > lo else 100.0)
        rows.append(row)
    avg = {m: float(np.mean(v)) for m, v in normalised.items()}
    note = scope_note(groups, complete, scope)
    label = f"Avg (normalized; {note})" if note else "Avg (normalized)"
    rows.append([label] + [f"{avg[m]:.1f}" if m in avg else "-" for m in methods])
    return ["task", *methods], rows, avg


def at_frames_table(groups, frames: list[int]) -> tuple[list[str], list[list[str]]]:
    """Mean +- std over seeds of the evaluation return at exactly these simulator frames
    (runs without an evaluation there are left out; n says how many seeds count)."""
    methods = sorted({m for t in groups.values() for m in t})
    header = ["task", "frames", *methods]
    rows = []
    for task in sorted(groups):
        for f in frames:
            row = [task, f"{f:,}"]
            for m in methods:
                vals = [float(r.returns[r.frames == f][0]) for r in groups[task].get(m, [])
                        if np.any(r.frames == f)]
                row.append(f"{np.mean(vals):.1f} +- {np.std(vals):.1f} (n={len(vals)})"
                           if vals else "-")
            if any(c != "-" for c in row[2:]):
                rows.append(row)
    return header, rows


def seeds_table(groups, frames: list[int]) -> tuple[list[str], list[list[str]]]:
    """Every run's own values, the inputs of table.md and at_frames.md: its score and its
    evaluation return at exactly these frames ("-" where it has none), two decimals, so that
    a seed's value quoted elsewhere can be read off (and rounded once) here."""
    header = ["task", "method", "seed", "score", *[f"{f:,}" for f in frames], "run"]
    rows = []
    for task in sorted(groups):
        for m in sorted(groups[task]):
            for r in sorted(groups[task][m], key=lambda r: (r.seed, r.path)):
                at = [f"{float(r.returns[r.frames == f][0]):.2f}" if np.any(r.frames == f)
                      else "-" for f in frames]
                rows.append([task, m, str(r.seed), f"{r.score():.2f}", *at,
                             f"`{os.path.relpath(r.path)}`"])
    return header, rows


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def nanmean(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """np.nanmean without its warning where everything is NaN (a metric a method never
    logged): NaN there."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        return np.nanmean(x, axis=axis)


# ---------------------------------------------------------------- rliable
def aggregates(groups, reps: int = 2000, seed: int = 0
               ) -> tuple[dict, dict, list[str], dict[str, int]]:
    """IQM / mean / median of score / 1000 over (seeds x tasks), with 95 % stratified
    bootstrap CIs (resampled with a RandomState seeded by `seed`, so a report is
    reproducible), over `aggregate_scope`'s tasks and methods. rliable needs the same number
    of runs on every task of a method, so each method uses its first n seeds (by seed) on
    every task, n = its smallest seed count there. Returns (point, ci, tasks used, n per
    method)."""
    from rliable import library as rly
    from rliable import metrics

    tasks, methods = aggregate_scope(groups)
    if not tasks:
        return {}, {}, [], {}
    n = {m: min(len(groups[t][m]) for t in tasks) for m in methods}
    scores = {m: np.array([[r.score() / 1000.0
                            for r in sorted(groups[t][m], key=lambda r: r.seed)[:n[m]]]
                           for t in tasks]).T for m in methods}

    def agg(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x),
                         metrics.aggregate_median(x)])

    point, ci = {}, {}
    saved = np.random.get_state()
    for m in methods:  # seeded per method: a CI does not depend on which others are shown
        # rliable's StratifiedBootstrap draws its indices from the global np.random (not from
        # the random_state it is given), so seed both; arch deprecates the RandomState.
        np.random.seed(seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            p, c = rly.get_interval_estimates({m: scores[m]}, agg, reps=reps,
                                              random_state=np.random.RandomState(seed))
        point[m], ci[m] = p[m], c[m]
    np.random.set_state(saved)
    return point, ci, tasks, n


def plot_aggregates(point, ci, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["IQM", "Mean", "Median"]
    methods = sorted(point)
    fig, axes = plt.subplots(1, 3, figsize=(10, 0.6 * len(methods) + 1.2), sharey=True)
    for j, ax in enumerate(axes):
        for i, m in enumerate(methods):
            lo, hi = ci[m][0, j], ci[m][1, j]
            ax.barh(i, hi - lo, left=lo, height=0.6, alpha=0.6)
            ax.plot([point[m][j]] * 2, [i - 0.3, i + 0.3], color="k")
        ax.set_title(names[j])
        ax.set_xlabel("return / 1000")
        ax.set_yticks(range(len(methods)), methods)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------- curves
def load_anchors(task: str) -> dict[str, list[tuple[float, float]]]:
    out = collections.defaultdict(list)
    for path in ANCHORS:
        if not os.path.exists(path):
            continue
        with open(path) as f:
            for row in csv.DictReader(f):
                if row["task"] == task:
                    out[row["alg"]].append((float(row["env_steps"]), float(row["mean"])))
    return out


def anchors_at_table(groups, frames: list[int]) -> tuple[list[str], list[list[str]]]:
    """Published results at these frames: the value itself where one was published there,
    else linearly interpolated between the nearest published frames around it (marked "~");
    "-" outside the published range."""
    header = ["task", "published (other implementations)", *[f"{f:,}" for f in frames]]
    rows = []
    for task in sorted(groups):
        for alg, pts in sorted(load_anchors(task).items()):
            xs, ys = zip(*sorted(pts))
            row = [task, alg]
            for f in frames:
                if f in xs:
                    row.append(f"{ys[xs.index(f)]:.0f}")
                elif xs[0] < f < xs[-1]:
                    row.append(f"~{np.interp(f, xs, ys):.0f}")
                else:
                    row.append("-")
            rows.append(row)
    return header, rows


def mean_curve(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over seeds on the frames every run has: ([T], [T], [T])."""
    n = min(len(r.frames) for r in runs)
    frames = runs[0].frames[:n]
    vals = np.stack([r.returns[:n] for r in runs])
    return frames, vals.mean(0), vals.std(0)


def plot_curves(groups, out: str, anchors: bool = True) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for task in sorted(groups):
        fig, ax = plt.subplots(figsize=(9, 4))
        max_frame = 0.0
        for i, m in enumerate(sorted(groups[task])):
            frames, mean, std = mean_curve(groups[task][m])
            max_frame = max(max_frame, frames[-1])
            ax.plot(frames, mean, color=f"C{i}", label=f"{m} (n={len(groups[task][m])})")
            ax.fill_between(frames, mean - std / 2, mean + std / 2, color=f"C{i}", alpha=0.25)
        if anchors:  # greys with one marker each, so they never look like one of ours
            published = sorted(load_anchors(task).items())
            for i, (alg, pts) in enumerate(published):
                pts = [(x, y) for x, y in pts if x <= max_frame * 1.05]
                if pts:
                    xs, ys = zip(*sorted(pts))
                    ax.scatter(xs, ys, marker="xv^<>sDP*hp+"[i % 12], s=28,
                               color=str(0.15 + 0.45 * i / max(len(published) - 1, 1)),
                               label=f"{alg} (other impl.)")
        ax.set_xlabel("simulator frames")
        ax.set_ylabel("evaluation return")
        ax.set_title(f"{task}: mean over seeds, band = half a std")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # off the data
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = os.path.join(out, f"curves_{task}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_overestimation(groups, out: str, methods: list[str] | None = None
                        ) -> list[list[str]]:
    """overestimation.png: predicted Q vs discounted MC return over training per task, for
    `methods` (all if None; the paper compares TD3 with d = 1 and IRA, e.g. ["td3-d1",
    "ira"]), mean over the seeds that recorded them (`value_columns`). Returns the rows of
    overestimation.md: per task and method, the mean relative gap (Q - MC) / MC over the
    evaluations of the second half of training."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    panels = {}
    for task in sorted(groups):
        for m in sorted(groups[task]):
            if methods is not None and m not in methods:
                continue
            rs = []
            for r in groups[task][m]:
                if np.isfinite(r.q_mean).any():
                    rs.append(r)
                else:
                    print(f"overestimation: {r.path} has no Q/MC values (run `tools/replay_mcap"
                          f".py values RUN --jsonl RUN/values.jsonl` on its recordings)",
                          file=sys.stderr)
            if not rs:
                continue
            n = min(len(r.frames) for r in rs)
            q = np.stack([r.q_mean[:n] for r in rs])
            g = np.stack([r.mc_return[:n] for r in rs])
            panels.setdefault(task, []).append((m, rs[0].frames[:n], q, g))
            late = slice(n // 2, n)
            rel = (q[:, late] - g[:, late]) / np.abs(g[:, late])
            rows.append([task, m, f"{np.nanmean(rel) * 100:+.1f} %", str(len(rs)),
                         f"{int(rs[0].frames[n // 2]):,}-{int(rs[0].frames[n - 1]):,}"])
    if not panels:
        return rows
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for ax, (task, lines) in zip(axes[0], panels.items()):
        for i, (m, frames, q, g) in enumerate(lines):
            ax.plot(frames, np.nanmean(q, 0), color=f"C{i}",
                    label=f"{m}: predicted Q (n={len(q)})")
            ax.plot(frames, np.nanmean(g, 0), color=f"C{i}", ls="--", label=f"{m}: MC return")
        ax.set_title(f"{task}: predicted Q vs MC return\n(recorded eval episode, steps with a "
                     "nearly complete MC return)", fontsize=9)
        ax.set_xlabel("simulator frames")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "overestimation.png"), dpi=120)
    plt.close(fig)
    return rows


DIAGNOSTICS = [  # (title, [(metric key, label)]) per panel of diagnostics_<task>.png
    ("neighbours' target-Q spread (max - min over k) vs Q (log scale)",
     [(mk.IRA_NEIGHBOUR_Q_SPREAD, "spread"), (mk.TRAIN_Q1, "Q1 (train batch)")]),
    ("a_opt is the nearest neighbour (share of states)", [(mk.IRA_OPT_IS_NEAREST, "share")]),
    ("L-inf distances", [(mk.IRA_DISTANCE_MEAN, "mean over k"), (mk.IRA_DISTANCE_KTH, "k-th"),
                         (mk.IRA_PI_MINUS_OPT, "|pi(s) - a_opt| (mean abs)")]),
    ("loss terms", [(mk.TRAIN_GAG_LOSS, "GAG"), (mk.TRAIN_RDE_LOSS, "RDE"),
                    (mk.TRAIN_TD_LOSS, "TD")]),
    ("mu", [(mk.TRAIN_MU, "mu")]),
    ("GAG's pull / the policy gradient's (median over states, log scale)",
     [(mk.IRA_GAG_GRAD_RATIO, "||dGAG/da|| / ||dQ/da||")]),
    ("GAG vs Q ascent, and what a_opt gains",
     [(mk.IRA_GAG_COSINE, "cosine"), (mk.IRA_OPT_GAIN, "Q'(s, a_opt) - Q'(s, pi(s))")]),
]


def read_metrics(run: Run) -> dict[str, np.ndarray]:
    """A run's metrics.jsonl as columns over the rows that have train/* values."""
    path = os.path.join(run.path, "metrics.jsonl")
    rows = [r for r in read_jsonl(path) if mk.TRAIN_TD_LOSS in r] if os.path.exists(path) else []
    keys = {k for r in rows for k in r}
    return {k: np.array([float(r.get(k, np.nan)) for r in rows]) for k in keys}


def ira_diagnostics(groups, out: str) -> list[list[str]]:
    """diagnostics_<task>.png for the methods that log retrieval metrics (ira/*): the
    neighbours' Q spread, how often a_opt is the nearest one, distances, loss terms and mu
    over training, mean over seeds. Returns the rows of diagnostics.md (each metric's mean
    over the last 10 % of the logged updates, mean over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for task in sorted(groups):
        per_method = {}
        for m in sorted(groups[task]):
            cols = [c for c in map(read_metrics, groups[task][m]) if mk.IRA_OPT_IS_NEAREST in c]
            if cols:
                n = min(len(c["frame"]) for c in cols)
                per_method[m] = (cols[0]["frame"][:n], {
                    key: nanmean(np.stack([c.get(key, np.full(n, np.nan))[:n]
                                           for c in cols]), 0)
                    for _, panel in DIAGNOSTICS for key, _ in panel}, len(cols))
        if not per_method:
            continue
        # A grid (4 panels a row) with one legend of the methods (colours) in the last
        # cell; each panel's own legend only says what its line styles are.
        cols = 4
        nrows = -(-(len(DIAGNOSTICS) + 1) // cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 3.4 * nrows), squeeze=False)
        axes = axes.ravel()
        for ax, (title, panel) in zip(axes, DIAGNOSTICS):
            for i, (frames, values, _) in enumerate(per_method.values()):
                for j, (key, _) in enumerate(panel):
                    ax.plot(frames, values[key], color=f"C{i}", ls=("-", "--", ":")[j], lw=1)
            ax.set_title(title, fontsize=8)
            if "log scale" in title:
                ax.set_yscale("log")
            ax.set_xlabel("simulator frames", fontsize=8)
            ax.tick_params(labelsize=7)
            if len(panel) > 1:
                ax.legend(handles=[plt.Line2D([], [], color="0.3", ls=("-", "--", ":")[j],
                                              label=label)
                                   for j, (_, label) in enumerate(panel)], fontsize=7)
            ax.grid(alpha=0.3)
        key_ax = axes[len(DIAGNOSTICS)]
        key_ax.axis("off")
        key_ax.legend(handles=[plt.Line2D([], [], color=f"C{i}", label=f"{m} (n={seeds})")
                               for i, (m, (_, _, seeds)) in enumerate(per_method.items())],
                      loc="center", fontsize=8, title="method (seeds)", title_fontsize=8)
        for ax in axes[len(DIAGNOSTICS) + 1:]:
            ax.axis("off")
        fig.suptitle(f"{task}: retrieval diagnostics, mean over seeds", fontsize=9)
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"diagnostics_{task}.png"), dpi=110)
        plt.close(fig)
        for m, (frames, values, seeds) in per_method.items():
            tail = slice(int(len(frames) * 0.9), len(frames))
            rows.append([task, m, str(seeds)] + [
                f"{nanmean(values[key][tail]):.3g}" for _, panel in DIAGNOSTICS
                for key, _ in panel])
    return rows


def runtime_table(groups) -> tuple[list[str], list[list[str]]]:
    """Wall hours per 1M simulator frames, per task, method and update backend (never
    averaged across them: the backends differ in speed, and so do the tasks)."""
    per = collections.defaultdict(list)
    for task in groups:
        for m, rs in groups[task].items():
            for r in rs:
                if r.frames[-1] > 0 and np.isfinite(r.wall[-1]):
                    per[(task, m, r.backend)].append(r.wall[-1] / r.frames[-1] * 1e6 / 3600.0)
    rows = [[t, m, b, f"{np.mean(v):.2f} +- {np.std(v):.2f}", str(len(v))]
            for (t, m, b), v in sorted(per.items())]
    return ["task", "method", "backend", "hours per 1M simulator frames", "runs"], rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("roots", nargs="*", help="run directories or their parents (each run's "
                   "method: its directory's parent's name)")
    p.add_argument("--manifest", default=None,
                   help="a study's manifest.csv (tools/manifest.py): its runs, each under the "
                   "method its row names (beside any roots)")
    p.add_argument("--methods", default="",
                   help="comma list: only these methods (e.g. ira,td3)")
    p.add_argument("--tasks", default="",
                   help="comma list: only these tasks (e.g. cheetah-run)")
    p.add_argument("--out", required=True, help="folder for the tables and plots")
    p.add_argument("--frames", type=int, default=None,
                   help="ignore evaluations after this many simulator frames")
    p.add_argument("--min_frames", type=int, default=None,
                   help="leave out runs that have not reached this many frames (in progress)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="seeds the bootstrap (reproducible CIs)")
    p.add_argument("--at", default="100000,250000,500000,1000000",
                   help="simulator frames for at_frames.md (evaluation return at each)")
    p.add_argument("--no_anchors", action="store_true")
    p.add_argument("--overestimation", default="",
                   help="comma list of the methods in overestimation.png (default: all), "
                   "e.g. td3-d1,ira for the paper's TD3 (d=1) vs IRA (d=1)")
    a = p.parse_args()
    if not a.roots and not a.manifest:
        p.error("give run directories (or their parents) or --manifest")
    skipped: list[tuple[str, int]] = []
    runs = find_runs(a.roots, a.frames, a.min_frames, skipped,
                     methods=a.methods.split(",") if a.methods else None,
                     tasks=a.tasks.split(",") if a.tasks else None, manifest=a.manifest)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "runs.md"), "w") as f:
        f.write("Runs in this report" + (f" (from `{os.path.relpath(a.manifest)}`, each as "
                                         "its method there)" if a.manifest else "")
                + ":\n\n" + "".join(
                    f"- `{os.path.relpath(r.path)}`"
                    + (f" as `{r.method}`" if a.manifest else "")
                    + f": {int(r.frames[-1]):,} frames, {len(r.frames)} evaluations\n"
                    for r in sorted(runs, key=lambda r: (r.path, r.method))))
        if skipped:
            f.write(f"\nLeft out (below --min_frames={a.min_frames:,}):\n\n" + "".join(
                f"- `{os.path.relpath(p)}`: {int(fr):,} frames so far\n" for p, fr in skipped))
    for p_, fr in skipped:
        print(f"left out {p_}: {int(fr):,} frames < --min_frames", file=sys.stderr)
    groups = group(runs)
    at = [int(float(x)) for x in a.at.split(",") if x]

    ah, ar = at_frames_table(groups, at)
    at_text = markdown(ah, ar)
    at_intro = ("Evaluation return (mean of 10 episodes) at these simulator frames; mean +- "
                "std over seeds (np.std, ddof = 0: with 3 seeds the sample std is 1.22x it)."
                "\n\n")
    with open(os.path.join(a.out, "at_frames.md"), "w") as f:
        f.write(at_intro + at_text)
    print(at_text)

    gym = gym_table.table(groups)
    if gym is not None:
        with open(os.path.join(a.out, "paper_table.md"), "w") as f:
            f.write(gym)
        print(gym)
    sh, sr = seeds_table(groups, at)
    with open(os.path.join(a.out, "seeds.md"), "w") as f:
        f.write("Every run's score (mean of its last 10 evaluations) and evaluation return at "
                "these simulator frames, two decimals: the values table.md and at_frames.md "
                "average over seeds.\n\n" + markdown(sh, sr))

    header, rows, _ = score_table(groups)
    table = markdown(header, rows)
    score_intro = ("Score: mean of each run's last 10 evaluations (the paper's protocol); "
                   f"{score_span(runs)}; mean +- std over seeds (np.std, ddof = 0); "
                   "** marks the best mean per task.\n\n")
    with open(os.path.join(a.out, "table.md"), "w") as f:
        f.write(score_intro + table)
    with open(os.path.join(a.out, "table.csv"), "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    print(table)
    with open(os.path.join(a.out, "README.md"), "w") as f:  # what to read first
        f.write("# Report\n\n## Return at fixed frames\n\n" + at_intro + at_text +
                "\n## Score (the paper's table form)\n\n" + score_intro + table +
                "\nAlso here: aggregates.md (rliable), curves_<task>.png, runtime.md, "
                "overestimation.md, diagnostics.md, runs.md (which runs).\n")
    if not a.no_anchors:
        nh, nr = anchors_at_table(groups, at)
        with open(os.path.join(a.out, "anchors_at_frames.md"), "w") as f:
            f.write("Published results of other implementations at the same frames (~: linear "
                    "interpolation between the nearest published frames; a rough guide "
                    "only).\n\n" + markdown(nh, nr))

    point, ci, used, n = aggregates(groups, a.reps, a.seed)
    note = scope_note(groups, used, sorted(point))
    if point:
        lines = ["| method | IQM | mean | median |", "|---|---|---|---|"]
        for m in sorted(point):
            # one seed per task: every bootstrap resample is the same runs, so no interval
            cells = [f"{point[m][j]:.3f} " + (f"[{ci[m][0, j]:.3f}, {ci[m][1, j]:.3f}]"
                                              if n[m] > 1 else "[no interval: 1 seed]")
                     for j in range(3)]
            most = max(len(groups[t][m]) for t in used)
            name = m if most == n[m] else f"{m} (its first {n[m]} of up to {most} seeds)"
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        text = ("rliable aggregates of score / 1000 over tasks x seeds, 95% stratified "
                f"bootstrap CIs ({a.reps} resamples, seed {a.seed}); tasks: {', '.join(used)}; "
                "seeds per task: " + ", ".join(f"{m} {k}" for m, k in sorted(n.items()))
                + (f"; {note}" if note else "")
                + ".\n\n" + "\n".join(lines) + "\n")
        with open(os.path.join(a.out, "aggregates.md"), "w") as f:
            f.write(text)
        plot_aggregates(point, ci, os.path.join(a.out, "aggregates.png"))
        print(text)
    else:
        print("no aggregates: no task has runs of every method", file=sys.stderr)
    plot_curves(groups, a.out, anchors=not a.no_anchors)
    over = a.overestimation.split(",") if a.overestimation else None
    known = {m for t in groups.values() for m in t}
    if over and not set(over) <= known:
        raise SystemExit(f"error: --overestimation names {', '.join(sorted(set(over) - known))}"
                         f", which no run has: choose from {', '.join(sorted(known))}")
    orows = plot_overestimation(groups, a.out, over)
    if orows:
        text = ("Predicted Q (min over critics) vs discounted MC return on the recorded "
                "evaluation episode, over its steps with a nearly complete MC return (tail "
                "weight gamma^(T-t) <= 0.05); mean of (Q - MC) / MC over the evaluations in "
                "the second half of each run (negative: underestimation).\n\n"
                + markdown(["task", "method", "(Q - MC) / MC", "runs", "frames"], orows))
        with open(os.path.join(a.out, "overestimation.md"), "w") as f:
            f.write(text)
        print(text)
    drows = ira_diagnostics(groups, a.out)
    if drows:
        keys = [key for _, panel in DIAGNOSTICS for key, _ in panel]
        with open(os.path.join(a.out, "diagnostics.md"), "w") as f:
            f.write("Retrieval diagnostics (per-update metrics, `metrics.jsonl`): each "
                    "metric's mean over the last 10 % of the logged updates, mean over seeds; "
                    "curves in diagnostics_<task>.png.\n\n"
                    + markdown(["task", "method", "seeds", *keys], drows))
    rh, rr = runtime_table(groups)
    rt = markdown(rh, rr)
    with open(os.path.join(a.out, "runtime.md"), "w") as f:
        f.write("Wall time of the runs as they ran (see the study's notes for how many ran "
                "at once).\n\n" + rt)
    print(rt)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
