"""Pins of the scripted expert that hold on any machine: its actions along a recorded trajectory.

A closed-loop rollout is not portable: the same seed, layout and code give other trajectories on
another CPU (docs/facts.md, "Reproduction across machines"), so pinning a rollout's action sums
pinned the machine as much as the expert. Here the expert runs with the sim state set, before every
step, to the state a recorded rollout had there (teacher forcing): each action is then a function
of one physics step from a recorded state and the expert's own state, no physics error grows
along the episode, and the actions must equal the recorded ones to round-off on every machine.

Record (overwrites the pins; only when the expert is meant to change):

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python tests/expert_pins.py
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import sys
from pathlib import Path

import numpy as np

PINS = Path(__file__).parent / "data" / "expert_pins"
# (suite, task): demo 0 of `collect`'s seed-0 layouts, done by the pick-and-place expert
TASKS = [("libero_object", 0), ("libero_spatial", 4)]


def pin_path(suite: str, task: int) -> Path:
    return PINS / f"{suite}-{task}.npz"


def demo_env(suite: str, task: int, attempt: int = 0):
    """(env, seed): the env on `collect`'s seed-0 layout of episode `attempt`."""
    from savla_cli.sim import make_env
    from stages.collect import demo_layout, episode_seed

    env = make_env(suite, task, render=False, hard_reset=True)
    seed = episode_seed(0, task, attempt)
    demo_layout(env, seed)
    return env, seed


def closed_loop(suite: str, task: int):
    """The expert's own rollout on demo 0's layout."""
    from savla_cli.sim.expert import ScriptedExpert

    env, seed = demo_env(suite, task)
    try:
        return ScriptedExpert().rollout(env, seed=seed)
    finally:
        env.close()


def forced(suite: str, task: int, states: np.ndarray):
    """The expert on demo 0's layout with the sim state set to `states[t]` (T, n) just before
    its t-th recorded step, so that what it reads before step t + 1 is one physics step from a
    recorded state; returns (Episode, success by the env). The settling no-op steps run as they do."""
    from savla_cli.sim.expert import ExpertConfig, ScriptedExpert

    env, seed = demo_env(suite, task)
    settle = ExpertConfig().settle_steps  # the pick-and-place expert's tasks settle exactly this many
    step, n = env.step, 0

    def forced_step(action, **kw):
        nonlocal n
        if 0 <= n - settle < len(states):
            env.set_state(states[n - settle])
        n += 1
        return step(action, **kw)

    env.step = forced_step
    try:
        ep = ScriptedExpert().rollout(env, seed=seed)
        return ep, env.check_success()
    finally:
        env.close()


def record() -> None:
    """Record each task's closed-loop states, then the actions the forced expert takes on them."""
    PINS.mkdir(parents=True, exist_ok=True)
    for suite, task in TASKS:
        ep = closed_loop(suite, task)
        assert ep.success, (suite, task, ep.reason)
        states = ep.states
        fep, ok = forced(suite, task, states)
        assert ok and fep.steps == ep.steps, (suite, task, fep.steps, ep.steps)
        drift = float(np.abs(fep.actions - ep.actions).max())
        path = pin_path(suite, task)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, states=states, actions=fep.actions)
        tmp.replace(path)
        print(f"{suite} {task}: {ep.steps} steps, forced vs closed-loop actions max |diff| {drift:.2e} -> {path}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    record()
