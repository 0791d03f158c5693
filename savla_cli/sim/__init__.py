"""The simulator layer: LIBERO environments, the virtual scene rotation, the scripted expert.

Importing this package sets `MUJOCO_GL=egl` (headless) and a writable `LIBERO_CONFIG_PATH` when
they are unset, before anything imports robosuite or LIBERO. It knows nothing of the models.
"""

import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LIBERO_CONFIG_PATH", os.path.join(tempfile.gettempdir(), "savla-libero-config"))

from savla_cli.sim.env import (  # noqa: E402
    CAMERAS, SUITES, CameraGeometry, LiberoEnv, Observation, make_env, task_info,
)

__all__ = ["CAMERAS", "SUITES", "CameraGeometry", "LiberoEnv", "Observation", "make_env", "task_info"]
