"""The expert's stage order from a BDDL goal (no simulator: a stand-in env with regions)."""

from __future__ import annotations

from types import SimpleNamespace

from savla_cli.sim.expert import _ordered


def _env(regions: dict[str, str]):
    sites = {n: SimpleNamespace(parent_name=p) for n, p in regions.items()}
    return SimpleNamespace(raw=SimpleNamespace(env=SimpleNamespace(object_sites_dict=sites)))


def test_close_comes_after_what_is_put_into_it():
    env = _env({"white_cabinet_1_bottom_region": "white_cabinet_1", "microwave_1_heating_region": "microwave_1"})
    drawer = [("close", "white_cabinet_1_bottom_region"), ("in", "akita_black_bowl_1", "white_cabinet_1_bottom_region")]
    assert _ordered(drawer, env) == drawer[::-1]
    door = [("in", "white_yellow_mug_1", "microwave_1_heating_region"), ("close", "microwave_1")]
    assert _ordered(door, env) == door  # the region's parent is what is closed


def test_other_goals_keep_their_bddl_order():
    env = _env({"flat_stove_1_cook_region": "flat_stove_1"})
    goal = [("turnon", "flat_stove_1"), ("on", "moka_pot_1", "flat_stove_1_cook_region")]
    assert _ordered(goal, env) == goal
    goal = [
        ("on", "moka_pot_1", "flat_stove_1_cook_region"),
        ("on", "moka_pot_2", "flat_stove_1_cook_region"),
        ("turnon", "flat_stove_1"),
    ]
    assert _ordered(goal, env) == goal
