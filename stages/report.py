"""`report`: the paper's tables and the success-vs-angle figure, from eval artifacts.

Shards of one evaluation (same head, canonicalizer and parameters but `shard`) are merged into
one row. Each row is labelled by what made it, read from the artifacts' provenance: the head
kind and canonicalization mode of the eval, the augmentation of the head's features and the
demo fraction of their demos. Tables (markdown + JSON): per-suite success at 0 deg (Table 1),
the rotation means over -30..30 and at +-35/45 (Table 2 and the ablation of Fig. 4), the
oracles' means over -30..30 and at |theta| >= 25 (Table 4), data efficiency (Table 5).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from savla_cli import stats
from savla_cli.plots import plot_success
from savla_cli.errors import UserError
from savla_cli.store import Artifact, BuildContext, Store

STAGE = "report"
VERSION = 3  # 2: Table 5 keeps recipes apart; 3: labels name a canonicalizer other than the features'
KIND = "report"

METHOD_NAMES = {
    ("groot", "none"): "GR00T N1.5",
    ("groot", "learned"): "GR00T N1.5 + canonicalization (full)",
    ("groot", "oracle-angle"): "GR00T N1.5 + canonicalization, ground-truth angle",
    ("groot", "oracle-view"): "GR00T N1.5 + true canonical view",
    ("savla", "learned"): "SAVLA",
    ("savla", "none"): "SAVLA w/o canonicalization",
    ("savla", "oracle-angle"): "SAVLA + ground-truth angle",
    ("savla", "oracle-view"): "SAVLA + true canonical view",
}


def provenance(store: Store, ev: Artifact) -> dict:
    """What made an eval: head kind, canon mode, features recipe, demo fraction, suite."""
    head = store.get(ev.inputs["head"])
    hp = head.params
    info = {"head": hp.get("head"), "canon_mode": ev.params["canon_mode"], "suite": ev.params["suite"],
            "augmentation": None, "recipe": None, "fraction": 1.0, "head_id": head.id,
            "checkpoint": ev.params.get("checkpoint")}
    feats_id = head.inputs.get("features")
    if feats_id:
        feats = store.get(feats_id)
        fp = feats.params
        if fp.get("augment_warped"):
            info["augmentation"] = "warped"
        info["recipe"] = fp.get("recipe")
        if (feats.inputs.get("rerendered") or fp.get("rerendered")) and info["recipe"] != "consistent":
            info["augmentation"] = "re-rendered"  # consistent training also reads re-renders, but is no augmentation
        canon_id = ev.inputs.get("canon")
        if canon_id and feats.inputs.get("canon") and canon_id != feats.inputs["canon"]:
            names = [n for n, i in store.refs().items() if i == canon_id]  # another canonicalizer at eval
            info["canon"] = sorted(names)[0] if names else canon_id[:12]
        if hp.get("state_frame") == "canonical":
            info["recipe"] = (info["recipe"] or "") + ("+" if info["recipe"] else "") + "canonical-frame"
        demos_id = feats.inputs.get("demos")
        while demos_id:
            demos = store.get(demos_id)
            if demos.stage == "subset":
                info["fraction"] *= float(demos.params["fraction"])
                demos_id = demos.inputs.get("demos")
            else:
                break
    return info


def label(info: dict) -> str:
    name = METHOD_NAMES.get((info["head"], info["canon_mode"]), f"{info['head']} ({info['canon_mode']})")
    if info.get("augmentation"):
        name += f" + rotation aug. ({info['augmentation']})"
    if info.get("recipe"):
        name += f" [{info['recipe']}]"
    if info["fraction"] < 1.0:
        name += f" @ {100 * info['fraction']:g}% data"
    if info.get("checkpoint"):
        name += f" (step {info['checkpoint']})"
    if info.get("canon"):
        name += f" (canonicalizer {info['canon']})"
    return name


def merge(store: Store, evals: list[Artifact]) -> list[dict]:
    """Rows: evaluations merged over shards, with their records and summary."""
    groups: dict = defaultdict(list)
    for ev in evals:
        key = json.dumps({"inputs": ev.inputs, "params": {k: v for k, v in ev.params.items() if k != "shard"}},
                         sort_keys=True)
        groups[key].append(ev)
    rows = []
    for members in groups.values():
        shards = sorted({tuple(m.params["shard"]) for m in members})
        n = shards[0][1]
        if len(members) != len(shards):
            raise UserError(f"report: shard {shards} of one evaluation given twice; pass each shard once")
        records = [json.loads(line) for m in members for line in (m.path / "episodes.jsonl").read_text().splitlines()
                   if line.strip()]
        info = provenance(store, members[0])
        rows.append({"label": label(info), "info": info, "evals": [m.id for m in members],
                     "shards": f"{len(shards)}/{n}", "complete": len(shards) == n,
                     "summary": stats.summarize(records)})
    return rows


def _mean(c: dict | None) -> str:
    if not c:
        return "-"
    lo, hi = c["ci95_pooled"]
    return f"{100 * c['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={c['n']})"


def tables(rows: list[dict]) -> dict[str, dict]:
    """Each table as {"columns": [...], "rows": [[label, cells...]]}; cells are formatted strings."""
    suites = sorted({r["info"]["suite"] for r in rows})
    t1 = {"title": "Table 1: success (%) at 0 deg per suite [Wilson 95 %] (n episodes)",
          "columns": ["method", *suites], "rows": []}
    by_label = defaultdict(dict)
    for r in rows:
        by_label[r["label"]][r["info"]["suite"]] = stats.pct(r["summary"]["per_angle"].get("0"))
    for lab, cells in by_label.items():
        t1["rows"].append([lab, *[cells.get(s, "-") for s in suites]])
    t2 = {"title": "Table 2 / Fig. 4: mean success (%) over the angles -30..30, and at +-35/45",
          "columns": ["method", "suite", "-30..30", "+-35/45"], "rows": []}
    t4 = {"title": "Table 4: mean success (%) over -30..30 and at |theta| >= 25",
          "columns": ["method", "suite", "-30..30", "|theta| >= 25"], "rows": []}
    for r in rows:
        s = r["summary"]
        t2["rows"].append([r["label"], r["info"]["suite"], _mean(s["mean_in_range_30"]),
                           _mean(s["mean_extrapolation_35_45"])])
        t4["rows"].append([r["label"], r["info"]["suite"], _mean(s["mean_in_range_30"]), _mean(s["mean_abs_ge_25"])])
    fracs = sorted({r["info"]["fraction"] for r in rows})
    t5 = {"title": "Table 5: success (%) at 0 deg by demonstration fraction",
          "columns": ["method", *[f"{100 * f:g}% data" for f in fracs]], "rows": []}
    by_method = defaultdict(dict)
    for r in rows:
        base = label(dict(r["info"], fraction=1.0))  # the whole label but the fraction: recipes stay apart
        by_method[base][r["info"]["fraction"]] = stats.pct(r["summary"]["per_angle"].get("0"))
    for m, cells in by_method.items():
        t5["rows"].append([m, *[cells.get(f, "-") for f in fracs]])
    return {"table1": t1, "table2": t2, "table4": t4, "table5": t5}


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


def run(store: Store, evals: list[Artifact], *, name: str | None = None, force: bool = False) -> Artifact:
    if not evals:
        raise UserError("report: give at least one eval artifact")
    ids = sorted({e.id for e in evals})
    evals = [store.get(i) for i in ids]

    def work(tmp: Path, ctx: BuildContext) -> dict:
        rows = merge(store, evals)
        tabs = tables(rows)
        md = markdown(tabs)
        (tmp / "report.md").write_text(md)
        (tmp / "report.json").write_text(json.dumps({"rows": rows, "tables": tabs}, indent=2) + "\n")
        plot_success(tmp / "success_vs_angle.png", {r["label"]: r["summary"] for r in rows})
        return {"rows": [{"label": r["label"], "shards": r["shards"], "complete": r["complete"],
                          "episodes": r["summary"]["episodes"],
                          "mean_in_range_30": r["summary"]["mean_in_range_30"],
                          "mean_extrapolation_35_45": r["summary"]["mean_extrapolation_35_45"]} for r in rows]}

    return store.build(STAGE, version=VERSION, kind=KIND, params={"evals": ids},
                       inputs={f"eval{j}": e for j, e in enumerate(evals)}, work=work, name=name, force=force)
