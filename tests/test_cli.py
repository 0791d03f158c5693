"""The `savla` command line: help, store commands, and every error path (one line, exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from conftest import ok_cli
from savla_cli.cli import main
from savla_cli.infra.errors import UserError
from savla_cli.infra.specs import parse_indices, parse_rotations


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    cap = capsys.readouterr()
    return (e.value.code or 0), cap.out, cap.err


def test_help_lists_stages_in_pipeline_order_then_store(capsys):
    text = ok_cli(["--help"], capsys)
    from savla_cli.cli import typer_command

    names = list(typer_command().commands)
    pipeline = [
        "quickstart",
        "collect",
        "rerender",
        "import-demos",
        "subset",
        "cache-features",
        "fit-canon",
        "fit-head",
        "eval",
        "report",
    ]
    present = [n for n in pipeline if n in names]
    assert present == [n for n in names if n in pipeline]  # registered in pipeline order
    assert names[-7:] == ["ls", "show", "verify", "gc", "export", "import", "compare"]
    for n in names:
        assert n in text


def test_every_command_help_documents_every_flag(capsys):
    from savla_cli.cli import typer_command

    for name, cmd in typer_command().commands.items():
        for p in cmd.params:
            assert getattr(p, "help", None), f"savla {name}: {p.name} has no help text"


def test_cli_import_subset_ls_show_verify_gc(tmp_path, official_files, capsys):
    dd = ["--data-dir", str(tmp_path / "d")]
    out = ok_cli(["import-demos", *map(str, official_files), *dd, "--name", "demos"], capsys)
    assert "imported 2 task file(s), 14 demos" in out and "built" in out
    out = ok_cli(["import-demos", *map(str, official_files), *dd], capsys)
    assert "cache hit" in out
    out = ok_cli(["subset", "--demos", "demos", "--fraction", "0.25", "--seed", "0", *dd], capsys)
    assert "kept 4 of 14 demos" in out
    rows = json.loads(ok_cli(["ls", "--json", *dd], capsys))
    assert {r["stage"] for r in rows} == {"import-demos", "subset"}
    assert any(r["names"] == ["demos"] for r in rows)
    assert "subset" in ok_cli(["ls", *dd], capsys)
    shown = json.loads(ok_cli(["show", "demos", *dd], capsys))
    assert shown["manifest"]["stage"] == "import-demos" and shown["metrics"]["demos"] == 14
    assert "intact" in ok_cli(["verify", "demos", *dd], capsys)
    sub = next(r for r in rows if r["stage"] == "subset")
    (tmp_path / "d" / "subset" / sub["id"] / "index.json").write_text("{}")
    code, out, _ = run_cli(["verify", sub["id"][:10], *dd], capsys)
    assert code == 1 and "changed: index.json" in out
    out = ok_cli(["gc", "--unreferenced", "--yes", *dd], capsys)
    assert "removed 1 item(s)" in out  # the subset: nothing refers to it


BAD = [
    (["subset", "--demos", "nope", "--fraction", "0.1"], "--demos: no artifact named or with id prefix 'nope'"),
    (["subset", "--fraction", "0.1"], "Missing option '--demos'"),
    (["subset", "--demos", "x", "--fraction", "abc"], "Invalid value for '--fraction'"),
    (["import-demos", "/no/such/file_demo.hdf5"], "/no/such/file_demo.hdf5: no such file"),
    (["show", "zzz"], "REF: no artifact named or with id prefix 'zzz'"),
    (["verify", "c"], "REF: 'c' is not a name, and an id prefix needs at least 6 hex characters (names resolve first)"),
    (["nosuchcommand"], "No such command"),
    (["ls", "--bogus"], "No such option"),
]


@pytest.mark.parametrize("args,message", BAD, ids=[" ".join(a[:2]) for a, _ in BAD])
def test_errors_are_one_line_exit_2_without_traceback(tmp_path, capsys, args, message):
    code, out, err = run_cli([*args, "--data-dir", str(tmp_path / "d")], capsys)
    assert code == 2
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


def test_error_in_a_real_process_has_no_traceback(tmp_path):
    env = dict(os.environ, SAVLA_DATA=str(tmp_path / "d"))
    p = subprocess.run(
        [sys.executable, "-m", "savla_cli", "subset", "--demos", "x", "--fraction", "2"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("error: --demos: no artifact")


def test_rotation_and_index_specs():
    assert parse_rotations("-30:30:5") == [float(a) for a in range(-30, 31, 5)]
    assert len(parse_rotations("-30:30:5")) == 13
    assert parse_rotations("-45,-35,35,45") == [-45.0, -35.0, 35.0, 45.0]
    assert parse_rotations("0") == [0.0]
    assert parse_rotations("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    for bad, msg in (
        ("-30:30:0", "step must be positive"),
        ("30:-30:5", "start 30 is above stop -30"),
        ("a:b:c", "not a number"),
        ("1,x", "not a number"),
        ("1:2", "start:stop:step"),
        ("", "empty"),
    ):
        with pytest.raises(UserError, match=msg):
            parse_rotations(bad)
    assert parse_indices("0-2,7") == [0, 1, 2, 7]
    with pytest.raises(UserError, match="out of range"):
        parse_indices("0-10", upper=10)
    with pytest.raises(UserError, match="runs backwards"):
        parse_indices("5-2")


def test_rotation_specs_reject_repeats_range_and_size():
    assert parse_rotations("-180,180") == [-180.0, 180.0]
    assert len(parse_rotations("-180:180:1")) == 361
    assert parse_rotations("30,30.00001") == [30.0, 30.00001]  # 1e-5 apart: two angles
    for bad, msg in (
        ("0,0,30.0000001,30", "angle 0.0 .* repeats 0.0"),
        ("30.0000001,30", "angle 30.0 .* repeats 30.0000001"),
        ("0,-0", "repeats"),
        ("180.5", "outside \\[-180, 180\\]"),
        ("-181:0:1", "outside"),
        ("-180:180:0.5", "gives 721 angles; at most 361"),
        ("0:1e15:1e-15", "at most 361"),
        (",".join(str(i) for i in range(-180, 182)) + ",0.5", "lists 363 angles; at most 361"),
    ):
        with pytest.raises(UserError, match=f"^--rotations: .*{msg}"):
            parse_rotations(bad)
    with pytest.raises(UserError, match="^--angles: "):  # the flag of the caller (rerender shares the parser)
        parse_rotations("1,1", "--angles")
    from savla_cli.infra.specs import angle_key

    assert [angle_key(a) for a in (30.0, -2.5, -0.0, 12.3456789, 30.0000001)] == ["30", "-2.5", "0", "12.345679", "30"]


def test_index_specs_bound_ranges_before_expanding_and_can_refuse_repeats():
    import time

    t0 = time.perf_counter()
    with pytest.raises(UserError, match="range '0-1000000000' spans 1000000001 indices; at most 10000"):
        parse_indices("0-1000000000")
    assert time.perf_counter() - t0 < 1.0  # refused, not expanded
    with pytest.raises(UserError, match="gives more than 10000 indices"):
        parse_indices("0-9999,10000-19999")
    assert parse_indices("0-9999") == list(range(10000))
    assert parse_indices("3,3,1") == [1, 3]  # repeats are kept once by default
    with pytest.raises(UserError, match="--init-states: index 3 is given twice"):
        parse_indices("3,1-4", "--init-states", duplicates=False)
    with pytest.raises(UserError, match="--seeds: '0-100' gives 101 indices; at most 100"):
        parse_indices("0-100", "--seeds", max_count=100)


def test_report_table5_keeps_recipes_apart_and_columns_fractions():
    from stages.report import tables

    def row(recipe, fraction, ok):
        info = {
            "head": "savla",
            "canon_mode": "learned",
            "recipe": recipe,
            "fraction": fraction,
            "suite": "libero_object",
            "augmentation": None,
        }
        per = {"0": {"successes": ok, "n": 5, "rate": ok / 5, "ci95": [0.0, 1.0]}}
        return {
            "label": "x",
            "info": info,
            "summary": {
                "per_angle": per,
                "mean_in_range_30": None,
                "mean_extrapolation_35_45": None,
                "mean_abs_ge_25": None,
            },
        }

    t5 = tables([row(None, 1.0, 1), row("consistent", 1.0, 2), row(None, 0.1, 3)])["table5"]
    assert t5["columns"] == ["method", "10% data", "100% data"]
    got = {r[0]: r[1:] for r in t5["rows"]}
    assert set(got) == {"SAVLA", "SAVLA [consistent]"}
    assert got["SAVLA"][0].startswith("60.0") and got["SAVLA"][1].startswith("20.0")
    assert got["SAVLA [consistent]"] == ["-", got["SAVLA [consistent]"][1]] and got["SAVLA [consistent]"][1].startswith(
        "40.0"
    )


def test_report_label_names_a_different_canonicalizer_and_checkpoint():
    from savla_cli.report.methods import label

    info = {"head": "savla", "canon_mode": "learned", "fraction": 1.0, "canon": "canon-b", "checkpoint": 1500}
    assert label(info) == "SAVLA (step 1500) (canonicalizer canon-b)"
    assert label(dict(info, canon=None, checkpoint=None)) == "SAVLA"
    fe = {
        "train": "canonical views through canonicalizer canon-a (features 0123456789ab)",
        "eval": "--canon-mode learned feeds canonical views through canonicalizer canon-b",
        "relation": "mismatch",
        "mismatch_allowed": True,
    }
    assert label(dict(info, checkpoint=None, frontend=fe)) == (
        "SAVLA (canonicalizer canon-b) [front-end mismatch allowed: trained on canonical views through canonicalizer "
        "canon-a; --canon-mode learned feeds canonical views through canonicalizer canon-b]"
    )
    assert label(dict(info, checkpoint=None, canon=None, frontend=dict(fe, mismatch_allowed=False))) == "SAVLA"


@pytest.mark.parametrize("name", ["x[/bold]", "x[red]", "a[/x]b"])
def test_user_text_is_printed_as_typed_never_parsed_as_markup(tmp_path, capsys, name):
    """Security class 6: names, paths and flags are interpolated into messages; rich parsed them as
    markup (a traceback for 'x[/bold]', 'x' for 'x[red]'), and the project's own messages lost
    their bracketed words ("needs  name = ..."). Both consoles print text as it is."""
    from conftest import cli_result

    code, _, err = cli_result(["show", name, "--data-dir", str(tmp_path / "s")], capsys)
    assert code == 2 and f"'{name}'" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    plan = tmp_path / "p.toml"
    plan.write_text("[plan]\n[[steps]]\nid = 'a'\nrun = 'ls'\n")
    code, _, err = cli_result(["plan", str(plan), "--data-dir", str(tmp_path / "s")], capsys)
    assert code == 2 and "needs [plan] name = " in err, err
    from savla_cli.infra import ui

    ui.log(f"a log line with {name}")  # raised MarkupError for '[/...]' before
    assert name in capsys.readouterr().err
