#!/usr/bin/env bash
# Issue 43: a recording's blueprint bytes before and after "one layout per segment".
#
#   bench/archive/recordings/sizes.sh OLD_TREE OUT     # e.g. /tmp/w43 (424edeb) runs/sizes
#
# The same short walker-walk IRA run (the config's defaults, 10 evaluation episodes, but
# hidden (64,64): the same entities and layout, less CPU; 12k steps, evaluation every 2k as
# the issue's run) in OLD_TREE (a worktree at
# the commit before, its .venv linked) and in this tree, then this tree's tools/rrd_sizes.py
# over both recordings. Checkpoints at fixed steps (every 4000, none by wall time), so both
# runs cut the same segments whatever the machine's load. Log: sizes.log beside this file.
set -u
cd "$(dirname "$0")/../../.." || exit 2
old=${1:?usage: sizes.sh OLD_TREE OUT}
out=$(realpath -m "${2:?usage: sizes.sh OLD_TREE OUT}")
flags="--config=configs/walker.py --seed=0 --config.num_steps=12000 --config.eval_every=2000
  --config.checkpoint_every=4000 --config.checkpoint_minutes=0 --config.agent.hidden=(64,64)"
echo "CPU: $(lscpu | grep 'Model name' | sed 's/.*: *//')"
for side in before after; do
  if [ $side = before ]; then tree=$old; else tree=$PWD; fi
  echo "== $side: $(git -C "$tree" rev-parse --short HEAD)$(git -C "$tree" diff --quiet HEAD -- ira configs || echo +dirty) in $tree"
  rm -rf "$out/$side"
  t0=$(date +%s)
  # shellcheck disable=SC2086
  (cd "$tree" && nice -n 5 .venv/bin/python -m ira.main $flags --workdir="$out/$side") \
    > "$out.$side.log" 2>&1 || { echo "$side: the run failed (see $out.$side.log)"; exit 1; }
  echo "run: $(( $(date +%s) - t0 )) s; $(tail -c 300 "$out.$side.log" | tr '\r' '\n' | grep -a 'done:' | tail -1)"
  nice -n 5 .venv/bin/python tools/rrd_sizes.py "$out/$side"
done
