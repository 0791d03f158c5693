"""report's checkpoint screening: per head, the checkpoint chosen on screening evals, and the check
of the reported evals against it.
"""

from __future__ import annotations

import json
from collections import defaultdict

from savla_cli.report import stats
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, Store
from savla_cli.report.methods import merge


SCREENING_RULE = (
    "per head, the checkpoint with the highest screening success rate (successes / episodes over "
    "its screening evals); ties go to the later step"
)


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
