#!/usr/bin/env bash
# Issue 19's table: the paper's main-table columns on cheetah-run and walker-walk at 250k
# frames. Copies the small files of the runs manifest.csv lists (the new baselines from
# runs/study, the study's IRA and TD3, the baselines' PPO and SAC; each from its source while it
# is there) into their homes under results/runs/ and rebuilds the reports from the manifest
# (from the repository root). Checkpoints and recordings stay in runs/.
set -euo pipefail
out=results/paper-table
manifest=$out/manifest.csv
tools/collect.sh --manifest "$manifest"
# report/: the runs with all 250k frames (MBPO's 100k-frame runs are left out); PPO's 1M-frame
# runs are cut at 250k (--frames); SAC is report-100k's.
.venv/bin/python tools/report.py --manifest "$manifest" \
  --methods alh,ddpg,ira,mbpo,peer,ppo,td3 --out "$out/report" \
  --at 100000,250000 --min_frames 250000 --frames 250000
# report-100k/: every column of the paper's table at 100k frames, where MBPO's runs end: the
# 250k-frame runs cut at 100k (--frames), with SAC's (results/baselines/) beside MBPO's.
.venv/bin/python tools/report.py --manifest "$manifest" \
  --out "$out/report-100k" --at 50000,100000 --min_frames 100000 --frames 100000
.venv/bin/python tools/manifest.py "$manifest" > "$out/provenance.md"
