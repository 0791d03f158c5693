"""Figures a reader would rather look at than read: success vs. scene rotation, loss curves.

Every figure is written to a temporary name and renamed, like every other artifact file.
"""

from __future__ import annotations

import os
from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp)
    _pyplot().close(fig)
    os.replace(tmp, path)


def plot_success(path: Path, curves: dict[str, dict]) -> None:
    """Success (%) vs scene rotation (deg), one curve per metrics dict, Wilson 95 % bars; the legend
    below the axes, where it covers no curve (the figure grows by a line per curve)."""
    plt = _pyplot()
    n = len(curves)
    fig, ax = plt.subplots(figsize=(6.4, 3.6 + 0.2 * n), dpi=120)
    for i, (label, m) in enumerate(curves.items()):
        pa = m["per_angle"]
        angles = sorted(pa, key=float)
        dodge = (i - (n - 1) / 2) * 0.6  # degrees: keep the curves' error bars apart
        x = [float(a) + dodge for a in angles]
        y = [100 * pa[a]["rate"] for a in angles]
        lo = [100 * (pa[a]["rate"] - pa[a]["ci95"][0]) for a in angles]
        hi = [100 * (pa[a]["ci95"][1] - pa[a]["rate"]) for a in angles]
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label)
    ax.set_xlabel("scene rotation θ (deg)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    fig.tight_layout()
    _save(fig, path)


def plot_probe(path: Path, by_angle: dict[str, dict], label: str) -> None:
    """`savla probe`'s figure: the chunks' translation error (and the zero predictor's) and the
    motion-direction error against the scene rotation, one probe."""
    plt = _pyplot()
    angles = sorted(by_angle, key=float)
    x = [float(a) for a in angles]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.0, 3.4), dpi=120)
    ax.plot(x, [by_angle[a]["err_xyz"] for a in angles], marker="o", label=label)
    ax.plot(x, [by_angle[a]["zero_xyz"] for a in angles], ls="--", color="gray", label="zero predictor")
    ax.set_ylabel("translation |error| (LIBERO action units)")
    bx.plot(x, [by_angle[a]["dir_err_deg"] for a in angles], marker="o")
    bx.set_ylabel("motion direction error (deg)")
    for a in (ax, bx):
        a.set_xlabel("scene rotation θ (deg)")
        a.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_losses(path: Path, curves: dict[str, tuple[list[int], list[float]]], ylabel: str = "loss") -> None:
    """Training curves: {label: (steps, values)}, log-scale y."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, (x, y) in curves.items():
        ax.plot(x, y, label=label)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_train_val(path: Path, train: tuple[list[int], list[float]], val_curve: list[dict], label: str = "") -> None:
    """Two panels side by side: the training loss (log y) and the open-loop validation error of
    `val_curve` ({step, val_err, zero_err, mean_err}) with the zero and mean-action predictors."""
    plt = _pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10.0, 4.0), dpi=120)
    ax0.plot(*train, label=label or "train")
    ax0.set_xlabel("step")
    ax0.set_ylabel("flow-matching loss (training batches)")
    ax0.set_yscale("log")
    ax0.grid(alpha=0.3)
    ax0.legend(fontsize=8)
    x = [p["step"] for p in val_curve]
    ax1.plot(x, [p["val_err"] for p in val_curve], marker="o", label=f"{label} (held-out demos)".strip())
    ax1.plot(x, [p["zero_err"] for p in val_curve], linestyle="--", color="gray", label="zero predictor")
    if all("mean_err" in p for p in val_curve):
        ax1.plot(x, [p["mean_err"] for p in val_curve], linestyle=":", color="black", label="mean action")
    if all("val_err_xyz" in p for p in val_curve):  # translation alone: what the 7-number mean can hide
        ax1.plot(x, [p["val_err_xyz"] for p in val_curve], marker="s", color="tab:red", label="translation (xyz)")
        ax1.plot(
            x,
            [p["zero_err_xyz"] for p in val_curve],
            linestyle="--",
            color="tab:red",
            alpha=0.5,
            label="translation, zero predictor",
        )
    ax1.set_xlabel("step")
    ax1.set_ylabel("open-loop error (mean |a - a_demo|)")
    ax1.set_ylim(bottom=0)
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_image_grid(path: Path, rows: list[tuple], row_labels: list[str], columns: tuple, title: str) -> None:
    """uint8 images in a grid, a row per entry of `rows` (one image per column), shown pixel for pixel
    (no smoothing), column titles on top and row labels on the left."""
    plt = _pyplot()
    size = (2.2 * len(columns), 2.2 * len(rows) + 0.4)
    fig, axes = plt.subplots(len(rows), len(columns), figsize=size, dpi=120, squeeze=False)
    for r, (label, images) in enumerate(zip(row_labels, rows)):
        for c, im in enumerate(images):
            ax = axes[r][c]
            ax.imshow(im, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(columns[c], fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
