"""3D plan view: every fragment in its own colour at its current pose, its planned pose in green,
unfractured bones white, from the camera presets of :mod:`scene`.

Poses are 4x4 LPS motions of the surfaces as extracted from the label map they come from: for a
preoperative label map the current pose is the identity and the planned pose the plan's matrix; for
the intraoperative scene the current pose is the registration and the planned pose the guidance target.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv

from fracture_reduction.logic.geometry import compose, invert
from fracture_reduction.widgets.scene import BONE_COLOR, FRAGMENT_COLORS, PLAN_COLOR, moved, render, scene_plotter

BONES = {0: "sacrum", 1: "left innominate", 2: "right innominate"}
PLAN_OPACITY = 0.45
MOVED_TOLERANCE = 0.5  # mm / deg: a planned pose closer than this to the current one is not drawn


def bone_of(label: int) -> str:
    """Bone of a PENGWIN fragment label: 1-10 sacrum, 11-20 left, 21-30 right innominate."""
    return BONES.get((int(label) - 1) // 10, "other")


def unfractured(labels) -> set[int]:
    """The labels that are the only fragment of their bone (an unbroken sacrum or innominate)."""
    labels = [int(v) for v in labels]
    return {v for v in labels if sum(bone_of(w) == bone_of(v) for w in labels) == 1}


def fragment_colors(labels) -> dict[int, str]:
    """Colour of each label: white for unfractured bones, the fragment palette (in label order) else."""
    whole = unfractured(labels)
    broken = [v for v in sorted(int(v) for v in labels) if v not in whole]
    colors = {v: FRAGMENT_COLORS[k % len(FRAGMENT_COLORS)] for k, v in enumerate(broken)}
    colors.update({v: BONE_COLOR for v in whole})
    return colors


def poses_differ(a: np.ndarray, b: np.ndarray, extent_mm: float = 100.0) -> bool:
    """Whether two poses differ by more than MOVED_TOLERANCE (mm at ``extent_mm`` from the origin)."""
    residual = compose(a, invert(b))
    return bool(np.abs(residual[:3, 3]).max() > MOVED_TOLERANCE
                or np.abs(residual[:3, :3] - np.eye(3)).max() * extent_mm > MOVED_TOLERANCE)


def shows_plan(label: int, colors: dict, planned: dict, pose) -> bool:
    """Whether to draw ``label``'s planned pose: always for a fragment, for an unfractured bone only
    when the plan moves it."""
    return label in planned and (colors[label] != BONE_COLOR or poses_differ(np.asarray(planned[label]), pose))


def plan_meshes(surfaces: dict[int, pv.PolyData], current: dict | None = None, planned: dict | None = None):
    """``(mesh, colour, opacity)`` triples and legend entries of a plan scene.

    ``surfaces``: label -> LPS polydata; ``current`` / ``planned``: label -> 4x4 motion of that
    surface (missing: identity / not drawn)."""
    current, planned = current or {}, planned or {}
    colors = fragment_colors(surfaces)
    meshes, legend = [], []
    for label in sorted(surfaces):
        surface, pose = surfaces[label], np.asarray(current.get(label, np.eye(4)), dtype=float)
        meshes.append((moved(surface, pose), colors[label], 1.0))
        if colors[label] != BONE_COLOR:
            legend.append((f"{label} {bone_of(label)}", colors[label]))
        if shows_plan(label, colors, planned, pose):
            meshes.append((moved(surface, np.asarray(planned[label], dtype=float)), PLAN_COLOR, PLAN_OPACITY))
    if planned:
        legend.append(("planned pose", PLAN_COLOR))
    if any(c == BONE_COLOR for c in colors.values()):
        legend.append(("unfractured bone", "#b0a890"))  # the legend swatch of white bone, visible on white
    return meshes, legend


def render_plan(surfaces: dict[int, pv.PolyData], path, current: dict | None = None,
                planned: dict | None = None, camera: str = "ap", size=(800, 800),
                title: str | None = None, overwrite: bool = True) -> str:
    """Render a plan scene (see :func:`plan_meshes`) offscreen to a PNG at ``size`` pixels."""
    meshes, legend = plan_meshes(surfaces, current, planned)
    return render(meshes, path, camera, size, title, legend, overwrite)


def plan_plotter(surfaces: dict[int, pv.PolyData], current: dict | None = None, planned: dict | None = None,
                 camera: str = "ap", title: str | None = None, off_screen: bool = False) -> pv.Plotter:
    """An (interactive by default) plotter of the same scene, for ``open_viewer``."""
    meshes, legend = plan_meshes(surfaces, current, planned)
    return scene_plotter(meshes, camera, (1000, 800), title, legend, off_screen=off_screen)
