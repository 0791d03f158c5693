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
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from savla_cli import stats
from savla_cli.plots import plot_success
from savla_cli.errors import UserError
from savla_cli.store import Artifact, BuildContext, Store
from savla_cli.options import options_from

STAGE = "report"
VERSION = 9  # 2: Table 5 keeps recipes apart; 3: labels name a canonicalizer other than the features';
# 4: rows merge by episode identity, front-end mismatches are labelled, checkpoint screening;
# 5: head seeds label and pool rows, paired comparisons, the paper's means beside ours; 6: rows in ROW_ORDER;
# 7: 10,000 bootstrap draws (2,000 left the second decimal of an interval to Monte Carlo noise),
# the ratio also resampled by scene; 8: the scene bootstrap draws a scene with all its head-seed pairs
# (v7 drew each (seed pair, scene) on its own: 2 seed pairs x 20 scenes = 40 clusters where 20 scenes were played);
# 9: SAVLA is compared against the wrapper too
SCREENING_RULE = (
    "per head, the checkpoint with the highest screening success rate (successes / episodes over "
    "its screening evals); ties go to the later step"
)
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


# The paper's means over the 13 angles -30..30 (%), by suite and method label: its rotation
# figure's caption (SAVLA and GR00T N1.5 on four suites), and on LIBERO-Goal its ablation figure,
# rotation-augmentation table and oracle table; docs/facts.md, "The paper's rotation numbers".
PAPER_MEAN_13 = {
    ("libero_spatial", "SAVLA"): 81.8,
    ("libero_spatial", "GR00T N1.5"): 40.5,
    ("libero_object", "SAVLA"): 53.9,
    ("libero_object", "GR00T N1.5"): 26.0,
    ("libero_goal", "SAVLA"): 90.4,
    ("libero_goal", "GR00T N1.5"): 41.5,
    ("libero_goal", "SAVLA w/o canonicalization"): 46.0,
    ("libero_goal", "GR00T N1.5 + canonicalization (full)"): 63.5,
    ("libero_goal", "GR00T N1.5 + rotation aug. (warped)"): 69.1,
    ("libero_goal", "GR00T N1.5 + rotation aug. (re-rendered)"): 74.5,
    ("libero_goal", "SAVLA + ground-truth angle"): 90.9,
    ("libero_goal", "SAVLA + true canonical view"): 97.3,
    ("libero_10", "SAVLA"): 25.4,
    ("libero_10", "GR00T N1.5"): 22.7,
}
ROW_ORDER = (  # rows and curves in this order (the paper's method, its baseline, ablations, oracles)
    ("savla", "learned"),
    ("groot", "none"),
    ("groot", "learned"),
    ("savla", "none"),
    ("savla", "oracle-angle"),
    ("savla", "oracle-view"),
    ("groot", "oracle-angle"),
    ("groot", "oracle-view"),
)
_METHOD = METHOD_NAMES[("savla", "learned")]
# What `comparisons` compares against, in this order, and which methods (name, head kind) meet each:
# every method the plain baseline, SAVLA's ablations and oracles SAVLA, SAVLA itself the wrapper.
REFERENCES = {
    METHOD_NAMES[("groot", "none")]: lambda method, head: True,
    _METHOD: lambda method, head: head == "savla",
    METHOD_NAMES[("groot", "learned")]: lambda method, head: method == _METHOD,
}
BOOTSTRAP_DRAWS = 10000


def eval_init_states(params: dict) -> list[int]:
    """The init states an eval ran (its params' `init_states`, else 0..episodes_per_angle-1)."""
    return list(params.get("init_states") or range(int(params["episodes_per_angle"])))


def eval_step(head: Artifact, ev: Artifact) -> int | None:
    """The training step of the weights an eval ran: its --checkpoint, else the head's final step."""
    if ev.params.get("checkpoint") is not None:
        return int(ev.params["checkpoint"])
    meta = head.path / "head.json"
    if meta.is_file():
        step = json.loads(meta.read_text()).get("step")
    else:  # a head the store knows only by its manifest (an imported eval's): its training steps
        step = (head.params.get("train") or {}).get("steps")
    return int(step) if step is not None else None


def provenance(store: Store, ev: Artifact) -> dict:
    """What made an eval: head kind, canon mode, features recipe, demo fraction, suite."""
    head = store.lookup(ev.inputs["head"])  # an imported eval's head may be known by its manifest only
    hp = head.params
    info = {
        "head": hp.get("head"),
        "canon_mode": ev.params["canon_mode"],
        "suite": ev.params["suite"],
        "augmentation": None,
        "recipe": None,
        "fraction": 1.0,
        "head_id": head.id,
        "checkpoint": ev.params.get("checkpoint"),
        "step": eval_step(head, ev),
        "init_states": eval_init_states(ev.params),
        "head_seed": (hp.get("train") or {}).get("seed"),
    }
    fe = ev.metrics.get("frontend")
    if fe:
        info["frontend"] = {
            "train": fe["train"]["text"],
            "eval": fe["eval"]["text"],
            "relation": fe["relation"],
            "mismatch_allowed": bool(fe["mismatch_allowed"]),
        }
    feats_id = head.inputs.get("features")
    if feats_id:
        feats = store.lookup(feats_id)  # an imported head's features: their manifest, kept on import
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
            demos = store.lookup(demos_id)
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
    fe = info.get("frontend")
    if fe and fe.get("mismatch_allowed"):
        train = fe["train"].split(" (features ")[0]
        name += f" [front-end mismatch allowed: trained on {train}; {fe['eval']}]"
    return name


METHOD_PARAMS = ("suite", "canon_mode", "checkpoint", "n_exec", "max_steps", "wait_steps")


def method_key(ev: Artifact) -> str:
    """What defines a method (one row): the eval's inputs (head, canonicalizer) and the params
    that change an episode's outcome; tasks, angles, seeds, init states and shards do not."""
    return json.dumps({"inputs": ev.inputs, "params": {k: ev.params.get(k) for k in METHOD_PARAMS}}, sort_keys=True)


def _records(ev: Artifact) -> list[dict]:
    lines = (ev.path / "episodes.jsonl").read_text().splitlines()
    return stats.unique_episodes(json.loads(x) for x in lines if x.strip())[0]


def merge(store: Store, evals: list[Artifact]) -> list[dict]:
    """Rows: evals of one method merged by episode identity, with their records and summary.
    Two evals of one method holding the same episode are refused (one line)."""
    groups: dict = defaultdict(list)
    for ev in evals:
        groups[method_key(ev)].append(ev)
    rows = []
    for members in groups.values():
        specs: dict = defaultdict(list)  # one evaluation's shards
        for m in members:
            specs[json.dumps({k: v for k, v in m.params.items() if k != "shard"}, sort_keys=True)].append(m)
        shard_text, complete = [], True
        for spec_members in specs.values():
            shards = sorted(tuple(m.params["shard"]) for m in spec_members)
            if len(set(shards)) != len(shards):
                raise UserError(f"report: shard {shards} of one evaluation given twice; pass each shard once")
            n = shards[0][1]
            shard_text.append(f"{len(shards)}/{n}")
            complete = complete and len(shards) == n and {s[1] for s in shards} == {n}
        info = provenance(store, members[0])
        owner: dict[str, str] = {}
        records = []
        for m in members:
            for r in _records(m):
                k = stats.episode_key(r)
                if k in owner:
                    raise UserError(
                        f"report: evals {owner[k][:12]} and {m.id[:12]} of one method ({label(info)}) "
                        f"both hold episode task|angle|seed|init = {k}; pass each episode once "
                        f"(not a shard together with the unsharded eval)"
                    )
                owner[k] = m.id
                records.append(r)
        info["init_states"] = sorted({i for m in members for i in eval_init_states(m.params)})
        name = label(info)
        rows.append(
            {
                "label": name,
                "method": name,
                "info": info,
                "evals": [m.id for m in members],
                "shards": ", ".join(shard_text),
                "complete": complete,
                "summary": stats.summarize(records),
                "records": records,  # for pooling and pairing; left out of report.json
            }
        )
    _name_seeds(rows)
    rows.sort(key=_row_order)
    return rows


def _seed_order(seed: int | None) -> tuple:
    """Head seeds ascending, an unknown seed (None) last."""
    return (seed is None, seed or 0)


def _row_order(r: dict) -> tuple:
    key = (r["info"]["head"], r["info"]["canon_mode"])
    rank = ROW_ORDER.index(key) if key in ROW_ORDER else len(ROW_ORDER)
    return (r["info"]["suite"], rank, r["method"], _seed_order(r["info"]["head_seed"]), r["label"])


def _name_seeds(rows: list[dict]) -> None:
    """Give rows sharing a label their head's seed (and, where the seed is shared too, the head's
    id), so that every row's label is its own; `method` keeps the label without them."""
    by_label: dict = defaultdict(list)
    for r in rows:
        by_label[r["label"]].append(r)
    for same in by_label.values():
        if len(same) < 2:
            continue
        seeds = [r["info"]["head_seed"] for r in same]
        for r in same:
            seed = r["info"]["head_seed"]
            head = f", head {r['info']['head_id'][:8]}" if seeds.count(seed) > 1 else ""
            r["suffix"] = f" (seed {seed}{head})"
            r["label"] += r["suffix"]


def pooled(rows: list[dict], word: str = "seeds") -> list[dict]:
    """One row per method (and suite) whose rows are heads of distinct seeds: all their episodes,
    labelled by `pooled_label` (`word` names the rows: seeds, or replicates of several builds)."""
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(r["method"], r["info"]["suite"])].append(r)
    out = []
    for (method, suite), same in groups.items():
        seeds = [r["info"]["head_seed"] for r in same]
        if len(same) < 2 or None in seeds or len(set(seeds)) < len(seeds):
            continue
        same = sorted(same, key=lambda r: r["info"]["head_seed"])
        out.append(
            {
                "method": method,
                "suite": suite,
                "seeds": [r["info"]["head_seed"] for r in same],
                "rows": [r["label"] for r in same],
                "label": pooled_label(method, same, word),
                "summary": stats.summarize([x for r in same for x in r["records"]], unique=False),
            }
        )
    return out


def pooled_label(method: str, same: list[dict], word: str = "seeds") -> str:
    """'SAVLA (seeds 0, 1 pooled; -45, -35, 35, 45 deg: seed 0 only)': the method's rows pooled,
    naming the angles that only some of them hold, so a curve does not claim more than it pools."""
    reps = [str(r["info"]["head_seed"]) for r in same]
    held: dict = defaultdict(set)
    for r, rep in zip(same, reps):
        for a in r["summary"]["per_angle"]:
            held[float(a)].add(rep)
    fewer: dict = defaultdict(list)
    for a in sorted(held):
        if len(held[a]) < len(reps):
            fewer[tuple(x for x in reps if x in held[a])].append(f"{a:g}")
    one = word.rstrip("s")
    parts = [f"{word} {', '.join(reps)} pooled"]
    parts += [
        f"{', '.join(angles)} deg: {one if len(sub) == 1 else word} {', '.join(sub)} only"
        for sub, angles in fewer.items()
    ]
    return f"{method} ({'; '.join(parts)})"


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
    """Paired comparisons over matched episodes at -30..30 (module docstring), one per `compared`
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


def screen(store: Store, screening: list[Artifact], rows: list[dict]) -> dict:
    """Choose each screened head's checkpoint (SCREENING_RULE) and check the reported rows of that
    head against it: same step, init states disjoint from the screening ones. Returns the record
    for report.json, keyed by head id."""
    out: dict = {}
    by_head: dict = defaultdict(list)
    for r in merge(store, screening):
        by_head[r["info"]["head_id"]].append(r)
    for head_id, cands in by_head.items():
        setups = {json.dumps({k: c["info"][k] for k in ("suite", "canon_mode")}, sort_keys=True) for c in cands}
        if len(setups) > 1:
            raise UserError(
                f"--screening: the evals of head {head_id[:12]} differ in more than the checkpoint "
                f"({', '.join(sorted(c['label'] for c in cands))}); screen one head's checkpoints "
                f"with one eval setup"
            )
        steps = [c["info"]["step"] for c in cands]
        if len(set(steps)) != len(steps):
            raise UserError(
                f"--screening: head {head_id[:12]} has two screening rows at step "
                f"{next(s for s in steps if steps.count(s) > 1)}; give each checkpoint once"
            )
        table = []
        for c in sorted(cands, key=lambda c: (c["info"]["step"] is None, c["info"]["step"] or 0)):
            cell = c["summary"]["success"]
            table.append(
                {
                    "step": c["info"]["step"],
                    "checkpoint": c["info"]["checkpoint"],
                    "label": c["label"],
                    "successes": cell["successes"],
                    "n": cell["n"],
                    "rate": cell["rate"],
                    "ci95": cell["ci95"],
                    "evals": c["evals"],
                    "init_states": c["info"]["init_states"],
                }
            )
        best = max(table, key=lambda t: (t["rate"] or 0.0, t["step"] if t["step"] is not None else -1))
        screen_inits = sorted({i for t in table for i in t["init_states"]})
        out[head_id] = {
            "rule": SCREENING_RULE,
            "candidates": table,
            "chosen_step": best["step"],
            "chosen_checkpoint": best["checkpoint"],
            "init_states": screen_inits,
        }
        for r in rows:
            info = r["info"]
            if info["head_id"] != head_id:
                continue
            if info["step"] != best["step"]:
                raise UserError(
                    f"--screening: '{r['label']}' runs head {head_id[:12]} at step {info['step']}, but "
                    f"screening chose step {best['step']} ({best['successes']}/{best['n']}); evaluate "
                    f"that checkpoint (savla eval --checkpoint {best['step']})"
                )
            both = sorted(set(info["init_states"]) & set(screen_inits))
            if both:
                raise UserError(
                    f"--screening: '{r['label']}' uses init states {both} that also screened head "
                    f"{head_id[:12]}; report evals on --init-states disjoint from the screening ones"
                )
    return out


def screening_markdown(store: Store, screened: dict) -> str:
    if not screened:
        return ""
    lines = [
        "### Checkpoint screening",
        "",
        f"Rule: {SCREENING_RULE}.",
        "",
        "| head | step | screening success (%) [Wilson 95 %] (n) | init states | chosen |",
        "|---|---|---|---|---|",
    ]
    for head_id, s in screened.items():
        names = sorted(store.names_of(head_id))
        head = f"{names[0]} ({head_id[:12]})" if names else head_id[:12]
        for t in s["candidates"]:
            cell = stats.pct({"n": t["n"], "rate": t["rate"], "ci95": t["ci95"]})
            lines.append(
                f"| {head} | {t['step']} | {cell} | {_ranges(t['init_states'])} | "
                f"{'**chosen**' if t['step'] == s['chosen_step'] else ''} |"
            )
    return "\n".join(lines) + "\n"


def _ranges(ix: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2,5'."""
    out, start = [], None
    for j, i in enumerate(ix):
        if start is None:
            start = i
        if j + 1 == len(ix) or ix[j + 1] != i + 1:
            out.append(f"{start}" if start == i else f"{start}-{i}")
            start = None
    return ",".join(out)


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
