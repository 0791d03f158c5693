"""`report`: the paper's tables and the success-vs-angle figure, from eval artifacts.

Evals of one method (same head, checkpoint, canonicalizer, canon mode, suite, n_exec, step
limits) are merged into one row by episode identity (task, angle, seed, init state): shards,
or evals of other angles or init states, add their episodes; two evals of one method that hold
the same episode (a shard and the unsharded eval, the same shard twice) are refused. Each row is
labelled by what made it, read from the artifacts' provenance: the head kind and canonicalization
mode of the eval, the augmentation of the head's features and the demo fraction of their demos,
and, when the eval ran with --allow-frontend-mismatch, both front ends. Tables (markdown + JSON):
per-suite success at 0 deg (Table 1), the rotation means over -30..30 and at +-35/45 (Table 2 and
the ablation of Fig. 4, next to the paper's mean where it gives one), the oracles' means over
-30..30 and at |theta| >= 25 (Table 4), data efficiency (Table 5).

Head seeds: rows of one method that differ only in the head (heads trained with other --seed) are
labelled with their seed, and pooled into one row per method ("Seeds pooled"). The pooled interval
is Wilson's over all their episodes: it covers episode sampling, not the spread between seeds,
which the per-seed rows show. A second figure, success_vs_angle_pooled.png, draws one curve per
method with its seeds pooled.

Paired comparisons (`comparisons`): each method against GR00T N1.5, each SAVLA-head method
against SAVLA, and SAVLA against the wrapper (GR00T N1.5 + canonicalization (full), the paper's
other baseline: on Goal 90.4 against 63.5), over the episodes both ran at -30..30 (same task,
angle, episode seed, init state, and head seed: seed 0 with seed 0, ...): the success rates on those matched episodes, their ratio
(the paper's headline, SAVLA / GR00T N1.5 = 81.8 / 40.5 = 2.02 on Spatial) and difference with
95 % paired-bootstrap intervals (stats.paired_bootstrap), the discordant counts and the exact
McNemar p-value. The bootstrap is given twice: over matched episodes, as if each were independent,
and over scenes (every pair of one task and init state resampled together, under every head-seed
pair: a scene's angles share it and both heads, and the head-seed pairs of a pooled comparison
play the same scenes, so a hard scene is one piece of evidence, not one per seed pair), which is
the wider and the honest one for a sweep. Neither covers the spread between head seeds beyond those
run.

Checkpoint screening (`screening`): evals of several checkpoints of one head on init states kept
apart from the reported ones. Per head the checkpoint with the highest screening success rate
(successes / episodes, pooled over that checkpoint's screening evals) is chosen, ties going to
the later step; every reported eval of that head must run the chosen checkpoint on init states
disjoint from the screening ones.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from savla_cli.report.plots import plot_success
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, BuildContext, Store
from savla_cli.infra.options import options_from
from savla_cli.report.comparisons import comparisons
from savla_cli.report.tables import markdown, tables
from savla_cli.report.methods import merge, pooled
from savla_cli.report.screening import screen, screening_markdown

STAGE = "report"
VERSION = 9  # 2: Table 5 keeps recipes apart; 3: labels name a canonicalizer other than the features';
# 4: rows merge by episode identity, front-end mismatches are labelled, checkpoint screening;
# 5: head seeds label and pool rows, paired comparisons, the paper's means beside ours; 6: rows in ROW_ORDER;
# 7: 10,000 bootstrap draws (2,000 left the second decimal of an interval to Monte Carlo noise),
# the ratio also resampled by scene; 8: the scene bootstrap draws a scene with all its head-seed pairs
# (v7 drew each (seed pair, scene) on its own: 2 seed pairs x 20 scenes = 40 clusters where 20 scenes were played);
# 9: SAVLA is compared against the wrapper too
KIND = "report"


@dataclass(frozen=True)
class Options:
    """report's knobs: none (what it reports is its input artifacts, the evals and the screening
    evals); kept so that report takes its params the way every stage does."""

    def params(self, eval_ids: list[str], screening_ids: list[str]) -> dict:
        """The artifact's hashed params: the sorted ids of the evals, and of the screening evals
        only when given, so ids of reports without screening stay as they were."""
        p = {"evals": sorted(eval_ids)}
        if screening_ids:
            p["screening"] = sorted(screening_ids)
        return p


def run(
    store: Store,
    evals: list[Artifact],
    options: Options | None = None,
    *,
    screening: list[Artifact] | None = None,
    name: str | None = None,
    force: bool = False,
    **knobs,
) -> Artifact:
    """Build (or find) the report of `evals` (each eval once, whatever the order), with checkpoint
    screening over `screening` (module docstring)."""
    opts = options_from(Options, options, knobs, "report.run")
    if not evals:
        raise UserError("report: give at least one eval artifact")
    ids = sorted({e.id for e in evals})
    evals = [store.get(i) for i in ids]
    screen_ids = sorted({e.id for e in screening or []})
    both = sorted(set(ids) & set(screen_ids))
    if both:
        raise UserError(f"--screening: eval {both[0][:12]} is given both as a reported and as a screening eval")
    screening = [store.get(i) for i in screen_ids]

    def work(tmp: Path, ctx: BuildContext) -> dict:
        rows = merge(store, evals)
        screened = screen(store, screening, rows) if screening else {}
        pools, comps = pooled(rows), comparisons(rows)
        tabs = tables(rows, pools, comps)
        md = markdown(tabs) + ("\n" + screening_markdown(store, screened) if screened else "")
        (tmp / "report.md").write_text(md)
        kept = [{k: v for k, v in r.items() if k != "records"} for r in rows]
        (tmp / "report.json").write_text(
            json.dumps(
                {"rows": kept, "pooled": pools, "comparisons": comps, "tables": tabs, "screening": screened}, indent=2
            )
            + "\n"
        )
        plot_success(tmp / "success_vs_angle.png", {r["label"]: r["summary"] for r in rows})
        if pools:  # one curve per method: head seeds pooled where there are several
            pooled_of = {(p["method"], p["suite"]): p for p in pools}
            curves = {}
            for r in rows:
                key = (r["method"], r["info"]["suite"])
                if key in pooled_of:
                    curves[pooled_of[key]["label"]] = pooled_of[key]["summary"]
                else:
                    curves[r["label"]] = r["summary"]
            plot_success(tmp / "success_vs_angle_pooled.png", curves)
        return {
            "rows": [
                {
                    "label": r["label"],
                    "shards": r["shards"],
                    "complete": r["complete"],
                    "episodes": r["summary"]["episodes"],
                    "mean_in_range_30": r["summary"]["mean_in_range_30"],
                    "mean_extrapolation_35_45": r["summary"]["mean_extrapolation_35_45"],
                }
                for r in rows
            ],
            "pooled": [
                {"method": p["method"], "suite": p["suite"], "seeds": p["seeds"]}
                | {"mean_in_range_30": p["summary"]["mean_in_range_30"]}
                for p in pools
            ],
            "comparisons": [
                {k: c[k] for k in ("a", "b", "suite", "matched", "a_rate", "b_rate", "ratio", "diff", "mcnemar_p")}
                | {"ratio_ci95": c["bootstrap"]["ratio_ci95"], "diff_ci95": c["bootstrap"]["diff_ci95"]}
                | {"ratio_ci95_by_scene": c["bootstrap_by_scene"]["ratio_ci95"]}
                for c in comps
            ],
            "screening": {
                h: {k: v for k, v in s.items() if k != "candidates"}
                | {"candidates": [{k: t[k] for k in ("step", "successes", "n", "rate")} for t in s["candidates"]]}
                for h, s in screened.items()
            },
        }

    params = opts.params(ids, screen_ids)
    inputs = {f"eval{j}": e for j, e in enumerate(evals)}
    inputs.update({f"screen{j}": e for j, e in enumerate(screening)})
    return store.build(
        STAGE, version=VERSION, kind=KIND, params=params, inputs=inputs, work=work, name=name, force=force
    )
