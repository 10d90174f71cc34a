#!/usr/bin/env bash
# Copies the bf16 grid's runs (and the native fp32 TD3 control) into results/bf16-250k/runs,
# adds the fp32 runs of results/study-250k/ they are compared with, and rebuilds the report
# (from the repository root). Checkpoints and recordings stay in runs/bf16.
set -euo pipefail
out=results/bf16-250k
tools/collect.sh "$out" runs/bf16
for t in cheetah-run walker-walk; do
  for m in td3 ira; do
    mkdir -p "$out/runs/$t"
    rm -rf "$out/runs/$t/$m"
    cp -r "results/study-250k/runs/$t/$m" "$out/runs/$t/$m"
  done
done
# walker-walk's native fp32 IRA cell: the study's three seeds (native fp32, Intel) with the
# seeds 3-5 of runs/bf16 (the same config, keys added since at their defaults).
for s in 0 1 2; do
  d="$out/runs/walker-walk/ira-fp32/seed$s"
  rm -rf "$d"
  mkdir -p "$(dirname "$d")"
  cp -r "results/study-250k/runs/walker-walk/ira/seed$s" "$d"
  printf '%s\n' "Not run for this grid: results/study-250k/runs/walker-walk/ira/seed$s" \
    "(native fp32 on Intel, at the study's commit), read here as seed $s of walker-walk's" \
    "native fp32 IRA cell beside the seeds 3-5 of runs/bf16/walker-walk/ira-fp32." \
    > "$d/REUSED.md"
done
.venv/bin/python tools/report.py "$out/runs" --out "$out/report" --at 100000,250000 \
  --min_frames 250000
.venv/bin/python results/bf16-250k/diagnostics.py > "$out/report/diagnostics_walker_ira.md"
.venv/bin/python results/bf16-250k/pooled.py > "$out/report/pooled_walker_ira.md"
