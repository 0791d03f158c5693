"""The whole pipeline through the CLI on tiny settings, in the real LIBERO scene:
collect -> subset -> fit-canon -> cache-features (tiny backbone, canonical views) -> fit-head
(both heads) -> eval (learned canonicalizer and oracle view, two angles) -> report.
Every artifact's manifest and metrics are checked."""

from __future__ import annotations

import json

import pytest

from conftest import ok_cli as cli
from evalkit import TINY_HEAD_FLAGS
from savla_cli.infra.store import Store

TINY_HEAD = [*TINY_HEAD_FLAGS, "--steps", "6", "--batch", "4"]


@pytest.mark.slow
def test_pipeline_end_to_end_through_the_cli(tmp_path, capsys):
    dd = ["--data-dir", str(tmp_path / "data")]
    cli(
        [
            "collect",
            "--suite",
            "libero_object",
            "--tasks",
            "0",
            "--demos-per-task",
            "1",
            "--seed",
            "0",
            "--name",
            "demos",
            *dd,
        ],
        capsys,
    )
    cli(["subset", "--demos", "demos", "--fraction", "0.5", "--name", "half", *dd], capsys)
    cli(
        [
            "fit-canon",
            "--demos",
            "half",
            "--steps",
            "4",
            "--batch",
            "4",
            "--max-frames",
            "40",
            "--n-cal",
            "2",
            "--n-eval",
            "1",
            "--name",
            "canon",
            *dd,
        ],
        capsys,
    )
    cli(["cache-features", "--demos", "half", "--backbone", "tiny", "--canon", "canon", "--name", "feats", *dd], capsys)
    for kind in ("savla", "groot"):
        cli(["fit-head", "--features", "feats", "--head", kind, *TINY_HEAD, "--name", kind, *dd], capsys)
    evals = []
    for kind, mode in (("savla", "learned"), ("savla", "oracle-view"), ("groot", "learned")):
        out = cli(
            [
                "eval",
                "--head",
                kind,
                "--suite",
                "libero_object",
                "--tasks",
                "0",
                "--rotations",
                "0,30",
                "--episodes-per-angle",
                "1",
                "--canon-mode",
                mode,
                "--max-steps",
                "8",
                "--n-exec",
                "4",
                "--videos",
                "1",
                "--name",
                f"eval-{kind}-{mode}",
                *dd,
            ],
            capsys,
        )
        assert "mean over -30..30" in out
        evals.append(f"eval-{kind}-{mode}")
    out = cli(["report", *evals, "--name", "report", *dd], capsys)
    assert "Table 2" in out and "SAVLA + true canonical view" in out and "GR00T N1.5 + canonicalization" in out

    store = Store(tmp_path / "data")
    arts = {a.stage: a for a in store.artifacts()}
    assert set(arts) >= {"collect", "subset", "fit-canon", "cache-features", "fit-head", "eval", "report"}
    for a in store.artifacts():
        m = a.manifest
        assert m["stage"] == a.stage and m["id"] == a.id and m["savla_version"] and m["wall_s"] >= 0
        assert all(store.get(i) for i in a.inputs.values())  # every input is in the store
        assert store.verify(a) == [], a.stage
        assert a.metrics, f"{a.stage} wrote no metrics"
    refs = store.refs()
    feats = store.get(refs["feats"])
    assert feats.inputs["demos"] == refs["half"] and feats.inputs["canon"] == refs["canon"]
    assert store.get(refs["savla"]).inputs == {"features": refs["feats"]}
    for name in evals:
        ev = store.get(refs[name])
        m = ev.metrics
        assert m["episodes"] == 2 and set(m["per_angle"]) == {"0", "30"}
        lines = [json.loads(x) for x in (ev.path / "episodes.jsonl").read_text().splitlines()]
        assert [r["angle"] for r in lines] == [0.0, 30.0] and all(r["steps"] <= 8 for r in lines)
        assert (ev.path / "success_vs_angle.png").stat().st_size > 0
        assert len(list((ev.path / "videos").glob("*.mp4"))) == 1
    oracle = [
        json.loads(x)
        for x in (store.get(refs["eval-savla-oracle-view"]).path / "episodes.jsonl").read_text().splitlines()
    ]
    assert [r["theta_hat_deg_first"] for r in oracle] == pytest.approx([0.0, 30.0])  # the oracle's angle
    rep = store.get(refs["report"])
    assert len(rep.metrics["rows"]) == 3 and (rep.path / "report.md").is_file()
    # a rerun is a cache hit all the way down
    out = cli(["fit-head", "--features", "feats", "--head", "savla", *TINY_HEAD, *dd], capsys)
    assert "cache hit" in out
