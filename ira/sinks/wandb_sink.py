"""Weights & Biases: the scalars of metrics.jsonl / evals.jsonl, the config, the video.

Every scalar row is one `run.log(values | {frame, update}, step=<policy step>)`: the same
keys as the JSONL files, W&B's step axis is the policy step, and `frame` / `update` can be
picked as the x axis in W&B's charts. A rendered evaluation episode goes in as an MP4
(`eval/video`). The resolved config is the run's config.

The run's files are in `<workdir>/wandb/`; its id is generated once (not from any training
RNG) and kept in `<workdir>/wandb-run-id`, so a resumed run logs into the same W&B run.
Online, with `resume="allow"`: W&B keeps its steps increasing and drops rows below its last
step, the rows the killed process logged after its checkpoint, which the resumed run logs
again (identically but for timings). Offline, each start writes its own
`offline-run-<time>-<id>/` with the same id; W&B's service buffers its file and loses what
it had not written when the process is killed (a SIGKILL within seconds of the start lost
all of it here), so each resumed offline start first logs the run's rows up to the
checkpoint again from metrics.jsonl / evals.jsonl: the newest offline directory holds the
whole history (`wandb sync` it; the videos are each session's own). A run that switches
W&B on at a resume gets its history so far the same way, online too.

W&B's console capture and system metrics are off: the progress bar and the loop's speed
stay as they are.
"""

from __future__ import annotations

import os
import uuid
from typing import Any

from ira import metric_keys as mk
from ira.configlib import ConfigError
from ira.logger import Clock, EpisodeRecord, Sink, jsonl_history
from ira.sinks import video

ID_FILE = "wandb-run-id"
SUBDIR = "wandb"


def run_id(workdir: str) -> str:
    """The run's W&B id: the one in <workdir>/wandb-run-id, else a new one written there."""
    path = os.path.join(workdir, ID_FILE)
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            found = f.read().strip()
        if found:
            return found
    new = uuid.uuid4().hex[:12]  # os.urandom: no training RNG is touched
    with open(path + ".tmp", "w", encoding="utf-8") as f:
        f.write(new + "\n")
    os.replace(path + ".tmp", path)
    return new


class WandbSink(Sink):
    def __init__(self, workdir: str, settings, config: dict, name: str, group: str,
                 context=None):
        """settings: `settings.WandbSettings`; config: the resolved config (plain dict);
        context: an object whose `.control_timestep` gives the video's frame rate."""
        import wandb

        self._wandb = wandb
        self.workdir = workdir
        self.settings = settings
        self.context = context
        self.id = run_id(workdir)
        self.media = os.path.join(workdir, SUBDIR, "media-tmp")
        os.makedirs(self.media, exist_ok=True)
        kwargs: dict[str, Any] = dict(
            project=settings.project, entity=settings.entity, mode=settings.mode,
            dir=workdir, id=self.id, name=name, group=group,
            settings=wandb.Settings(console="off", silent=True, x_disable_stats=True,
                                    disable_git=True, disable_code=True))
        if settings.mode == "online":  # offline ignores resume (with a warning)
            kwargs["resume"] = "allow"
        try:
            self.run = wandb.init(**kwargs)
            # Only logging.* may differ on resume; allow_val_change lets them.
            self.run.config.update(config, allow_val_change=True)
        except Exception as e:  # noqa: BLE001 - wandb raises many kinds; all mean "cannot start"
            detail = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ConfigError(
                f"W&B could not start a run ({detail}): log in with `.venv/bin/wandb login`, "
                "or pass --config.logging.wandb.mode=offline (no network; `wandb sync` later), "
                "or --config.logging.wandb.enabled=False") from None

    def scalars(self, clock: Clock, values: dict[str, float]) -> None:
        self.run.log({**values, "frame": clock.frame, "update": clock.update},
                     step=clock.step)

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        if not self.settings.video or not record.images or record.index != 0:
            return
        steps = [t for t, _ in record.images]
        fps = video.episode_fps(steps, record.frames_per_step,
                                getattr(self.context, "control_timestep", None))
        path = os.path.join(self.media, f"eval-{clock.step}.mp4")
        video.write_mp4(path, [img for _, img in record.images], fps)
        self.run.log({mk.EVAL_VIDEO: self._wandb.Video(path, format="mp4")}, step=clock.step)
        os.remove(path)  # W&B copied it into the run's media

    def close(self) -> None:
        if self.run is not None:
            run, self.run = self.run, None
            run.finish()

    def position(self) -> dict[str, Any]:
        return {"id": self.id}

    def resumed(self, position: Any) -> None:
        """Logs the rows up to the checkpoint again (offline, or when W&B was off before)."""
        if position is not None and self.settings.mode == "online":
            return
        for clock, values in jsonl_history(self.workdir):
            self.scalars(clock, values)
