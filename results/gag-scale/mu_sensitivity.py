"""Step 3's mu grid on cheetah-run: return at 250k frames and score against GAG's strength.

    .venv/bin/python results/gag-scale/mu_sensitivity.py   (from the repository root)

Reads the cheetah-run runs manifest.csv lists (from their homes under results/runs/): IRA
without GAG (mu = 0, `ira-nogag`) and the scale-free `grad` form at mu_start 0.01, 0.03 and
0.1 (each decayed to a tenth in 10 steps over the run's updates, as the paper's 1 -> 0.1). Writes
`mu_sensitivity.md` (one row per cell: every seed, the mean and np.std over seeds,
ddof = 0 as tools/report.py) and `mu_sensitivity.png` (seeds as dots, means as a line; the
paper's GAG and TD3 with d = 1 as horizontal references). Only runs that reached 250k
frames count.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
from tools.manifest import read_manifest  # noqa: E402

TASK = "cheetah-run"
FRAMES = 250_000
GRID = [(0.0, "ira-nogag"), (0.01, "ira-grad-mu0.01"), (0.03, "ira-grad-mu0.03"),
        (0.1, "ira-grad-mu0.1")]
REFERENCES = [("ira", "the paper's GAG (mu 1 -> 0.1)"), ("td3-d1", "TD3, d = 1")]


def finished_runs(method: str) -> list[tuple[str, float, float]]:
    """(seed directory, return at FRAMES, score) of each run of `method` that reached FRAMES."""
    out = []
    dirs = {os.path.basename(e.path): e.path for e in read_manifest(
        os.path.join(HERE, "manifest.csv")) if e.method == method and e.run.split("/")[2] == TASK}
    for seed in sorted(dirs):
        path = os.path.join(dirs[seed], "summary.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            s = json.load(f)
        if s["frame"] >= FRAMES:
            out.append((seed, float(s["last_eval"]), float(s["score"])))
    return out


def cell(values: list[float]) -> str:
    if not values:
        return "-"
    v = np.asarray(values)
    spread = f" +- {v.std():.1f}" if len(v) > 1 else ""
    return f"{v.mean():.1f}{spread} ({', '.join(f'{x:.0f}' for x in v)})"


def main() -> int:
    rows, points = [], []
    for mu, method in GRID + [(None, m) for m, _ in REFERENCES]:
        runs = finished_runs(method)
        label = f"{mu:g}" if mu is not None else dict(REFERENCES)[method]
        rows.append(f"| {label} | `{method}` | {len(runs)} | {cell([r[1] for r in runs])} | "
                    f"{cell([r[2] for r in runs])} |")
        points.append((mu, method, runs))
    table = "\n".join([
        "cheetah-run, 250k frames, native fp32; return = the evaluation at 250k frames (10 "
        "episodes), score = mean of the last 10 evaluations; mean +- std (ddof = 0) over "
        "seeds, each seed in brackets. Written by `mu_sensitivity.py`.",
        "",
        "| mu (start) | cell | seeds | return at 250k frames | score |",
        "|---|---|---:|---|---|",
        *rows, ""])
    with open(os.path.join(HERE, "mu_sensitivity.md"), "w") as f:
        f.write(table)
    print(table)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=False)
    x_of = {mu: i for i, (mu, _) in enumerate(GRID)}
    for ax, col, name in ((axes[0], 1, "return at 250k frames"), (axes[1], 2, "score")):
        means = []
        for mu, method, runs in points:
            vals = [r[col] for r in runs]
            if mu is None:
                if vals:
                    ax.axhline(np.mean(vals), ls="--", lw=1,
                               color="tab:red" if method == "ira" else "tab:gray",
                               label=dict(REFERENCES)[method])
                continue
            ax.scatter([x_of[mu]] * len(vals), vals, color="tab:blue", s=14, alpha=0.7)
            means.append((x_of[mu], np.mean(vals) if vals else np.nan))
        ax.plot(*zip(*means), color="tab:blue", marker="o", label="IRA, mean over seeds")
        ax.set_xticks(range(len(GRID)), [f"{mu:g}" for mu, _ in GRID])
        ax.set_xlabel("mu at the start (scale-free `grad` GAG; 0 = no GAG)")
        ax.set_title(f"cheetah-run: {name}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "mu_sensitivity.png"), dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
