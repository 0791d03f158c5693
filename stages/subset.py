"""`subset`: the data-efficiency subsets of the paper (10 % and 25 % of the demos of each task).

Per task the demos are put in one seeded random order that does not depend on the fraction, and
the first max(1, round_half_up(F * n)) are kept; so at one seed the 10 % subset lies inside the
25 % subset, which lies inside the full set, and every method sees the same demos. A subset
copies no data: its index points at the files of the artifact that holds them.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from savla_cli.formats import demos as D
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, BuildContext, Store
from savla_cli.infra.options import options_from

STAGE = "subset"
VERSION = 1


def keep_count(fraction: float, n: int) -> int:
    """round(F * n) with halves rounded up, at least 1."""
    return max(1, min(n, math.floor(fraction * n + 0.5)))


def task_order(seed: int, task: D.TaskDemos) -> list[str]:
    """The seeded order of one task's demos; the subset of any fraction is a prefix of it."""
    key = hashlib.sha256(f"{task.bddl_file_name}|{task.language}|{task.file.name}".encode()).digest()
    rng = np.random.default_rng([seed, int.from_bytes(key[:8], "little")])
    demos = sorted(task.demos, key=D.demo_sort_key)
    return [demos[i] for i in rng.permutation(len(demos))]


def choose(tasks: list[D.TaskDemos], fraction: float, seed: int) -> list[list[str]]:
    out = []
    for t in tasks:
        chosen = task_order(seed, t)[: keep_count(fraction, len(t.demos))]
        out.append(sorted(chosen, key=D.demo_sort_key))
    return out


@dataclass(frozen=True)
class Options:
    """subset's knobs, checked on construction: a bad value raises the one-line UserError naming
    its flag."""

    fraction: float  # of each task's demos, in (0, 1]
    seed: int = 0  # of the per-task demo order

    def __post_init__(self):
        if not (0.0 < self.fraction <= 1.0) or not math.isfinite(self.fraction):
            raise UserError(f"--fraction: {self.fraction} must be in (0, 1], e.g. 0.1 for 10 %")

    def params(self) -> dict:
        """The artifact's hashed params (the fraction as given: 1 and 1.0 hash differently)."""
        return {"fraction": self.fraction, "seed": self.seed}


def run(
    store: Store,
    demos: Artifact,
    options: Options | None = None,
    *,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Build (or find) the subset of `demos`; the knobs are `Options` (given whole, or as keyword
    arguments: run(store, demos, fraction=0.1, seed=0))."""
    opts = options_from(Options, options, knobs, "subset.run")
    tasks = D.load_demos(store, demos)
    chosen = choose(tasks, opts.fraction, opts.seed)

    def work(tmp: Path, ctx: BuildContext) -> dict:
        index = []
        for t, keys in zip(tasks, chosen):
            index.append(dict(t.entry, demos=keys, lengths={k: t.lengths[k] for k in keys if k in t.lengths}))
        D.write_demos_index(tmp, index, parent=demos.id)
        return {
            "tasks": len(tasks),
            "demos": sum(map(len, chosen)),
            "parent_demos": sum(len(t.demos) for t in tasks),
            "per_task": {t.language: len(k) for t, k in zip(tasks, chosen)},
        }

    return store.build(
        STAGE,
        version=VERSION,
        kind=D.KIND,
        params=opts.params(),
        inputs={"demos": demos},
        work=work,
        name=name,
        force=force,
    )
