"""report's tables (the paper's Tables 1, 2, 4, 5, seeds pooled, comparisons) as cells, and as
markdown.
"""

from __future__ import annotations

from collections import defaultdict

from savla_cli.report import stats
from savla_cli.report.methods import PAPER_MEAN_13, label
from savla_cli.report.comparisons import comparisons_table


def _mean(c: dict | None) -> str:
    if not c:
        return "-"
    lo, hi = c["ci95_pooled"]
    return f"{100 * c['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={c['n']})"


def _paper(suite: str, method: str) -> str:
    v = PAPER_MEAN_13.get((suite, method))
    return "-" if v is None else f"{v:.1f}"


def tables(rows: list[dict], pools: list[dict] | None = None, comps: list[dict] | None = None) -> dict[str, dict]:
    """Each table as {"columns": [...], "rows": [[label, cells...]]}; cells are formatted strings."""
    suites = sorted({r["info"]["suite"] for r in rows})
    t1 = {
        "title": "Table 1: success (%) at 0 deg per suite [Wilson 95 %] (n episodes)",
        "columns": ["method", *suites],
        "rows": [],
    }
    by_label = defaultdict(dict)
    for r in rows:
        by_label[r["label"]][r["info"]["suite"]] = stats.pct(r["summary"]["per_angle"].get("0"))
    for lab, cells in by_label.items():
        t1["rows"].append([lab, *[cells.get(s, "-") for s in suites]])
    t2 = {
        "title": "Table 2 / Fig. 4: mean success (%) over the angles -30..30, and at +-35/45",
        "columns": ["method", "suite", "-30..30", "+-35/45", "paper -30..30"],
        "rows": [],
    }
    t4 = {
        "title": "Table 4: mean success (%) over -30..30 and at |theta| >= 25",
        "columns": ["method", "suite", "-30..30", "|theta| >= 25"],
        "rows": [],
    }
    for r in rows:
        s = r["summary"]
        t2["rows"].append(
            [
                r["label"],
                r["info"]["suite"],
                _mean(s["mean_in_range_30"]),
                _mean(s["mean_extrapolation_35_45"]),
                _paper(r["info"]["suite"], r.get("method", r["label"])),
            ]
        )
        t4["rows"].append([r["label"], r["info"]["suite"], _mean(s["mean_in_range_30"]), _mean(s["mean_abs_ge_25"])])
    fracs = sorted({r["info"]["fraction"] for r in rows})
    t5 = {
        "title": "Table 5: success (%) at 0 deg by demonstration fraction",
        "columns": ["method", *[f"{100 * f:g}% data" for f in fracs]],
        "rows": [],
    }
    by_method = defaultdict(dict)
    for r in rows:
        base = label(dict(r["info"], fraction=1.0)) + r.get("suffix", "")  # all but the fraction: recipes stay apart
        by_method[base][r["info"]["fraction"]] = stats.pct(r["summary"]["per_angle"].get("0"))
    for m, cells in by_method.items():
        t5["rows"].append([m, *[cells.get(f, "-") for f in fracs]])
    tp = {
        "title": "Seeds pooled: success (%) at 0 deg and mean over -30..30, all head seeds' episodes "
        "[Wilson 95 % over episodes, not seeds]",
        "columns": ["method", "suite", "head seeds", "0 deg", "-30..30", "+-35/45", "paper -30..30"],
        "rows": [],
    }
    for p in pools or []:
        s = p["summary"]
        tp["rows"].append(
            [
                p["method"],
                p["suite"],
                ", ".join(map(str, p["seeds"])),
                stats.pct(s["per_angle"].get("0")),
                _mean(s["mean_in_range_30"]),
                _mean(s["mean_extrapolation_35_45"]),
                _paper(p["suite"], p["method"]),
            ]
        )
    tabs = {"table1": t1, "table2": t2, "pooled": tp, "table4": t4, "table5": t5}
    tabs["comparisons"] = comparisons_table(comps or [])
    return tabs


def markdown(tabs: dict[str, dict]) -> str:
    out = []
    for t in tabs.values():
        if not t["rows"]:
            continue
        out.append(f"### {t['title']}\n")
        out.append("| " + " | ".join(t["columns"]) + " |")
        out.append("|" + "---|" * len(t["columns"]))
        out.extend("| " + " | ".join(map(str, row)) + " |" for row in t["rows"])
        out.append("")
    return "\n".join(out)
