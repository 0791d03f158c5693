"""Does the open-loop probe track closed-loop success? Rank correlations between `savla probe`'s
per-angle errors and the committed sweeps' per-angle success, over every (row, angle) point.

    python experiments/probe_validation.py \\
        --pair "SAVLA learned=PROBE_FOLDER:docs/results/spatial-full-r4/spatial-full-sw-savla-s0" \\
        --pair "GR00T raw=PROBE_FOLDER:docs/results/spatial-full-r4/spatial-full-sw-groot-s0" ... \\
        --out docs/results/probe-r4/validation

A pair is LABEL=PROBE:SWEEP[+SWEEP...]: PROBE a folder holding probe.json (a store artifact or
an export of one), SWEEP the folders of that head's closed-loop evals (episodes.jsonl). For each
probe quantity (translation, rotation and gripper error, direction error, |theta_hat - theta|)
it writes Spearman's rho against the success rate pooled over the rows, and per row, to
OUT.json and OUT.md, and a scatter of success against translation error to OUT.png. The issue's
bar: rho <= -0.7 before the probe is relied on to screen recipes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

QUANTITIES = ("err_xyz", "err_rot", "err_grip", "dir_err_deg", "theta_err_deg")
BAR = -0.7


def ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties given their average rank."""
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        if tie.sum() > 1:
            r[tie] = r[tie].mean()
    return r


def spearman(x, y) -> float | None:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = ~(np.isnan(x) | np.isnan(y))
    if ok.sum() < 3:
        return None
    rx, ry = ranks(x[ok]), ranks(y[ok])
    if rx.std() == 0 or ry.std() == 0:
        return None
    return round(float(np.corrcoef(rx, ry)[0, 1]), 4)


def success_by_angle(folders: list[Path]) -> dict[float, tuple[int, int]]:
    """{angle: (successes, episodes)} over the folders' episodes.jsonl."""
    out: dict[float, list[int]] = defaultdict(lambda: [0, 0])
    for folder in folders:
        for line in (folder / "episodes.jsonl").read_text().splitlines():
            if line.strip():
                e = json.loads(line)
                out[float(e["angle"])][0] += bool(e["success"])
                out[float(e["angle"])][1] += 1
    return {a: (s, n) for a, (s, n) in out.items()}


def points(pairs: list[tuple[str, Path, list[Path]]]) -> list[dict]:
    """One point per (row, angle) the probe and the sweep share."""
    pts = []
    for label, probe, sweeps in pairs:
        by_angle = json.loads((probe / "probe.json").read_text())["by_angle"]
        succ = success_by_angle(sweeps)
        for a, block in by_angle.items():
            if float(a) in succ:
                s, n = succ[float(a)]
                pts.append({"row": label, "angle": float(a), "success": s / n, "episodes": n,
                            **{q: block.get(q) for q in QUANTITIES}})  # fmt: skip
    return pts


def correlations(pts: list[dict]) -> dict:
    rows = sorted({p["row"] for p in pts})
    out = {"points": len(pts), "bar": BAR, "pooled": {}, "per_row": {r: {} for r in rows}}
    for q in QUANTITIES:
        vals = [np.nan if p[q] is None else p[q] for p in pts]
        out["pooled"][q] = spearman(vals, [p["success"] for p in pts])
        for r in rows:
            sel = [i for i, p in enumerate(pts) if p["row"] == r]
            out["per_row"][r][q] = spearman([vals[i] for i in sel], [pts[i]["success"] for i in sel])
    return out


def markdown(corr: dict) -> str:
    head = "| quantity | pooled rho | " + " | ".join(corr["per_row"]) + " |"
    lines = [head, "|" + " --- |" * (2 + len(corr["per_row"]))]
    for q in QUANTITIES:
        cells = [str(corr["pooled"][q])] + [str(corr["per_row"][r][q]) for r in corr["per_row"]]
        lines.append(f"| {q} | " + " | ".join(cells) + " |")
    return (
        f"Spearman's rho of each probe quantity against closed-loop success, {corr['points']} (row, angle) "
        f"points; the bar for relying on the probe: rho <= {corr['bar']}.\n\n" + "\n".join(lines) + "\n"
    )


def plot(pts: list[dict], path: Path) -> None:
    from savla_cli.report.plots import _pyplot, _save

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=120)
    for r in sorted({p["row"] for p in pts}):
        sel = [p for p in pts if p["row"] == r]
        ax.scatter([p["err_xyz"] for p in sel], [100 * p["success"] for p in sel], label=r, s=18)
    ax.set_xlabel("probe: translation |error| (LIBERO action units)")
    ax.set_ylabel("closed-loop success (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def parse_pair(text: str) -> tuple[str, Path, list[Path]]:
    label, sep, rest = text.partition("=")
    probe, sep2, sweeps = rest.partition(":")
    if not (sep and sep2 and label and probe and sweeps):
        raise SystemExit(f"error: --pair '{text}': expected LABEL=PROBE:SWEEP[+SWEEP...]")
    folders = [Path(s) for s in sweeps.split("+")]
    for f in [Path(probe) / "probe.json", *(f / "episodes.jsonl" for f in folders)]:
        if not f.is_file():
            raise SystemExit(f"error: --pair '{label}': {f} is not a file")
    return label, Path(probe), folders


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", action="append", required=True, help="LABEL=PROBE:SWEEP[+SWEEP...] (repeatable)")
    ap.add_argument("--out", required=True, help="output path without suffix (.json, .md, .png are written)")
    args = ap.parse_args(argv)
    pts = points([parse_pair(p) for p in args.pair])
    corr = correlations(pts)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.json.tmp")
    tmp.write_text(json.dumps({"correlations": corr, "points": pts}, indent=2) + "\n")
    tmp.replace(out.with_suffix(".json"))
    out.with_suffix(".md").write_text(markdown(corr))
    plot(pts, out.with_suffix(".png"))
    print(markdown(corr))


if __name__ == "__main__":
    main()
