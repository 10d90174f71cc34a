"""Rendered frames to video files: MP4 through imageio-ffmpeg (its own ffmpeg binary), GIF
through Pillow. Used by the TensorBoard and W&B sinks, `tools/replay_mcap.py export` and
`tools/evaluate.py`."""

from __future__ import annotations

import io
import os

import numpy as np


def episode_fps(steps: list[int], frames_per_step: int, control_timestep: float | None,
                default: float = 10.0) -> float:
    """Frames per simulated second of frames taken at policy steps `steps` (real time): one
    frame every median(diff(steps)) policy steps of frames_per_step x control_timestep s."""
    if control_timestep is None or len(steps) < 2:
        return default
    stride = float(np.median(np.diff(np.asarray(steps, np.float64))))
    seconds = stride * frames_per_step * control_timestep
    return 1.0 / seconds if seconds > 0 else default


def write_mp4(path: str, frames: list[np.ndarray], fps: float) -> None:
    """frames: [H, W, 3] uint8 each (H and W multiples of 8 keep their size; others are
    padded by ffmpeg's macro blocks). Written to `path` + ".tmp" first, then renamed."""
    import imageio.v2 as imageio

    tmp = path + ".tmp.mp4"  # the extension tells imageio the format
    with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7,
                            macro_block_size=8) as w:
        for f in frames:
            w.append_data(np.ascontiguousarray(f))
    os.replace(tmp, path)


def gif_bytes(frames: list[np.ndarray], fps: float) -> bytes:
    """An animated GIF (looping) of frames [H, W, 3] uint8."""
    from PIL import Image

    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    out = io.BytesIO()
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, round(1000 / fps)), loop=0)
    return out.getvalue()


def write_gif(path: str, frames: list[np.ndarray], fps: float) -> None:
    data = gif_bytes(frames, fps)
    with open(path + ".tmp", "wb") as f:
        f.write(data)
    os.replace(path + ".tmp", path)
