#!/usr/bin/env bash
# The decisive DMC study's 120 runs (PLAN.md), seed-major: every cell and task at seed 0,
# then seed 1, ...; each round first continues whatever an earlier round left unfinished.
# Run from the study's frozen worktree (PLAN.md, "How the runs are launched"); a second copy
# at the same time uses the second core (each sweep skips the runs another one holds).
#   ROOT=/work/main/runs/dmc-decisive results/dmc-decisive/queue.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
root=${ROOT:-/work/main/runs/dmc-decisive}
py=${PYTHON:-.venv/bin/python}
common=(--root="$root" --tasks=cheetah,walker,quadruped --num_steps=125000 --parallel=1)
extra=(-- --config.agent.backend=native --config.agent.precision=fp32
       --config.checkpoint_every=25000)
for last in 0 1 2 3 4 5 6 7 8 9; do
  seeds=$(seq -s, 0 "$last")
  "$py" tools/sweep.py "${common[@]}" --algorithms=ira,ira_nogag,td3 --seeds="$seeds" \
      "${extra[@]}"
  "$py" tools/sweep.py "${common[@]}" --algorithms=td3 --variant "d1:agent.policy_delay=1" \
      --seeds="$seeds" "${extra[@]}"
done
