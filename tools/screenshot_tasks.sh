#!/usr/bin/env bash
# The Evaluation tab's 3D panel on every task config, as a user reaches it (issue 43).
#
#   tools/screenshot_tasks.sh [--docs] OUT [TASK ...]
#
# For each task (default: all below, in this order): a short IRA run with the commands of
# docs/recordings/tasks/README.md into OUT/TASK/run, then tools/screenshot_recording.py over
# its recording-*.rrd (served as they are, Training tab first, then a click on Evaluation)
# into OUT/TASK/{training,evaluation}.png, its output in OUT/TASK/shot.log. One line per
# task goes to OUT/summary.tsv: task, commit, Evaluation share, verdict, run s, shot s.
# With --docs the PNGs are copied to docs/recordings/tasks/TASK-{training,evaluation}.png
# (quantized to 256 colours with Pillow: ~70-120 KB each). A task whose run dir already
# holds a finished run (summary.json) is not trained again. Slow: ~4-5 min per tab on two
# loaded cores, plus the run (the README's table says how long the last sweep took).
# Run from anywhere; everything runs under nice -n 5. Needs chromium (apt-get install chromium).
set -u
cd "$(dirname "$0")/.." || exit 2
docs=0
if [ "${1:-}" = "--docs" ]; then docs=1; shift; fi
out=${1:?usage: tools/screenshot_tasks.sh [--docs] OUT [TASK ...]}
shift
mkdir -p "$out"
all="cheetah walker hopper quadruped humanoid reacher cartpole_two_poles cartpole_balance
gym-halfcheetah gym-hopper"
tasks=${*:-$all}
commit=$(git rev-parse --short HEAD)$(git diff --quiet HEAD -- ira configs || echo "+dirty")
short="--config.start_steps=1000 --config.agent.hidden=(64,64)"
for task in $tasks; do
  case $task in
    gym-*) config=configs/gym/${task#gym-}.py
           steps="--config.num_steps=3000 --config.eval_every=1000" ;;
    *) config=configs/$task.py
       steps="--config.num_steps=4000 --config.eval_every=2000" ;;
  esac
  if [ ! -f "$config" ]; then echo "$task: no $config" >&2; exit 2; fi
  dir=$out/$task
  mkdir -p "$dir"
  t0=$(date +%s)
  if [ ! -f "$dir/run/summary.json" ]; then
    rm -rf "$dir/run"
    # shellcheck disable=SC2086
    nice -n 5 ./run python -m ira.main --config="$config" --workdir="$dir/run" $steps $short \
      > "$dir/run.log" 2>&1 || { echo "$task: the run failed (see $dir/run.log)" >&2; continue; }
  fi
  t1=$(date +%s)
  nice -n 5 ./run python tools/screenshot_recording.py "$dir/run" --out="$dir" \
    --tabs=Training,Evaluation > "$dir/shot.log" 2>&1
  rc=$?
  t2=$(date +%s)
  line=$(grep ": Evaluation: " "$dir/shot.log" | tail -1)
  share=$(printf '%s' "$line" | sed -n 's/.*: \([0-9.]*\) non-grid.*/\1/p')
  case $rc in 0) verdict=ok ;; 1) verdict=FAIL ;; *) verdict="error $rc" ;; esac
  printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$task" "$commit" "${share:-none}" "$verdict" \
    "$((t1 - t0))" "$((t2 - t1))" | tee -a "$out/summary.tsv"
  if [ $docs = 1 ] && [ -f "$dir/evaluation.png" ]; then
    for tab in training evaluation; do
      ./run python -c "
import sys
from PIL import Image
src, dst = sys.argv[1:]
Image.open(src).convert('RGB').quantize(256).save(dst, optimize=True)
" "$dir/$tab.png" "docs/recordings/tasks/$task-$tab.png"
    done
  fi
done
