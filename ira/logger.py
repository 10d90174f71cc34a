"""One logging interface, several sinks.

The loop and the learner emit plain data to a `Logger`; the logger fans it out to the
sinks the config switched on. A sink implements any of the hooks below (the base class
makes each one a no-op), so the loop never knows which sinks exist:

- `scalars(clock, values)`: a dict of namespaced floats (`train/critic_loss`, `eval/return`);
- `episode(clock, record)`: a finished evaluation episode with its per-step arrays;
- `probe(clock, data)`: retrieval diagnostics for the fixed probe states;
- `text(clock, message)`: a line for humans;
- `progress(clock, status)`: where the run is, about twice a second (the console's bar);
  `status` has the last evaluation return and the score so far (None before any);
- `flush()` / `close()`; `position()` / `truncate(position)` for exact resume;
  `resumed(position)` after every sink was truncated on resume (the checkpoint's position of
  this sink, None when it was not on then): `metrics.jsonl` / `evals.jsonl` then hold exactly
  the rows up to the checkpoint (`jsonl_history`), which a sink that lost them may log again.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import json
import os
import sys
import time
from typing import Any

import numpy as np
import torch

from ira import metric_keys as mk


@dataclasses.dataclass(frozen=True)
class Clock:
    """Where the run is: policy steps, simulator frames, gradient updates, wall time (s)."""

    step: int
    frame: int
    update: int
    wall: float = 0.0


@dataclasses.dataclass
class EpisodeRecord:
    """One evaluation episode, T policy steps.

    obs [T, O], action [T, A], reward [T], discount [T], q [T, E] (online critics at
    (s_t, a_t)), mc_return [T] (discounted Monte-Carlo return from t, with the config's
    discount), and optionally: neighbours [T, K, A], distances [T, K], neighbour_q [T, K]
    (min target-Q), neighbour_opt / neighbour_sub [T] (the learner's own ranking: indices
    of a_opt and a_sub into K, as its update uses them), images (list of (t, [H, W, 3]
    uint8)), body_pos [T, nbody, 3] and body_quat [T, nbody, 4] (wxyz) for the 3D scene.
    """

    index: int  # which evaluation episode of this evaluation (0-based)
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    q: np.ndarray
    mc_return: np.ndarray
    frames_per_step: int
    neighbours: np.ndarray | None = None
    distances: np.ndarray | None = None
    neighbour_q: np.ndarray | None = None
    neighbour_opt: np.ndarray | None = None
    neighbour_sub: np.ndarray | None = None
    images: list[tuple[int, np.ndarray]] = dataclasses.field(default_factory=list)
    body_pos: np.ndarray | None = None
    body_quat: np.ndarray | None = None

    @property
    def length(self) -> int:
        return int(self.reward.shape[0])

    @property
    def total_return(self) -> float:
        return float(self.reward.sum())


class Sink:
    """Base class: every hook is a no-op."""

    def scalars(self, clock: Clock, values: dict[str, float]) -> None: ...

    def episode(self, clock: Clock, record: EpisodeRecord) -> None: ...

    def probe(self, clock: Clock, data: dict[str, Any]) -> None: ...

    def text(self, clock: Clock, message: str) -> None: ...

    def progress(self, clock: Clock, status: dict[str, float | None]) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...

    def position(self) -> Any:
        return None

    def truncate(self, position: Any) -> None: ...

    def resumed(self, position: Any) -> None: ...


def to_float(value: Any) -> float:
    if isinstance(value, torch.Tensor):
        return float(value.detach().cpu())
    return float(value)


class Logger:
    def __init__(self, sinks: list[Sink]):
        self.sinks = list(sinks)

    def scalars(self, clock: Clock, values: dict[str, Any]) -> None:
        floats = {k: to_float(v) for k, v in values.items()}  # one host sync per key here
        for s in self.sinks:
            s.scalars(clock, floats)

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        for s in self.sinks:
            s.episode(clock, record)

    def probe(self, clock: Clock, data: dict[str, Any]) -> None:
        for s in self.sinks:
            s.probe(clock, data)

    def text(self, clock: Clock, message: str) -> None:
        for s in self.sinks:
            s.text(clock, message)

    def progress(self, clock: Clock, status: dict[str, float | None]) -> None:
        for s in self.sinks:
            s.progress(clock, status)

    def flush(self) -> None:
        for s in self.sinks:
            s.flush()

    def close(self) -> None:
        for s in self.sinks:
            s.close()

    def positions(self) -> dict[str, Any]:
        return {type(s).__name__: s.position() for s in self.sinks}

    def truncate(self, positions: dict[str, Any]) -> None:
        for s in self.sinks:
            if type(s).__name__ in positions:
                s.truncate(positions[type(s).__name__])
        for s in self.sinks:
            s.resumed(positions.get(type(s).__name__))


def jsonl_history(workdir: str) -> list[tuple[Clock, dict[str, float]]]:
    """The rows of `metrics.jsonl` and `evals.jsonl` as (clock, values), merged in step order
    (rows of one step in file order, the metrics first); non-finite values back as floats."""

    def rows(name: str):
        path = os.path.join(workdir, name)
        if not os.path.exists(path):
            return []
        out = []
        with open(path, encoding="utf-8") as f:
            for line in f:
                r = json.loads(line)
                clock = Clock(r.pop("step"), r.pop("frame"), r.pop("update"), r.pop("wall"))
                out.append((clock, {k: float(v) for k, v in r.items()}))
        return out

    return list(heapq.merge(rows("metrics.jsonl"), rows("evals.jsonl"),
                            key=lambda row: row[0].step))


class JsonlSink(Sink):
    """Scalars as JSON lines: {"step", "frame", "update", "wall", key: value, ...}.

    Written to `metrics.jsonl`, except `eval/*` rows which go to `evals.jsonl`. Every row
    is flushed, so a killed run loses at most the row being written; `truncate` cuts the
    files back to a checkpoint's positions on resume so no row is duplicated.
    """

    def __init__(self, workdir: str):
        self.paths = {"metrics": os.path.join(workdir, "metrics.jsonl"),
                      "evals": os.path.join(workdir, "evals.jsonl")}
        self.files = {k: open(p, "a", encoding="utf-8") for k, p in self.paths.items()}

    def scalars(self, clock: Clock, values: dict[str, float]) -> None:
        target = "evals" if any(k.startswith(mk.EVAL_PREFIX) for k in values) else "metrics"
        row = {"step": clock.step, "frame": clock.frame, "update": clock.update,
               "wall": round(clock.wall, 3)}
        row.update({k: (v if np.isfinite(v) else str(v)) for k, v in values.items()})
        f = self.files[target]
        f.write(json.dumps(row) + "\n")
        f.flush()

    def flush(self) -> None:
        for f in self.files.values():
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        for f in self.files.values():
            f.close()

    def position(self) -> dict[str, int]:
        for f in self.files.values():
            f.flush()
        return {k: os.path.getsize(p) for k, p in self.paths.items()}

    def truncate(self, position: dict[str, int]) -> None:
        for k, size in position.items():
            f = self.files[k]
            f.flush()
            if os.path.getsize(self.paths[k]) > size:
                f.truncate(size)
            f.seek(0, os.SEEK_END)


class ConsoleSink(Sink):
    """A progress bar and summary lines on stderr.

    The bar moves about twice a second (`progress`). Its rate and ETA come from the
    learning phase only, over the last `RATE_WINDOW` seconds: the random-action steps before
    `start_steps` are many times faster and would make the ETA far too short. It also shows
    the last evaluation return and the run's current score, as the trainer reports them.
    """

    RATE_WINDOW = 120.0  # seconds of (wall, step) samples the rate is measured over

    def __init__(self, total_steps: int, initial_step: int = 0, progress: bool = True,
                 every: int = 10_000, stream=None, start_steps: int = 0):
        self.stream = stream or sys.stderr
        self.every = every
        self.total, self.start_steps = total_steps, start_steps
        self.last_eval: float | None = None
        self.score: float | None = None
        self._samples: collections.deque[tuple[float, int]] = collections.deque()
        self.bar = None
        self._last_print = -1
        if progress:
            from tqdm import tqdm

            tty = hasattr(self.stream, "isatty") and self.stream.isatty()
            # miniters=1: tqdm would otherwise tune how many steps pass between redraws in
            # the fast random phase (hundreds) and then freeze for seconds once learning
            # slows the steps down; mininterval alone keeps the redraws to ~2 a second.
            self.bar = tqdm(total=total_steps, initial=initial_step, unit="step",
                            dynamic_ncols=True, file=self.stream, miniters=1,
                            mininterval=0.5 if tty else 60.0,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}] "
                                       "{postfix}")
        self._step = initial_step

    def rate(self) -> float | None:
        """Learning-phase policy steps per second over the recent window (None: unknown)."""
        if len(self._samples) < 2:
            return None
        (t0, s0), (t1, s1) = self._samples[0], self._samples[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 and s1 > s0 else None

    def status(self) -> str:
        """The bar's right-hand side: rate, ETA, last evaluation and score."""
        parts = []
        if self._step < self.start_steps:
            parts.append(f"random actions until step {self.start_steps}")
        else:
            rate = self.rate()
            if rate is None:
                parts.append("measuring speed")
            else:
                left = max(self.total - self._step, 0) / rate
                parts.append(f"{rate:.1f} steps/s, ETA {_duration(left)}")
        if self.last_eval is not None:
            parts.append(f"last eval {self.last_eval:.1f}")
        if self.score is not None:
            parts.append(f"score {self.score:.1f}")
        return ", ".join(parts)

    def advance(self, step: int, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if step > self.start_steps:
            self._samples.append((now, step))
            while len(self._samples) > 2 and now - self._samples[0][0] > self.RATE_WINDOW:
                self._samples.popleft()
        if self.bar is not None and step > self._step:
            self.bar.update(step - self._step)
        self._step = step

    def progress(self, clock: Clock, status: dict[str, float | None]) -> None:
        self.last_eval, self.score = status.get("last_eval"), status.get("score")
        self.advance(clock.step)
        if self.bar is not None:
            self.bar.set_postfix_str(self.status(), refresh=False)

    def scalars(self, clock: Clock, values: dict[str, float]) -> None:
        self.advance(clock.step)
        if mk.EVAL_RETURN in values:
            self.last_eval = values[mk.EVAL_RETURN]
            self.text(clock, eval_line(clock, values))
        elif summary_due(self.every, clock.step, self._last_print, values):
            self._last_print = clock.step
            self.text(clock, summary_line(clock, values))

    def text(self, clock: Clock, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message, file=self.stream)
        else:
            print(message, file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


SUMMARY_KEYS = (mk.TRAIN_CRITIC_LOSS, mk.TRAIN_ACTOR_LOSS, mk.TRAIN_Q1, mk.TRAIN_EPISODE_RETURN,
                mk.TRAIN_ALPHA, mk.TRAIN_VALUE_LOSS, mk.TRAIN_POLICY_LOSS, mk.TRAIN_APPROX_KL)


def eval_line(clock: Clock, values: dict[str, float]) -> str:
    """The console's line for an evaluation row (also in the Rerun log)."""
    return (f"eval at step {clock.step} (frame {clock.frame}): return "
            f"{values['eval/return']:.1f} +- {values.get('eval/return_std', 0):.1f}")


def summary_due(every: int, step: int, last: int, values: dict[str, float]) -> bool:
    """Whether a training row gets the console's summary line: the first learner row
    (PPO's too) in each `every` steps after the one at step `last`."""
    return bool(every) and step // every != last // every and \
        (mk.TRAIN_CRITIC_LOSS in values or mk.TRAIN_VALUE_LOSS in values)


def summary_line(clock: Clock, values: dict[str, float]) -> str:
    shown = {k.split("/", 1)[1]: v for k, v in values.items() if k in SUMMARY_KEYS}
    return f"step {clock.step}: " + ", ".join(f"{k} {v:.3g}" for k, v in shown.items())


def print_line(message: str, stream=None, final: bool = False) -> None:
    """Prints one line on stderr (or `stream`) without gluing it to a progress bar that is
    up: through tqdm.write (the bar is cleared and redrawn below the line), or, with
    `final` (the process is about to exit), after closing the bars, so the line comes last."""
    stream = stream or sys.stderr
    tqdm_module = sys.modules.get("tqdm")
    bars = list(getattr(getattr(tqdm_module, "tqdm", None), "_instances", ()) or ())
    if not bars:
        print(message, file=stream, flush=True)
    elif final:
        for bar in bars:
            bar.close()
        print(message, file=stream, flush=True)
    else:
        tqdm_module.tqdm.write(message, file=stream)


def _duration(seconds: float) -> str:
    """4521 -> '1:15:21', 75 -> '1:15'."""
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def wall_clock() -> float:
    return time.time()
