#!/usr/bin/env bash
# Issue 43: a recording's blueprint bytes per segment, at several commits.
#
#   bench/archive/recordings/sizes.sh OUT TREE [TREE ...]   # TREE: a worktree, "." this one
#
# e.g. `sizes.sh runs/sizes /tmp/w43 .` (/tmp/w43: `git worktree add --detach /tmp/w43
# 424edeb`, its .venv linked to this one's). The same short walker-walk IRA run in each
# tree (the config's defaults, 10 evaluation episodes, but hidden (64,64): the same entities
# and layout, less CPU; 12k steps, evaluation every 2k as the issue's run; checkpoints at
# fixed steps, every 4000 and none by wall time, so every run cuts the same segments
# whatever the machine's load), then this tree's tools/rrd_sizes.py over its recording.
# Log: sizes.log beside this file.
set -u
cd "$(dirname "$0")/../../.." || exit 2
out=$(realpath -m "${1:?usage: sizes.sh OUT TREE [TREE ...]}")
shift
[ $# -gt 0 ] || { echo "usage: sizes.sh OUT TREE [TREE ...]"; exit 2; }
flags="--config=configs/walker.py --seed=0 --config.num_steps=12000 --config.eval_every=2000
  --config.checkpoint_every=4000 --config.checkpoint_minutes=0 --config.agent.hidden=(64,64)"
echo "command: bench/archive/recordings/sizes.sh $(realpath --relative-to=. "$out") $*"
echo "CPU: $(lscpu | grep 'Model name' | sed 's/.*: *//')"
for tree in "$@"; do
  tree=$(realpath "$tree")
  commit=$(git -C "$tree" rev-parse --short HEAD)
  dirty=$(git -C "$tree" diff --quiet HEAD -- ira configs || echo +dirty)
  echo "== $commit$dirty in $tree"
  dir=$out/$commit
  rm -rf "$dir"
  t0=$(date +%s)
  # shellcheck disable=SC2086
  (cd "$tree" && nice -n 5 .venv/bin/python -m ira.main $flags --workdir="$dir") \
    > "$dir.log" 2>&1 || { echo "$commit: the run failed (see $dir.log)"; exit 1; }
  echo "run: $(( $(date +%s) - t0 )) s; $(tr '\r' '\n' < "$dir.log" | grep -a -o 'done: score.*' | tail -1)"
  nice -n 5 .venv/bin/python tools/rrd_sizes.py "$dir"
done
