"""Whether two runs took the same trajectory: every row of metrics.jsonl and evals.jsonl that
both runs logged (same step, update and keys; wall-clock fields left out) compared on the keys
they share. Usage: python compare.py RUN_A RUN_B

results/gag-scale/reuse_check.py is the same check on the training metrics alone (on these
two runs: 45 rows, 0 differ); this one adds the evaluations, which the bisect's claim covers.
"""
import json
import sys
from pathlib import Path

TIMES = {"wall", "eval/seconds"}


def rows(run: Path, name: str) -> list[dict]:
    return [json.loads(line) for line in (run / name).read_text().splitlines()]


def main(a: Path, b: Path) -> int:
    differing = 0
    for name in ("metrics.jsonl", "evals.jsonl"):
        ra, rb = rows(a, name), rows(b, name)
        by_key = {(r["step"], r.get("update"), tuple(sorted(r))): r for r in ra}
        matched, diff, first = 0, 0, None
        for r in rb:
            other = by_key.get((r["step"], r.get("update"), tuple(sorted(r))))
            if other is None:
                continue
            matched += 1
            keys = [k for k in r if k in other and k not in TIMES and r[k] != other[k]]
            if keys:
                diff += 1
                first = first or (r["step"], keys[:3])
        print(f"{name}: {len(ra)} / {len(rb)} rows, {matched} matched, {diff} differ"
              + (f", first at step {first[0]} ({', '.join(first[1])})" if first else "")
              + f"; last step {ra[-1]['step']} / {rb[-1]['step']}")
        differing += diff
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
