#!/usr/bin/env bash
# Copies the small files of every run under runs/study (and the ablations under runs/ablation)
# into results/study-250k/runs and rebuilds the reports (run from the repository root).
# Checkpoints and recordings stay in runs/.
set -euo pipefail
out=results/study-250k
for d in runs/study/*/*/seed* runs/ablation/*/*/seed*; do
  [ -d "$d" ] || continue
  rel=${d#runs/*/}
  mkdir -p "$out/runs/$rel"
  for f in config.json evals.jsonl meta.json summary.json metrics.jsonl stdout.log; do
    if [ -f "$d/$f" ]; then cp "$d/$f" "$out/runs/$rel/$f"; fi
  done
  # Q vs MC return over the recorded episodes' steps with a nearly complete MC return, for
  # runs started before evals.jsonl carried eval/head_* (read by report.py's value_columns)
  if compgen -G "$d/mcap/eval-*.mcap" > /dev/null; then  # (none yet in a run just started)
    .venv/bin/python tools/replay_mcap.py values "$d" --jsonl "$out/runs/$rel/values.jsonl" \
      > /dev/null
  fi
done
# report/: finished runs only (all 250k frames); report-all/: also the runs in progress that
# passed 100k frames (curves are drawn over the frames every run of a method has).
# report/overestimation.png: the paper's TD3 (d=1) vs IRA (d=1); report-all/: every method.
.venv/bin/python tools/report.py "$out/runs" --out "$out/report" --at 100000,250000 \
  --min_frames 250000 --overestimation td3-d1,ira
.venv/bin/python tools/report.py "$out/runs" --out "$out/report-all" --at 100000,250000 \
  --min_frames 100000
# report-ira-td3/: IRA vs TD3 alone (finished runs), so that the normalised average and the
# rliable aggregates cover every task both have (TD3 d=1 ran on cheetah-run only).
.venv/bin/python tools/report.py "$out"/runs/*/ira "$out"/runs/*/td3 --out "$out/report-ira-td3" \
  --at 100000,250000 --min_frames 250000
