import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import ira  # noqa: E402,F401  (sets MUJOCO_GL before anything imports dm_control)
