"""Simulator tests: envs of the four suites, camera geometry, the virtual rotation, the expert.

All of them run LIBERO (marked slow); envs are shared per module because creation costs seconds.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import libero.libero  # noqa: E402,F401  (a declared dependency: a missing install fails, never skips)

from savla_cli.infra.errors import UserError  # noqa: E402
from savla_cli.geometry.rotations import rz  # noqa: E402

pytestmark = pytest.mark.slow

THETAS = [-45.0, -30.0, -15.0, -5.0, 5.0, 15.0, 30.0, 45.0]


@pytest.fixture(scope="module")
def object_env():
    from savla_cli.sim import make_env

    env = make_env("libero_object", 0, init_state=0)
    yield env
    env.close()


@pytest.mark.parametrize("suite", ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
def test_env_of_each_suite_resets_steps_and_renders_upright(suite):
    from savla_cli.sim import make_env

    with make_env(suite, 1, init_state=2, image_size=64) as env:
        np.testing.assert_allclose(env.get_state(), env.init_states[2], atol=1e-9)
        obs = env.reset(3, images=True)
        assert obs.state.shape == (8,) and obs.instruction
        assert set(obs.images) == {"agentview", "robot0_eye_in_hand"}
        for _ in range(3):
            obs, reward, done, _ = env.step(np.zeros(7))
        img = env.render("agentview")
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 5
        # Upright: render() is the raw (bottom-up) frame flipped, and in it the support plane in
        # front of the camera is nearer at the bottom rows than at the top rows.
        raw, depth = env.sim.render(camera_name="agentview", width=64, height=64, depth=True)
        np.testing.assert_array_equal(img, raw[::-1])
        upright_depth = depth[::-1]
        assert upright_depth[-4:].mean() < upright_depth[:4].mean()
        # The support plane: floor for LIBERO-Object, a table top (~0.9 or ~0.41 m) elsewhere.
        if suite == "libero_object":
            assert env.plane_z == 0.0
        else:
            assert env.plane_z > 0.3
        assert env.sim._render_context_offscreen.con.offSamples == 0


def test_bad_suite_task_and_init_state_are_one_line_errors():
    from savla_cli.sim import make_env, task_info

    with pytest.raises(UserError, match="unknown suite 'libero_foo'"):
        task_info("libero_foo", 0)
    with pytest.raises(UserError, match=r"task index 10 is out of range for libero_object \(0-9\)"):
        task_info("libero_object", 10)
    with pytest.raises(UserError, match="init-state: index 50"):
        make_env("libero_object", 0, init_state=50)


def test_projection_lands_on_rendered_objects(object_env):
    """K, pose and pixel convention agree with the renderer: the depth buffer at the projected
    pixel of an object's centre is about that object's depth along the optical axis."""
    env = object_env
    env.reset(0)
    g = env.camera_geometry(size=128)
    _, depth = env.sim.render(camera_name="agentview", width=128, height=128, depth=True)
    m = env.sim.model
    extent, near = m.stat.extent, m.vis.map.znear * m.stat.extent
    far = m.vis.map.zfar * m.stat.extent
    z_buf = near / (1 - depth[::-1] * (1 - near / far))  # metric depth, upright
    hits = 0
    for p, _ in env.object_poses().values():
        u, v = np.rint(g.project(p)).astype(int)
        z = g.to_camera(p)[2]
        hits += abs(z_buf[v, u] - z) < 0.06  # within an object's radius of its centre
    assert hits >= len(env.object_poses()) - 1, extent


def test_orbit_keeps_c_ws_fixed_and_images_the_rotated_scene(object_env):
    from savla_cli.sim.rotation import RotatedScene

    env = object_env
    env.reset(0)
    g0 = env.camera_geometry()
    c = env.c_ws
    points = np.stack([p for p, _ in env.object_poses().values()])
    for theta in THETAS:
        scene = RotatedScene(env, theta)
        g = scene.camera_geometry()
        np.testing.assert_allclose(g.project(c), g0.project(c), atol=1e-6)
        rotated = c + (points - c) @ rz(np.radians(theta)).T
        np.testing.assert_allclose(g.project(points), g0.project(rotated), atol=1e-6)
        # the policy sees the objects at their rotated positions
        seen = np.stack([p for p, _ in scene.observe().objects.values()])
        np.testing.assert_allclose(seen, rotated, atol=1e-12)
    RotatedScene(env, 0.0)  # restore the original camera for the other tests
    np.testing.assert_array_equal(env.camera_geometry().position, g0.position)


def test_orbit_is_reapplied_after_reset_and_theta_zero_is_identity(object_env):
    from savla_cli.sim.rotation import RotatedScene

    env = object_env
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(4, 7))

    def rollout(stepper, reset):
        obs = reset()
        out = [obs.state, obs.images["agentview"]]
        for a in actions:
            obs, *_ = stepper(a)
            out += [obs.state, obs.images["agentview"]]
        return out

    plain = rollout(lambda a: env.step(a, images=["agentview"]), lambda: env.reset(0, images=["agentview"]))
    scene = RotatedScene(env, 0.0)
    same = rollout(lambda a: scene.step(a, images=["agentview"]), lambda: scene.reset(0, images=["agentview"]))
    for x, y in zip(plain, same):
        np.testing.assert_array_equal(x, y)

    g0 = env.camera_geometry()
    scene = RotatedScene(env, 30.0)
    scene.reset(0)  # a hard reset rebuilds the model: the orbit must be re-applied
    moved = scene.camera_geometry()
    assert np.linalg.norm(moved.position - g0.position) > 0.1
    np.testing.assert_allclose(moved.project(env.c_ws), g0.project(env.c_ws), atol=1e-6)
    scene.reset(0)
    np.testing.assert_allclose(scene.camera_geometry().position, moved.position, atol=1e-12)

    oracle = RotatedScene(env, 30.0, oracle_view=True)
    obs = oracle.reset(0, images=["agentview"])
    np.testing.assert_array_equal(obs.images["agentview"], plain[1])
    assert oracle.theta == pytest.approx(np.radians(30.0))
    assert not np.allclose(obs.state[:3], plain[0][:3])
    RotatedScene(env, 0.0)


def test_state_and_action_transforms_round_trip_and_commute_with_stepping(object_env):
    from savla_cli.sim.rotation import RotatedScene

    env = object_env
    a = np.array([0.4, -0.7, 0.2, 0.1, -0.2, 0.3, -1.0])
    obs = env.reset(0)
    plain, *_ = env.step(a)
    plain_next = env.get_state()
    for theta in (-40.0, 25.0):
        scene = RotatedScene(env, theta)
        R = rz(np.radians(theta))
        np.testing.assert_allclose(scene.action_to_sim(scene.action_to_policy(a)), a, atol=1e-12)
        s = scene.state_to_policy(obs.state)
        np.testing.assert_allclose(s[:3], env.c_ws + R @ (obs.state[:3] - env.c_ws), atol=1e-12)
        np.testing.assert_allclose(s[6:], obs.state[6:])
        # stepping the rotated scene with the rotated action is stepping the sim with `a`
        scene.reset(0)
        rotated, *_ = scene.step(scene.action_to_policy(a))
        np.testing.assert_allclose(env.get_state(), plain_next, atol=1e-9)
        np.testing.assert_allclose(rotated.state, scene.state_to_policy(plain.state), atol=1e-9)
    RotatedScene(env, 0.0)


@pytest.mark.parametrize(
    "suite,task", [("libero_object", 0), ("libero_spatial", 0), ("libero_goal", 8), ("libero_spatial", 4)]
)  # 4: the bowl in the open drawer
def test_scripted_episode_succeeds_by_the_env_check(suite, task):
    from savla_cli.sim import make_env
    from savla_cli.sim.expert import ScriptedExpert

    # seeded: unseeded, the fixtures stand where numpy's entropy-seeded global RNG puts them, and
    # the expert's grasp in Spatial 4's drawer missed on one such draw (it succeeds on seeds 0-3)
    with make_env(suite, task, init_state=0, render=False, seed=0) as env:
        ep = ScriptedExpert().rollout(env, seed=0)
        assert ep.success and env.check_success(), ep.reason
        assert ep.actions.shape == (ep.steps, 7) and ep.states.shape[0] == ep.steps
        if suite == "libero_object":  # deterministic given seed and init state
            env.reset(0)
            again = ScriptedExpert().rollout(env, seed=0)
            np.testing.assert_array_equal(again.actions, ep.actions)


def test_demo_layouts_stay_away_from_the_fixed_init_states():
    """Spatial 7 starts the bowl on the stove: with hard resets (as `collect` does) its demo
    layouts lie 1-8 cm from the nearest fixed state; a soft reset misplaces the bowl by tens of
    cm and `perturb_layout` refuses it."""
    from savla_cli.sim import make_env
    from savla_cli.sim.layouts import layout_distance, perturb_layout
    from stages.collect import demo_layout

    with make_env("libero_spatial", 7, render=False, hard_reset=True) as env:
        d = demo_layout(env, 3)
        state = env.get_state()
        assert 0.01 <= d <= 0.08
        assert min(layout_distance(env, state, f) for f in env.init_states) == pytest.approx(d)
    with make_env("libero_spatial", 7, render=False, hard_reset=False) as env:
        np.random.seed(3)
        env.reset()
        with pytest.raises(RuntimeError, match="hard_reset=True"):
            perturb_layout(env, np.random.default_rng(3))


def _model_arrays(env) -> dict[str, np.ndarray]:
    m = env.sim.model._model
    out = {}
    for k in dir(m):
        v = getattr(m, k, None) if not k.startswith("_") else None
        if isinstance(v, np.ndarray):
            out[k] = v.copy()
    return out


def test_a_repeated_seeded_reset_gives_the_rebuilds_scene_without_rebuilding():
    """LiberoEnv.reset(init, seed=s) a second time replays the first rebuild's draws on the model
    it has (a soft reset) instead of rebuilding: after another seed's scene, orbit and gripper
    motion ran in between, every model array, the simulation state after four steps and the rotated render
    equal those of a rebuild with seed s."""
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    actions = np.random.default_rng(0).uniform(-1, 1, size=(4, 7))

    def episode(env):
        scene = RotatedScene(env, 15.0)
        scene.reset(0, seed=11)
        for a in actions:
            scene.step(a)
        return _model_arrays(env), env.get_state(), scene.render()

    with make_env("libero_spatial", 0, image_size=32) as env:  # cabinet and stove: fixtures
        first = episode(env)
        scene = RotatedScene(env, -30.0)  # another scene, another orbit, the gripper closing
        scene.reset(3, seed=22)
        for _ in range(3):
            scene.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
        other = _model_arrays(env)
        model = env.sim.model._model
        soft = episode(env)
        assert env.sim.model._model is model  # no rebuild
        env.forget_scenes()
        hard = episode(env)
        assert env.sim.model._model is not model  # a rebuild
    changed = {k for k in other if not np.array_equal(first[0][k], other[k])}
    assert "body_pos" in changed and changed <= {"body_pos", "body_quat", "cam_pos", "cam_quat"}
    assert hard[0].keys() == soft[0].keys()
    for k in hard[0]:
        np.testing.assert_array_equal(soft[0][k], hard[0][k], err_msg=k)
    np.testing.assert_array_equal(soft[1], hard[1])
    np.testing.assert_array_equal(soft[2], hard[2])


def test_a_seeded_rebuild_places_the_scene_whatever_rebuilds_came_before():
    """LIBERO-Spatial 4 opens its cabinet's top drawer in the initial state: LIBERO keeps one more
    OpenCloseSampler per model build, so unpatched, seed 7 rebuilt after two other seeds' rebuilds
    placed the cabinet and the bowls elsewhere than seed 7 rebuilt first (measured: up to 4.2 cm on
    LIBERO-10 3; docs/facts.md, "LIBERO's reset history"). Patched, the rebuild gives the same
    model poses and simulation state, and every build keeps one sampler."""
    from savla_cli.sim import make_env

    def scene(env, seed):
        env.reset(seed=seed)
        return env.sim.model.body_pos.copy(), env.sim.model.body_quat.copy(), env.get_state()

    with make_env("libero_spatial", 4, render=False) as env:
        first = scene(env, 7)
        assert len(env.raw.env.object_property_initializers) == 1
    with make_env("libero_spatial", 4, render=False) as env:
        others = [scene(env, s) for s in (3, 5)]
        after = scene(env, 7)
        assert len(env.raw.env.object_property_initializers) == 1
    assert not np.array_equal(others[0][0], first[0])  # seeds do move the fixtures
    for a, b in zip(first, after):
        np.testing.assert_array_equal(a, b)


def test_libero_paths_are_the_packages_own_and_its_config_folder_is_private(tmp_path, monkeypatch):
    """Security class 4: LIBERO_CONFIG_PATH defaulted to a fixed folder under /tmp that savla never
    created, so anyone who wrote a config.yaml there swapped the init states under an unchanged eval
    id. Now an unset LIBERO_CONFIG_PATH becomes a private folder of the process, and a config.yaml
    that points LIBERO's files elsewhere is refused in one line."""
    import stat
    import subprocess
    import sys

    from savla_cli.infra.errors import UserError
    from savla_cli.sim import env as E

    probe = "import os, savla_cli.sim; p = os.environ['LIBERO_CONFIG_PATH']; print(p, oct(os.stat(p).st_mode & 0o777))"
    environ = {k: v for k, v in os.environ.items() if k != "LIBERO_CONFIG_PATH"}
    out = subprocess.run([sys.executable, "-c", probe], env=environ, capture_output=True, text=True, check=True)
    folder, mode = out.stdout.split()
    assert mode == oct(stat.S_IRWXU) and "savla-libero-config-" in folder and not os.path.exists(folder)  # gone at exit
    (tmp_path / "init_files").mkdir()
    (tmp_path / "config.yaml").write_text(f"init_states: {tmp_path / 'init_files'}\n")
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    with pytest.raises(UserError, match="points LIBERO's init_states at") as e:
        E._check_libero_paths()
    assert "\n" not in str(e.value)
    (tmp_path / "config.yaml").write_text("")  # no overrides: the package's paths
    E._check_libero_paths()
