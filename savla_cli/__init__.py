"""savla: symmetry-aware vision-language-action policies for robot manipulation (the SAVLA paper).

The package is the library under the `savla` command: infra (the artifact store and run
plumbing), formats, geometry, policy, train, rollout, report, plans, models, backbones, canon
and sim. Stages live in the top-level `stages/`.
"""

from savla_cli.infra import blas as _blas

_blas.pin()  # before anything imports numpy: one BLAS kernel set on every x86-64 CPU (blas.py)

__version__ = "0.1.0"
