"""Simulated robots: Meta-World demonstrations, the training data built from them, and closed-loop evaluation.

Optional: needs the ``sim`` extra (``pip install -e ".[sim]"``: metaworld, MuJoCo). Importing this package sets
``MUJOCO_GL=egl`` (offscreen rendering on CPU) unless the caller chose a backend.
"""

import os

# Before anything imports MuJoCo (metaworld does): its GL backend is chosen once, at import.
os.environ.setdefault("MUJOCO_GL", "egl")
