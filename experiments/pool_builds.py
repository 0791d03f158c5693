"""Pool and pair sweep rows across builds from committed exports, without a store.

`savla report` reads rows from the store; when a store is lost and the recipe is run again on
another machine (a second build, whose artifacts are new draws), the rows of both builds exist
only as exported folders (episodes.jsonl, metrics.json). This script treats every head, of any
build, as one replicate: it pools each method's replicates and pairs methods replicate by
replicate over matched episodes (task, angle, episode seed, init state) with the report's own
code (savla_cli/report: `methods.pooled`, `comparisons.comparisons`; paired bootstrap by episode and by scene, exact
McNemar). Means are over -30..30 (the paper's 13 angles); a row that lacks some of them says so.

    python experiments/pool_builds.py \\
        --row "SAVLA=docs/results/spatial-full/spatial-full-sw-savla-s0" \\
        --row "SAVLA=docs/results/spatial-full/spatial-full-sw-savla-s1" \\
        --row "GR00T N1.5=docs/results/spatial-full/spatial-full-sw-groot-s0" \\
        --row "GR00T N1.5=docs/results/spatial-full/spatial-full-sw-groot-s1" --out pooled.json --plot pooled.png

A row is METHOD[@REPLICATE]=FOLDER[+FOLDER...] (folders of one head, e.g. its sweep and its
+-35/45 eval). Without @REPLICATE the k-th row of a method is its replicate k, paired with the
k-th row of every other method; with it (given on every row, e.g. b1-s0, b1-s1, r2-s0) rows pair
where their replicates are equal, so a method that only one build has (the wrapper of r2) meets
that build's baseline and no other; without names, a method with one row and no equal replicate
elsewhere is paired with a method of one row, as `savla report` does. The folders of one row must
be evals of one suite, head kind and canonicalization mode.
Methods are named as the report names them ("SAVLA", "GR00T N1.5", ...) so that the paper's
numbers and the reference methods apply; a row whose evals the report names otherwise is refused,
and so are the folders of one row that whole exports (their manifests) show to come from other
heads or settings, and a method and replicate given twice. With named replicates, a replicate that
a comparison leaves out (its reference has no replicate of that name) is said on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from savla_cli.report import stats  # noqa: E402
from savla_cli.infra.errors import UserError  # noqa: E402
from savla_cli.report.plots import plot_success  # noqa: E402
from savla_cli.infra.specs import parse_rotations  # noqa: E402
from stages.report import comparisons, pooled  # noqa: E402
from savla_cli.report.methods import METHOD_NAMES, METHOD_PARAMS  # noqa: E402
from savla_cli.report.comparisons import compared, comparisons_table  # noqa: E402

SWEEP = parse_rotations("-30:30:5")  # the paper's 13 angles


def read_row(method: str, folders: list[Path], replicate: int | str) -> dict:
    """A report-style row: the episodes of a head's folders, `head_seed` set to the replicate."""
    records, kinds, makers = [], {}, {}
    for f in folders:
        try:
            m = json.loads((f / "metrics.json").read_text())
            lines = (f / "episodes.jsonl").read_text().splitlines()
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"--row: {f} is not an exported eval (metrics.json, episodes.jsonl): {e}") from None
        kinds[f] = (m.get("suite"), m.get("head"), m.get("canon_mode"))
        if (f / "manifest.json").is_file():  # a whole export: the head and settings that made it
            man = json.loads((f / "manifest.json").read_text())
            params = man.get("params", {})
            makers[f] = json.dumps({"inputs": man.get("inputs"), **{k: params.get(k) for k in METHOD_PARAMS}})
        records += [json.loads(x) for x in lines if x.strip()]
    if len(set(kinds.values())) > 1:
        seen = "; ".join(f"{f.name}: {'/'.join(map(str, k))}" for f, k in kinds.items())
        raise UserError(f"--row {method}: its folders are evals of different suites, heads or canon modes ({seen})")
    if len(set(makers.values())) > 1:
        raise UserError(
            f"--row {method}: its folders are evals of different heads, canonicalizers or settings "
            f"(their manifests' inputs and {', '.join(METHOD_PARAMS)} differ: {', '.join(f.name for f in makers)}); "
            "join only the evals of one head"
        )
    suite, head, canon_mode = next(iter(kinds.values()))
    check_method(method, head, canon_mode, folders[0])
    records, dropped = stats.unique_episodes(records)
    if dropped:
        raise UserError(f"--row {method}: {dropped} episode(s) held twice in {', '.join(map(str, folders))}")
    info = {"suite": suite, "head": head, "canon_mode": canon_mode, "head_seed": replicate}
    label = f"{method} (replicate {replicate}: {'+'.join(f.name for f in folders)})"
    return {"label": label, "method": method, "info": info, "records": records, "summary": stats.summarize(records)}


def check_method(method: str, head: str, canon_mode: str, folder: Path) -> None:
    """The row's method must be the report's name of its evals' (head, canon mode), so that the
    paper's numbers and the references apply to the right rows: the longest report name the method
    starts with is that one (a suffix such as ' + rotation aug. (warped)' may follow)."""
    want = METHOD_NAMES.get((head, canon_mode))
    if want is None:
        return
    given = [n for n in METHOD_NAMES.values() if method == n or method.startswith(n + " ")]
    if max(given, key=len, default=None) != want:
        raise UserError(
            f"--row {method}: {folder} is an eval of a {head} head with --canon-mode {canon_mode}, "
            f"which the report names '{want}'; name the row so"
        )


def unpaired(rows: list[dict], comps: list[dict]) -> list[str]:
    """Notes for named replicates that a comparison the rows call for leaves out: a replicate with
    no row of the same name in the reference, or one whose rows share no episode at -30..30."""
    paired = {
        (c["suite"], c["a"], c["b"]): {x["head_seeds"][0] for x in c["per_seed_pair"] if x["matched"]} for c in comps
    }
    notes = []
    for suite, method, a_rows, ref, ref_rows in compared(rows):
        have = {r["info"]["head_seed"] for r in ref_rows}
        for r in a_rows:
            tag = r["info"]["head_seed"]
            if tag in paired.get((suite, method, ref), set()):
                continue
            why = f"{ref} has no replicate {tag}" if tag not in have else "no matched episode at -30..30"
            notes.append(f"note: {method}@{tag} vs {ref}: left out of the comparison ({why})")
    return notes


def parse_row(spec: str) -> tuple[str, str | None, list[Path]]:
    """'METHOD[@REPLICATE]=FOLDER[+FOLDER...]' -> (method, replicate or None, folders)."""
    head, sep, folders = spec.partition("=")
    method, at, tag = head.partition("@")
    if not sep or not method.strip() or not folders or (at and not tag.strip()):
        raise UserError(f"--row: '{spec}' must be METHOD[@REPLICATE]=FOLDER[+FOLDER...]")
    return method.strip(), tag.strip() if at else None, [Path(f) for f in folders.split("+")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", action="append", required=True, help="METHOD[@REPLICATE]=FOLDER[+FOLDER...], repeatable")
    ap.add_argument("--out", type=Path, help="also write the rows' means, the pooled means and the comparisons here")
    ap.add_argument(
        "--plot",
        type=Path,
        help="also draw success (%%) vs rotation (deg) here (PNG), one curve per method: its replicates "
        "pooled where it has several, Wilson 95 %% bars, every angle the rows hold (+-35/45 included)",
    )
    args = ap.parse_args(argv)
    count: dict = defaultdict(int)
    rows = []
    try:
        specs = [parse_row(spec) for spec in args.row]
        tagged = [tag is not None for _, tag, _ in specs]
        if any(tagged) and not all(tagged):
            raise UserError("--row: name the replicate of every row (METHOD@REPLICATE=...) or of none")
        named = [(method, tag) for method, tag, _ in specs if tag is not None]
        twice = sorted({f"{m}@{t}" for m, t in named if named.count((m, t)) > 1})
        if twice:
            raise UserError(
                f"--row: {', '.join(twice)} given twice; one row per method and replicate "
                "(join one head's folders with +)"
            )
        for method, tag, folders in specs:
            rows.append(read_row(method, folders, count[method] if tag is None else tag))
            count[method] += 1
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    means = [
        {
            "row": r["label"],
            **{k: r["summary"]["mean_in_range_30"][k] for k in ("successes", "n", "mean", "ci95_pooled", "angles")},
        }
        for r in rows
    ]
    pools = [
        {"method": p["method"], "replicates": len(p["seeds"]), **p["summary"]["mean_in_range_30"]} for p in pooled(rows)
    ]
    comps = comparisons(rows, pair_unmatched=not any(tagged))
    for note in unpaired(rows, comps) if any(tagged) else []:
        print(note, file=sys.stderr)
    for c in [] if any(tagged) else comps:  # unnamed rows pair by order: rows beyond the other's count stay out
        if len(c["head_seeds"]) < max(count[c["a"]], count[c["b"]]):
            print(
                f"note: {c['a']} vs {c['b']}: {count[c['a']]} and {count[c['b']]} rows, only the "
                f"{len(c['head_seeds'])} of equal order paired",
                file=sys.stderr,
            )
    print("success over -30..30: episodes pooled (Wilson 95 %), and the mean of the per-angle rates")
    for m in means:
        print(f"{m['row']}: {_mean_line(m)}")
    for p in pools:
        print(f"pooled {p['method']} ({p['replicates']} replicates): {_mean_line(p)}")
    table = comparisons_table(comps)
    print(" | ".join(table["columns"]))
    for r in table["rows"]:
        print(" | ".join(map(str, r)))
    if args.out:
        args.out.write_text(json.dumps({"rows": means, "pooled": pools, "comparisons": comps}, indent=1) + "\n")
    if args.plot:
        plot_success(args.plot, curves(rows))
    return 0


def _mean_line(m: dict) -> str:
    """'164/520 = 31.5 % [27.7, 35.7], 13 angles': the mean over angles beside it where it differs
    (uneven episodes per angle) and the missing angles where some of the 13 are not there."""
    lo, hi = m["ci95_pooled"]
    k, n = m["successes"], m["n"]
    line = f"{k}/{n} = {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}], {len(m['angles'])} angles"
    if abs(m["mean"] - k / n) > 5e-4:
        line += f" (mean of the per-angle rates {100 * m['mean']:.1f} %: episodes per angle are uneven)"
    missing = [a for a in SWEEP if a not in m["angles"]]
    if missing:
        line += f" (missing: {', '.join(f'{a:g}' for a in missing)} deg)"
    return line


def curves(rows: list[dict]) -> dict[str, dict]:
    """{label: summary} per method in the rows' order: all its replicates' episodes pooled."""
    by_method: dict = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    pools = {p["method"]: p for p in pooled(rows, word="replicates")}
    out = {}
    for method, same in by_method.items():
        if method in pools:
            out[pools[method]["label"]] = pools[method]["summary"]
        elif len(same) == 1:
            out[f"{method} (1 replicate)"] = same[0]["summary"]
    return out


if __name__ == "__main__":
    raise SystemExit(main())
