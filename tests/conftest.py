"""Shared test set-up: no network, headless rendering, one thread, and small demo files.

`make_official_file` writes a small file in the official LIBERO demonstration layout (the
format `import-demos` reads and `collect` writes); tests build what they need from it.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):  # `make test` runs two workers: each writes its own LIBERO config
    import tempfile

    os.environ.setdefault(
        "LIBERO_CONFIG_PATH",
        os.path.join(tempfile.gettempdir(), f"savla-libero-config-{os.environ['PYTEST_XDIST_WORKER']}"),
    )

import savla_cli  # noqa: E402, F401  (before numpy: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def make_official_file(
    path: Path,
    *,
    demos: int = 3,
    steps: int = 5,
    size: int = 16,
    seed: int = 0,
    language: str = "pick up the alphabet soup and place it in the basket",
    suite: str = "libero_object",
) -> Path:
    """A LIBERO-layout task file with `demos` demos of `steps` frames each (random but seeded)."""
    from savla_cli.formats.demos import LiberoFileWriter

    rng = np.random.default_rng(seed)
    name = language.replace(" ", "_")
    info = {
        "problem_name": "libero_tabletop_manipulation",
        "domain_name": "robosuite",
        "language_instruction": language,
    }
    with LiberoFileWriter(
        path,
        env_name="Libero_Tabletop_Manipulation",
        problem_info=info,
        bddl_file_name=f"libero/bddl_files/{suite}/{name}.bddl",
        bddl_file_content="(define (problem x))",
        env_args={"type": 1},
    ) as w:
        for i in range(demos):
            t = steps + i  # unequal lengths, as real demos have
            obs = {
                "agentview_rgb": rng.integers(0, 255, (t, size, size, 3), dtype=np.uint8),
                "eye_in_hand_rgb": rng.integers(0, 255, (t, size, size, 3), dtype=np.uint8),
                "ee_pos": rng.normal(size=(t, 3)),
                "ee_ori": rng.normal(size=(t, 3)),
                "ee_states": rng.normal(size=(t, 6)),
                "gripper_states": rng.normal(size=(t, 2)),
                "joint_states": rng.normal(size=(t, 7)),
            }
            w.add_demo(
                f"demo_{i}",
                obs=obs,
                actions=rng.uniform(-1, 1, (t, 7)),
                states=rng.normal(size=(t, 20)),
                robot_states=rng.normal(size=(t, 9)),
                rewards=np.zeros(t),
                dones=np.r_[np.zeros(t - 1), 1],
                init_state=rng.normal(size=20),
                model_file="<mujoco/>",
            )
    return path


def plane_camera(size: int = 32, c_ws=(0.0, 0.0, 0.9)):
    """A synthetic oblique pinhole camera (fovy 45 deg) looking at c_ws on the plane z = c_ws[2]."""
    from savla_cli.canon.homography import PlaneCamera

    c_ws = np.asarray(c_ws, float)
    pos = c_ws + np.array([0.9, 0.0, 0.7])
    fwd = (c_ws - pos) / np.linalg.norm(c_ws - pos)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    f = 0.5 * size / np.tan(np.radians(22.5))
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    return PlaneCamera(
        K=K,
        R_wc=np.stack([right, down, fwd], 1),
        position=pos,
        plane_z=float(c_ws[2]),
        c_ws=c_ws,
        width=size,
        height=size,
    )


@pytest.fixture
def store(tmp_path):
    from savla_cli.infra.store import Store

    return Store(tmp_path / "data")


@pytest.fixture
def official_files(tmp_path):
    """Two task files in the official layout."""
    d = tmp_path / "official"
    d.mkdir()
    return [
        make_official_file(d / "task_a_demo.hdf5", demos=4, seed=1),
        make_official_file(
            d / "task_b_demo.hdf5", demos=10, seed=2, language="pick up the ketchup and place it in the basket"
        ),
    ]


def cli_result(args, capsys) -> tuple[int, str, str]:
    """Run `savla ARGS` in-process: (exit code, stdout, stderr), whether it succeeded or not."""
    from savla_cli.cli import main

    try:
        main(list(args))
        code = 0
    except SystemExit as e:
        code = e.code or 0
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def ok_cli(args, capsys) -> str:
    """Run `savla ARGS` in-process, assert it succeeded, return its stdout."""
    from savla_cli.cli import main

    try:
        main(list(args))
    except SystemExit as e:
        assert (e.code or 0) == 0, capsys.readouterr()
    return capsys.readouterr().out


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
