import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
# ... and the scripts the tests start (tools/*.py, `-c` snippets) import this checkout too,
# not the one the shared .venv's editable install points at (./run does the same)
if os.environ.get("PYTHONPATH", "").split(os.pathsep)[0] != ROOT:
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)

# One thread per process, the tests' subprocesses included: the suite runs two workers on
# two cores (pytest-xdist), and a second torch thread beside a busy core makes small products
# many times slower (bench/threads.md).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

import ira  # noqa: E402,F401  (sets MUJOCO_GL before anything imports dm_control)

torch.set_num_threads(1)
