#!/usr/bin/env bash
# Copies the small files of this study's runs (manifest.csv: each run's source under runs/study
# or runs/ablation, while it is there) into their homes under results/runs/ and rebuilds the
# reports from the manifest (run from the repository root). Checkpoints and recordings stay in
# runs/.
set -euo pipefail
out=results/study-250k
manifest=$out/manifest.csv
tools/collect.sh --manifest "$manifest"
# Q vs MC return over the recorded episodes' steps with a nearly complete MC return, for
# runs started before evals.jsonl carried eval/head_* (read by report.py's value_columns)
while IFS=, read -r method run source; do
  case "$method" in ''|'#'*|method) continue ;; esac
  if [ -n "$source" ] && compgen -G "$source/mcap/eval-*.mcap" > /dev/null; then
    .venv/bin/python tools/replay_mcap.py values "$source" --jsonl "$run/values.jsonl" \
      > /dev/null
  fi
done < "$manifest"
# report/: finished runs only (all 250k frames); report-all/: also the runs in progress that
# passed 100k frames (curves are drawn over the frames every run of a method has).
# report/overestimation.png: the paper's TD3 (d=1) vs IRA (d=1); report-all/: every method.
.venv/bin/python tools/report.py --manifest "$manifest" --out "$out/report" \
  --at 100000,250000 --min_frames 250000 --overestimation td3-d1,ira
.venv/bin/python tools/report.py --manifest "$manifest" --out "$out/report-all" \
  --at 100000,250000 --min_frames 100000
# report-ira-td3/: IRA vs TD3 alone (finished runs), so that the normalised average and the
# rliable aggregates cover every task both have (TD3 d=1 ran on cheetah-run only).
.venv/bin/python tools/report.py --manifest "$manifest" --methods ira,td3 \
  --out "$out/report-ira-td3" --at 100000,250000 --min_frames 250000
.venv/bin/python tools/manifest.py "$manifest" > "$out/provenance.md"
