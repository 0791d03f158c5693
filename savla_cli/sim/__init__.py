"""The simulator layer: LIBERO environments, the virtual scene rotation, the scripted expert.

Importing this package sets `MUJOCO_GL=egl` (headless) and, when `LIBERO_CONFIG_PATH` is unset, a
private empty folder for it (made by this process with mode 0700, removed at exit): LIBERO reads
path overrides from a config.yaml there, and a fixed folder under /tmp would let anyone who
writes one swap the init states under an unchanged eval id (security class 4; the paths LIBERO
then resolves are checked against the package's own, `env._check_libero_paths`). It also drops
robosuite's "No private macro file found!" import warnings (only those three lines; its other
warnings still show), before anything imports robosuite or LIBERO. It knows nothing of the models.
"""

import atexit
import logging
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
if not os.environ.get("LIBERO_CONFIG_PATH"):
    _private = tempfile.mkdtemp(prefix="savla-libero-config-")  # 0700, ours alone
    atexit.register(shutil.rmtree, _private, True)
    os.environ["LIBERO_CONFIG_PATH"] = _private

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
