"""The pipeline stages, one module each: collect -> subset -> cache-features -> fit-canon ->
fit-head -> eval -> report. Each reads its input artifacts, does its work and writes its output
artifact through the store; stages never call each other.

One convention for every stage's knobs: a frozen dataclass `Options` (defaults are the stage's),
which checks itself on construction (`__post_init__` raises the one-line UserError naming the
flag) and whose `params(...)` is what the artifact id hashes, execution-only knobs (workers,
threads, progress) left out; `run(store, <input artifacts>, options=None, *, name=None,
force=False, **knobs)` takes an Options or the same knobs as keywords, never both.
"""

import savla_cli  # noqa: F401  (before any stage imports numpy: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)
