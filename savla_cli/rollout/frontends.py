"""The front end a head was trained on (from its features' provenance) against the one an eval
feeds, in words and in metrics.json's `frontend` record (stages/evaluate.py's docstring, "Front
end").
"""

from __future__ import annotations

from savla_cli.policy import frontend as FE
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, Store


def _canon_name(store: Store, canon_id: str) -> str:
    names = sorted(store.names_of(canon_id))
    return f"{names[0]} ({canon_id[:12]})" if names else canon_id[:12]


def training_frontend(store: Store, head: Artifact, meta: dict) -> dict:
    """The front end the head's features were made with, from their provenance (the head's
    `features` input; head.json's `canon` when that artifact is not in the store)."""
    feats_id = head.inputs.get("features") or meta.get("features")
    fe = {"kind": "raw", "canon": None, "angle": None, "augmentation": None, "features": feats_id}
    feats = None
    if feats_id:
        try:
            feats = store.lookup(feats_id)  # its manifest is enough: an imported head's features
        except UserError:
            feats = None
    if feats is not None:
        fp = feats.params
        fe["canon"] = feats.inputs.get("canon") or None
        if fp.get("recipe", "paper") == "consistent":
            fe["kind"] = "consistent"
            fe["angle"] = fp.get("consistent_angle", "estimated")
        elif fe["canon"]:
            fe["kind"] = "canonical"
        if fp.get("augment_warped"):
            fe["augmentation"] = "warped"
        elif (feats.inputs.get("rerendered") or fp.get("rerendered")) and fe["kind"] != "consistent":
            fe["augmentation"] = "re-rendered"
    elif meta.get("canon"):
        fe.update(kind="canonical", canon=meta["canon"])
    return fe


def describe_training(store: Store, fe: dict) -> str:
    """'canonical views through canonicalizer canon-a (features 1a2b3c4d5e6f)' and the like."""
    if fe["kind"] == "raw":
        text = "raw frames" + (f" with rotation augmentation ({fe['augmentation']})" if fe["augmentation"] else "")
    elif fe["kind"] == "canonical":
        text = f"canonical views through canonicalizer {_canon_name(store, fe['canon'])}"
    elif fe["canon"]:
        text = f"canonicalization-consistent views through canonicalizer {_canon_name(store, fe['canon'])}"
    else:
        text = "canonicalization-consistent views warped by the true angle"
    return text + (f" (features {fe['features'][:12]})" if fe.get("features") else "")


def describe_eval(store: Store, mode: str, canon_id: str | None) -> str:
    if mode == "none":
        return "--canon-mode none feeds raw views"
    if mode == "learned":
        return f"--canon-mode learned feeds canonical views through canonicalizer {_canon_name(store, canon_id)}"
    if mode == "oracle-angle":
        return "--canon-mode oracle-angle feeds views warped by the true angle"
    return "--canon-mode oracle-view feeds the true canonical render"


def check_frontend(
    store: Store, head: Artifact, meta: dict, canon_mode: str, canon: Artifact | None, allow_mismatch: bool
) -> dict:
    """The `frontend` record of metrics.json; a UserError for a mismatch that was not asked for
    (the table in stages/evaluate.py's docstring)."""
    fe = training_frontend(store, head, meta)
    canon_id = canon.id if canon is not None else None
    rel, why = FE.relation(fe["kind"], fe["canon"], meta["head"], canon_mode, canon_id)
    train_text, eval_text = describe_training(store, fe), describe_eval(store, canon_mode, canon_id)
    if rel == "mismatch" and not allow_mismatch:
        flag = "--canon-mode none" if canon_mode == "none" else "--canon"
        raise UserError(
            f"{flag}: the head was trained on {train_text}; {eval_text} ({why}); pass "
            f"--allow-frontend-mismatch to run this ablation"
        )
    return {
        "train": {**fe, "text": train_text},
        "eval": {"canon_mode": canon_mode, "canon": canon_id, "text": eval_text},
        "relation": rel,
        "why": why,
        "mismatch_allowed": rel == "mismatch",
    }
