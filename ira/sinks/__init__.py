"""Builds the logger and its sinks from the config's `logging` section."""

from __future__ import annotations

from ira.logger import ConsoleSink, JsonlSink, Logger


def build(config, workdir: str, seed: int, start_step: int = 0):
    """Returns (logger, hooks); hooks (or None) add rendering/3D recording to evaluations."""
    lc = config.logging
    sinks = [
        ConsoleSink(config.num_steps, start_step, progress=lc.progress, every=lc.console_every),
        JsonlSink(workdir),
    ]
    return Logger(sinks), None
