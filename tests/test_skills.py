"""The scripted expert's skills in the real LIBERO scenes (slow: each runs the simulator).

One scripted success per skill added after pick-and-place (drawer open, drawer then pick-place,
push, knob, drawer push shut, insertion through a microwave's side and its door pushed shut, and
the LIBERO-10 sequences), each on `collect`'s demo layout of its first measured
attempt and checked by LIBERO's own predicates, and the pick-and-place demos of the tasks covered
before them pinned to the actions they had, by forcing the expert along their recorded states
(tests/expert_pins.py: a pin that holds on any machine).
"""

from __future__ import annotations

import numpy as np
import pytest

import libero.libero  # noqa: F401  (a declared dependency: a missing install fails, never skips)
from expert_pins import TASKS, demo_env, forced, pin_path

pytestmark = pytest.mark.slow


def _rollout(suite: str, task: int, *, attempt: int):
    """The expert on `collect`'s demo layout of episode `attempt` (seed 0)."""
    from savla_cli.sim.expert import ScriptedExpert, plan

    env, seed = demo_env(suite, task, attempt)
    try:
        stages = plan(env)
        ep = ScriptedExpert().rollout(env, seed=seed)
        return ep, stages, env.check_success()
    finally:
        env.close()


@pytest.mark.parametrize(
    "suite,task,attempt,skills",
    [
        ("libero_goal", 0, 0, ["open_drawer"]),  # open the middle drawer of the cabinet
        ("libero_goal", 3, 0, ["open_drawer", "pick_place"]),  # open the top drawer and put the bowl inside
        ("libero_goal", 5, 0, ["push"]),  # push the plate to the front of the stove: straight legs, pinched anew
        ("libero_goal", 7, 0, ["turn_on"]),  # turn on the stove
        ("libero_10", 0, 0, ["pick_place", "pick_place"]),  # both the alphabet soup and the tomato sauce in the basket
        ("libero_10", 1, 0, ["pick_place", "pick_place"]),  # two flat boxes between tall cartons, into the basket
        ("libero_10", 3, 0, ["pick_place", "close_drawer"]),  # the bowl in the bottom drawer, pushed shut
        ("libero_10", 2, 0, ["turn_on", "pick_place"]),  # the moka pot by its handle, across the bar
        ("libero_10", 4, 0, ["pick_place", "pick_place"]),  # two mugs, each pinched at the rim away from its handle
        ("libero_10", 5, 0, ["pick_place"]),  # the book turned and leaning into the caddy's back compartment
        ("libero_10", 8, 0, ["pick_place", "pick_place", "turn_on"]),  # both moka pots spread on the stove, on already
        ("libero_10", 9, 0, ["insert", "close_door"]),  # the mug into the microwave by its handle, door pushed shut
    ],
)
def test_new_skill_succeeds_by_the_env_check(suite, task, attempt, skills):
    ep, stages, success = _rollout(suite, task, attempt=attempt)
    assert [s.skill for s in stages] == skills
    assert ep.success and success, ep.reason
    assert ep.actions.shape == (ep.steps, 7) and ep.states.shape[0] == ep.steps


@pytest.mark.parametrize("suite,task", TASKS)
def test_pick_place_demos_are_unchanged(suite, task):
    """The expert, forced along demo 0's recorded states, takes the recorded actions (tests/expert_pins.py).

    The states and actions were recorded on an AVX2 machine (AMD EPYC); an AVX-512 machine gives
    the same actions only with numpy's BLAS kernels pinned to Haswell's, which that machine ran
    (savla_cli/infra/blas.py, test_blas.py; elsewhere the test skips, saying which kernels run):
    unpinned, Object 0 differs at step 38 by 6e-6 and Spatial 4 from step 145 by up to 5e-3
    (docs/facts.md, "Reproduction across machines")."""
    from savla_cli.infra import blas

    if blas.core() != blas.PINNED:
        pytest.skip(f"the pins hold for numpy's {blas.PINNED} BLAS kernels; this process runs {blas.core()}")
    pin = np.load(pin_path(suite, task))
    ep, success = forced(suite, task, pin["states"])
    assert ep.success and success and ep.steps == len(pin["actions"]), ep.reason
    np.testing.assert_allclose(ep.actions, pin["actions"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("suite,task", TASKS)
def test_pick_place_demos_still_succeed_closed_loop(suite, task):
    ep, stages, success = _rollout(suite, task, attempt=0)
    assert [s.skill for s in stages] == ["pick_place"]
    assert ep.success and success, ep.reason
