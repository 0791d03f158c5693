"""The pipeline stages, one module each: collect -> subset -> cache-features -> fit-canon ->
fit-head -> eval -> report. Each reads its input artifacts, does its work and writes its output
artifact through the store; stages never call each other.
"""
