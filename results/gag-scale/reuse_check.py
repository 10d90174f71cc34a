"""Whether a finished run can stand in for a new cell: the new code's first updates must give
the old run's training metrics bit for bit (same config, same seed).

  python -m ira.main --config=configs/cheetah.py:ira --seed=0 --workdir=/tmp/nogag_check \
      --config.num_steps=8000 --config.logging.progress=False --config.ira.mu_start=0 \
      --config.ira.mu_end=0 --config.agent.backend=native --threads=1
  python results/gag-scale/reuse_check.py results/runs/cheetah-run/ira-nogag-native-fp32/seed0 \
      /tmp/nogag_check
"""
import json
import sys


def rows(path):
    with open(path) as f:
        return {(d["step"], d["update"]): d for d in map(json.loads, f) if d["update"] > 0}


old, new = (rows(f"{p}/metrics.jsonl") for p in sys.argv[1:3])
shared = sorted(set(old) & set(new))
if not shared:
    sys.exit("no logged update in common: run the new one past the old one's first log row")
bad = 0
for key in shared:
    names = [k for k in new[key] if k.startswith(("train/", "ira/")) and k in old[key]]
    diff = [k for k in names if old[key][k] != new[key][k]]
    bad += bool(diff)
    print(f"step {key[0]} update {key[1]}: {len(names)} metrics, "
          + (f"differ: {diff}" if diff else "all identical"))
print(f"{len(shared)} rows compared, {bad} differ")
sys.exit(1 if bad else 0)
