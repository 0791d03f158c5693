"""Training an action head on cached features, the parts `stages/fit_head.py` composes (its
docstring states the recipe): the optimisation settings and the checks of every knob (`config`),
typed, normalised batches and the held-out split (`data`), the open-loop validation error
(`validation`), and the seeded, resumable, optionally distributed loop (`loop`). The heads are
`savla_cli.models`; the stage owns the options, the params and the artifact.
"""
