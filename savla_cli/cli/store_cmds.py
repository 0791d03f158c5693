"""CLI for the artifact store itself: `ls`, `show`, `verify`, `gc`, `export` / `compare` of the
small results a commit keeps, and `import` of whole exports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from savla_cli.infra import provenance
from savla_cli.cli.app import STORE, DataDir, app, get_store, out, warn
from savla_cli.cli.store_view import describe
from savla_cli.infra.errors import UserError
from savla_cli.formats.export import WHOLE_MAX_BYTES
from savla_cli.infra.store import MIN_PREFIX

Ref = Annotated[
    str, typer.Argument(help="Artifact: a name, a full id or an unambiguous id prefix.", show_default=False)
]


@app.command("ls", rich_help_panel=STORE)
def ls(
    stage: Annotated[
        Optional[str], typer.Option("--stage", help="Only artifacts of this stage (e.g. collect).", show_default=False)
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")] = False,
    data_dir: DataDir = None,
) -> None:
    """List the artifacts in the store: stage, id, name, age, size, key parameters."""
    store = get_store(data_dir)
    rows = [describe(store, a) for a in store.artifacts(stage)]
    rows.sort(key=lambda r: r["created"] or "")
    if as_json:
        out.print_json(json.dumps(rows))
        return
    table = Table(title=f"artifacts in {store.root}", title_justify="left")
    for col in ("stage", "id", "name", "age", "size", "parameters"):
        table.add_column(col, overflow="fold")
    for r in rows:
        table.add_row(r["stage"], r["id"][:12], ", ".join(r["names"]), r["age"], r["size_h"], r["params"])
    out.print(table)


@app.command("show", rich_help_panel=STORE)
def show(ref: Ref, data_dir: DataDir = None) -> None:
    """Print an artifact's manifest (what made it, the software versions included) and metrics (its
    headline numbers); warn when the installed versions differ from those it was made with."""
    store = get_store(data_dir)
    art = store.resolve(ref, flag="REF")
    manifest = dict(art.manifest)
    files = manifest.pop("files", [])
    manifest["files"] = f"{len(files)} files, {sum(f['size'] for f in files)} bytes"
    manifest["names"] = store.names_of(art.id)
    manifest["path"] = str(art.path)
    out.print_json(json.dumps({"manifest": manifest, "metrics": art.metrics}, default=str))
    changed = provenance.differences(manifest.get("software"))
    if changed:
        warn(
            "made with "
            + ", ".join(f"{k} {was}" for k, (was, _) in changed.items())
            + "; this environment has "
            + ", ".join(f"{k} {now}" for k, (_, now) in changed.items())
        )


@app.command("verify", rich_help_panel=STORE)
def verify(
    ref: Annotated[
        Optional[str],
        typer.Argument(
            help="Artifact: a name, a full id or an unambiguous id prefix. Default: every artifact in the store, "
            "and every broken entry.",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDir = None,
) -> None:
    """Re-hash an artifact's files against its manifest; exit 1 if any changed, is missing or is
    temporary, or if the artifact (or, without REF, any store entry) cannot be read."""
    store = get_store(data_dir)
    if ref is None:
        broken = store.broken()
        for b in broken:
            out.print(b.line(), style="red", highlight=False)
        arts = store.artifacts()
    else:
        broken = [
            b
            for b in store.broken()
            if b.path.name == ref.strip()
            or (
                b.what.startswith("artifact")
                and len(ref.strip()) >= MIN_PREFIX
                and b.path.name.startswith(ref.strip().lower())
            )
        ]
        for b in broken:  # the ref itself cannot be read: that is what verify reports
            out.print(b.line(), style="red", highlight=False)
        if broken:
            raise typer.Exit(1)
        arts = [store.resolve(ref, flag="REF")]
    bad = len(broken)
    for art in arts:
        problems = _problems(store, art)
        if problems:
            bad += 1
            for p in problems:
                out.print(p, style="red", highlight=False)
            out.print(f"{art.stage} {art.id}: {len(problems)} problem(s)", highlight=False)
        elif ref is not None:
            out.print(f"{art.stage} {art.id}: {len(art.manifest.get('files', []))} files intact", highlight=False)
    if ref is None:
        out.print(f"{len(arts)} artifact(s) checked, {bad} with problems or unreadable", highlight=False)
    if bad:
        raise typer.Exit(1)


def _problems(store, art) -> list[str]:
    problems = store.verify(art)
    if art.kind == "eval":  # a stage's own consistency check, cheap: one pass over its episodes
        from savla_cli.rollout.records import episode_problems

        problems += episode_problems(art)
    return problems


@app.command("gc", rich_help_panel=STORE)
def gc(
    unreferenced: Annotated[
        bool, typer.Option("--unreferenced", help="Also remove artifacts that no name and no other artifact refers to.")
    ] = False,
    broken: Annotated[
        bool,
        typer.Option(
            "--broken",
            help="Also remove broken entries: artifacts whose manifest "
            "and names whose ref file cannot be read (kept and listed otherwise).",
        ),
    ] = False,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Delete without asking.")] = False,
    data_dir: DataDir = None,
) -> None:
    """Remove leftovers of interrupted builds (and, with --unreferenced, unused artifacts).

    A copy that an interrupted --force build swapped out is moved back when its artifact is
    missing, removed when the artifact is there and verifies, and kept otherwise."""
    store = get_store(data_dir)
    for path, state in store.old_copies():
        if state == "orphan":
            final = store.restore_old(path)
            if final is not None:
                out.print(
                    f"  restored: {final} (from {path.name}, left by an interrupted --force build)", highlight=False
                )
    doomed = [(p, "leftover") for p in store.leftovers()]
    for path, state in store.old_copies():
        if state == "superseded":
            doomed.append((path, "replaced copy"))
        else:
            out.print(
                f"  kept: {path} (the copy a --force build replaced; the artifact beside it does not "
                f"verify: compare them, keep one, remove the other)",
                highlight=False,
            )
    bad = store.broken()
    for b in bad:
        if broken:
            doomed.append((b.path, f"broken {b.what}"))
        else:
            out.print(f"  kept {b.line()} (--broken removes it)", highlight=False)
    if unreferenced:
        if bad and not broken:
            warn(
                f"--unreferenced: nothing unreferenced removed while {len(bad)} broken entr"
                f"{'y' if len(bad) == 1 else 'ies'} may refer to artifacts; fix them or add --broken"
            )
        else:
            doomed += [(a.path, f"{a.stage} {a.id[:12]}") for a in store.unreferenced()]
    if not doomed:
        out.print("nothing to remove")
        return
    for path, what in doomed:
        out.print(f"  {what}: {path}", highlight=False)
    if not yes:
        if not typer.confirm(f"remove these {len(doomed)} item(s)?", default=False, err=True):
            raise UserError("gc: nothing removed (pass --yes to delete without asking)")
    for path, _ in doomed:
        store.remove(path)
    out.print(f"removed {len(doomed)} item(s)")


@app.command("export", rich_help_panel=STORE)
def export_cmd(
    to: Annotated[
        Path,
        typer.Option(
            "--to",
            help="Folder to write into: one sub-folder per artifact, named as the REF was given "
            "(a name), or its first name, or its id.",
            show_default=False,
        ),
    ],
    refs: Annotated[
        Optional[list[str]],
        typer.Argument(
            help="Artifacts: names, full ids or unambiguous id prefixes (none with --in-flight alone).",
            show_default=False,
        ),
    ] = None,
    strip_prefix: Annotated[
        str, typer.Option("--strip-prefix", help="Drop this prefix from the sub-folders' names, e.g. 'spatial-full-'.")
    ] = "",
    whole: Annotated[
        bool,
        typer.Option(
            "--whole",
            help="Copy every file of the artifact (weights, checkpoints, videos), each checked against "
            "its manifest's sha256, so that 'savla import' can put the same artifact into another store. "
            f"For heads, canonicalizers, evals and reports of at most {WHOLE_MAX_BYTES >> 20} MiB; demos, "
            "re-renders and features are refused (they are rebuilt, not carried).",
        ),
    ] = False,
    in_flight: Annotated[
        bool,
        typer.Option(
            "--in-flight",
            help="Also snapshot every unfinished fit-head, fit-canon and eval build of the store (running "
            "or interrupted: its resume state, checkpoints and episodes so far) into TO/in-flight/, each "
            "replacing its older snapshot (kept where a new copy cannot be made; removed once the store "
            "holds the finished artifact); 'savla import TO' puts them back in another store, where the "
            "same command then resumes instead of starting at step 0. Safe while the builds run.",
        ),
    ] = False,
    data_dir: DataDir = None,
) -> None:
    """Copy artifacts' small results into a folder to commit: ARTIFACT (stage/id), manifest.json
    (parameters, inputs, software, every file's hash), metrics.json and the top-level JSON, JSONL,
    markdown, CSV and PNG files of at most 4 MiB (episodes, curves, reports). Weights and HDF5 stay
    in the store unless --whole is given. 'savla compare' checks a rebuilt store against such a
    folder."""
    from savla_cli.formats import export as ex

    if not refs and not in_flight:
        raise UserError("REF: name at least one artifact to export, or give --in-flight")
    store = get_store(data_dir)
    arts = [(r, store.resolve(r, flag="REF")) for r in refs or []]  # every ref checked before anything is written
    for ref, art in arts:
        names = store.names_of(art.id)
        folder = ref if ref in names else (names[0] if names else art.id)
        if strip_prefix and folder.startswith(strip_prefix) and folder != strip_prefix:
            folder = folder[len(strip_prefix) :]
        written = ex.export(art, to / folder, whole=whole, store=store)
        out.print(f"{art.stage} {art.id[:12]} -> {to / folder} ({len(written)} files)", highlight=False, soft_wrap=True)
    if in_flight:
        records = ex.snapshot_in_flight(store, to)
        for r in records:
            out.print(
                f"in flight: {r['stage']} {r['id'][:12]} ({'running' if r['live'] else 'interrupted'}) "
                f"{r['status']}"
                + (f": {r['files']} files, {r['bytes'] / 2**20:.1f} MiB" if r["status"] == "copied" else ""),
                highlight=False,
                soft_wrap=True,
            )
        copied = sum(r["status"] == "copied" for r in records)
        out.print(
            f"{copied} unfinished build(s) -> {to / ex.IN_FLIGHT}" if copied else "no unfinished build to snapshot"
        )


@app.command("import", rich_help_panel=STORE)
def import_cmd(
    exports: Annotated[
        list[Path],
        typer.Argument(
            help="Whole export folders (made by 'savla export --whole' or 'savla plan --export-whole'), or "
            "folders of them (one level down: their folders that are not whole are skipped and listed).",
            show_default=False,
        ),
    ],
    name: Annotated[
        Optional[str],
        typer.Option(
            "--name",
            help="Name for the imported artifact (one export folder only). Default: the export folder's name.",
            show_default=False,
        ),
    ] = None,
    data_dir: DataDir = None,
) -> None:
    """Put exported artifacts into the store as they were made: every file is checked against the
    export's manifest (sha256) before anything is written, the artifact keeps its id, and the name is
    set. An artifact the store already holds is verified and kept. Its inputs (the demos and features
    a head was trained on) need not be in the store: eval runs a head without them. A folder's
    in-flight snapshots ('savla export --in-flight') are put back as unfinished builds, checked the
    same way, where the store has neither the artifact nor a build of its own."""
    from savla_cli.formats import export as ex

    store = get_store(data_dir)
    whole, skipped, snaps = [], [], []
    for p in exports:  # each path on its own: a folder of snapshots alone is fine, a wrong path is not
        found = ex.in_flight_snapshots(p)
        snaps += found
        try:
            folders = ex.export_folders([p])
        except UserError:
            if found:
                continue
            raise
        for f in folders:
            (whole if f == p or ex.is_whole(f) else skipped).append(f)
    if name is not None and len(whole) != 1:
        raise UserError(f"--name: names one artifact, but {len(whole)} export folders were given")
    if not whole and not snaps:
        raise UserError(
            f"EXPORT: none of the {len(skipped)} export folders is whole (weights included); "
            f"export them with 'savla export --whole'"
        )
    for f in whole:
        art, status = ex.import_whole(store, f, name=name)
        out.print(
            f"{art.stage} {art.id[:12]} {status} as {name or f.name} ({len(art.manifest.get('files', []))} files)",
            highlight=False,
            soft_wrap=True,
        )
    for snap in snaps:  # after the whole exports: a build they finish needs no restoring
        stage, aid, status = ex.restore_in_flight(store, snap)
        out.print(f"in flight: {stage} {aid[:12]} {status}", highlight=False, soft_wrap=True)
    if skipped:
        warn(f"not whole, not imported ({len(skipped)}): " + ", ".join(f.name for f in skipped))


@app.command("compare", rich_help_panel=STORE)
def compare_cmd(
    exports: Annotated[
        list[Path],
        typer.Argument(
            help="Export folders (made by 'savla export'), or folders of them (one level down).", show_default=False
        ),
    ],
    rtol: Annotated[
        float,
        typer.Option("--rtol", help="Relative tolerance for numbers in metrics (0: equal exactly).", min=0.0),
    ] = 0.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")] = False,
    data_dir: DataDir = None,
) -> None:
    """Check that the store's artifacts reproduce exported results: for each export folder, the
    artifact of the same id is compared on its metrics (wall times, rates, thread counts and resume
    counts left out), its episodes record by record (success, steps, actions_sha256, θ̂, ...) and,
    where the export holds a manifest, every file's sha256. Exit 1 if any differs; an id the store
    does not hold is listed as missing. Where the two manifests name another CPU, SIMD target or
    BLAS kernel set, a line says so (not itself a difference)."""
    from savla_cli.formats import export as ex

    store = get_store(data_dir)
    results = [ex.compare(store, f, rtol=rtol) for f in ex.export_folders(exports)]
    if as_json:
        out.print_json(json.dumps([r.as_json() for r in results]))
    else:
        table = Table(title=f"exports against {store.root}", title_justify="left")
        for col in ("export", "stage", "id", "status", "compared", "first differences"):
            table.add_column(col, overflow="fold")
        for r in results:
            colour = {"same": "green", "differs": "red"}.get(r.status, "yellow")
            compared = ", ".join(f"{k} {v}" if v is not True else k for k, v in r.compared.items())
            first = "; ".join(r.differences[:3]) + (
                f"; {len(r.differences) - 3} more" if len(r.differences) > 3 else ""
            )
            table.add_row(r.folder.name, r.stage, r.id[:12], f"[{colour}]{r.status}[/{colour}]", compared, first)
        out.print(table)
        counts = {s: sum(r.status == s for r in results) for s in ("same", "differs", "missing")}
        out.print(", ".join(f"{n} {s}" for s, n in counts.items()), highlight=False)
        for r in results:
            if r.hosts:
                what = ", ".join(f"{k} {x} there, {y} here" for k, (x, y) in r.hosts.items())
                out.print(
                    f"{r.folder.name}: made on another host ({what}); simulator rollouts are expected to "
                    "differ across BLAS kernels (docs/facts.md, 'Reproduction across machines')",
                    highlight=False,
                )
    if any(r.status == "differs" for r in results):
        raise typer.Exit(1)
