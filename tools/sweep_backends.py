r"""Where `tools/sweep.py` runs its grid: this machine, a Ray cluster or Slurm (submitit).

Every backend runs each `Command` (one training run) the same way, through `Run`: wait until
no other process holds the run's workdir lock, start `python -m ira.main ...` in its own
session with `OMP_NUM_THREADS` and `--threads` set, its output appended to `stdout.log` in
the workdir, and wait for it. The binary resumes by itself from the workdir's checkpoint, so
running the same command again is how a run comes back after any interruption.

Stopping a run is always SIGTERM first (the binary writes a checkpoint and exits), SIGKILL
only if it has not exited `STOP_GRACE_S` seconds later. The child dies with its parent
(PR_SET_PDEATHSIG on Linux: SIGTERM when the worker that started it dies), so a lost worker
leaves no orphan training behind it, and it ignores SIGUSR2 (Slurm's warning before a time
limit, which `SlurmTask.checkpoint` handles for it).

- `LocalBackend` (in sweep.py): N runs at once as subprocesses of the sweep.
- `RayBackend`: one Ray task per run (1 CPU, a GPU fraction for runs on CUDA). A task whose
  training process is killed (by a signal, or exit 130/143) raises `ChildProcessError`, and
  one whose worker dies is lost: Ray retries both up to `retries` times, and the retry
  resumes from the checkpoint. Each attempt writes its start and end to the run's
  `ray_attempts.jsonl`; the driver prints them (not Ray's forwarded logs, which come late
  and out of order), so each run's lines are in order, and a run's seconds are from its
  first attempt's start to its last one's end. Ctrl-C on the driver cancels every task
  (SIGTERM to each run) and waits for the runs to release their workdirs.
- `SlurmBackend`: submitit job arrays, one array task per run. At Slurm's warning signal
  (SIGUSR2, `SIGNAL_DELAY_S` before the time limit, or a preemption by `scancel --signal`)
  `SlurmTask.checkpoint` stops the run (SIGTERM: it writes its checkpoint) and submitit
  requeues the same command, which resumes. Each run's job id goes to its `slurm.json`,
  through which `slurm_states` (for `--status`) finds it in squeue's or sacct's answer.

Assumed of a cluster: shared storage, i.e. the repository, its Python environment and the
sweep root lie at the same paths on every machine that runs a task.

The worker side (`Command`, `Run`, `ray_task`, `SlurmTask`) uses only the standard library
and is pickled by value (`register_pickle_by_value`), so workers need not import this file.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time

STOP_GRACE_S = 120  # SIGTERM -> SIGKILL: time for the binary to write its checkpoint
LOCK_WAIT_S = STOP_GRACE_S + 30  # a retry waits this long for the previous try to let go
SIGNAL_DELAY_S = STOP_GRACE_S + 60  # Slurm's SIGUSR2 this long before the time limit
POLL_S = 0.1
RAY_POLL_S = 1.0  # the Ray driver reads the runs' attempt lines this often
LOCK_NAME = ".lock"  # ira/main.py's workdir lock
SLURM_JOB_NAME = "ira-sweep"  # every array's job name
SLURM_RECORD = "slurm.json"  # in a run's workdir: the job id of its last Slurm submission
QUEUE_TIMEOUT_S = 15  # squeue/sacct: longer, and --status goes on without the queue


@dataclasses.dataclass(frozen=True)
class Command:
    """One training run as a worker executes it."""

    name: str  # e.g. cartpole-balance/td3/seed0
    argv: list[str]
    env: dict[str, str]  # set on top of the worker's environment
    workdir: str
    cwd: str  # the repository root (argv refers to configs/ relative to it)

    def shell(self) -> str:
        """The command as one shell line (what --dry_run prints)."""
        env = " ".join(f"{k}={shlex.quote(v)}" for k, v in sorted(self.env.items()))
        return f"{env} {shlex.join(self.argv)}" if env else shlex.join(self.argv)

    def wants_cuda(self) -> bool:
        for i, a in enumerate(self.argv):
            if a.startswith("--device=cuda") or (
                    a == "--device" and i + 1 < len(self.argv)
                    and self.argv[i + 1].startswith("cuda")):
                return True
        return False


def locked(workdir: str) -> bool:
    """Whether a live process holds the workdir's lock (a training run is there)."""
    try:
        f = open(os.path.join(workdir, LOCK_NAME))
    except FileNotFoundError:
        return False
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def _child_setup(parent: int, prctl) -> None:
    """Runs in the forked child before exec (the dispositions survive exec)."""
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)
    if prctl is not None:
        prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the call above
            os.kill(os.getpid(), signal.SIGTERM)


def start(cmd: Command) -> subprocess.Popen:
    """Starts the run in its own session (a Ctrl-C in the terminal reaches only the sweep,
    which decides what the runs get), output appended to <workdir>/stdout.log. Call it from
    a thread that lives as long as the run (PDEATHSIG fires when the forking thread ends):
    every backend calls it from its main thread."""
    prctl = None
    if sys.platform.startswith("linux"):
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    os.makedirs(cmd.workdir, exist_ok=True)
    with open(os.path.join(cmd.workdir, "stdout.log"), "a") as log:
        parent = os.getpid()
        return subprocess.Popen(cmd.argv, cwd=cmd.cwd, env={**os.environ, **cmd.env},
                                stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                start_new_session=True,
                                preexec_fn=lambda: _child_setup(parent, prctl))


def stop_all(procs: list[subprocess.Popen], grace: float = STOP_GRACE_S) -> list[int | None]:
    """SIGTERM to each (once), SIGKILL to those still there `grace` seconds later; returns
    the exit statuses (None where one could not be collected). Only timed waits: this also
    runs inside signal handlers, where a blocking Popen.wait could deadlock."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.time() + grace
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.time(), 0.01))
        except subprocess.TimeoutExpired:
            p.kill()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
    return [p.returncode for p in procs]


def stop(proc: subprocess.Popen, grace: float = STOP_GRACE_S) -> int | None:
    return stop_all([proc], grace)[0]


def note(workdir: str, text: str) -> None:
    """Appends one line from the sweep to the run's stdout.log (after the run's own lines)."""
    with open(os.path.join(workdir, "stdout.log"), "a") as f:
        f.write(f"sweep: {text}\n")


def stop_noted(procs: list[subprocess.Popen], workdirs: list[str], why: str) -> None:
    """`stop_all` with a line in each run's stdout.log before the SIGTERM and one with the
    exit status after (the second may be missing where the worker was ended as soon as the
    run let go of its workdir)."""
    for wd in workdirs:
        note(wd, f"{why}: sending SIGTERM to the run")
    t0 = time.time()
    codes = stop_all(procs)
    for wd, code in zip(workdirs, codes):
        note(wd, f"the run exited with status {code} after {time.time() - t0:.1f} s")


class Run:
    """One run in the foreground: `Run(cmd)()` -> exit status. Any exception while it waits
    (KeyboardInterrupt from `ray.cancel`, SystemExit from submitit's requeue) stops the run
    first (SIGTERM, its checkpoint) and then propagates."""

    def __init__(self, cmd: Command):
        self.cmd, self.proc = cmd, None

    def __call__(self) -> int:
        deadline = time.time() + LOCK_WAIT_S
        while locked(self.cmd.workdir) and time.time() < deadline:
            time.sleep(POLL_S)  # the previous try of this run may still be checkpointing
        self.proc = start(self.cmd)
        try:
            while self.proc.poll() is None:  # polling, not wait(): see stop_all()
                time.sleep(POLL_S)
        except BaseException as e:
            self.stop(f"{type(e).__name__} in the worker (cancelled)")
            raise
        return self.proc.returncode

    def stop(self, why: str) -> None:
        """Stops the run if it is still going, with a line in its stdout.log."""
        if self.proc is not None and self.proc.poll() is None:
            stop_noted([self.proc], [self.cmd.workdir], why)


def interrupted(code: int) -> bool:
    """Killed by a signal, or stopped by SIGINT/SIGTERM: the run can resume."""
    return code < 0 or code in (130, 143)


ATTEMPTS = "ray_attempts.jsonl"  # in a run's workdir: each Ray attempt's start and end


def _attempt_records(workdir: str, sweep: str) -> list[dict]:
    """The lines of the run's ray_attempts.jsonl that sweep `sweep` wrote (complete ones)."""
    try:
        with open(os.path.join(workdir, ATTEMPTS)) as f:
            lines = f.read().splitlines()
    except OSError:
        return []
    records = []
    for ln in lines:
        try:
            r = json.loads(ln)
        except ValueError:
            continue  # a line cut short by a killed worker
        if isinstance(r, dict) and r.get("sweep") == sweep:
            records.append(r)
    return records


def _record_attempt(workdir: str, record: dict) -> None:
    """Appends one line (in one write); after a line cut short, on a line of its own."""
    with open(os.path.join(workdir, ATTEMPTS), "ab+") as f:
        size = f.seek(0, os.SEEK_END)
        cut = size > 0 and f.seek(size - 1) >= 0 and f.read(1) != b"\n"
        f.write((("\n" if cut else "") + json.dumps(record) + "\n").encode())


def ray_task(cmd: Command, sweep: str = "") -> tuple[int, float, str, int]:
    """A Ray task: (exit status, seconds, host, attempt). Raises ChildProcessError when the
    run was killed, which Ray retries (`retry_exceptions`); a failure of the run itself (bad
    config, NaN) returns its status and is not retried. Each attempt writes a start and an
    end line to the run's ray_attempts.jsonl (tagged `sweep`; the end is missing where the
    worker died), which the driver prints in order: the task itself prints nothing."""
    host, t0 = socket.gethostname(), time.time()
    os.makedirs(cmd.workdir, exist_ok=True)
    attempt = 1 + sum(r.get("event") == "start" for r in _attempt_records(cmd.workdir, sweep))
    resuming = os.path.exists(os.path.join(cmd.workdir, "checkpoint.pt"))
    _record_attempt(cmd.workdir, {"sweep": sweep, "attempt": attempt, "event": "start",
                                  "time": t0, "host": host, "pid": os.getpid(),
                                  "resuming": resuming})
    code = None
    try:
        code = Run(cmd)()
    finally:  # code None: cancelled (Ctrl-C on the driver) or an error in the worker
        _record_attempt(cmd.workdir, {"sweep": sweep, "attempt": attempt, "event": "end",
                                      "time": time.time(), "code": code})
    if interrupted(code):
        raise ChildProcessError(f"{cmd.name}: the training process was stopped (exit {code})")
    return code, time.time() - t0, host, attempt


class SlurmTask:
    """A submitit array task (submitit's checkpointing protocol: `checkpoint` returns the
    submission to requeue). Raises when the run fails, so Slurm marks the task failed."""

    def __init__(self):
        self.run = None

    def __call__(self, cmd: Command) -> int:
        self.run = Run(cmd)
        code = self.run()
        if code != 0:
            raise ChildProcessError(f"{cmd.name} exited with status {code}: see "
                                    f"{cmd.workdir}/stdout.log")
        return code

    def checkpoint(self, cmd: Command):
        """On SIGUSR2 (time limit near, or preemption): stop the run, which writes its
        checkpoint, and requeue the same command (it resumes)."""
        from submitit.helpers import DelayedSubmission

        if self.run is not None:
            self.run.stop("SIGUSR2 from Slurm (time limit near, or preemption): requeued")
        return DelayedSubmission(SlurmTask(), cmd)

    def __getstate__(self):
        return {"run": None}  # a Popen does not pickle; a requeued task starts afresh


def _pickle_by_value(cloudpickle) -> None:
    """Workers get this module's code with the task, not by importing it."""
    cloudpickle.register_pickle_by_value(sys.modules[__name__])


class RayBackend:
    """One Ray task per run. `address=None` starts a local Ray with `num_cpus` CPUs in this
    process; "auto" or "host:port" joins a running cluster."""

    def __init__(self, address: str | None, num_cpus: int, gpus_per_run: float, retries: int):
        self.address, self.num_cpus = address, num_cpus
        self.gpus_per_run, self.retries = gpus_per_run, retries

    def run(self, cmds: list[Command]) -> list[int]:
        import ray

        _pickle_by_value(ray.cloudpickle)
        sigterm = signal.getsignal(signal.SIGTERM)
        t0 = time.time()
        if self.address and self.address != "auto":
            reachable(self.address)
        # log_to_driver=False: the workers' lines would reach this terminal late and out of
        # order (a retry's start before the failure it follows), and without Ray's "will be
        # retried" tracebacks; each run's attempts are printed by this driver from its
        # ray_attempts.jsonl instead (AttemptLog). Ray still prints a lost worker's error.
        os.environ.setdefault("RAY_enable_output_error_log_if_still_retry", "0")
        try:
            if self.address:
                ray.init(address=self.address, logging_level="warning", log_to_driver=False)
            else:
                # Ray starts its workers at niceness 15 by default, below anything else on
                # the machine; the runs get the sweep's own (and --nice on top)
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=self.num_cpus, include_dashboard=False,
                         logging_level="warning", log_to_driver=False)
        except ConnectionError as e:
            raise SystemExit(f"error: cannot reach the Ray cluster at {self.address} ({e}): "
                             "start it (ray start --head) or leave --ray_address out for a "
                             "local Ray") from None
        signal.signal(signal.SIGTERM, sigterm)  # ray.init installs a crash logger there
        cpus = ray.cluster_resources().get("CPU", 0)
        print(f"ray: {'joined ' + self.address if self.address else 'started a local Ray'} "
              f"({cpus:.0f} CPUs) in {time.time() - t0:.1f} s", flush=True)
        task = ray.remote(max_retries=self.retries,
                          retry_exceptions=[ChildProcessError])(ray_task)
        sweep = f"{socket.gethostname()}-{os.getpid()}-{time.time():.6f}"  # this sweep's tag
        logs = [AttemptLog(c, sweep, self.retries + 1) for c in cmds]
        refs = {task.options(num_cpus=1, name=c.name,
                             num_gpus=self.gpus_per_run if c.wants_cuda() else 0
                             ).remote(c, sweep): i for i, c in enumerate(cmds)}
        codes: list[int | None] = [None] * len(cmds)
        pending = list(refs)

        def say(indices) -> None:  # the runs' new attempt lines, each run's in order
            for i in indices:
                for line in logs[i].poll():
                    print(line, flush=True)

        try:
            while pending:
                say(refs[r] for r in pending)
                done, pending = ray.wait(pending, num_returns=1, timeout=RAY_POLL_S)
                for ref in done:
                    i = refs[ref]
                    try:
                        codes[i], seconds, host, attempt = ray.get(ref)
                    except ray.exceptions.RayError as e:  # retries used up
                        codes[i] = 1
                        say([i])
                        tries = logs[i].attempts() or self.retries + 1
                        print(f"FAILED {cmds[i].name} after {tries} attempts: "
                              f"{str(e).strip().splitlines()[-1]}", flush=True)
                        continue
                    say([i])
                    state = "finished" if codes[i] == 0 else "FAILED"
                    print(f"{state} {cmds[i].name} on {host} (exit {codes[i]}, "
                          f"{logs[i].summary(seconds, attempt)})", flush=True)
        except KeyboardInterrupt:
            busy = [cmds[refs[r]] for r in pending]
            say(refs[r] for r in pending)
            print(f"interrupted: stopping {len(busy)} runs (each writes its checkpoint)",
                  flush=True)
            for ref in pending:
                ray.cancel(ref)  # a running task gets KeyboardInterrupt: Run stops the run
            wait_released(busy)
            raise
        finally:
            ray.shutdown()
        return codes


class AttemptLog:
    """The driver's view of one run's Ray attempts: the lines of its ray_attempts.jsonl that
    this sweep wrote, as lines to print, each once and in the run's own order (a retry's
    start after the end of the attempt before it), whatever order Ray's own logs take."""

    def __init__(self, cmd: Command, sweep: str, max_attempts: int):
        self.name, self.workdir, self.sweep = cmd.name, cmd.workdir, sweep
        self.max_attempts = max_attempts
        self.seen = 0  # records already turned into lines
        self.starts: dict[int, dict] = {}
        self.ends: dict[int, dict] = {}

    def poll(self) -> list[str]:
        records = _attempt_records(self.workdir, self.sweep)
        new, self.seen = records[self.seen:], len(records)
        lines = []
        for r in new:
            n = r.get("attempt", 0)
            if r.get("event") == "start":
                if n > 1 and n - 1 in self.starts and n - 1 not in self.ends:
                    last = self.starts[n - 1]  # its pid: the one in Ray's "worker died" line
                    lines.append(f"{self.name}: attempt {n - 1} ended without a word (its Ray "
                                 f"worker, pid {last.get('pid', '?')} on "
                                 f"{last.get('host', '?')}, or its node died); Ray retried it")
                self.starts[n] = r
                again = f" (attempt {n} of {self.max_attempts})" if n > 1 else ""
                lines.append(f"{'resuming' if r.get('resuming') else 'starting'} {self.name} "
                             f"on {r.get('host', '?')}{again}")
            elif r.get("event") == "end":
                self.ends[n] = r
                code = r.get("code")
                if isinstance(code, int) and interrupted(code):
                    then = ("Ray retries it" if n < self.max_attempts
                            else "no retries left")
                    lines.append(f"{self.name}: attempt {n} stopped: the training process "
                                 f"exited with status {code}; {then}")
        return lines

    def attempts(self) -> int:
        return len(self.starts)

    def summary(self, seconds: float, attempt: int) -> str:
        """"123 s" or "123 s, 2 attempts": from the first attempt's start to the last one's
        end (the waits between attempts included); the last attempt's own `seconds` where
        no attempt lines could be read (a workdir the driver does not share)."""
        if self.starts and self.ends:
            seconds = (max(r["time"] for r in self.ends.values())
                       - min(r["time"] for r in self.starts.values()))
            attempt = max(attempt, self.attempts())
        return f"{seconds:.0f} s" + (f", {attempt} attempts" if attempt > 1 else "")


def reachable(address: str) -> None:
    """A one-line error for a Ray address nothing listens on (ray.init would retry for
    minutes)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except ValueError:
        raise SystemExit(f"error: --ray_address={address} is not host:port or auto") from None
    except OSError as e:
        raise SystemExit(f"error: nothing answers at --ray_address={address} ({e.strerror or e}):"
                         " start the cluster there (ray start --head), or pass auto on one of "
                         "its nodes, or leave --ray_address out for a local Ray") from None


def failure(job, error: Exception, cmd: Command) -> str:
    """Why an array task ended without finishing its run, in one line: the run's exit status
    (from SlurmTask's error in submitit's trace; missing where the task itself was killed
    before it could report), Slurm's state (when sacct knows it), the run's last line (its
    stdout.log), and what to do."""
    found = re.search(r" exited with status (-?\d+): see ", str(error))
    status = f"the run exited with status {found[1]}; " if found else ""
    try:
        state = job.state  # CANCELLED, FAILED, TIMEOUT, ... (UNKNOWN without accounting)
    except Exception:  # noqa: BLE001 - status lookups may fail in many ways
        state = "UNKNOWN"
    last = ""
    log = os.path.join(cmd.workdir, "stdout.log")
    if os.path.exists(log):
        with open(log, errors="replace") as f:
            lines = [ln.strip() for ln in f if ln.strip()]
        last = lines[-1] if lines else ""
    detail = last.split(": resume with")[0] or (str(error).strip().splitlines() or ["?"])[-1]
    if found and not interrupted(int(found[1])):  # the run failed by itself (exit 2-4)
        then = f"it failed by itself: see {log}"
    elif os.path.exists(os.path.join(cmd.workdir, "checkpoint.pt")):
        then = "rerun the same command to resume it from its checkpoint"
    else:
        then = "rerun the same command to start it again (it wrote no checkpoint yet)"
    return f"{status}Slurm state {state}; the run's last line: {detail[:200]}; {then}"


def wait_released(cmds: list[Command], timeout: float = STOP_GRACE_S + 15) -> None:
    """Waits until no run of `cmds` holds its workdir (a second Ctrl-C stops waiting)."""
    deadline = time.time() + timeout
    try:
        while any(locked(c.workdir) for c in cmds) and time.time() < deadline:
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        pass


class _QuietSacct:
    """A filter on submitit's logger: without Slurm accounting every poll of `--wait` fails to
    call sacct and submitit warns twice ("Bypassing sacct error"); the states then come from
    the task's own files, so one note replaces them all."""

    def __init__(self):
        self.noted = False

    def filter(self, record) -> bool:
        if "Bypassing sacct error" not in record.getMessage():
            return True
        if not self.noted:
            self.noted = True
            print("note: sacct fails here (no Slurm accounting, which the sweep does not need); "
                  "submitit reads the tasks' states from their files instead", flush=True)
        return False


class _QuietCheckOutput:
    """subprocess, whose check_output sends the child's stderr to /dev/null unless told: for
    submitit's sacct calls, whose "Slurm accounting storage is disabled" on every poll would
    reach the terminal (the failure itself still arrives, as the warning _QuietSacct notes)."""

    def __getattr__(self, name):
        return getattr(subprocess, name)

    @staticmethod
    def check_output(*args, **kwargs):
        kwargs.setdefault("stderr", subprocess.DEVNULL)
        return subprocess.check_output(*args, **kwargs)


def quiet_sacct() -> _QuietSacct:
    """Installs `_QuietSacct` on submitit's logger and `_QuietCheckOutput` in its status
    poller (once); returns the filter."""
    import logging

    try:
        from submitit.core import core

        if not isinstance(core.subprocess, _QuietCheckOutput):
            core.subprocess = _QuietCheckOutput()
    except ImportError:  # (the filter alone is harmless)
        pass
    log = logging.getLogger("submitit")
    for f in log.filters:
        if isinstance(f, _QuietSacct):
            return f
    f = _QuietSacct()
    log.addFilter(f)
    return f


class SlurmBackend:
    """submitit job arrays, one array task per run (runs on CUDA in an array with one GPU
    per task). `cluster="local"` runs the array on this machine (submitit's LocalExecutor).
    Returns after submitting, or with `wait` once every task has ended."""

    def __init__(self, folder: str, cluster: str, partition: str | None, time_min: int,
                 mem_gb: float, cpus: int, array_parallelism: int,
                 params: dict[str, str], timeouts: int, wait: bool):
        self.folder, self.cluster, self.partition = folder, cluster, partition
        self.time_min, self.mem_gb, self.cpus = time_min, mem_gb, cpus
        self.array_parallelism, self.params = array_parallelism, params
        self.timeouts, self.wait = timeouts, wait

    def executor(self, gpus: int):
        import submitit

        ex = submitit.AutoExecutor(folder=self.folder, cluster=self.cluster,
                                   slurm_max_num_timeout=self.timeouts,
                                   local_max_num_timeout=self.timeouts)
        ex.update_parameters(name=SLURM_JOB_NAME, timeout_min=self.time_min, mem_gb=self.mem_gb,
                             cpus_per_task=self.cpus, gpus_per_node=gpus,
                             slurm_partition=self.partition,
                             slurm_array_parallelism=self.array_parallelism,
                             slurm_signal_delay_s=SIGNAL_DELAY_S,
                             slurm_additional_parameters=self.params or None)
        return ex

    def run(self, cmds: list[Command]) -> list[int] | None:
        import cloudpickle

        _pickle_by_value(cloudpickle)
        jobs = [None] * len(cmds)
        for gpus in (0, 1):
            idx = [i for i, c in enumerate(cmds) if c.wants_cuda() == bool(gpus)]
            if not idx:
                continue
            array = self.executor(gpus).map_array(SlurmTask(), [cmds[i] for i in idx])
            for i, job in zip(idx, array):
                jobs[i] = job
                record_submission(cmds[i].workdir, job.job_id, self.cluster, self.folder)
            ids = sorted({j.job_id.split("_")[0] for j in array})  # one id per Slurm array
            runs = f"{len(idx)} run{'' if len(idx) == 1 else 's'}"
            print(f"submitted {runs}{' with a GPU each' if gpus else ''}: job "
                  f"{', '.join(ids)} (submitit's files in {self.folder})", flush=True)
        if not self.wait:
            print("the runs go on without this command: see them with the same command and "
                  "--status", flush=True)
            return None
        codes = []
        quiet_sacct()
        try:
            for cmd, job in zip(cmds, jobs):
                try:
                    job.result()
                    codes.append(0)
                    print(f"finished {cmd.name}", flush=True)
                except Exception as e:  # submitit re-raises the task's error as text
                    codes.append(1)
                    print(f"FAILED {cmd.name}: {failure(job, e, cmd)}", flush=True)
        except KeyboardInterrupt:
            print("stopped waiting: the array goes on (scancel it to stop the runs; each "
                  "stays resumable)", flush=True)
            raise
        return codes


def record_submission(workdir: str, job_id: str, cluster: str, folder: str) -> None:
    """Writes <workdir>/slurm.json: which array task runs the run (what --status asks squeue
    and sacct about). A later submission of the same run replaces it."""
    os.makedirs(workdir, exist_ok=True)
    tmp = os.path.join(workdir, SLURM_RECORD + ".tmp")
    with open(tmp, "w") as f:
        json.dump({"job_id": job_id, "cluster": cluster, "folder": folder,
                   "submitted": time.time()}, f)
    os.replace(tmp, os.path.join(workdir, SLURM_RECORD))


def submitted_job(workdir: str) -> str | None:
    """The Slurm job id ("1234_5") of the run's last submission to a real Slurm, or None."""
    try:
        with open(os.path.join(workdir, SLURM_RECORD)) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("cluster") != "slurm":
        return None  # never submitted, or to submitit's local executor (its ids are pids)
    job_id = record.get("job_id")
    return job_id if isinstance(job_id, str) and job_id else None


@dataclasses.dataclass(frozen=True)
class QueueState:
    """What squeue (or, for a job that left the queue, sacct) says of one array task."""

    job_id: str
    state: str  # Slurm's: PENDING, RUNNING, FAILED, ... ("CANCELLED by 0" -> CANCELLED)
    node: str = ""
    reason: str = ""  # why it is pending (Priority, Resources, BeginTime, JobHeldUser, ...)
    restarts: int = 0  # times Slurm requeued it (squeue's RestartCnt)

    LIVE = {"RUNNING": "running", "COMPLETING": "running", "CONFIGURING": "running",
            "SIGNALING": "running", "STAGE_OUT": "running", "RESIZING": "running",
            "PENDING": "pending", "REQUEUED": "requeued", "REQUEUE_HOLD": "requeued",
            "REQUEUE_FED": "requeued", "SPECIAL_EXIT": "requeued", "SUSPENDED": "suspended",
            "STOPPED": "suspended", "RESV_DEL_HOLD": "pending"}

    def live(self) -> str | None:
        """The run's state while Slurm still has its task: running, pending, requeued (a
        pending task Slurm has requeued before) or suspended; None once the task ended."""
        word = self.LIVE.get(self.state)
        return "requeued" if word == "pending" and self.restarts > 0 else word

    def detail(self) -> str:
        """The slurm column of a --status row: "12_3 on node7", "12_3 (Priority)",
        "12_3 requeued 1x (BeginTime)", "12_3 FAILED"."""
        parts = [self.job_id]
        if self.live() is None:
            parts.append(self.state)
        if self.node and self.live() == "running":
            parts.append(f"on {self.node}")
        if self.restarts:
            parts.append(f"requeued {self.restarts}x")
        if self.reason and self.reason != "None" and self.live() in ("pending", "requeued"):
            parts.append(f"({self.reason})")
        return " ".join(parts)


def _ask(argv: list[str]) -> list[list[str]]:
    """One squeue/sacct call: its '|'-separated lines, [] where it is missing, fails or
    hangs (no controller, accounting disabled): --status then shows what the files say."""
    if shutil.which(argv[0]) is None:
        return []
    try:
        p = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                           timeout=QUEUE_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return []
    if p.returncode != 0:
        return []
    return [[x.strip() for x in ln.split("|")] for ln in p.stdout.splitlines() if ln.strip()]


def slurm_states(workdirs: list[str]) -> dict[str, QueueState]:
    """{workdir: QueueState} for the runs whose last submission Slurm still knows: one
    squeue call for the whole grid (its arrays' tasks, one a line), then one sacct call for
    the tasks squeue no longer lists (sacct needs Slurm accounting). Nothing is asked when
    no run was submitted to Slurm."""
    wanted = {}  # job id -> workdir
    for wd in workdirs:
        job_id = submitted_job(wd)
        if job_id is not None:
            wanted[job_id] = wd
    if not wanted:
        return {}

    def arrays(ids) -> str:  # "12_3" -> "12": one id per array, all its tasks
        return ",".join(sorted({i.split("_")[0] for i in ids}, key=lambda a: (len(a), a)))

    found: dict[str, QueueState] = {}
    # (a task of another name is not ours: an id Slurm gave again, e.g. a cluster reinstalled)
    for row in _ask(["squeue", "-h", "-r", "-j", arrays(wanted), "-O",
                     "JobArrayID:|,Name:|,State:|,NodeList:|,Reason:|,RestartCnt:"]):
        if len(row) >= 6 and row[0] in wanted and row[1] == SLURM_JOB_NAME and row[2]:
            restarts = int(row[5]) if row[5].isdigit() else 0
            found[row[0]] = QueueState(row[0], row[2], row[3], row[4], restarts)
    gone = [i for i in wanted if i not in found]
    if gone:
        for row in _ask(["sacct", "-n", "-P", "-X", "-j", arrays(gone), "-o",
                         "JobID,JobName,State,NodeList"]):
            if (len(row) >= 4 and row[0] in gone and row[0] not in found
                    and row[1] == SLURM_JOB_NAME and row[2]):
                node = "" if row[3] in ("", "None assigned") else row[3]
                found[row[0]] = QueueState(row[0], row[2].split()[0], node)
    return {wanted[i]: s for i, s in found.items()}
