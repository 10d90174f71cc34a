"""The `logging` section of the config, read once into plain frozen dataclasses.

Every field is read here, whether or not its sink is on, so the config-coverage test sees
them all and a bad value fails at start-up with a one-line `ConfigError` naming the field,
not half-way through a run.
"""

from __future__ import annotations

import dataclasses
import importlib.util

from ira.configlib import ConfigError

MAX_RENDER_HEIGHT, MAX_RENDER_WIDTH = 480, 640  # the suite's off-screen buffer
COMPRESSIONS = ("zstd", "lz4", "none")
WANDB_MODES = ("online", "offline", "disabled")
# The optional sinks' packages: requirements-extras.txt (docs/recordings.md, "TensorBoard and W&B").
EXTRAS_COMMAND = ".venv/bin/pip install -r requirements-extras.txt -c requirements.lock"


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    enabled: bool
    every_evals: int  # render on evaluations 0, n, 2n, ... of the run
    stride: int  # one frame every `stride` policy steps
    max_frames: int  # clip length in frames
    height: int
    width: int
    camera: int  # MuJoCo camera id; -1 is the free camera
    jpeg_quality: int


@dataclasses.dataclass(frozen=True)
class ProbeSettings:
    num: int  # fixed probe states; 0 turns probes off
    every_evals: int


@dataclasses.dataclass(frozen=True)
class TensorBoardSettings:
    enabled: bool
    video: bool  # the rendered evaluation frames as an animated GIF (images tab)


@dataclasses.dataclass(frozen=True)
class WandbSettings:
    enabled: bool
    project: str
    entity: str | None  # None: the account's default entity
    mode: str  # online | offline (no network; `wandb sync` later) | disabled
    video: bool  # the rendered evaluation frames as an MP4


@dataclasses.dataclass(frozen=True)
class Settings:
    progress: bool
    console_every: int
    record_episodes: int
    rerun: bool
    mcap: bool
    mcap_chunk_size: int
    mcap_compression: str
    scene: bool
    render: RenderSettings
    probes: ProbeSettings
    tensorboard: TensorBoardSettings
    wandb: WandbSettings

    @property
    def wants_images(self) -> bool:
        """Rendering is on and some sink stores the frames."""
        return self.render.enabled and (
            self.rerun or self.mcap or (self.tensorboard.enabled and self.tensorboard.video)
            or (self.wandb.enabled and self.wandb.video and self.wandb.mode != "disabled"))


def _positive(path: str, value, minimum: int = 1) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"logging.{path} must be an integer >= {minimum}, got {value!r}: "
                          f"set --config.logging.{path}")
    return value


def read(config) -> Settings:
    """Reads and checks `config.logging` (a ConfigDict or anything with the same fields)."""
    lc = config.logging
    r, m, p = lc.render, lc.mcap, lc.probes
    render = RenderSettings(
        enabled=bool(r.enabled), every_evals=_positive("render.every_evals", r.every_evals),
        stride=_positive("render.stride", r.stride),
        max_frames=_positive("render.max_frames", r.max_frames),
        height=_positive("render.height", r.height), width=_positive("render.width", r.width),
        camera=r.camera, jpeg_quality=_positive("render.jpeg_quality", r.jpeg_quality))
    if render.height > MAX_RENDER_HEIGHT or render.width > MAX_RENDER_WIDTH:
        raise ConfigError(f"logging.render.height x width must fit the suite's off-screen "
                          f"buffer ({MAX_RENDER_HEIGHT} x {MAX_RENDER_WIDTH}), got "
                          f"{render.height} x {render.width}: lower --config.logging.render."
                          "height/width")
    if render.jpeg_quality > 100:
        raise ConfigError(f"logging.render.jpeg_quality must be in 1..100, got "
                          f"{render.jpeg_quality}: set --config.logging.render.jpeg_quality")
    if not isinstance(render.camera, int) or render.camera < -1:
        raise ConfigError(f"logging.render.camera must be a camera id >= 0 or -1 (free "
                          f"camera), got {render.camera!r}: set --config.logging.render.camera")
    tb, wb = lc.tensorboard, lc.wandb
    if wb.mode not in WANDB_MODES:
        raise ConfigError(f"logging.wandb.mode must be one of {', '.join(WANDB_MODES)}, got "
                          f"{wb.mode!r}: set --config.logging.wandb.mode (offline needs no "
                          "network)")
    if not isinstance(wb.project, str) or not wb.project.strip():
        raise ConfigError(f"logging.wandb.project must be a project name, got {wb.project!r}: "
                          "set --config.logging.wandb.project")
    if wb.entity is not None and (not isinstance(wb.entity, str) or not wb.entity.strip()):
        raise ConfigError(f"logging.wandb.entity must be a W&B user or team name, got "
                          f"{wb.entity!r}: set --config.logging.wandb.entity, or leave it "
                          "unset for your default entity")
    tensorboard = TensorBoardSettings(enabled=bool(tb.enabled), video=bool(tb.video))
    wandb = WandbSettings(enabled=bool(wb.enabled), project=wb.project, entity=wb.entity,
                          mode=wb.mode, video=bool(wb.video))
    compression = m.compression
    if compression not in COMPRESSIONS:
        raise ConfigError(f"logging.mcap.compression must be one of {', '.join(COMPRESSIONS)}, "
                          f"got {compression!r}: set --config.logging.mcap.compression")
    return Settings(
        progress=bool(lc.progress), console_every=lc.console_every,
        record_episodes=_positive("record_episodes", lc.record_episodes),
        rerun=bool(lc.rerun.enabled), mcap=bool(m.enabled),
        mcap_chunk_size=_positive("mcap.chunk_size", m.chunk_size, minimum=1024),
        mcap_compression=compression, scene=bool(lc.scene.enabled), render=render,
        probes=ProbeSettings(num=_positive("probes.num", p.num, minimum=0),
                             every_evals=_positive("probes.every_evals", p.every_evals)),
        tensorboard=tensorboard, wandb=wandb)


def check_installed(settings: Settings) -> None:
    """Raises a one-line ConfigError when a sink is switched on and its optional package
    (requirements-extras.txt) is not installed: at start-up, before the workdir is touched."""
    wanted = [("tensorboard", "logging.tensorboard.enabled", settings.tensorboard.enabled),
              ("wandb", "logging.wandb.enabled", settings.wandb.enabled)]
    for package, flag, enabled in wanted:
        if enabled and not _installed(package):
            raise ConfigError(f"--config.{flag}=True needs the {package} package, which is not "
                              f"installed: {EXTRAS_COMMAND} (or set {flag}=False)")


def _installed(package: str) -> bool:
    try:
        return importlib.util.find_spec(package) is not None
    except ValueError:  # sys.modules[package] is None: an import of it is blocked
        return False
