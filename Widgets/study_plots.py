"""Box plots of a leave-one-out study, like the source study's Figs. 5-8 (matplotlib, no display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from fracture_reduction.logic.metrics import SUCCESS_DICE  # noqa: E402
from fracture_reduction.logic.study import SUCCESS_MM  # noqa: E402


def _box(ax, groups: dict, ylabel: str, limit: float | None = None):
    names = list(groups)
    ax.boxplot([groups[n] for n in names], showfliers=True)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    if limit:
        ax.axhline(limit, color="grey", linestyle=":", linewidth=1)
    ax.grid(axis="y", alpha=0.3)


def _save(fig, path: Path, written: list) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)


def _mm_and_deg(path: Path, groups: dict, what: str, limit, width: float, written: list) -> None:
    """Two box plots side by side: mm and deg per group (``groups``: name -> (mm list, deg list))."""
    fig, axes = plt.subplots(1, 2, figsize=(width, 4.5))
    _box(axes[0], {k: v[0] for k, v in groups.items()}, f"{what} (mm)", limit)
    _box(axes[1], {k: v[1] for k, v in groups.items()}, f"{what} (deg)", limit)
    _save(fig, path, written)


def box_plots(rows, out) -> list[Path]:
    """planning.png (plan error per category and method), registration.png and segmentation.png in ``out``
    from the study's CSV rows (dicts); returns the files written."""
    out = Path(out)
    good = [r for r in rows if not r.get("error")]
    written = []
    plan = {}
    for r in good:
        if r["dislocated"]:
            mm, deg = plan.setdefault(f"{r['category']}\n{r['method']}/{r['segmentation']}", ([], []))
            mm.append(r["plan_error_mm"])
            deg.append(r["plan_error_deg"])
    if plan:
        _mm_and_deg(out / "planning.png", plan, "plan error", SUCCESS_MM, 12, written)
    registered = {(r["subject"], r["category"], r["fragment"]): r for r in good  # once per fragment
                  if r["dislocated"] and r.get("registration_error_mm") not in (None, "")}
    if registered:
        groups = {}
        for (_, category, _), r in registered.items():
            mm, deg = groups.setdefault(category, ([], []))
            mm.append(r["registration_error_mm"])
            deg.append(r["registration_error_deg"])
        _mm_and_deg(out / "registration.png", groups, "3D-2D error", None, 9, written)
    dice = {}
    for r in good:
        dice.setdefault(r["segmentation"], {})[(r["subject"], r["category"], r["fragment"])] = r["dice"]
    if dice:
        fig, ax = plt.subplots(figsize=(5, 4))
        _box(ax, {k: list(v.values()) for k, v in dice.items()}, "Dice per fragment", SUCCESS_DICE)
        _save(fig, out / "segmentation.png", written)
    return written
