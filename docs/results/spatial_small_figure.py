"""The README figure of the LIBERO-Spatial small-scale run, from the results committed beside it.

    .venv/bin/python docs/results/spatial_small_figure.py   # writes docs/spatial_small_gate.png

Left: open-loop action error on held-out demos during training (each head's metrics.json
`val_curve`) against the zero predictor. Right: success at 0 degrees on LIBERO init states 0-4
of all 10 tasks (the competence gate; Wilson 95 % intervals), the plan's threshold dashed.
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent / "spatial-small"
OUT = Path(__file__).resolve().parents[1] / "spatial_small_gate.png"
HEADS = [
    ("savla-s0", "SAVLA", "tab:blue"),
    ("groot-s0", "GR00T-style (dropout 0.2, min-max)", "tab:orange"),
    ("groot-d0-rms", "GR00T-style (dropout 0, RMS)", "tab:green"),
]


def load(name: str) -> dict | None:
    p = HERE / f"spatial-small-{name}" / "metrics.json"
    return json.loads(p.read_text()) if p.is_file() else None


def main() -> None:
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    zero = None
    for name, label, color in HEADS:
        m = load(name)
        if not m:
            continue
        c = m["val_curve"]
        a.plot([p["step"] for p in c], [p["val_err"] for p in c], "o-", ms=3, color=color, label=label)
        zero = c[-1]["zero_err"]
    if zero is not None:
        a.axhline(zero, ls="--", color="gray", label="zero predictor")
    a.set(
        xlabel="training step",
        ylabel="open-loop error on held-out demos\n(mean |a - a_demo|, raw action units)",
        ylim=(0, None),
        title="fit: held-out demos (9 train / 1 val per task)",
    )
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    xs, labels, passed = [], [], []
    for i, (name, label, color) in enumerate(HEADS):
        m = load(f"gate-{name}")
        if not m:
            continue
        s = m["success"]
        r, (lo, hi) = s["rate"], s["ci95"]
        b.bar(i, 100 * r, color=color, yerr=[[100 * (r - lo)], [100 * (hi - r)]], capsize=6)
        b.text(i, 100 * hi + 2, f"{s['successes']}/{s['n']}", ha="center")
        xs.append(i)
        if r >= 0.6:
            passed.append(label)
        labels.append(label.replace(" (", "\n("))
    b.axhline(60, ls="--", color="red", label="competence gate (60 %)")
    b.set_xticks(xs, labels, fontsize=8)
    b.set(ylabel="success at 0 deg (%)", ylim=(0, 100), title="closed loop: 0 deg, init states 0-4, 10 tasks")
    b.legend(fontsize=8)
    verdict = f"gate passed by {', '.join(passed)}" if passed else "no head passes the competence gate"
    fig.suptitle(f"LIBERO-Spatial, 10 scripted demos per task, 3,000 steps, 2-core CPU: {verdict}")
    fig.tight_layout()
    tmp = OUT.with_name(".spatial_small_gate.tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(OUT)
    print(OUT)


if __name__ == "__main__":
    main()
