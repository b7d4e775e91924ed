"""Box plots of a leave-one-out study, like the source study's Figs. 5-8 (matplotlib, no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _box(ax, groups: dict, ylabel: str, limit: float | None = None):
    names = list(groups)
    ax.boxplot([groups[n] for n in names], showfliers=True)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    if limit:
        ax.axhline(limit, color="grey", linestyle=":", linewidth=1)
    ax.grid(axis="y", alpha=0.3)


def box_plots(rows, out) -> list[Path]:
    """planning.png (plan error per category and method), registration.png and segmentation.png in ``out``
    from the study's CSV rows (dicts); returns the files written."""
    out = Path(out)
    good = [r for r in rows if not r.get("error")]
    written = []
    plan = {}
    for r in good:
        if r["dislocated"]:
            key = f"{r['category']}\n{r['method']}/{r['segmentation']}"
            plan.setdefault(key, ([], []))
            plan[key][0].append(r["plan_error_mm"])
            plan[key][1].append(r["plan_error_deg"])
    if plan:
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        _box(axes[0], {k: v[0] for k, v in plan.items()}, "plan error (mm)", 5.0)
        _box(axes[1], {k: v[1] for k, v in plan.items()}, "plan error (deg)", 5.0)
        fig.tight_layout()
        fig.savefig(out / "planning.png", dpi=100)
        plt.close(fig)
        written.append(out / "planning.png")
    registered = {}
    for r in good:
        if r.get("registration_error_mm") not in (None, ""):
            registered[(r["subject"], r["category"], r["fragment"])] = r
    if registered:
        groups_mm, groups_deg = {}, {}
        for (_, category, _), r in registered.items():
            groups_mm.setdefault(category, []).append(r["registration_error_mm"])
            groups_deg.setdefault(category, []).append(r["registration_error_deg"])
        fig, axes = plt.subplots(1, 2, figsize=(9, 4))
        _box(axes[0], groups_mm, "3D-2D error (mm)")
        _box(axes[1], groups_deg, "3D-2D error (deg)")
        fig.tight_layout()
        fig.savefig(out / "registration.png", dpi=100)
        plt.close(fig)
        written.append(out / "registration.png")
    dice = {}
    for r in good:
        dice.setdefault(r["segmentation"], {})[(r["subject"], r["category"], r["fragment"])] = r["dice"]
    if dice:
        fig, ax = plt.subplots(figsize=(5, 4))
        _box(ax, {k: list(v.values()) for k, v in dice.items()}, "Dice per fragment", 0.70)
        fig.tight_layout()
        fig.savefig(out / "segmentation.png", dpi=100)
        plt.close(fig)
        written.append(out / "segmentation.png")
    return written
