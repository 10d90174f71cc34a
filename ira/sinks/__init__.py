"""Builds the logger and its sinks from the config's `logging` section.

Sinks: console (progress bar and summary lines), metrics files (`metrics.jsonl`,
`evals.jsonl`), Rerun (`recording-<segment>.rrd`), MCAP (`mcap/eval-<step>-<i>.mcap`) and,
off by default (requirements-extras.txt), TensorBoard (`tensorboard/`) and W&B (`wandb/`).
The evaluation hooks (`ira/sinks/hooks.py`) feed them with rendered frames, body poses and
retrieval probes. Nothing here imports dm_control: rendering's GL backend is
settled first (`ira/sinks/render.py`).
"""

from __future__ import annotations

import json
import os

from ira.logger import Clock, ConsoleSink, JsonlSink, Logger
from ira.sinks import settings as settings_lib


def run_metadata(config, seed: int, workdir: str) -> dict[str, str]:
    """Config, seed, commit and package versions as MCAP metadata (str -> str)."""
    from ira import runinfo

    meta = runinfo.metadata(seed=seed, workdir=os.path.abspath(workdir))
    out = {k: (v if isinstance(v, str) else json.dumps(v, sort_keys=True))
           for k, v in meta.items()}
    out["config"] = json.dumps(config.to_dict(), sort_keys=True, default=list)
    return out


def build(config, workdir: str, seed: int, start_step: int = 0):
    """Returns (logger, hooks): the sinks the config switches on and the evaluation hooks."""
    from ira.sinks.hooks import EvalHooks

    s = settings_lib.read(config)
    if s.mcap:  # an unwritable mcap/ fails before any file is opened
        from ira.sinks.mcap_sink import check_writable

        check_writable(os.path.join(workdir, "mcap"))
    sinks = [
        ConsoleSink(config.num_steps, start_step, progress=s.progress, every=s.console_every,
                    start_steps=config.start_steps),
        JsonlSink(workdir),
    ]
    hooks = EvalHooks(s, seed)
    notes = []
    if s.wants_images:
        from ira.sinks.render import ensure_backend

        backend = ensure_backend()
        notes.append(f"rendering with MUJOCO_GL={backend.name} ({backend.renderer})")
        if backend.warning:
            notes.append(f"warning: {backend.warning}")
    app_id = f"ira_{config.env.domain}_{config.env.task}_{config.algorithm}"
    if s.rerun or s.mcap:
        meta = run_metadata(config, seed, workdir)
    if s.rerun:
        from ira.sinks.rerun_sink import Layout, RerunSink

        props = {k: meta[k] for k in ("commit", "seed", "started")}
        props["app"] = app_id
        layout = Layout.of(config, s.probes.num if hooks.wants_probes else 0)
        sinks.append(RerunSink(workdir, app_id, s.render.jpeg_quality, layout, scene_source=hooks,
                               properties=props, render=s.render if s.wants_images else None,
                               console_every=s.console_every))
    if s.mcap:
        from ira.sinks.mcap_sink import McapSink

        sinks.append(McapSink(workdir, s.mcap_chunk_size, s.mcap_compression,
                              s.render.jpeg_quality, context=hooks, run_metadata=meta))
    if s.tensorboard.enabled:
        from ira.sinks.tensorboard_sink import TensorBoardSink

        sinks.append(TensorBoardSink(workdir, config.to_dict(), s.tensorboard.video,
                                     context=hooks))
    if s.wandb.enabled:
        from ira.sinks.wandb_sink import WandbSink

        group = f"{config.env.domain}-{config.env.task}/{config.algorithm}"
        sinks.append(WandbSink(workdir, s.wandb, config.to_dict(), name=f"{group}/seed{seed}",
                               group=group, context=hooks))
    for note in notes:  # console only: on resume the other sinks are not truncated yet
        sinks[0].text(Clock(start_step, 0, 0), note)
    return Logger(sinks), hooks
