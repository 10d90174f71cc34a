#!/usr/bin/env bash
# Issue 39's HalfCheetah-v5 study (PLAN.md): TD3 and the paper's IRA, seeds 0-2, 1M steps,
# seed-major, one run at a time, from the study's frozen worktree:
#   git -C /work/main worktree add --detach /work/wt-gym <commit>; ln -s /work/main/.venv /work/wt-gym/.venv
#   cd /work/wt-gym && ROOT=/work/main/runs/gym-halfcheetah nohup results/gym-halfcheetah/queue.sh &
# The same command continues what was stopped (checkpoints every 10 minutes).
set -euo pipefail
cd "$(dirname "$0")/../.."
root=${ROOT:-/work/main/runs/gym-halfcheetah}
py=${PYTHON:-.venv/bin/python}
for last in 0 1 2; do
  "$py" tools/sweep.py --root="$root" --tasks=gym/halfcheetah --algorithms=td3,ira \
      --seeds="$(seq -s, 0 "$last")" --num_steps=1000000 --parallel=1 \
      -- --config.agent.backend=native --config.agent.precision=fp32
done
