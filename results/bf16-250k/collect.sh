#!/usr/bin/env bash
# Copies the small files of the bf16 grid's runs and the fp32 runs they are compared with
# (manifest.csv: each run's source under runs/bf16 or runs/study, while it is there) into their
# homes under results/runs/ and rebuilds the report from the manifest (from the repository
# root). Checkpoints and recordings stay in runs/. walker-walk's native fp32 IRA cell
# (`ira-fp32`) is the study's three seeds (native fp32, Intel) with the seeds 3-5 of
# runs/bf16/walker-walk/ira-fp32: manifest.csv lists the study's runs under both names.
set -euo pipefail
out=results/bf16-250k
manifest=$out/manifest.csv
tools/collect.sh --manifest "$manifest"
.venv/bin/python tools/report.py --manifest "$manifest" --out "$out/report" \
  --at 100000,250000 --min_frames 250000
.venv/bin/python results/bf16-250k/diagnostics.py > "$out/report/diagnostics_walker_ira.md"
.venv/bin/python results/bf16-250k/pooled.py > "$out/report/pooled_walker_ira.md"
.venv/bin/python results/bf16-250k/subsets.py > "$out/report/subsets.md"
.venv/bin/python tools/manifest.py "$manifest" > "$out/provenance.md"
