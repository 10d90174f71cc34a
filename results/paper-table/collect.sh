#!/usr/bin/env bash
# Issue 19's table: the paper's main-table columns on cheetah-run and walker-walk at 250k
# frames. Copies the new baselines' runs (ALH now; DDPG, PEER, MBPO as they finish) from
# runs/study, puts the study's IRA and TD3 and the baselines' PPO beside them, and rebuilds
# the report (from the repository root). Checkpoints and recordings stay in runs/.
set -euo pipefail
out=results/paper-table
mkdir -p "$out/runs"
for d in runs/study/*/*/seed*; do
  [ -f "$d/config.json" ] || continue
  rel=${d#runs/study/}
  mkdir -p "$out/runs/$rel"
  for f in config.json evals.jsonl meta.json summary.json metrics.jsonl stdout.log; do
    if [ -f "$d/$f" ]; then cp "$d/$f" "$out/runs/$rel/$f"; fi
  done
done
for task in cheetah-run walker-walk; do
  for m in ira td3; do
    rm -rf "$out/runs/$task/$m"
    cp -r "results/study-250k/runs/$task/$m" "$out/runs/$task/$m"
  done
done
# report/: the runs with all 250k frames (MBPO's 100k-frame runs are left out); PPO's 1M-frame runs
# are cut at 250k (--frames).
.venv/bin/python tools/report.py "$out/runs" results/baselines/runs/*/ppo --out "$out/report" \
  --at 100000,250000 --min_frames 250000 --frames 250000
# report-100k/: every column of the paper's table at 100k frames, where MBPO's runs end: the
# 250k-frame runs cut at 100k (--frames), with SAC's (results/baselines/) beside MBPO's.
.venv/bin/python tools/report.py "$out/runs" results/baselines/runs/*/ppo results/baselines/runs/*/sac \
  --out "$out/report-100k" --at 50000,100000 --min_frames 100000 --frames 100000
