"""How a stage's `run` takes its knobs: one `Options` dataclass given whole, or its fields as
keyword arguments (`run(store, demos, batch_size=8)`), never both."""

from __future__ import annotations


def options_from(cls, options, knobs: dict, caller: str):
    """`options` if given, else `cls(**knobs)` (which validates them); TypeError if both are given."""
    if options is not None and knobs:
        raise TypeError(f"give {caller} either an Options or keyword knobs, not both")
    return options if options is not None else cls(**knobs)
