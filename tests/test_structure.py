"""The code's structure: stages meet only through artifacts (no stage imports another), and
stages hold no file open after they return or raise."""

from __future__ import annotations

import ast
import gc
from pathlib import Path

import h5py
import pytest

from conftest import make_official_file, plane_camera
from savla_cli.infra.errors import UserError
from stages import cache_features, import_demos
from test_features import C_WS, KW, hand_rerender

STAGES = Path(__file__).resolve().parents[1] / "stages"


def stage_imports(path: Path) -> list[str]:
    """'line: import' for every import of a stage module (`stages`, `stages.x`, or relative) in `path`."""
    bad = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            bad += [
                f"{node.lineno}: import {a.name}"
                for a in node.names
                if a.name == "stages" or a.name.startswith("stages.")
            ]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level > 0 or mod == "stages" or mod.startswith("stages."):
                bad.append(
                    f"{node.lineno}: from {'.' * node.level}{mod} import {', '.join(a.name for a in node.names)}"
                )
    return bad


def test_no_stage_imports_another_stage():
    modules = sorted(STAGES.glob("*.py"))
    assert len(modules) >= 10  # every stage module is looked at
    found = {p.name: stage_imports(p) for p in modules}
    assert not {k: v for k, v in found.items() if v}, (
        f"stages import stages (move shared code to savla_cli/): { {k: v for k, v in found.items() if v} }"
    )


def test_the_import_check_sees_every_form(tmp_path):
    p = tmp_path / "m.py"
    p.write_text(
        "import os\nimport stages.rerender\nfrom stages import collect\nfrom stages.fit_canon import x\n"
        "from . import subset\nfrom .rerender import Rerendered\nfrom savla_cli.formats import demos\n"
        "def f():\n    import stages\n"
    )
    assert [b.split(":")[0] for b in stage_imports(p)] == ["2", "3", "4", "5", "6", "9"]


# ------------------------------------------------------------------ open files


@pytest.fixture
def demos(store, tmp_path):
    d = tmp_path / "official"
    d.mkdir()
    files = [
        make_official_file(d / "a_demo.hdf5", demos=2, steps=6, size=32, seed=1),
        make_official_file(
            d / "b_demo.hdf5",
            demos=2,
            steps=6,
            size=32,
            seed=2,
            language="pick up the ketchup and place it in the basket",
        ),
    ]
    return import_demos.run(store, files)


def open_h5_files() -> list:
    gc.collect()
    return [o for o in gc.get_objects() if isinstance(o, h5py.File) and o.id.valid]


@pytest.fixture
def opened(monkeypatch):
    """Every h5py.File made from here on (kept alive, so an unclosed one stays open and is seen)."""
    made = []
    init = h5py.File.__init__

    def recording_init(self, *a, **k):
        init(self, *a, **k)
        made.append(self)

    monkeypatch.setattr(h5py.File, "__init__", recording_init)
    return made


def assert_all_closed(opened: list, before: list):
    still = [f.filename for f in opened if f.id.valid]
    assert not still, f"left open: {still}"
    assert len(open_h5_files()) == len(before)


def test_cache_features_closes_its_files_on_a_build_a_cache_hit_and_an_early_error(store, demos, opened):
    rr = hand_rerender(store, demos, [0.0, 20.0])
    before = open_h5_files()
    art = cache_features.run(store, demos, **KW, rerendered=rr)  # a build
    assert not art.cached and opened
    assert_all_closed(opened, before)
    opened.clear()
    hit = cache_features.run(store, demos, **KW, rerendered=rr)  # a cache hit (the rerender's c_ws is read)
    assert hit.cached and hit.id == art.id and opened
    assert_all_closed(opened, before)
    geometry = [{"c_ws": C_WS, "camera": plane_camera().to_dict()}] * 2
    errors = [  # each after the rerender's files are open
        (dict(KW, c_ws=[0.1, 0.0, 0.9]), "re-rendered about c_ws"),
        (dict(KW, c_ws=None, geometry=geometry, recipe="consistent", canon=demos), "not a canonicalizer"),
    ]
    for kw, match in errors:
        opened.clear()
        with pytest.raises(UserError, match=match) as e:
            cache_features.run(store, demos, **kw, rerendered=rr)
        assert opened, "the early error came before any file was opened"
        assert_all_closed(opened, before)  # with the traceback (and so run's frame) still alive
        del e
    opened.clear()
    bad = hand_rerender(store, demos, [0.0, 20.0], sign=-1.0)
    with pytest.raises(UserError, match="rotation convention"):  # an error inside the build
        cache_features.run(store, demos, **KW, rerendered=bad)
    assert_all_closed(opened, before)


def test_bad_options_are_one_line_errors_before_any_work():
    with pytest.raises(UserError, match="--dtype"):
        cache_features.Options(token_dtype="int8")
    with pytest.raises(UserError, match="--augment-warped"):
        cache_features.Options(augment_warped=-1)
    with pytest.raises(UserError, match="--consistent-angle"):
        cache_features.Options(consistent_angle="maybe")
    with pytest.raises(TypeError):
        cache_features.Options(no_such_knob=1)


# ------------------------------------------------------------------ one owner per convention


def test_one_canonicalizer_check(store, demos):
    from savla_cli.canon import is_canonicalizer, require_canonicalizer
    from test_features import random_canon

    canon = random_canon(store, plane_camera())
    assert is_canonicalizer(canon) and require_canonicalizer(canon) is canon
    with pytest.raises(UserError, match=r"^--canon: import-demos/.* is not a canonicalizer \(a demos artifact\)"):
        require_canonicalizer(demos)
    empty = store.build("fit-canon", version=1, kind="canon", params={"empty": 1}, inputs={}, work=lambda t, c: {})
    assert not is_canonicalizer(empty)
    with pytest.raises(UserError, match=r"no canon\.json"):
        require_canonicalizer(empty, flag="--canon")


def test_frames_are_read_upright_and_written_bottom_up(store, demos):
    import numpy as np

    from savla_cli.formats import demos as D
    from savla_cli.formats.orientation import bottom_up, upright

    td = D.load_demos(store, demos)[0]
    with td.open() as f:
        stored = f["data/demo_0/obs/agentview_rgb"][()]
        assert np.array_equal(D.frames_upright(f, "demo_0", 2), stored[2][::-1])
        assert np.array_equal(
            D.frames_upright(f, "demo_0", [0, 3], camera="eye_in_hand_rgb"),
            f["data/demo_0/obs/eye_in_hand_rgb"][[0, 3]][:, ::-1],
        )
    assert np.array_equal(bottom_up(upright(stored)), stored)


# ------------------------------------------------------------------ the layout


ROOT = STAGES.parent


def imports_of(path: Path, package: str) -> set[str]:
    """The savla_cli modules `path` imports (lazy imports too), with the packages each runs first."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            names = [".".join(base + [node.module] if node.module else base)]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for n in names:
            parts = n.split(".")
            out |= {".".join(parts[:i]) for i in range(1, len(parts) + 1) if parts[0] == "savla_cli"}
    return out


def test_savla_cli_has_no_import_cycle():
    mods = {}
    for p in (ROOT / "savla_cli").rglob("*.py"):
        parts = p.relative_to(ROOT).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for m, p in mods.items():
        package = m if p.name == "__init__.py" else m.rpartition(".")[0]
        graph[m] = {t for t in imports_of(p, package) if t in mods and t != m and not m.startswith(t + ".")}
    done, path = set(), []

    def visit(m):
        if m in path:
            raise AssertionError(f"import cycle: {' -> '.join(path[path.index(m) :] + [m])}")
        if m not in done:
            path.append(m)
            for t in sorted(graph[m]):
                visit(t)
            path.pop()
            done.add(m)

    for m in sorted(graph):
        visit(m)


def test_the_layout_is_packages_and_flat_stages():
    loose = sorted(p.name for p in (ROOT / "savla_cli").glob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    assert not loose, f"savla_cli/ holds packages only; move {loose} into one"
    nested = sorted(str(p.relative_to(ROOT)) for p in STAGES.rglob("*.py") if p.parent != STAGES)
    assert not nested, f"stages/ is one module per stage (the import check sees only stages/*.py): {nested}"
