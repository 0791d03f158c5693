"""Software provenance: every manifest records the versions it was made with, and a
simulator-dependent stage's id changes when the simulator's versions do (a cache miss, not a
silent reuse), while every other stage's id stays what it was."""

from __future__ import annotations

import json
import platform

from savla_cli import __version__
from savla_cli.infra import provenance
from savla_cli.infra.store import Store, artifact_id


def _build(store: Store, *, simulator_dependent: bool, value: int = 1):
    def work(tmp, ctx):
        (tmp / "x.txt").write_text(str(value))
        return {"value": value}

    return store.build(
        "demo-stage",
        version=1,
        kind="demo",
        params={"value": value},
        inputs={},
        work=work,
        simulator_dependent=simulator_dependent,
    )


def test_versions_are_read_from_the_installed_distributions():
    v = provenance.software_versions()
    assert set(v) == {"python", "savla", *provenance.PACKAGES.values()}
    assert v["python"] == platform.python_version() and v["savla"] == __version__
    assert v["torch"] and v["mujoco"] and v["robosuite"] and v["libero"]  # installed here
    sim = provenance.simulator_versions()
    assert set(sim) == {"mujoco", "robosuite", "libero", *provenance.SIMULATOR_PATCHES}
    assert sim["resets"] == "2"  # the LIBERO reset correction (savla_cli/sim/env.py)


def test_every_manifest_records_the_software_and_the_cpu(tmp_path):
    art = _build(Store(tmp_path), simulator_dependent=False)
    assert art.manifest["software"] == json.loads(json.dumps(provenance.software_versions()))
    assert "simulator" not in art.manifest
    host = art.manifest["host"]
    assert set(host) == {"platform", "cpus", "cpu", "simd", "blas"} and host["cpus"] >= 1
    assert host["simd"] in provenance._SIMD  # every CPU numpy 2 runs on has one of them
    assert host["cpu"]  # /proc/cpuinfo's model name on Linux


def test_other_stages_keep_their_ids(tmp_path):
    art = _build(Store(tmp_path), simulator_dependent=False)
    assert art.id == artifact_id("demo-stage", 1, {"value": 1}, {})


def test_a_simulator_version_change_is_a_cache_miss(tmp_path, monkeypatch):
    store = Store(tmp_path)
    first = _build(store, simulator_dependent=True)
    assert first.manifest["simulator"] == provenance.simulator_versions()
    assert first.id == artifact_id("demo-stage", 1, {"value": 1}, {}, provenance.simulator_versions())
    assert first.id != _build(store, simulator_dependent=False).id
    again = _build(store, simulator_dependent=True)
    assert again.id == first.id and again.cached

    other = dict(provenance.software_versions(), mujoco="0.0.1")
    monkeypatch.setattr(provenance, "software_versions", lambda: other)
    moved = _build(store, simulator_dependent=True)
    assert moved.id != first.id and not moved.cached
    assert moved.manifest["simulator"]["mujoco"] == "0.0.1"

    monkeypatch.setattr(provenance, "SIMULATOR_PATCHES", {"resets": "3"})  # a new correction
    patched = _build(store, simulator_dependent=True)
    assert patched.id not in (first.id, moved.id) and not patched.cached


def test_differences_name_what_changed():
    now = {"mujoco": "3.17.0", "torch": "2.13.0"}
    assert provenance.differences({"mujoco": "3.3.2", "torch": "2.13.0"}, now) == {"mujoco": ("3.3.2", "3.17.0")}
    assert provenance.differences(None, now) == {}
    assert provenance.differences({"gone": "1"}, now) == {}


def _show(tmp_path, capsys):
    from savla_cli.cli import main

    try:
        main(["show", "a", "--data-dir", str(tmp_path)])
    except SystemExit as e:
        assert (e.code or 0) == 0
    return capsys.readouterr()


def test_show_prints_the_versions_and_warns_on_a_difference(tmp_path, capsys, monkeypatch):
    store = Store(tmp_path)
    store.set_ref("a", _build(store, simulator_dependent=True))
    mujoco = provenance.software_versions()["mujoco"]
    res = _show(tmp_path, capsys)
    assert '"software"' in res.out and mujoco in res.out and "made with" not in res.err
    other = dict(provenance.software_versions(), mujoco="0.0.1")
    monkeypatch.setattr(provenance, "software_versions", lambda: other)
    res = _show(tmp_path, capsys)
    assert f"made with mujoco {mujoco}; this environment has mujoco 0.0.1" in res.err
