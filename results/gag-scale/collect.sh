#!/usr/bin/env bash
# Copies the small files of issue 16's runs and the runs they are compared with (manifest.csv:
# each run's source under runs/gag, runs/study, runs/ablation or runs/bf16, while it is there)
# into their homes under results/runs/ and rebuilds the reports from the manifest (from the
# repository root): the paper's GAG in bf16 (results/bf16-250k's `ira-bf16`), the fp32 study's
# IRA and TD3 and its one-seed ablations (`ira-nogag` seed 0, reused as step 2's; TD3 d = 1 on
# the PyTorch update as `td3-d1-torch`, apart from step 2's native `td3-d1`).
set -euo pipefail
out=results/gag-scale
manifest=$out/manifest.csv
tools/collect.sh --manifest "$manifest"
.venv/bin/python tools/report.py --manifest "$manifest" --out "$out/report" \
  --at 100000,250000 --min_frames 250000
# Step 2's comparison alone (the issue's IQM over tasks): the five cells run on every task of
# step 2, so that rliable's aggregate covers every task that has them all.
.venv/bin/python tools/report.py --manifest "$manifest" \
  --methods ira,td3,ira-grad-mu0.03,ira-nogag,td3-d1 --out "$out/report-step2" \
  --at 100000,250000 --min_frames 250000
# Step 3, the mu grid on cheetah-run: no GAG (mu 0), `grad` at mu 0.01, 0.03 and 0.1, the
# paper's GAG (fp32 study) and TD3 with d = 1 (native).
.venv/bin/python tools/report.py --manifest "$manifest" --tasks cheetah-run \
  --methods ira-nogag,ira-grad-mu0.01,ira-grad-mu0.03,ira-grad-mu0.1,ira,td3-d1 \
  --out "$out/report-step3" --at 100000,250000 --min_frames 250000
.venv/bin/python results/gag-scale/mu_sensitivity.py > /dev/null
.venv/bin/python tools/manifest.py "$manifest" > "$out/provenance.md"
