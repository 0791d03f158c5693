"""The episodes an eval runs: LIBERO's protocol constants, the plan of (task, angle, seed, init
state), shards and init states.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from savla_cli.infra.errors import UserError


MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


WAIT_STEPS = 10


NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


N_INIT_STATES = 50  # LIBERO's fixed init states per task


@dataclass(frozen=True)
class Episode:
    task: int
    angle: float
    seed: int
    init: int

    def noise_seed(self) -> int:
        key = f"{self.seed}|{self.task}|{self.angle:g}|{self.init}".encode()
        return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def plan(tasks: list[int], angles: list[float], seeds: list[int], init_states) -> list[Episode]:
    """All episodes, grouped by task (one env per task), then angle, seed and init state.
    init_states: the init-state indices of each (task, angle, seed), or a count n (states 0..n-1)."""
    inits = range(init_states) if isinstance(init_states, int) else list(init_states)
    return [Episode(t, float(a), s, i) for t in tasks for a in angles for s in seeds for i in inits]


def parse_shard(spec: str | None) -> tuple[int, int]:
    if not spec:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise UserError(f"--shard: '{spec}' must be i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard: '{spec}' needs 0 <= i < n")
    return i, n


def shard(episodes: list[Episode], i: int, n: int) -> list[Episode]:
    """Episode k goes to shard k mod n: deterministic, balanced over tasks and angles."""
    return episodes[i::n]


def check_init_states(init_states, flag: str = "--init-states") -> list[int]:
    inits = [int(i) for i in init_states]
    if not inits:
        raise UserError(f"{flag}: give at least one init state (indices 0-{N_INIT_STATES - 1})")
    if len(set(inits)) != len(inits):
        twice = next(i for i in inits if inits.count(i) > 1)
        raise UserError(f"{flag}: init state {twice} is given twice; give each once")
    bad = [i for i in inits if not 0 <= i < N_INIT_STATES]
    if bad:
        raise UserError(f"{flag}: {bad} out of range; LIBERO has init states 0-{N_INIT_STATES - 1} per task")
    return sorted(inits)


def eval_init_states(params: dict) -> list[int]:
    """The init states an eval's params run (the default: 0..episodes_per_angle-1)."""
    return list(params.get("init_states") or range(int(params["episodes_per_angle"])))
