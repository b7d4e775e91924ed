"""Render what a folder holds: a CASE folder, a plan folder, a registration folder, or a demo output
folder with ``case/``, ``plan/``, ``registration/`` (and ``report.json``).

- ``plan_CAMERA.png`` (cameras ap, inlet, outlet, lateral): the 3D plan view. With a plan, fragments at
  their preoperative pose and the plan in green; with a case alone, the ground-truth healthy pose
  (inverse of the simulated dislocation) in green; with a plan folder alone, the surfaces of
  ``planned_labels.nii.gz`` moved back by the inverse plan.
- ``guidance_VIEW.png`` per fluoroscopy view of the case: registered DRR edges and the planned pose
  (with a registration folder), or the simulator's ground truth (true geometry and intraoperative poses).
- ``report.html`` when ``report.json`` is present: the HTML case report with these images.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import compose, invert
from fracture_reduction.logic.projection import CArmGeometry
from fracture_reduction.widgets.guidance_view import guidance_layers, render_guidance
from fracture_reduction.widgets.plan_view import plan_plotter, render_plan
from fracture_reduction.widgets.report import merge_plan_terms, write_report
from fracture_reduction.widgets.scene import CAMERAS, label_surfaces

MARKERS = {"case": "case.json", "plan": "plan.json", "registration": "registration.json"}


@dataclass
class Sources:
    """The folders found: each ``None`` when absent; ``report`` is a report.json path."""
    case: Path | None = None
    plan: Path | None = None
    registration: Path | None = None
    report: Path | None = None


def find_sources(directory) -> Sources:
    """Which of case / plan / registration folders (and report.json) ``directory`` is or holds."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: not a folder")
    found = Sources()
    if (directory / "report.json").is_file():
        found.report = directory / "report.json"
    # A run folder (workflow.run_case) keeps one plan per method in plan/METHOD/; its report's method first.
    method = io.read_json(found.report).get("planning", {}).get("method", "") if found.report else ""
    for kind, marker in MARKERS.items():
        candidates = [directory, directory / kind, directory / kind / method, *sorted((directory / kind).glob("*"))]
        for folder in candidates:
            if (folder / marker).is_file():
                setattr(found, kind, folder)
                break
    if not (found.case or found.plan or found.registration):
        raise InputError(f"{directory}: holds no case.json, plan.json or registration.json "
                         f"(nor case/, plan/, registration/ folders with them)")
    return found


def _matrices(entries, where: str) -> dict[int, np.ndarray]:
    """``{label: 4x4}`` from a list of ``{label, matrix}`` records."""
    try:
        return {int(e["label"]): io.read_matrix(e["matrix"], f"{where}: fragment {e['label']} matrix")
                for e in entries}
    except (KeyError, TypeError):
        raise InputError(f"{where}: each fragment needs a label and a 4x4 matrix") from None


def _truth(record: dict, key: str) -> dict[int, np.ndarray]:
    return {int(f["label"]): np.asarray(f[key], dtype=float) for f in record["fragments"]}


def plan_scene(sources: Sources):
    """``(labels image, current poses, planned poses, title)`` of the 3D plan view, or None."""
    if sources.plan:
        plan = io.read_json(sources.plan / "plan.json")
        planned = _matrices(plan.get("fragments", []), str(sources.plan / "plan.json"))
        method = plan.get("method", "plan")
        if sources.case:
            return (io.read_image(sources.case / "labels.nii.gz"), {}, planned,
                    f"{method} plan: fragments at preoperative pose, planned pose green")
        labels = io.read_image(sources.plan / "planned_labels.nii.gz")
        return (labels, {k: invert(m) for k, m in planned.items()}, {k: np.eye(4) for k in planned},
                f"{method} plan: fragments at preoperative pose, planned pose green")
    if sources.case:
        record = io.read_json(sources.case / "case.json")
        healthy = {k: invert(m) for k, m in _truth(record, "dislocation").items()}
        return (io.read_image(sources.case / "labels.nii.gz"), {}, healthy,
                f"{record.get('category', 'case')}: fragments, healthy pose (ground truth) green")
    return None


def guidance_scenes(sources: Sources) -> list[dict]:
    """Per fluoroscopy view of the case: name, image, geometry, poses, planned poses and title."""
    if not sources.case:
        return []
    record = io.read_json(sources.case / "case.json")
    views = record.get("views", [])
    if sources.registration:
        where = sources.registration / "registration.json"
        registration = io.read_json(where)
        geometries = [CArmGeometry.from_dict(v) for v in registration.get("views", [])]
        if len(geometries) != len(views):
            raise InputError(f"{where}: {len(geometries)} views, but the case has {len(views)}")
        poses = _matrices(registration.get("fragments", []), str(where))
        if registration.get("guidance"):
            guidance = _matrices(registration["guidance"], f"{where}: guidance")
            planned = {k: compose(g, poses.get(k, np.eye(4))) for k, g in guidance.items()}
        elif sources.plan:   # reference bones keep the identity registration, so the plan is the target
            planned = _matrices(io.read_json(sources.plan / "plan.json")["fragments"], str(sources.plan))
        else:
            planned = {}
        what = "registered DRR edges" + (", planned pose green" if planned else "")
    else:
        geometries = [CArmGeometry.load(sources.case / v["true_geometry"]) for v in views]
        poses = _truth(record, "intraoperative")
        planned = {k: invert(m) for k, m in _truth(record, "dislocation").items()}
        what = "ground-truth DRR edges, healthy pose green"
    return [{"name": v["name"], "image": view_array(sources.case / v["image"]), "geometry": g,
             "poses": poses, "planned": planned, "title": f"{v['name']}: {what}"}
            for v, g in zip(views, geometries)]


def view_array(path) -> np.ndarray:
    """A 2D fluoroscopy image file as a (rows, cols) array."""
    return sitk.GetArrayFromImage(io.read_image(path, dimension=2))


def render_directory(directory, out_dir, overwrite: bool = False, size=(800, 800)) -> list[Path]:
    """Render everything ``directory`` allows (see module doc) into ``out_dir``; returns the files.

    Every output name is checked before any work, so a refused ``overwrite`` costs nothing."""
    sources = find_sources(directory)
    out_dir = Path(out_dir)
    scene = plan_scene(sources)
    views = guidance_scenes(sources)
    outputs = [out_dir / f"plan_{camera}.png" for camera in CAMERAS] if scene else []
    outputs += [out_dir / f"guidance_{view['name']}.png" for view in views]
    if sources.report:
        outputs.append(out_dir / "report.html")
    for path in outputs:
        io.check_output(path, overwrite)
    written = []
    if scene:
        labels, current, planned, title = scene
        surfaces = label_surfaces(labels)
        for camera in CAMERAS:
            written.append(Path(render_plan(surfaces, out_dir / f"plan_{camera}.png", current, planned,
                                            camera, size, f"{title} ({camera})", overwrite)))
    if views:
        ct = io.read_image(sources.case / "ct.nii.gz")
        labels = io.read_image(sources.case / "labels.nii.gz")
        for view in views:
            layers = guidance_layers(view["image"], view["geometry"], ct, labels, view["poses"], view["planned"])
            written.append(Path(render_guidance(layers, out_dir / f"guidance_{view['name']}.png", view["title"],
                                                (size[0], size[1] + 60), overwrite)))
    if sources.report:
        images = {path.stem.replace("_", " "): path for path in written}
        report = io.read_json(sources.report)
        if sources.plan:
            report = merge_plan_terms(report, io.read_json(sources.plan / "plan.json"))
        written.append(write_report(report, images, out_dir / "report.html", overwrite))
    return written


def display_available() -> bool:
    """Whether an interactive window can open: a DISPLAY / WAYLAND_DISPLAY on Linux, always elsewhere."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def open_viewer(directory) -> None:
    """Open the 3D plan view of ``directory`` in an interactive pyvista window (blocks until closed)."""
    if not display_available():
        raise InputError(f"{directory}: no display to open a window on (DISPLAY is not set); "
                         f"use 'fracture-reduction render {directory} --out DIR' to write images instead")
    scene = plan_scene(find_sources(directory))
    if scene is None:
        raise InputError(f"{directory}: nothing to show in 3D (no case labels and no plan)")
    labels, current, planned, title = scene
    plan_plotter(label_surfaces(labels), current, planned, "ap", title).show()
