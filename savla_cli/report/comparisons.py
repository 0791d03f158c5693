"""report's paired comparisons over matched episodes at -30..30 (stages/report.py's docstring,
"Paired comparisons").
"""

from __future__ import annotations

from collections import defaultdict

from savla_cli.report import stats
from savla_cli.report.methods import METHOD_NAMES, PAPER_MEAN_13, _seed_order


_METHOD = METHOD_NAMES[("savla", "learned")]


# What `comparisons` compares against, in this order, and which methods (name, head kind) meet each:
# every method the plain baseline, SAVLA's ablations and oracles SAVLA, SAVLA itself the wrapper.
REFERENCES = {
    METHOD_NAMES[("groot", "none")]: lambda method, head: True,
    _METHOD: lambda method, head: head == "savla",
    METHOD_NAMES[("groot", "learned")]: lambda method, head: method == _METHOD,
}


BOOTSTRAP_DRAWS = 10000


def _pairs(a_rows: list[dict], b_rows: list[dict], pair_unmatched: bool = True) -> list[tuple[dict, dict]]:
    """Rows of A and B matched by head seed; two single rows of other seeds are matched too, unless
    `pair_unmatched` is False (replicates named across builds: only equal names meet)."""
    a_by = {r["info"]["head_seed"]: r for r in a_rows}
    b_by = {r["info"]["head_seed"]: r for r in b_rows}
    if len(a_by) < len(a_rows) or len(b_by) < len(b_rows):
        return []  # two heads of one seed: no one pairing
    common = sorted((s for s in a_by if s in b_by), key=_seed_order)
    if common:
        return [(a_by[s], b_by[s]) for s in common]
    if pair_unmatched and len(a_rows) == 1 and len(b_rows) == 1:
        return [(a_rows[0], b_rows[0])]
    return []


def _scene(key: str) -> tuple[str, str]:
    """(task, init state) of an episode key (stats.episode_key: task|angle|seed|init)."""
    task, _, _, init = key.split("|")
    return task, init


def _outcomes_in_range(row: dict) -> dict[str, bool]:
    """{episode key: success} of a row's episodes at -30..30."""
    return {stats.episode_key(x): bool(x["success"]) for x in row["records"] if abs(x["angle"]) <= 30}


def compared(rows: list[dict]):
    """(suite, method, its rows, reference, the reference's rows) for every comparison the rows call
    for: each method against each reference in REFERENCES present in its suite that takes it."""
    for suite in sorted({r["info"]["suite"] for r in rows}):
        methods: dict = defaultdict(list)
        for r in rows:
            if r["info"]["suite"] == suite:
                methods[r["method"]].append(r)
        for ref, takes in REFERENCES.items():
            if ref not in methods:
                continue
            for method, a_rows in methods.items():
                if method != ref and takes(method, a_rows[0]["info"]["head"]):
                    yield suite, method, a_rows, ref, methods[ref]


def comparisons(rows: list[dict], pair_unmatched: bool = True) -> list[dict]:
    """Paired comparisons over matched episodes at -30..30 (stages/report.py), one per `compared`
    entry whose rows share episodes. `pair_unmatched`: as in `_pairs`."""
    out = []
    for suite, method, a_rows, ref, ref_rows in compared(rows):
        pairs = _pairs(a_rows, ref_rows, pair_unmatched)
        a, b, seeds, scenes, per_pair = [], [], [], [], []
        for ra, rb in pairs:
            ea, eb = _outcomes_in_range(ra), _outcomes_in_range(rb)
            keys = sorted(set(ea) & set(eb))
            a += [ea[k] for k in keys]
            b += [eb[k] for k in keys]
            scenes += [_scene(k) for k in keys]
            seeds.append([ra["info"]["head_seed"], rb["info"]["head_seed"]])
            ka, kb = sum(ea[k] for k in keys), sum(eb[k] for k in keys)
            per_pair.append(
                {"head_seeds": seeds[-1], "matched": len(keys), "a_successes": ka, "b_successes": kb}
                | {"ratio": (ka / kb) if kb else None}
            )
        if not a:
            continue
        only_a = sum(x and not y for x, y in zip(a, b))
        only_b = sum(y and not x for x, y in zip(a, b))
        both = sum(x and y for x, y in zip(a, b))
        ka, kb, n = sum(a), sum(b), len(a)
        paper_a, paper_b = PAPER_MEAN_13.get((suite, method)), PAPER_MEAN_13.get((suite, ref))
        out.append(
            {
                "a": method,
                "b": ref,
                "suite": suite,
                "head_seeds": seeds,
                "per_seed_pair": per_pair,
                "matched": n,
                "a_successes": ka,
                "b_successes": kb,
                "a_rate": ka / n,
                "b_rate": kb / n,
                "ratio": (ka / kb) if kb else None,
                "diff": (ka - kb) / n,
                "both": both,
                "only_a": only_a,
                "only_b": only_b,
                "neither": n - both - only_a - only_b,
                "mcnemar_p": stats.mcnemar_exact(only_a, only_b),
                "bootstrap": stats.paired_bootstrap(a, b, draws=BOOTSTRAP_DRAWS, seed=0),
                "bootstrap_by_scene": stats.paired_bootstrap(a, b, draws=BOOTSTRAP_DRAWS, seed=0, clusters=scenes),
                "paper_ratio": (paper_a / paper_b) if paper_a and paper_b else None,
            }
        )
    return out


def _ratio_cell(ratio: float | None, bs: dict | None) -> str:
    """'1.04 [0.88, 1.23]', with the share of draws the interval holds when B failed in some."""
    if ratio is None:
        return "-"
    cell = f"{ratio:.2f}"
    if bs and bs["ratio_ci95"]:
        cell += f" [{bs['ratio_ci95'][0]:.2f}, {bs['ratio_ci95'][1]:.2f}]"
        if bs["ratio_draws_defined"] < bs["draws"]:
            cell += f" (defined in {100 * bs['ratio_draws_defined'] / bs['draws']:.0f} % of draws)"
    return cell


def comparisons_table(comps: list[dict]) -> dict:
    t = {
        "title": "Paired comparisons over matched episodes at -30..30 (A vs B; 95 % paired bootstrap "
        "resampling episodes, or scenes: a task and init state with all its angles and head-seed pairs)",
        "columns": [
            "A vs B",
            "suite",
            "head seeds (A, B)",
            "matched",
            "A (%)",
            "B (%)",
            "A / B [by episode]",
            "A / B [by scene]",
            "A / B per seed pair",
            "A - B (points) [by episode]",
            "only A / only B",
            "McNemar p",
            "paper A / B",
        ],
        "rows": [],
    }
    for c in comps:
        bs = c["bootstrap"]
        lo, hi = bs["diff_ci95"]
        t["rows"].append(
            [
                f"{c['a']} vs {c['b']}",
                c["suite"],
                "; ".join(f"{x}, {y}" for x, y in c["head_seeds"]),
                c["matched"],
                f"{100 * c['a_rate']:.1f}",
                f"{100 * c['b_rate']:.1f}",
                _ratio_cell(c["ratio"], bs),
                _ratio_cell(c["ratio"], c.get("bootstrap_by_scene")),
                "; ".join("-" if x["ratio"] is None else f"{x['ratio']:.2f}" for x in c.get("per_seed_pair", [])),
                f"{100 * c['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]",
                f"{c['only_a']} / {c['only_b']}",
                f"{c['mcnemar_p']:.2g}",
                "-" if c["paper_ratio"] is None else f"{c['paper_ratio']:.2f}",
            ]
        )
    return t
