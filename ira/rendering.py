"""Choosing MuJoCo's off-screen GL backend before dm_control is imported.

MuJoCo reads `MUJOCO_GL` once, when it is first imported, so the choice has to be made
before anything imports dm_control. Importing `ira` sets a default (EGL) without any
probing and remembers whether the user had chosen one; `select_backend()` is called once
by the binary, before any environment exists, when rendering is on: it respects a
`MUJOCO_GL` the user set, else tries EGL and then OSMesa in a throw-away subprocess (so a
failed attempt cannot poison this process), and fails with a message naming the missing
system package when neither works.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

_PROBE = r"""
import os, sys
os.environ["MUJOCO_GL"] = sys.argv[1]
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
from OpenGL import GL
print((GL.glGetString(GL.GL_RENDERER) or b"?").decode(), flush=True)
ctx.free()
"""

# Debian packages each backend needs (for the error message and the README).
APT_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}

_SOFTWARE_RASTERIZERS = ("llvmpipe", "softpipe", "swrast", "software")


class RenderingUnavailableError(RuntimeError):
    """No off-screen GL backend works on this machine."""


@dataclasses.dataclass(frozen=True)
class Backend:
    name: str  # the MUJOCO_GL value in force
    renderer: str  # GL_RENDERER string reported by the driver
    warning: str | None = None

    @property
    def is_software(self) -> bool:
        return any(s in self.renderer.lower() for s in _SOFTWARE_RASTERIZERS)


def ensure_gl_backend() -> str:
    """Sets MUJOCO_GL=egl unless a backend is chosen already; returns the value in force."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")
    return os.environ["MUJOCO_GL"]


def _probe(name: str, timeout: float = 60.0) -> tuple[bool, str]:
    env = dict(os.environ, MUJOCO_GL=name, MESA_SHADER_CACHE_DISABLE="true")
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE, name], env=env, timeout=timeout,
                             capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        return False, f"{name} probe timed out"
    if out.returncode == 0:
        return True, out.stdout.strip().splitlines()[-1] if out.stdout.strip() else "?"
    lines = (out.stderr or out.stdout).strip().splitlines()
    return False, lines[-1] if lines else f"exit {out.returncode}"


def _has_gpu() -> bool:
    return os.path.exists("/dev/nvidia0") or os.path.exists("/dev/dri/renderD128")


def select_backend() -> Backend:
    """Picks and verifies the backend; must run before dm_control is imported."""
    import ira

    user_choice = ira.USER_MUJOCO_GL
    if "mujoco" in sys.modules and not user_choice:
        raise RuntimeError("select_backend() must run before mujoco is imported")
    candidates = [user_choice] if user_choice else ["egl", "osmesa"]
    failures = []
    for name in candidates:
        ok, info = _probe(name)
        if ok:
            os.environ["MUJOCO_GL"] = name
            ensure_gl_backend()
            backend = Backend(name, info)
            if backend.is_software and _has_gpu():
                backend = dataclasses.replace(
                    backend, warning=f"{name} is using the software rasterizer {info!r} on a "
                    "machine with a GPU: install the GPU vendor's EGL driver for fast rendering")
            elif name == "osmesa" and not user_choice:
                backend = dataclasses.replace(
                    backend, warning=f"EGL failed ({failures[-1]}); rendering with OSMesa")
            return backend
        failures.append(f"{name}: {info}")
    if user_choice:
        hint = APT_PACKAGES.get(user_choice, "the GL libraries for that backend")
        raise RenderingUnavailableError(
            f"MUJOCO_GL={user_choice} does not work here ({failures[0]}): install {hint} "
            "(apt-get install), unset MUJOCO_GL, or turn rendering off with "
            "--config.logging.render.enabled=False")
    raise RenderingUnavailableError(
        "no off-screen GL backend works (" + "; ".join(failures) + "): apt-get install "
        f"{APT_PACKAGES['egl']} (EGL) or {APT_PACKAGES['osmesa']} (OSMesa), or turn "
        "rendering off with --config.logging.render.enabled=False")
