"""The scripted expert's skills in the real LIBERO scenes (slow: each runs the simulator).

One scripted success per skill added after pick-and-place (drawer open, drawer then pick-place,
push, knob, drawer push shut, insertion through a microwave's side and its door pushed shut, and
the LIBERO-10 sequences), each on `collect`'s demo layout of its first measured
attempt and checked by LIBERO's own predicates, and the pick-and-place demos of the tasks covered
before them pinned to the actions they had (same seed, same layout, same actions).
"""

from __future__ import annotations

import numpy as np
import pytest

import libero.libero  # noqa: F401  (a declared dependency: a missing install fails, never skips)

pytestmark = pytest.mark.slow


def _rollout(suite: str, task: int, *, init_state: int | None = None, attempt: int | None = None):
    """The expert on a fixed init state or on `collect`'s demo layout of episode `attempt` (seed 0)."""
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert, plan
    from stages.collect import demo_layout, episode_seed

    env = make_env(suite, task, render=False, hard_reset=True, init_state=init_state)
    try:
        seed = 0
        if attempt is not None:
            seed = episode_seed(0, task, attempt)
            demo_layout(env, seed)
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


@pytest.mark.parametrize(
    "suite,task,steps,action_sum",
    [
        # recorded with the single pick-and-place expert before the skills were split out; Spatial 4
        # re-recorded when LIBERO's reset stopped piling up joint samplers (docs/facts.md, "LIBERO's
        # reset history"): its demo layout moved, the expert did not change
        ("libero_object", 0, 119, [15.782197, 16.807634, -7.491261, 0.454018, 0.548269, -0.050691, 29.0]),
        ("libero_spatial", 4, 372, [22.355111, 17.837654, -32.211927, 1.118857, 7.112647, 10.006284, 10.0]),
    ],
)
def test_pick_place_demos_are_unchanged(suite, task, steps, action_sum):
    ep, stages, _ = _rollout(suite, task, attempt=0)
    assert [s.skill for s in stages] == ["pick_place"]
    assert ep.success and ep.steps == steps
    np.testing.assert_allclose(ep.actions.sum(0), action_sum, atol=1e-5)
