"""The paper's Table for Gymnasium runs: our score beside the paper's row and published TD3.

`tools/report.py` writes `paper_table.md` with it when its runs include Gymnasium tasks
(run directories named `<Name>-v5`, e.g. HalfCheetah-v5). Per task and method: our score
(mean of each run's last 10 evaluations; mean +- std over seeds, np.std ddof 0) and our best
evaluation (the maximum over a run's evaluations, the metric of Fujimoto et al.'s Table 1),
next to the published numbers in `results/anchors/gym_published.csv` (the paper's Table:
last 10 evaluations, 10 seeds, v3 tasks; Fujimoto et al. 2018: max average return, 10
seeds, v1 tasks). Published numbers are other implementations on older task versions: a
guide, not a like-for-like comparison.
"""

from __future__ import annotations

import csv
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ANCHORS = os.path.join(ROOT, "results", "anchors", "gym_published.csv")
PAPER_NAMES = {"ira": "IRA", "td3": "TD3", "ddpg": "DDPG", "peer": "PEER", "alh": "ALH",
               "ppo": "PPO", "mbpo": "MBPO"}


def published(path: str = ANCHORS) -> dict[tuple[str, str, str], tuple[float, float, int]]:
    """{(task, alg, source): (mean, std, seeds)} from gym_published.csv."""
    with open(path) as f:
        return {(r["task"], r["alg"], r["source"]): (float(r["mean"]), float(r["std"]),
                                                     int(r["n_seeds"]))
                for r in csv.DictReader(f)}


def gym_name(task: str) -> str | None:
    """'HalfCheetah-v5' -> 'HalfCheetah'; None for a dm_control task ('cheetah-run')."""
    name, _, version = task.rpartition("-")
    return name if name[:1].isupper() and version[:1] == "v" else None


def method_base(method: str) -> str:
    """A run directory's method name without its variant suffix ('ira-k5' -> 'ira')."""
    return method.split("-")[0]


def table(groups, path: str = ANCHORS) -> str | None:
    """Markdown of the paper's table form for the Gymnasium tasks in `groups`
    ({task: {method: [Run]}}, tools/report.py's), or None when there are none."""
    anchors = published(path)
    lines = []
    for task in sorted(groups):
        name = gym_name(task)
        if name is None:
            continue
        for method in sorted(groups[task]):
            runs = groups[task][method]
            scores = [r.score() for r in runs]
            best = [float(np.max(r.returns)) for r in runs]
            frames = min(int(r.frames[-1]) for r in runs)
            paper_alg = PAPER_NAMES.get(method_base(method))
            paper = next((v for (t, a, s), v in anchors.items()
                          if t == name and a == paper_alg and s.startswith("Gao")), None)
            fuji = next((v for (t, a, s), v in anchors.items()
                         if t == name and a == paper_alg and s.startswith("Fujimoto")), None)
            lines.append(
                f"| {task} | {method} | {np.mean(scores):.0f} +- {np.std(scores):.0f} "
                f"(n={len(scores)}, {frames:,} steps) | {np.mean(best):.0f} +- "
                f"{np.std(best):.0f} | "
                + (f"{paper[0]:.0f} +- {paper[1]:.0f}" if paper else "-") + " | "
                + (f"{fuji[0]:.0f} +- {fuji[1]:.0f}" if fuji else "-") + " |")
    if not lines:
        return None
    return ("The paper's Table form (Gymnasium tasks). Ours: the score (mean of each run's "
            "last 10 evaluations) and the best evaluation, mean +- std over seeds (np.std, "
            "ddof 0). The paper (Gao et al., its Table: last 10 evaluations, 10 seeds, Gym "
            "MuJoCo v3) and Fujimoto et al. 2018 (TD3's Table 1: max average return, 10 "
            "seeds, v1) from `results/anchors/gym_published.csv`: other implementations on "
            "older task versions.\n\n"
            "| task | method | ours: score | ours: best evaluation | the paper's (last 10) "
            "| Fujimoto et al. 2018 (max average) |\n|---|---|---|---|---|---|\n"
            + "\n".join(lines) + "\n")
