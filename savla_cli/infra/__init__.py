"""The store and run infrastructure every stage and command stands on: the content-hashed artifact
store (`store`) and the software its manifests record (`provenance`), the one error a user sees
(`errors`), how a stage takes its knobs (`options`) and the small argument languages they share
(`specs`), where and in what precision a network runs (`device`), thread counts (`threads`),
numpy's pinned BLAS kernels (`blas`), named wall-time phases (`timing`), training states saved
without pickle (`trainstate`) and terminal output (`ui`). It knows no model, data format or
simulator. This file imports nothing: `savla_cli/__init__.py` imports `infra.blas` before
anything imports numpy.
"""
