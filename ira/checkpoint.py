"""Atomic checkpoints with no pickle on load.

`save` writes to a temporary file in the same directory, fsyncs it, keeps the previous
checkpoint as `checkpoint.prev.pt`, then renames the new one into place: a kill at any
moment leaves at least one complete checkpoint. `load` uses `torch.load(weights_only=True)`,
which accepts only tensors and plain containers, and turns any failure into
`CheckpointError` with a message that says what to do.
"""

from __future__ import annotations

import json
import os
import random
from typing import Any

import numpy as np
import torch

from ira import faults

NAME = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not match the run."""


def path_in(workdir: str) -> str:
    return os.path.join(workdir, NAME)


def exists(workdir: str) -> bool:
    return os.path.exists(path_in(workdir))


def save(workdir: str, state: dict[str, Any]) -> str:
    final = path_in(workdir)
    tmp = final + f".tmp{os.getpid()}"
    faults.disk_full_if("disk_full")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    faults.kill_if("checkpoint_write", truncate=tmp)
    if os.path.exists(final):
        prev = os.path.join(workdir, PREVIOUS)
        if os.path.exists(prev):
            os.remove(prev)
        os.link(final, prev)
    os.replace(tmp, final)
    dir_fd = os.open(workdir, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return final


def remove_partial(workdir: str) -> None:
    """Deletes temporary files left by a write that was killed."""
    for name in os.listdir(workdir):
        if name.startswith(NAME + ".tmp"):
            os.remove(os.path.join(workdir, name))


REQUIRED_KEYS = ("format", "config", "config_raw", "run", "agent", "replay", "rng")


def _read(path: str) -> dict[str, Any]:
    """The checkpoint at `path`; raises ValueError when it is unreadable or not ours."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure means the file is unusable
        raise ValueError(f"corrupt or truncated ({type(e).__name__})") from None
    if not isinstance(state, dict):
        raise ValueError(f"not an ira checkpoint (a {type(state).__name__})")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise ValueError(f"not an ira checkpoint (no {', '.join(missing)})")
    wrong = _wrong_types(state)
    if wrong:
        raise ValueError(f"not an ira checkpoint ({'; '.join(wrong)})")
    return state


# What each field holds: a type (or types) per key, for the top level and the run counters.
_TYPES = {"format": int, "config": str, "config_raw": str, "run": dict, "agent": dict,
          "replay": (dict, type(None)), "rng": dict}
_RUN_TYPES = {"step": int, "frame": int, "episode": int, "evals": list,
              "wall_offset": (int, float)}


def _wrong_types(state: dict[str, Any]) -> list[str]:
    """Fields whose type is not what `Trainer.save_checkpoint` writes, as "<key> is a <type>"."""
    def check(d: dict, types: dict, prefix: str = "") -> list[str]:
        out = []
        for key, want in types.items():
            value = d.get(key)
            if isinstance(value, bool) or not isinstance(value, want):
                name = type(value).__name__
                out.append(f"{prefix}{key} is {'an' if name[0] in 'aeiou' else 'a'} {name}")
        return out

    wrong = check(state, _TYPES)
    for key in ("config", "config_raw"):
        if isinstance(state[key], str):
            try:
                parsed = json.loads(state[key])
            except ValueError:
                parsed = None
            if not isinstance(parsed, dict):
                wrong.append(f"{key} is not a JSON object")
    if isinstance(state["run"], dict):
        wrong += check(state["run"], _RUN_TYPES, "run.")
    return wrong


def load(workdir: str) -> dict[str, Any]:
    """The workdir's checkpoint; `CheckpointError` saying what to do when it is unusable."""
    path = path_in(workdir)
    try:
        return _read(path)
    except ValueError as e:
        problem = str(e)
    prev = os.path.join(workdir, PREVIOUS)
    if os.path.exists(prev):
        try:
            _read(prev)
        except ValueError as e:
            hint = (f"{prev} is unusable too ({e}): pass --fresh to start over (the old "
                    "files are moved aside)")
        else:
            hint = f"restore the previous one (mv {prev} {path}) or pass --fresh"
    else:
        hint = "pass --fresh to start over (the old files are moved aside)"
    raise CheckpointError(f"checkpoint {path} is {problem}: {hint}")


def load_file(path: str) -> dict[str, Any]:
    """A checkpoint file given by its path (tools); `CheckpointError` when it is unusable."""
    try:
        return _read(path)
    except ValueError as e:
        raise CheckpointError(f"{path} is {e}: pass a run directory or its checkpoint.pt "
                              f"(or {PREVIOUS})") from None


# ---------------------------------------------------------------- RNG states as plain data
def _plain(value: Any) -> Any:
    """numpy arrays -> tensors, tuples -> lists, recursively (weights_only-safe)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def global_rng_state() -> dict[str, Any]:
    return {"python": _plain(random.getstate()),
            "numpy": _plain(np.random.get_state(legacy=False)),
            "torch": torch.get_rng_state()}


def set_global_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = dict(state["numpy"])
    np_state["state"] = {"key": np.asarray(np_state["state"]["key"].numpy(), dtype=np.uint32),
                         "pos": int(np_state["state"]["pos"])}
    np.random.set_state(np_state)
    torch.set_rng_state(state["torch"])


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    return _plain(rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state


def random_state_to_plain(rs: np.random.RandomState) -> list:
    return _plain(rs.get_state())


def random_state_from_plain(rs: np.random.RandomState, state: list) -> None:
    name, keys, pos, has_gauss, cached = state
    rs.set_state((name, np.asarray(keys.numpy(), dtype=np.uint32), pos, has_gauss, cached))
