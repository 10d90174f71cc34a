#!/bin/bash
# One `git bisect run` trial (QUEUE item A, continued): walker-walk IRA on the native fp32
# update, seed 0, to step 6000 (1000 updates), at the checked-out commit, run from that
# commit's worktree. Its metrics at step 6000 are compared with those in $REF (written by
# the first trial, at the reference commit); exit 0: the same bits, 1: different, 125: this
# commit cannot run the config (git bisect skips it).
#   REF=/work/bisect/ref_2aff51b.json OUT=/work/bisect bash trial.sh
set -u
: "${REF:?the reference fingerprint file}" "${OUT:?a scratch folder}"
rev=$(git rev-parse --short HEAD)
run="$OUT/run-$rev"
rm -rf "$run"
ln -sfn /work/main/.venv .venv
timeout 900 nice -n 10 .venv/bin/python -m ira.main --config=configs/walker.py:ira --seed=0 \
  --workdir="$run" --config.num_steps=6000 --config.logging.progress=False \
  --config.agent.backend=native --config.ira.mu_start=1 --config.ira.mu_end=0.1 \
  --config.ira.mu_decay_steps=125000 --threads=1 > "$run.log" 2>&1 || { echo "$rev skip"; exit 125; }
python3 - "$run/metrics.jsonl" "$REF" "$rev" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
at = {k: v for r in rows if r["step"] == 6000 for k, v in r.items()}
m = {k: at[k] for k in ("train/critic_loss", "train/td_loss", "train/episode_return")}
try:
    ref = json.load(open(sys.argv[2]))
except FileNotFoundError:
    json.dump(m, open(sys.argv[2], "w"))
    print(sys.argv[3], "reference", m)
    sys.exit(0)
print(sys.argv[3], "same" if m == ref else "differs", m)
sys.exit(0 if m == ref else 1)
PY
