"""IRA (Instant Retrospect Action) and its baselines on the DeepMind Control Suite."""

import os as _os

# MuJoCo fixes its GL backend when first imported, so the default must be in place before
# anything imports dm_control. The user's own choice (if any) is remembered and respected.
USER_MUJOCO_GL = _os.environ.get("MUJOCO_GL")
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("MESA_SHADER_CACHE_DISABLE", "true")  # no shader cache in ~/.cache
