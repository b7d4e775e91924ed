"""One simulated case through every stage, scored against its ground truth: the demo's and the study's unit.

``run_case`` takes a CASE folder (:func:`fracture_reduction.logic.simulation.case.simulate_case`) and a
template, and writes into an output folder (each file atomically; other files in it are left alone)::

    labels.nii.gz        the fragments, segmented from the simulated seeds (or the ground truth)
    plan/                the reduction plan (``planning.plan_files``), one folder per method: plan/METHOD/
    registration/        the 3D-2D registration and guidance (``registration.register_files``)
    report.json          the figures below, written last, so a folder with it is a finished case

``report.json`` keys (stable; the demo, the study and the HTML report read them):
``case`` {subject, category, seed}; ``segmentation`` {method, seconds, success, fragments [{label, dice,
hausdorff_mm, hd95_mm}]}; ``planning`` {method, seconds, fragments [{label, bone, dislocated,
error_translation_mm, error_rotation_deg}]} for the first method that applies, and ``plans`` {method: the
same, or {method, skipped: why} for a method that does not apply (mirror with both innominates dislocated)};
``registration`` {seconds, views [names], fragments [{label, error_translation_mm, error_rotation_deg,
error_in_plane_mm, error_out_of_plane_mm (in the first view), views {name: {in_plane_mm, out_of_plane_mm,
in_plane_deg, out_of_plane_deg}}, reliable}]}; ``guidance`` {seconds, fragments [{label, translation_mm [3],
rotation_deg [3]}]}; ``seconds`` per stage. ``segmentation``, each plan and ``registration`` also hold
``warnings`` [str], what that stage reported (a fragment too small to plan, an unreliable registration).

Errors follow README "Errors": the residual of estimate against truth at the fragment's centroid.
Planning: residual ``inverse(P_o) @ P_n @ D_n`` (plan after dislocation, relative to the reference bone o's
plan, so a rigid shift of the whole plan is no error) at the healthy centroid. Registration: residual
``R_n @ inverse(T_n)`` (estimated against true intraoperative motion) at the intraoperative centroid, split
along each view's true direction.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, invert, transform_error
from fracture_reduction.logic.metrics import evaluate
from fracture_reduction.logic.projection import CArmGeometry
from fracture_reduction.logic.timing import StageTimer

log = logging.getLogger(__name__)

SEGMENTATIONS = ("cmf", "region-grow", "truth")
REFERENCE_FRAGMENT = 1  # the sacrum: never dislocated in the simulated categories


def read_case(case_dir) -> dict:
    """``case.json`` of a CASE folder, with matrices as arrays and paths made absolute."""
    case_dir = Path(case_dir)
    record = io.read_json(case_dir / "case.json")
    if not isinstance(record, dict) or "fragments" not in record:
        raise InputError(f"{case_dir / 'case.json'}: not a fracture-reduction case")
    for fragment in record["fragments"]:
        for key in ("dislocation", "intraoperative"):
            fragment[key] = np.asarray(fragment[key], float)
        fragment["centroid_mm"] = np.asarray(fragment["centroid_mm"], float)
    for view in record["views"]:
        for key in ("image", "png", "geometry", "true_geometry"):
            view[key] = case_dir / view[key]
    record["folder"] = case_dir
    return record


def _matrices(entries) -> dict:
    return {int(f["label"]): np.asarray(f["matrix"], float) for f in entries}


def segmentation_scores(truth, labels) -> dict:
    """Dice, Hausdorff and HD95 per true fragment, and the study's success criterion."""
    scores = evaluate(truth, labels)
    fragments = [{"label": int(k), "dice": round(s["dice"], 4), "hausdorff_mm": round(s["hausdorff_mm"], 3),
                  "hd95_mm": round(s["hd95_mm"], 3)} for k, s in sorted(scores["fragments"].items())]
    return {"fragments": fragments, "success": scores["success"]}


def plan_errors(plan: dict, case: dict) -> list[dict]:
    """Error of each fragment's planned pose against the healthy pose (see module doc)."""
    reference = invert(plan[REFERENCE_FRAGMENT]) if REFERENCE_FRAGMENT in plan else np.eye(4)
    rows = []
    for fragment in case["fragments"]:
        label = fragment["label"]
        if label not in plan:
            continue
        residual = reference @ plan[label] @ fragment["dislocation"]
        healthy_centroid = apply_transform(invert(fragment["dislocation"]), fragment["centroid_mm"])[0]
        error = transform_error(residual, healthy_centroid)
        rows.append({"label": label, "bone": fragment["bone"], "dislocated": bool(fragment["dislocated"]),
                     "error_translation_mm": round(error["translation_mm"], 3),
                     "error_rotation_deg": round(error["rotation_deg"], 3)})
    return rows


def registration_errors(registered: dict, reliable: dict, case: dict) -> list[dict]:
    """Error of each fragment's registered intraoperative pose, split per view (see module doc)."""
    from fracture_reduction.logic.registration import registration_error
    names = [v["name"] for v in case["views"]]
    directions = [CArmGeometry.load(v["true_geometry"]).view_direction for v in case["views"]]
    rows = []
    for fragment in case["fragments"]:
        label = fragment["label"]
        if label not in registered:
            continue
        error = registration_error(registered[label], fragment["intraoperative"], fragment["centroid_mm"], directions)
        first = error["views"][0]
        rows.append({"label": label, "error_translation_mm": round(error["translation_mm"], 3),
                     "error_rotation_deg": round(error["rotation_deg"], 3),
                     "error_in_plane_mm": round(first["in_plane_mm"], 3),
                     "error_out_of_plane_mm": round(first["out_of_plane_mm"], 3),
                     "views": {name: {k: round(e[k], 3) for k in ("in_plane_mm", "out_of_plane_mm", "in_plane_deg",
                                                                   "out_of_plane_deg")}
                               for name, e in zip(names, error["views"])},
                     "reliable": bool(reliable.get(label, True))})
    return rows


def run_case(case_dir, out, template, segmentation: str = "cmf", methods=("adaptive",), register: bool = True,
             overwrite: bool = False, echo=None) -> dict:
    """Segment, plan (each of ``methods``), register and score one simulated case; write ``out`` (see
    module doc) and return the report. ``template``: a template folder; ``echo``: announce each stage
    (e.g. ``print``)."""
    from fracture_reduction.logic.planning import mirror_inapplicable, plan_files
    from fracture_reduction.logic.registration import register_files
    from fracture_reduction.logic.segmentation import segment_files
    if segmentation not in SEGMENTATIONS:
        raise InputError(f"segmentation {segmentation!r}: expected one of {', '.join(SEGMENTATIONS)}")
    case = read_case(case_dir)
    folder = Path(out)
    # report.json is written last: without it the folder holds an unfinished run, which is redone.
    io.check_output(folder / "report.json", overwrite)
    timer = StageTimer(echo)
    labels = folder / "labels.nii.gz"
    truth = io.read_image(case["folder"] / "labels.nii.gz")
    segmentation_warnings = []
    with timer.stage("segmentation"):
        if segmentation == "truth":
            io.write_image(labels, truth, overwrite=True)
        else:
            summary = segment_files(case["folder"] / "ct.nii.gz", case["folder"] / "seeds.mrk.json", labels,
                                    segmentation, overwrite=True)
            segmentation_warnings = summary["info"].get("warnings", [])
    report = {"format": "fracture-reduction report", "case": {k: case[k] for k in ("subject", "category", "seed")},
              "template": str(template),
              "segmentation": {"method": segmentation, "seconds": round(timer.seconds["segmentation"], 2),
                               **segmentation_scores(truth, io.read_image(labels)),
                               "warnings": segmentation_warnings}}
    # The simulated study gives the planner the dislocated bones, as the source study did.
    dislocated = sorted({f["bone"] for f in case["fragments"] if f["dislocated"]}) or None
    plans = {}
    for method in methods:
        if method == "mirror" and mirror_inapplicable(dislocated):
            plans[method] = {"method": method, "skipped": mirror_inapplicable(dislocated), "fragments": []}
            continue
        with timer.stage(f"planning ({method})"):
            plan_dir = plan_files(labels, template, folder / "plan" / method, method=method, overwrite=True,
                                  dislocated=dislocated)
        record = io.read_json(Path(plan_dir) / "plan.json")
        plans[method] = {"method": method, "seconds": round(timer.seconds[f"planning ({method})"], 2),
                         "fragments": plan_errors(_matrices(record["fragments"]), case),
                         "warnings": record.get("warnings", [])}
    planned = [m for m in methods if "skipped" not in plans[m]]
    if not planned:
        raise InputError(f"no planning method of {', '.join(methods)} applies to this case")
    report["planning"] = plans[planned[0]]
    report["plans"] = plans
    if register:
        with timer.stage("registration and guidance"):
            reg_dir = register_files(labels, [(v["image"], v["geometry"]) for v in case["views"]],
                                     folder / "registration", plan_dir=folder / "plan" / planned[0],
                                     ct_path=case["folder"] / "ct.nii.gz", overwrite=True)
        record = io.read_json(Path(reg_dir) / "registration.json")
        reliable = {int(f["label"]): f.get("reliable", True) for f in record["fragments"]}
        report["registration"] = {"seconds": round(float(record["seconds"]), 2),
                                  "views": [v["name"] for v in case["views"]],
                                  "fragments": registration_errors(_matrices(record["fragments"]), reliable, case),
                                  "warnings": record.get("warnings", [])}
        report["guidance"] = {"seconds": round(float(record.get("guidance_seconds", 0.0)), 3),
                              "fragments": [{"label": int(g["label"]),
                                             "translation_mm": [round(float(x), 2) for x in g["translation_mm"]],
                                             "rotation_deg": [round(float(x), 2) for x in g["rotation_deg"]]}
                                            for g in record.get("guidance", [])]}
    report["seconds"] = {k: round(v, 2) for k, v in timer.seconds.items()}
    io.write_json(folder / "report.json", report, overwrite=True)
    return report
