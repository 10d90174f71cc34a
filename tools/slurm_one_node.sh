#!/usr/bin/env bash
# Brings up a one-node Slurm cluster on this machine and runs a two-run grid through
# `tools/sweep.py --backend=slurm` with a SIGUSR2 requeue of one task in the middle, then
# checks that both runs reach the evaluation returns of the same grid run locally.
#
#   sudo tools/slurm_one_node.sh [ROOT]      (default /tmp/ira-slurm; Debian 12, as root)
#   sudo tools/slurm_one_node.sh --up        (only bring the cluster up)
#   sudo tools/slurm_one_node.sh --stop      (stop the daemons it started)
#
# It installs slurm-wlm and munge (apt-get) if they are missing, writes /etc/slurm/slurm.conf
# for this one node (SlurmUser=root, ProctrackType=proctrack/linuxproc, TaskPlugin=task/none:
# no cgroups needed, as in a container; select/cons_tres; no accounting), starts munged,
# slurmctld and slurmd, and leaves them running.
# The grid: cartpole-balance, TD3, seeds 0 and 1, 3000 steps of tiny runs (~1-3 min each).
# What it prints is in bench/archive/sweep/slurm_one_node.log.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--stop" ]; then
  scontrol shutdown 2>/dev/null || true  # slurmctld and slurmd
  [ -f /run/munge/munged.pid ] && kill "$(cat /run/munge/munged.pid)"
  exit 0
fi
ROOT=${1:-/tmp/ira-slurm}
[ "$(id -u)" = 0 ] || { echo "error: run as root (it starts slurmctld and slurmd)" >&2; exit 2; }
say() { echo "[$(date +%H:%M:%S)] $*"; }

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge"
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends slurm-wlm munge \
    >/dev/null
fi
[ -s /etc/munge/munge.key ] || mungekey --create
chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
mkdir -p /run/munge /var/log/munge /var/lib/munge && chown munge:munge /run/munge \
  /var/log/munge /var/lib/munge
pgrep -x munged >/dev/null || runuser -u munge -- munged
node=$(hostname -s)
cpus=$(nproc)
mem=$(awk '/MemTotal/ {print int($2 / 1024 * 0.8)}' /proc/meminfo)
mkdir -p /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
cat > /etc/slurm/slurm.conf <<EOF
ClusterName=ira
SlurmctldHost=$node
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
pgrep -x slurmctld >/dev/null || slurmctld
pgrep -x slurmd >/dev/null || slurmd
for _ in $(seq 60); do
  sinfo -h -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)' && break
  sleep 1
done
say "cluster up: $(sinfo -h -o '%P %D %t %c CPUs')"
[ "$ROOT" = "--up" ] && exit 0

TINY=(--config.env.time_limit=0.5 --config.start_steps=100 --config.eval_every=500
      --config.eval_episodes=2 --config.checkpoint_every=100 --config.log_every=50
      --config.agent.hidden='(32,32,)' --config.agent.batch_size=32
      --config.logging.rerun.enabled=False --config.logging.mcap.enabled=False
      --config.logging.progress=False)
GRID=(--tasks=cartpole_balance --algorithms=td3 --seeds=0,1 --num_steps=3000)
rm -rf "$ROOT" && mkdir -p "$ROOT"
say "reference: the same grid on the local backend"
./run python tools/sweep.py --root="$ROOT/local" "${GRID[@]}" -- "${TINY[@]}" | tail -n 2
say "submitting the grid to Slurm"
./run python tools/sweep.py --root="$ROOT/slurm" "${GRID[@]}" --backend=slurm \
  --slurm_time=30 --slurm_mem=1 -- "${TINY[@]}"
job=$(squeue -h -o %F | head -n 1)
run0="$ROOT/slurm/cartpole-balance/td3/seed0"
say "job array $job; waiting for seed 0 to pass step 1000, then SIGUSR2 to its task"
for _ in $(seq 600); do
  step=$({ tail -n 1 "$run0/metrics.jsonl" 2>/dev/null || true; } \
         | sed -nE 's/^\{"step": ([0-9]+).*/\1/p')
  [ "${step:-0}" -ge 1000 ] && break
  sleep 1
done
scancel --signal=USR2 "${job}_0"
say "sent USR2 at about step ${step:-?}; queue:"
squeue -o '%i %T %r %M' | sed 's/^/  /'
for _ in $(seq 900); do
  [ -z "$(squeue -h -j "$job" 2>/dev/null)" ] && break
  sleep 2
done
say "array finished; queue empty"
./run python tools/sweep.py --root="$ROOT/slurm" "${GRID[@]}" --status
grep -h "requeued\|resuming" "$run0/stdout.log" 2>/dev/null | sed 's/^/  seed0: /' || true
status=0
for seed in 0 1; do
  a="$ROOT/local/cartpole-balance/td3/seed$seed/evals.jsonl"
  b="$ROOT/slurm/cartpole-balance/td3/seed$seed/evals.jsonl"
  if diff <(./run python -c "import json,sys; [print(r['step'], r['eval/return']) for r in map(json.loads, open(sys.argv[1]))]" "$a") \
          <(./run python -c "import json,sys; [print(r['step'], r['eval/return']) for r in map(json.loads, open(sys.argv[1]))]" "$b") >/dev/null; then
    say "seed $seed: the same evaluation returns as the local grid ($(wc -l < "$b") evaluations)"
  else
    say "seed $seed: evaluation returns DIFFER from the local grid"; status=1
  fi
done
exit $status
