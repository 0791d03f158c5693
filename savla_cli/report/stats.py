"""Success-rate statistics: Wilson score intervals and the paper's aggregates over angles.

The paper's rotation numbers are means over the 13 angles -30..30 (every 5 degrees) and over the
extrapolation angles +-35/45; we keep every count so intervals can always be recomputed.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable

from savla_cli.infra.specs import angle_key

EPISODE_FIELDS = ("task", "angle", "seed", "init")  # what identifies an episode within one method


def episode_key(r: dict) -> str:
    """The identity of an episode record: task, angle (to 1e-6 deg), seed, init state."""
    return f"{int(r['task'])}|{angle_key(r['angle'])}|{int(r['seed'])}|{int(r['init'])}"


def unique_episodes(records: Iterable[dict]) -> tuple[list[dict], int]:
    """(the records with the first of each episode key kept, how many repeats were dropped)."""
    seen, out, dropped = set(), [], 0
    for r in records:
        k = episode_key(r)
        if k in seen:
            dropped += 1
        else:
            seen.add(k)
            out.append(r)
    return out, dropped


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval for k successes in n trials (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval holds p exactly (at k = n, centre + half rounds to just below 1 = p otherwise)
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def cell(k: int, n: int) -> dict:
    lo, hi = wilson(k, n)
    return {"n": n, "successes": k, "rate": (k / n) if n else None, "ci95": [lo, hi]}


def group(records: Iterable[dict], key: str) -> dict:
    """{value of `key`: cell} over episode records with a boolean `success`."""
    counts: dict = defaultdict(lambda: [0, 0])
    for r in records:
        c = counts[r[key]]
        c[0] += bool(r["success"])
        c[1] += 1
    return {k: cell(*v) for k, v in sorted(counts.items())}


def angle_mean(per_angle: dict, predicate=lambda a: True) -> dict | None:
    """Mean of the per-angle rates over angles satisfying `predicate` (equal weight per angle,
    as the paper averages), with the pooled Wilson interval of the episodes behind it."""
    cells = [(float(a), c) for a, c in per_angle.items() if predicate(float(a)) and c["n"]]
    if not cells:
        return None
    k = sum(c["successes"] for _, c in cells)
    n = sum(c["n"] for _, c in cells)
    return {
        "mean": sum(c["rate"] for _, c in cells) / len(cells),
        "angles": [a for a, _ in cells],
        "n": n,
        "successes": k,
        "ci95_pooled": list(wilson(k, n)),
    }


def summarize(records: list[dict], *, unique: bool = True) -> dict:
    """The headline numbers of an eval: success per angle and per task, and the paper's means.
    Each episode counts once: a record repeating an earlier one's key (`episode_key`) is dropped;
    `unique=False` keeps them all (pooling heads of several seeds, whose episodes share keys)."""
    records, dropped = unique_episodes(records) if unique else (list(records), 0)
    per_angle = group(records, "angle")
    out = {
        "episodes": len(records),
        "success": cell(sum(bool(r["success"]) for r in records), len(records)),
        "per_angle": {angle_key(a): c for a, c in per_angle.items()},
        "per_task": {str(t): c for t, c in group(records, "task").items()},
        "mean_over_angles": angle_mean(per_angle),
        "mean_in_range_30": angle_mean(per_angle, lambda a: abs(a) <= 30),
        "mean_abs_ge_25": angle_mean(per_angle, lambda a: abs(a) >= 25),
        "mean_extrapolation_35_45": angle_mean(per_angle, lambda a: abs(a) in (35.0, 45.0)),
    }
    if dropped:
        out["duplicate_records_dropped"] = dropped
    return out


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the binomial(n, 1/2) sign test on the n = only_a + only_b
    discordant pairs of a paired comparison (1.0 when there are none)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_bootstrap(
    a: list[bool], b: list[bool], draws: int = 2000, seed: int = 0, clusters: list | None = None
) -> dict:
    """95 % percentile intervals of the ratio rate(a) / rate(b) and the difference rate(a) - rate(b)
    over matched pairs (a[i], b[i]), resampling with replacement (`draws` times, seeded): the pairs
    themselves, or, given `clusters` (one hashable key per pair, e.g. the scene it was played in),
    whole clusters, so that pairs which share a cluster are not counted as independent evidence.
    A resample where b never succeeds has no ratio and is left out of the ratio's interval
    (`ratio_draws_defined` says how many draws it holds)."""
    import numpy as np

    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(x) != len(y) or not len(x):
        raise ValueError("paired_bootstrap: give two equally long, non-empty outcome lists")
    rng = np.random.default_rng(seed)
    if clusters is None:
        idx = rng.integers(0, len(x), size=(draws, len(x)))
        ra, rb = x[idx].mean(axis=1), y[idx].mean(axis=1)
    else:
        if len(clusters) != len(x):
            raise ValueError("paired_bootstrap: give one cluster key per pair")
        keys = {k: i for i, k in enumerate(dict.fromkeys(clusters))}
        member = np.asarray([keys[k] for k in clusters])
        sa, sb, size = (np.bincount(member, weights=w, minlength=len(keys)) for w in (x, y, np.ones_like(x)))
        counts = rng.multinomial(len(keys), np.full(len(keys), 1.0 / len(keys)), size=draws)  # clusters drawn
        n = counts @ size
        ra, rb = (counts @ sa) / n, (counts @ sb) / n
    diff = np.percentile(ra - rb, [2.5, 97.5])
    ok = rb > 0
    ratio = np.percentile(ra[ok] / rb[ok], [2.5, 97.5]) if ok.any() else None
    out = {
        "draws": draws,
        "seed": seed,
        "ratio_ci95": None if ratio is None else [float(ratio[0]), float(ratio[1])],
        "ratio_draws_defined": int(ok.sum()),
        "diff_ci95": [float(diff[0]), float(diff[1])],
    }
    if clusters is not None:
        out["clusters"] = len(keys)
    return out


def pct(c: dict | None) -> str:
    """'62.5 [41.2, 79.8] (n=24)' for a cell; '-' for none."""
    if not c or not c.get("n"):
        return "-"
    lo, hi = c["ci95"]
    return f"{100 * c['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={c['n']})"
