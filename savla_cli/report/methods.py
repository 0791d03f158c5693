"""report's rows: evals of one method merged by episode identity, labelled by what made them, head
seeds named and pooled.
"""

from __future__ import annotations

import json
from collections import defaultdict

from savla_cli.report import stats
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, Store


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
        "treatment": ev.params.get("treatment"),  # the warp's wedge (eval --treatment); None: as warped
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
    if info.get("treatment"):
        name += f" + wedge {info['treatment']}"
    if info.get("checkpoint"):
        name += f" (step {info['checkpoint']})"
    if info.get("canon"):
        name += f" (canonicalizer {info['canon']})"
    fe = info.get("frontend")
    if fe and fe.get("mismatch_allowed"):
        train = fe["train"].split(" (features ")[0]
        name += f" [front-end mismatch allowed: trained on {train}; {fe['eval']}]"
    return name


METHOD_PARAMS = ("suite", "canon_mode", "checkpoint", "n_exec", "max_steps", "wait_steps", "treatment")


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
