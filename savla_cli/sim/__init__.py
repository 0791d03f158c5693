"""The simulator layer: LIBERO environments, the virtual scene rotation, the scripted expert.

Importing this package sets `MUJOCO_GL=egl` (headless) and a writable `LIBERO_CONFIG_PATH` when
they are unset, and drops robosuite's "No private macro file found!" import warnings (only
those three lines; its other warnings still show), before anything imports robosuite or
LIBERO. It knows nothing of the models.
"""

import logging
import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LIBERO_CONFIG_PATH", os.path.join(tempfile.gettempdir(), "savla-libero-config"))

_MACRO_WARNINGS = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run: python ",
)


class _NoMacroWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_MACRO_WARNINGS)


_robosuite_logger = logging.getLogger("robosuite_logs")  # robosuite.utils.log_utils' logger name
if not any(isinstance(f, _NoMacroWarnings) for f in _robosuite_logger.filters):
    _robosuite_logger.addFilter(_NoMacroWarnings())

from savla_cli.sim.env import (  # noqa: E402
    CAMERAS,
    SUITES,
    CameraGeometry,
    LiberoEnv,
    Observation,
    make_env,
    task_info,
)

__all__ = ["CAMERAS", "SUITES", "CameraGeometry", "LiberoEnv", "Observation", "make_env", "task_info"]
