"""TensorBoard: `<workdir>/tensorboard/events.out.tfevents.<time>.ira.<session>`.

Every scalar row of metrics.jsonl / evals.jsonl becomes one event at step = the policy step,
with the same keys as tags; `clock/frame` and `clock/update` are written once per logged
step, so frames can be read off beside the steps. The resolved config goes in once per
start as hyperparameters (the HPARAMS tab), and a rendered evaluation episode as an
animated GIF (`eval/video`, the IMAGES tab).

Each start of a run writes its own event file in the same logdir (the session number in the
name keeps them in order even within one second). A resumed run first writes a
`SessionLog(START)` at the step after the last one the checkpoint had seen: TensorBoard's
reader then drops the earlier files' events from that step on, the rows the killed process
wrote after its checkpoint, which the resumed run writes again (as `JsonlSink.truncate`
cuts metrics.jsonl back). A run that switches TensorBoard on at a resume gets its rows so
far from metrics.jsonl / evals.jsonl.

The event file is written synchronously and unbuffered (no writer thread) and fsynced at
every checkpoint (`flush`), so everything before a checkpoint is on disk when it is taken.
"""

from __future__ import annotations

import glob
import json
import os
import re
import time
from typing import Any

from ira import metric_keys as mk
from ira.logger import Clock, EpisodeRecord, Sink, jsonl_history
from ira.sinks import video

SUBDIR = "tensorboard"
_SESSION = re.compile(r"events\.out\.tfevents\.(\d+)\.ira\.(\d+)$")


def flat_hparams(config: dict, prefix: str = "") -> dict[str, bool | int | float | str]:
    """The config as TensorBoard hyperparameters: dotted keys, lists and None as strings."""
    out: dict[str, bool | int | float | str] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(flat_hparams(value, f"{prefix}{key}."))
        elif isinstance(value, (bool, int, float, str)):
            out[f"{prefix}{key}"] = value
        else:
            out[f"{prefix}{key}"] = json.dumps(value if not isinstance(value, tuple)
                                               else list(value))
    return out


def sessions(logdir: str) -> list[tuple[int, int, str]]:
    """The event files this sink wrote: (time, session, path), in order."""
    found = []
    for path in glob.glob(os.path.join(logdir, "events.out.tfevents.*")):
        m = _SESSION.search(os.path.basename(path))
        if m:
            found.append((int(m.group(1)), int(m.group(2)), path))
    return sorted(found, key=lambda t: (t[1], t[0]))


class TensorBoardSink(Sink):
    def __init__(self, workdir: str, config: dict, video_enabled: bool = True, context=None):
        """config: the resolved config (plain dict); context: an object whose
        `.control_timestep` (seconds per simulator frame) gives the video's frame rate (the
        evaluation hooks)."""
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.record_writer import RecordWriter

        self._event, self._summary = event_pb2, summary_pb2
        self.logdir = os.path.join(workdir, SUBDIR)
        os.makedirs(self.logdir, exist_ok=True)
        earlier = sessions(self.logdir)
        session = earlier[-1][1] + 1 if earlier else 0
        # Names sort by time first (TensorBoard loads files in name order): never earlier
        # than the last file's, whatever this machine's clock says.
        stamp = max([int(time.time())] + [t for t, _, _ in earlier])
        self.path = os.path.join(self.logdir,
                                 f"events.out.tfevents.{stamp:010d}.ira.{session:04d}")
        # Unbuffered: each event is one write (rows come every few hundred steps), so a killed
        # process leaves every event it wrote in the file.
        self._file = open(self.path, "wb", buffering=0)
        self._writer = RecordWriter(self._file)
        self.config = config
        self.video_enabled = video_enabled
        self.context = context
        self._hparams_written = False
        self._last_step: int | None = None  # the step of the last row (for clock/*)
        self._max_step = -1  # the latest step any event was written at
        self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))

    # ------------------------------------------------------------------ writing
    def _write(self, event) -> None:
        self._writer.write(event.SerializeToString())

    def _summary_event(self, step: int, values: list) -> None:
        self._write(self._event.Event(wall_time=time.time(), step=step,
                                      summary=self._summary.Summary(value=values)))
        self._max_step = max(self._max_step, step)

    def _start(self, step: int) -> None:
        """The config as hyperparameters, once per start, after any purge (`truncate`)."""
        if self._hparams_written:
            return
        from tensorboard.plugins.hparams import summary_v2

        self._hparams_written = True
        summary = summary_v2.hparams_pb(flat_hparams(self.config))
        self._write(self._event.Event(wall_time=time.time(), step=step, summary=summary))

    # ------------------------------------------------------------------ hooks
    def scalars(self, clock: Clock, values: dict[str, float]) -> None:
        self._start(clock.step)
        value = self._summary.Summary.Value
        out = [value(tag=k, simple_value=float(v)) for k, v in values.items()]
        if clock.step != self._last_step:
            out += [value(tag="clock/frame", simple_value=float(clock.frame)),
                    value(tag="clock/update", simple_value=float(clock.update))]
            self._last_step = clock.step
        self._summary_event(clock.step, out)

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        if not self.video_enabled or not record.images or record.index != 0:
            return
        self._start(clock.step)
        steps = [t for t, _ in record.images]
        frames = [img for _, img in record.images]
        fps = video.episode_fps(steps, record.frames_per_step,
                                getattr(self.context, "control_timestep", None))
        h, w = frames[0].shape[:2]
        image = self._summary.Summary.Image(height=h, width=w, colorspace=3,
                                            encoded_image_string=video.gif_bytes(frames, fps))
        self._summary_event(clock.step, [self._summary.Summary.Value(tag=mk.EVAL_VIDEO,
                                                                     image=image)])

    def flush(self) -> None:
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def position(self) -> dict[str, Any]:
        """The latest step written so far: a resume drops the events after it."""
        return {"step": self._max_step}

    def truncate(self, position: dict[str, Any]) -> None:
        """Marks a restart: TensorBoard's reader drops the earlier files' events at steps
        after the checkpoint's (they are logged again)."""
        purge = int(position["step"]) + 1
        self._write(self._event.Event(
            wall_time=time.time(), step=purge,
            session_log=self._event.SessionLog(status=self._event.SessionLog.START)))
        self._max_step = max(self._max_step, purge - 1)

    def resumed(self, position: Any) -> None:
        """A run that switches TensorBoard on at a resume: its rows so far, from the JSONL."""
        if position is None:  # (a START at step 0 first drops any older session's events)
            self._write(self._event.Event(
                wall_time=time.time(), step=0,
                session_log=self._event.SessionLog(status=self._event.SessionLog.START)))
            for clock, values in jsonl_history(os.path.dirname(self.logdir)):
                self.scalars(clock, values)
