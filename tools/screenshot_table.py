"""The rows of docs/recordings/tasks/README.md's table from tools/screenshot_tasks.sh's outputs.

  python tools/screenshot_table.py OUT [OUT ...]

Reads OUT/summary.tsv (task, commit, Evaluation share, verdict, run s, shot s) and each
OUT/TASK/shot.log (the seconds per tab); a task in several OUTs takes its last line.
"""

from __future__ import annotations

import os
import re
import sys

ORDER = ("cheetah walker hopper quadruped humanoid reacher cartpole_two_poles "
         "cartpole_balance gym-halfcheetah gym-hopper").split()


def rows(outs: list[str]) -> dict[str, tuple]:
    got = {}
    for out in outs:
        summary = os.path.join(out, "summary.tsv")
        if not os.path.exists(summary):
            continue
        with open(summary) as f:
            for line in f:
                task, commit, share, verdict, run_s, _ = line.rstrip("\n").split("\t")
                with open(os.path.join(out, task, "shot.log")) as g:
                    tabs = dict(re.findall(r": (Training|Evaluation): .*?; (\d+) s", g.read()))
                got[task] = (commit, share, verdict, run_s, tabs.get("Training", "?"),
                             tabs.get("Evaluation", "?"))
    return got


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip())
        return 2
    got = rows(argv)
    for task in ORDER + sorted(set(got) - set(ORDER)):
        if task not in got:
            continue
        commit, share, verdict, run_s, training, evaluation = got[task]
        config = f"configs/gym/{task[4:]}.py" if task.startswith("gym-") else f"configs/{task}.py"
        print(f"| {task} (`{config}`) | {commit} | {share} | {verdict} | {run_s} s | "
              f"{training} s | {evaluation} s | [Training]({task}-training.png), "
              f"[Evaluation]({task}-evaluation.png) |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
