r"""Trains one agent on one dm_control (or Gymnasium MuJoCo) task.

  ./run python -m ira.main --config=configs/cheetah.py                 # IRA on cheetah-run
  ./run python -m ira.main --config=configs/cheetah.py:td3 --seed=1    # TD3 (any algorithm)
  ./run python -m ira.main --config=configs/walker.py --config.ira.k=5 --config.num_steps=100000
  ./run python -m ira.main --config=configs/gym/halfcheetah.py         # Gymnasium's HalfCheetah

From the repository root; `./run` runs the command in the project's .venv (made on first use).

Run-level settings are flags; everything about the algorithm and the task is in the
config, overridable as --config.a.b=value. Starting on a workdir that holds a checkpoint
resumes it (pass --fresh to start over; the old files are moved aside, never deleted).
"""

from __future__ import annotations

import os
import signal
import sys
import time

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Path to a config file, optionally with :algorithm (e.g. "
    "configs/cheetah.py:td3). Override fields with --config.a.b=value.", lock_config=True)
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run directory. Default: runs/<domain>-<task>/<algorithm>/seed<seed>.")
_SEED = flags.DEFINE_integer("seed", 0, "Seeds the networks, the replay sampling, the "
                             "exploration and both environments.")
_DEVICE = flags.DEFINE_enum("device", "auto", ["auto", "cpu", "cuda"],
                            "auto: CUDA when available, else CPU.")
_THREADS = flags.DEFINE_integer(
    "threads", 1, "torch intra-op threads. One is fastest on small networks, alone and beside "
    "other work (bench/threads.md); 0: torch's default (all cores).")
_FRESH = flags.DEFINE_bool("fresh", False, "Start over even if the workdir holds a checkpoint "
                           "(existing files are moved to <workdir>/previous-<time>/).")


# dm_control seeds its tasks' RandomState (unsigned 32-bit) with the seed and, for the
# evaluation environment, the seed + loop.EVAL_SEED_OFFSET (10000).
MAX_SEED = 2**32 - 1 - 10_000


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def _say(message: str, final: bool = False) -> None:
    """A line on stderr, printed through the progress bar when one is up (not glued to it);
    `final`: the process exits next, so the bar is closed first and the line comes last."""
    logger = sys.modules.get("ira.logger")  # not imported yet: no bar, and no torch import
    if logger is None:
        print(message, file=sys.stderr, flush=True)
    else:
        logger.print_line(message, final=final)


def _fail(message: str, status: int = 2) -> None:
    _say(f"error: {message}", final=True)
    sys.exit(status)


_HELP_FLAGS = ("--help", "-h", "-?", "--helpshort", "--helpfull")


def _print_help(full: bool) -> None:
    print(__doc__.strip() + "\n")
    print(flags.FLAGS.get_help() if full else flags.FLAGS.main_module_help())
    print("\nConfig fields, their defaults and comments: configs/base.py (override any as "
          "--config.a.b=value).")


def _parse_flags(argv: list[str]) -> list[str]:
    asked = [a for a in argv[1:] if a in _HELP_FLAGS]
    if asked:  # absl's own --help exits with status 1
        _print_help(full="--helpfull" in asked)
        sys.exit(0)
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        msg = str(e).splitlines()[0]
        if "config" in msg:
            msg += " (the fields and their types are in configs/base.py)"
        _fail(msg)
    except (AttributeError, KeyError) as e:  # ml_collections: an override of an unknown key
        key = str(e).strip("\"'")
        culprit = next((a for a in argv if a.startswith("--config.") and key in a), key)
        _fail(f"unknown config key in {culprit}: check its spelling against configs/base.py")
    return []


LOCK_NAME = ".lock"
_EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


class _StopNow(BaseException):
    """A second SIGINT/SIGTERM: leave at once (the last checkpoint is intact)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _install_stop_handlers(trainer_box: list) -> None:
    """SIGINT/SIGTERM: the trainer checkpoints after the current step and stops; a second
    one (or one before training started) stops at once."""

    def second(signum, frame):
        raise _StopNow(signum)

    def first(signum, frame):
        trainer = trainer_box[0] if trainer_box else None
        if trainer is None:
            raise _StopNow(signum)
        trainer.request_stop(signum)
        _say(f"{signal.Signals(signum).name}: writing a checkpoint after this step (again to "
             "quit at once; the last checkpoint stays intact)")
        signal.signal(signal.SIGINT, second)
        signal.signal(signal.SIGTERM, second)

    signal.signal(signal.SIGINT, first)
    signal.signal(signal.SIGTERM, first)


def _lock(workdir: str):
    """Holds an exclusive lock on the workdir for the life of the process."""
    import fcntl

    f = open(os.path.join(workdir, LOCK_NAME), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise UsageError(f"another process is training in {workdir}: wait for it, or pass "
                         "another --workdir") from None
    return f


def _check_writable(workdir: str) -> None:
    try:
        os.makedirs(workdir, exist_ok=True)
        probe = os.path.join(workdir, f".write-test-{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"cannot write to workdir {workdir!r} ({e.strerror}): pass a writable "
                         "--workdir") from None


_RUN_FILES = ("checkpoint.pt", "checkpoint.prev.pt", "metrics.jsonl", "evals.jsonl",
              "config.json", "meta.json", "summary.json", "recording.rrd", "mcap", "recordings",
              "tensorboard", "wandb", "wandb-run-id")


def _is_empty_dir(path: str) -> bool:
    return os.path.isdir(path) and not os.path.islink(path) and not os.listdir(path)


def _move_aside(workdir: str) -> str | None:
    """Moves an earlier run's files into previous-<time>/; empty directories (an mcap/
    made for a run that never recorded) are no earlier run's files and stay. On a failure
    everything moved so far goes back and no previous-<time>/ is left behind."""
    present = [n for n in os.listdir(workdir) if (n in _RUN_FILES or n.startswith("recording"))
               and not _is_empty_dir(os.path.join(workdir, n))]
    if not present:
        return None
    dest = os.path.join(workdir, time.strftime("previous-%Y%m%d-%H%M%S"))
    moved: list[str] = []
    try:
        os.makedirs(dest)
        for name in present:
            os.rename(os.path.join(workdir, name), os.path.join(dest, name))  # no copying
            moved.append(name)
    except OSError as e:
        for name in reversed(moved):
            os.rename(os.path.join(dest, name), os.path.join(workdir, name))
        if os.path.isdir(dest) and not os.listdir(dest):
            os.rmdir(dest)
        raise UsageError(f"cannot move the previous run's {os.path.basename(e.filename or '')} "
                         f"in {workdir} aside into previous-<time>/ ({e.strerror}): make it "
                         "writable (or a plain directory, not a mount point), or pass another "
                         "--workdir; nothing was moved") from None
    return dest


def main(argv: list[str]) -> None:
    del argv
    trainer_box: list = []  # the Trainer, once it exists (for the signal handlers)
    _install_stop_handlers(trainer_box)
    try:
        _main(trainer_box)
    except (_StopNow, KeyboardInterrupt) as e:
        signum = e.signum if isinstance(e, _StopNow) else signal.SIGINT
        note = trainer_box[0].checkpoint_note() if trainer_box else "nothing was trained yet"
        _say(f"stopped at once: {note}", final=True)
        sys.exit(_EXIT_STATUS[signum])


def _main(trainer_box: list) -> None:
    from absl import logging

    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.ERROR)  # dm_control's model-compiler deprecation notes
    if not 0 <= _SEED.value <= MAX_SEED:
        _fail(f"--seed={_SEED.value} is out of range: pass a seed in 0..{MAX_SEED} (the "
              "environments are seeded with it and with it + 10000, unsigned 32-bit)")
    import torch

    from ira import checkpoint as ckpt
    from ira import configlib, runinfo
    from ira.buffers import BufferTooLargeError
    from ira.loop import Interrupted, NonFiniteError, trainer_class, write_json
    from ira.native import NativeBuildError
    from ira.rendering import RenderingUnavailableError

    loaded = _CONFIG.value
    if loaded is None:
        _fail("pass --config=configs/<task>.py (e.g. --config=configs/cheetah.py)")
    try:
        raw_config = loaded.to_dict()
    except OSError as e:  # the config file does not exist or failed to import
        detail = str(e).strip().splitlines()[-1].strip()
        _fail(f"cannot load the config file ({detail}): pass an existing file such as "
              "--config=configs/cheetah.py")
    from ira.sinks import settings as sink_settings

    try:
        logging_settings = sink_settings.read(loaded)
        sink_settings.check_installed(logging_settings)
    except configlib.ConfigError as e:
        _fail(str(e))
    if logging_settings.wants_images:
        from ira.sinks.render import ensure_backend  # must run before dm_control is imported

        try:
            ensure_backend()
        except RenderingUnavailableError as e:
            _fail(str(e))
    else:  # nothing renders: no GL at all, whatever MUJOCO_GL says
        os.environ["MUJOCO_GL"] = "disable"
    if _DEVICE.value == "cuda" and not torch.cuda.is_available():
        _fail("--device=cuda but CUDA is not available: pass --device=cpu or auto")
    device = torch.device("cuda" if _DEVICE.value == "cuda" or (
        _DEVICE.value == "auto" and torch.cuda.is_available()) else "cpu")
    notices: list[str] = []
    try:
        config = configlib.resolve(loaded, device=device.type, notices=notices)
        config = configlib.build_native(config, loaded, device.type, notices)  # the kernel
    except configlib.ConfigError as e:
        _fail(str(e))
    for line in notices:
        print(line, file=sys.stderr, flush=True)
    seed = _SEED.value
    workdir = _WORKDIR.value or os.path.join(
        "runs", f"{config.env.domain}-{config.env.task}", config.algorithm, f"seed{seed}")
    if config.agent.backend == "native" and device.type != "cpu":
        _fail(f"agent.backend=native runs on the CPU, not {device}: pass --device=cpu or "
              "--config.agent.backend=torch")
    if _THREADS.value > 0:
        torch.set_num_threads(_THREADS.value)

    trainer = None
    resume = runinfo.command(drop=("--fresh",))
    try:
        _check_writable(workdir)
        lock = _lock(workdir)  # noqa: F841 - released when the process exits
        ckpt.remove_partial(workdir)
        resume_state = None
        if ckpt.exists(workdir) and not _FRESH.value:
            resume_state = ckpt.load(workdir)
            saved_raw = configlib.with_added_keys(
                configlib.json.loads(resume_state["config_raw"]))
            saved = configlib.with_added_keys(configlib.json.loads(resume_state["config"]))
            diff = configlib.resume_differences(saved_raw, saved, raw_config)
            if diff:
                raise UsageError(
                    f"{workdir} holds a run with a different config ({', '.join(diff)}): use "
                    "the same config to resume, another --workdir, or --fresh")
            # The budget may change on resume; everything else comes from the checkpoint.
            config = configlib.with_budget(saved, config)
            if config.agent.backend == "native" and device.type != "cpu":
                raise UsageError(f"{workdir} holds a run on the native update, which runs on "
                                 f"the CPU, not {device}: resume it with --device=cpu")
        else:
            moved = _move_aside(workdir)
            if moved:
                print(f"moved the previous run's files to {moved}", file=sys.stderr)
        torch.manual_seed(seed)
        from ira import sinks

        start_step = resume_state["run"]["step"] if resume_state is not None else 0
        logger, hooks = sinks.build(config, workdir, seed, start_step=start_step)
        write_json(os.path.join(workdir, "config.json"), config.to_dict())
        meta = runinfo.metadata(seed=seed, device=str(device), workdir=workdir)
        if resume_state is not None:  # keep what the earlier starts of this run ran
            meta["earlier_starts"] = runinfo.earlier_starts(os.path.join(workdir, "meta.json"),
                                                            start_step)
        write_json(os.path.join(workdir, "meta.json"), meta)
        trainer = trainer_class(config)(config, workdir, seed, device, logger, hooks,
                                        raw_config=raw_config)
        trainer_box.append(trainer)
        clock = trainer.clock()
        if resume_state is not None:
            try:
                trainer.load_checkpoint(resume_state)
            except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
                detail = (str(e).splitlines() or [""])[0]
                raise ckpt.CheckpointError(
                    f"checkpoint {ckpt.path_in(workdir)} does not match this run's learner "
                    f"({type(e).__name__}: {detail}): pass --fresh to start over (the old "
                    "files are moved aside)") from None
            clock = trainer.clock()
            logger.text(clock, f"resuming {workdir} from step {clock.step} "
                        f"(frame {clock.frame}, {_count(len(trainer.state.evals), 'evaluation')}; "
                        f"{_update_name(config)})")
        else:
            logger.text(clock, f"training {config.algorithm} on {config.env.domain}-"
                        f"{config.env.task}, seed {seed}, {device} ({_update_name(config)}), "
                        f"into {workdir}")
        summary = trainer.run()
        write_json(os.path.join(workdir, "summary.json"), summary)
        score = summary["score"]
        scored = _count(min(config.score_last_evals, len(trainer.state.evals)), "evaluation")
        logger.text(trainer.clock(), f"done: score (mean of the last {scored}) "
                    f"{'none' if score is None else f'{score:.1f}'}; the run is in {workdir}")
        logger.close()
    except (UsageError, configlib.ConfigError, ckpt.CheckpointError,
            RenderingUnavailableError, BufferTooLargeError, NativeBuildError) as e:
        _fail(str(e))
    except NonFiniteError as e:
        _fail(str(e), status=3)
    except Interrupted as e:
        logger.close()
        clock = trainer.clock()
        _say(f"stopped at step {clock.step} (frame {clock.frame}) with a checkpoint: resume "
             f"with {resume}", final=True)
        sys.exit(_EXIT_STATUS[e.signum])
    except OSError as e:
        if e.errno == 28:  # ENOSPC
            if ckpt.exists(workdir):
                then = "rerun the same command to resume from the last checkpoint"
            else:
                then = ("no checkpoint was written yet, so rerunning the same command starts "
                        "the run over (the files written so far are moved to previous-<time>/)")
            _fail(f"the disk holding {workdir} is full: free space, then {then}", status=4)
        raise
    finally:
        if trainer is not None:
            trainer.close()


def _count(n: int, noun: str) -> str:
    """1 evaluation, 2 evaluations."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _update_name(config) -> str:
    """How the update runs, for the start-up line: e.g. "native update, bf16"."""
    backend = {"native": "native", "torch": "PyTorch"}[config.agent.backend]
    return f"{backend} update, {config.agent.precision}"


def run() -> None:
    app.run(main, flags_parser=_parse_flags)


if __name__ == "__main__":
    run()
