#!/usr/bin/env bash
# Copies issue 16's runs into results/gag-scale/runs, adds the cheetah-run runs they are
# compared with (the paper's GAG in bf16 from results/bf16-250k, the fp32 study and its
# one-seed ablations), and rebuilds the report (from the repository root).
set -euo pipefail
out=results/gag-scale
tools/collect.sh "$out" runs/gag
src=results/study-250k/runs/cheetah-run
mkdir -p "$out/runs/cheetah-run"
# ira-nogag is not copied: its seed 0 is in runs/gag (reused there, reuse_check.log) beside
# step 2's seeds 1 and 2.
for m in ira td3; do
  rm -rf "$out/runs/cheetah-run/$m"
  cp -r "$src/$m" "$out/runs/cheetah-run/$m"
done
# The study's one-seed TD3 d = 1 ran on the PyTorch update: `td3-d1-torch` here, apart from
# step 2's native `td3-d1` cells (same directory name in runs/gag; copied above).
rm -rf "$out/runs/cheetah-run/td3-d1-torch"
cp -r "$src/td3-d1" "$out/runs/cheetah-run/td3-d1-torch"
# (Only where neither runs/gag nor results/ has it: a new machine's runs/ holds only the runs
# of its own sessions, and results/ keeps the three seeds.)
[ -d runs/gag/cheetah-run/ira-nogag ] || [ -d "$out/runs/cheetah-run/ira-nogag" ] \
  || cp -r "$src/ira-nogag" "$out/runs/cheetah-run/ira-nogag"
# step 2's other tasks: the study's IRA (the paper's GAG) and TD3 beside its cells
for task in walker-walk quadruped-run; do
  [ -d "runs/gag/$task" ] || continue
  mkdir -p "$out/runs/$task"
  for m in ira td3; do
    rm -rf "$out/runs/$task/$m"
    cp -r "results/study-250k/runs/$task/$m" "$out/runs/$task/$m"
  done
done
rm -rf "$out/runs/cheetah-run/ira-bf16"
cp -r results/bf16-250k/runs/cheetah-run/ira-bf16 "$out/runs/cheetah-run/ira-bf16"
.venv/bin/python tools/report.py "$out/runs" --out "$out/report" --at 100000,250000 \
  --min_frames 250000
# Step 2's comparison alone (the issue's IQM over tasks): the five cells run on every task of
# step 2, so that rliable's aggregate covers every task that has them all.
step2=()
for task in cheetah-run walker-walk quadruped-run; do
  for m in ira td3 ira-grad-mu0.03 ira-nogag td3-d1; do
    [ -d "$out/runs/$task/$m" ] && step2+=("$out/runs/$task/$m")
  done
done
.venv/bin/python tools/report.py "${step2[@]}" --out "$out/report-step2" --at 100000,250000 \
  --min_frames 250000
# Step 3, the mu grid on cheetah-run: no GAG (mu 0), `grad` at mu 0.01, 0.03 and 0.1, the
# paper's GAG (fp32 study) and TD3 with d = 1 (native).
step3=()
for m in ira-nogag ira-grad-mu0.01 ira-grad-mu0.03 ira-grad-mu0.1 ira td3-d1; do
  [ -d "$out/runs/cheetah-run/$m" ] && step3+=("$out/runs/cheetah-run/$m")
done
.venv/bin/python tools/report.py "${step3[@]}" --out "$out/report-step3" --at 100000,250000 \
  --min_frames 250000
.venv/bin/python results/gag-scale/mu_sensitivity.py > /dev/null
