#!/usr/bin/env bash
# Copies the small files of runs (config, evaluations, metrics, meta with commit and packages,
# summary, stdout) out of the sweeps' working directories, so that a study's numbers can be
# committed and re-reported without its checkpoints and recordings (those stay in runs/).
# From the repository root, either
#   tools/collect.sh --manifest results/bf16-250k/manifest.csv
# which copies each row's source (a run's workdir, e.g. runs/bf16/walker-walk/ira-bf16/seed0)
# into its run directory (results/runs/<task>/<cell>/seed<k>, the run's one home; rows whose
# source is not in this checkout's runs/ are left as they are), or
#   tools/collect.sh DEST SWEEP_ROOT...
# which copies every run under the sweep roots into DEST/runs/<task>/<method>/seed<s> (a
# layout of its own: give the runs a home under results/runs/ and a manifest row before a
# study reads them).
# Runs still in progress are copied as far as they got (report.py's --min_frames leaves them
# out of the tables that need the whole budget).
set -euo pipefail
FILES="config.json evals.jsonl meta.json summary.json metrics.jsonl stdout.log"
copy() {  # copy SRC DST: the small files of one run
  mkdir -p "$2"
  for f in $FILES; do
    if [ -f "$1/$f" ]; then cp "$1/$f" "$2/$f"; fi
  done
}
if [ "${1:-}" = "--manifest" ]; then
  if [ $# -ne 2 ] || [ ! -f "$2" ]; then
    echo "usage: tools/collect.sh --manifest results/<study>/manifest.csv" >&2
    exit 2
  fi
  count=0
  while IFS=, read -r method run source; do
    case "$method" in ''|'#'*|method) continue ;; esac
    if [ -n "$source" ] && [ -f "$source/config.json" ]; then
      copy "$source" "$run"
      count=$((count + 1))
    fi
  done < "$2"
  echo "copied $count runs of $2 from runs/"
  exit 0
fi
if [ $# -lt 2 ]; then
  echo "usage: tools/collect.sh --manifest MANIFEST, or tools/collect.sh DEST SWEEP_ROOT..." >&2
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
    copy "$d" "$dest/runs/$rel"
    if [ -f "$d/REUSED.md" ]; then cp "$d/REUSED.md" "$dest/runs/$rel/REUSED.md"; fi
    count=$((count + 1))
  done
done
echo "copied $count runs into $dest/runs"
