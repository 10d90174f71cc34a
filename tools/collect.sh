#!/usr/bin/env bash
# Copies the small files of every run under the given sweep roots (config, evaluations,
# metrics, meta with commit and packages, summary, stdout) into DEST/runs/<task>/<method>/seed<s>,
# so that a study's numbers can be committed and re-reported without its checkpoints and
# recordings (those stay in runs/). From the repository root:
#   tools/collect.sh results/bf16-250k runs/bf16
# Runs still in progress are copied as far as they got (report.py's --min_frames leaves them
# out of the tables that need the whole budget).
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: tools/collect.sh DEST SWEEP_ROOT... (e.g. tools/collect.sh results/x runs/x)" >&2
  exit 2
fi
dest=$1
shift
count=0
for root in "$@"; do
  if [ ! -d "$root" ]; then
    echo "error: no sweep root $root: pass the --root of a tools/sweep.py command" >&2
    exit 2
  fi
  for d in "$root"/*/*/seed*; do
    [ -f "$d/config.json" ] || continue
    rel=${d#"$root"/}
    mkdir -p "$dest/runs/$rel"
    for f in config.json evals.jsonl meta.json summary.json metrics.jsonl stdout.log REUSED.md; do
      if [ -f "$d/$f" ]; then cp "$d/$f" "$dest/runs/$rel/$f"; fi
    done
    count=$((count + 1))
  done
done
echo "copied $count runs into $dest/runs"
