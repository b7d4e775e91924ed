"""Reduction planning (issue 6) on the built-in 40-subject atlas: adaptive template against the mirror
baseline, leave-one-out, per fracture category.

    nice -n 5 python3 benchmarks/bench_planning.py [--subjects 1-39] [--categories unilateral-2,...]
                                                   [--spacing 2] [--minutes 80] [--report-only]
                                                   [--detection SUBJECTS]

For each held-out subject K (K >= 1: member 0 is the template's reference, holding it out redoes all
registrations) and each category: the leave-one-out template (``build_template(..., exclude=[K])``,
cached registrations), the subject's 1 mm label map resampled to ``--spacing`` mm, a fracture drawn by
the simulator (:func:`fracture.draw_fracture`, seed (K, category)), the preoperative fragment label map
(ground-truth fragment labels: CMF segmentation is not in this loop), then both planners with the
dislocated bones given. Error per dislocated fragment: the residual ``plan o dislocation`` at the
fragment's healthy centroid (mm) and its rotation angle (deg), :func:`geometry.transform_error`.
Dislocation detection (:func:`planning.detect_dislocated`) is scored against the truth on the side;
``--detection SUBJECTS`` scores only that (no planning), into ``results/planning_detection.json``.

Cases run subject by subject, all categories per subject, until ``--minutes`` have passed; every case
is appended to ``benchmarks/results/planning.json`` as it finishes (a rerun continues where it
stopped) and ``benchmarks/results/planning.md`` is rewritten from that file at the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from fracture_reduction.logic import io, planning
from fracture_reduction.logic import template as tm
from fracture_reduction.logic.geometry import compose, transform_error
from fracture_reduction.logic.simulation import fracture
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES
from fracture_reduction.logic.simulation.atlas import AtlasParameters, builtin_atlas, load_atlas, prepare_reference
from machine import describe

RESULTS = Path(__file__).resolve().parent / "results"
CATEGORIES = ("unilateral-2", "unilateral-3", "bilateral-2")
STUDY = {"unilateral-2": {"adaptive": (2.2, 1.6, 2.2, 1.6), "mirror": (5.3, 3.7, 7.4, 4.3), "within_5": 88.0},
         "unilateral-3": {"adaptive": (2.6, 1.6, 3.7, 1.8), "mirror": (6.2, 4.4, 9.5, 5.7), "within_5": 77.5},
         "bilateral-2": {"adaptive": (2.8, 1.5, 3.3, 2.1), "mirror": None, "within_5": None}}
GOALS = {"unilateral-2": (1.5, 1.5), "unilateral-3": (2.0, 2.0), "bilateral-2": (2.0, 2.0)}
_SETTINGS = planning.PlanSettings()
CRITERION = (f"template's sacroiliac facet, placed by the fragment at the joint, off the sacrum by "
             f"> {_SETTINGS.joint_rms_mm} mm RMS (AdaptivePlanner.detect)")
log = logging.getLogger("bench_planning")


def resampled(labels: sitk.Image, spacing: float) -> sitk.Image:
    """A label map on an isotropic ``spacing`` grid over the same box (nearest neighbour)."""
    size = [int(np.ceil(n * s / spacing)) for n, s in zip(labels.GetSize(), labels.GetSpacing())]
    grid = sitk.Image(size, sitk.sitkUInt8)
    grid.SetSpacing([spacing] * 3)
    grid.SetOrigin(labels.GetOrigin())
    grid.SetDirection(labels.GetDirection())
    return sitk.Resample(labels, grid, sitk.Transform(), sitk.sitkNearestNeighbor)


def fractured_case(labels: sitk.Image, category: str, seed: tuple) -> tuple[sitk.Image, list]:
    """Preoperative PENGWIN label map and the fragments' ground truth of one simulated fracture."""
    healthy = sitk.GetArrayFromImage(labels)
    fragments = fracture.draw_fracture(healthy, labels, category, np.random.default_rng(list(seed)))
    preop = np.zeros(healthy.shape, np.uint8)
    for f in fragments:
        preop[f["moved"]] = f["label"]
    image = sitk.GetImageFromArray(preop)
    image.CopyInformation(labels)
    return image, fragments


def score(result: planning.PlanResult, fragments: list) -> list[dict]:
    """Residual error of every dislocated fragment."""
    rows = []
    for f in fragments:
        if f["dislocated"]:
            error = transform_error(compose(result.matrices[f["label"]], f["dislocation"]), f["centroid"])
            start = transform_error(f["dislocation"], f["centroid"])
            rows.append({"label": f["label"], "mm": error["translation_mm"], "deg": error["rotation_deg"],
                         "dislocation_mm": start["translation_mm"], "dislocation_deg": start["rotation_deg"]})
    return rows


def run_case(atlas_dir: Path, atlas: dict, subject: int, category: str, spacing: float, templates: Path,
             detection_only: bool = False) -> dict:
    """One leave-one-out case: both planners (mirror only for unilateral fractures), or only the
    dislocation detection."""
    folder = templates / f"loo_{subject:03d}"
    if not folder.exists():
        tm.build_template(atlas_dir, folder, exclude=[subject])
    template = tm.load_template(folder)
    labels = resampled(io.read_image(atlas_dir / atlas["subjects"][subject]["labels"]), spacing)
    started = time.perf_counter()
    preop, fragments = fractured_case(labels, category, (subject, CATEGORIES.index(category)))
    record = {"subject": subject, "category": category, "simulate_seconds": time.perf_counter() - started}
    truth = sorted({f["bone"] for f in fragments if f["dislocated"]})
    planner = planning.AdaptivePlanner(preop, template)
    found = planner.detect()
    record["detected"] = {"truth": [BONE_NAMES[b] for b in truth], "found": [BONE_NAMES[b] for b in found],
                          "joint_rms_mm": {BONE_NAMES[b]: round(v, 2) for b, v in planner.joint_rms.items()},
                          "dislocations": {f["label"]: [round(v, 1) for v in transform_error(f["dislocation"],
                                                                                           f["centroid"]).values()]
                                           for f in fragments if f["dislocated"]}}
    record["criterion"] = CRITERION
    if detection_only:
        return record
    methods = ["adaptive"] + (["mirror"] if category.startswith("unilateral") else [])
    for method in methods:
        result = planning.plan(preop, template, method, dislocated=truth if method == "adaptive" else None)
        record[method] = {"seconds": result.seconds, "cpu_seconds": result.cpu_seconds,
                          "fragments": score(result, fragments),
                          "warnings": result.warnings, "cost_ml": result.cost}
    record["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return record


def information_floor(category: str, reference, params: AtlasParameters = AtlasParameters(),
                      draws: int = 100_000, seed: int = 0) -> tuple[float, float]:
    """A lower bound (mm at the bone centroid, deg) on any planner's mean error for the dislocated
    innominates of ``category`` on the built-in atlas: the mean effect of the generator's rotations that
    nothing in a case observes (:func:`atlas.draw_poses`), drawn on the reference pelvis. Each
    innominate's own turn about its sacroiliac-symphysis axis moves neither joint; with both innominates
    dislocated, the sacrum's nod against them (about the left-right axis through the sacroiliac joints;
    the innominates' shared nod adds to it) moves no joint either. The free motions and the random joint
    gaps are left out, so the true floor is higher. ``reference``: :func:`atlas.prepare_reference`."""
    joints, rng = reference.joint_centers, np.random.default_rng(seed)
    center = 0.5 * (joints["left_sacroiliac"] + joints["right_sacroiliac"])
    bones = ((3, "left_sacroiliac"), (2, "right_sacroiliac")) if category == "bilateral-2" else ((2, "right_sacroiliac"),)
    nod_sd = np.hypot(params.sacrum_nod_sd_deg, params.innominate_shared_sd_deg) if category == "bilateral-2" else 0.0
    mm, deg = [], []
    for bone, joint in bones:
        axis = joints["pubic_symphysis"] - joints[joint]
        turns = np.radians(rng.normal(0, params.innominate_own_sd_deg, draws))[:, None] * axis / np.linalg.norm(axis)
        nods = np.radians(rng.normal(0, nod_sd, draws))[:, None] * np.array([1.0, 0.0, 0.0])
        own, nod = Rotation.from_rotvec(turns), Rotation.from_rotvec(nods)
        centroid = reference.centroids[bone]
        # the nod about the sacroiliac axis, then the own turn about the axis through this joint
        moved = nod.apply(own.apply(centroid - joints[joint]) + joints[joint] - center) + center
        mm.append(np.linalg.norm(moved - centroid, axis=1))
        deg.append(np.degrees((nod * own).magnitude()))
    return float(np.mean(mm)), float(np.mean(deg))


def summary(rows: list[dict]) -> dict:
    mm = np.array([r["mm"] for r in rows])
    deg = np.array([r["deg"] for r in rows])
    return {"n": len(rows), "mm": (mm.mean(), mm.std()), "deg": (deg.mean(), deg.std()),
            "median": (np.median(mm), np.median(deg)), "p90": (np.percentile(mm, 90), np.percentile(deg, 90)),
            "within_5": 100.0 * np.mean((mm <= 5.0) & (deg <= 5.0))}


def report(records: list[dict], meta: dict, detection: list[dict]) -> str:
    """planning.md from the case records (and the detection-only runs)."""
    lines = ["# Reduction planning (issue 6): benchmark", "",
             f"`nice -n 5 python3 benchmarks/bench_planning.py {meta.get('argv', '')}` on the built-in atlas "
             f"(40 subjects), leave-one-out templates (2 mm), label maps resampled to {meta['spacing']} mm. "
             f"{meta.get('machine', str(meta['cores']) + ' cores')}, load average {meta['load_before']} before the run and {meta['load_after']} "
             "after (the machine is shared with other jobs: times are upper bounds).", "",
             "Fragments: **ground-truth fragment labels** of the simulated fracture (CMF segmentation from the "
             "seeds is not in this loop yet). Dislocated bones given from the simulation (detection scored "
             "below). Error per dislocated fragment: residual plan o dislocation at the healthy centroid (mm), "
             "rotation angle (deg). Mean +- SD over fragments.", "",
             "| category | cases | fragments | adaptive mm | adaptive deg | within 5 mm & 5 deg | mirror mm | "
             "mirror deg | mirror within 5 | study adaptive | study mirror | goal (adaptive) | floor of this atlas |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    checks = []
    reference = prepare_reference()
    for category in CATEGORIES:
        cases = [r for r in records if r["category"] == category]
        if not cases:
            continue
        adaptive = summary([f for r in cases for f in r["adaptive"]["fragments"]])
        mirror_rows = [f for r in cases if "mirror" in r for f in r["mirror"]["fragments"]]
        mirror = summary(mirror_rows) if mirror_rows else None
        study = STUDY[category]
        goal = GOALS[category]
        floor = information_floor(category, reference)
        cells = [category, str(len(cases)), str(adaptive["n"]),
                 f"{adaptive['mm'][0]:.2f} +- {adaptive['mm'][1]:.2f}",
                 f"{adaptive['deg'][0]:.2f} +- {adaptive['deg'][1]:.2f}", f"{adaptive['within_5']:.0f} %"]
        cells += ([f"{mirror['mm'][0]:.2f} +- {mirror['mm'][1]:.2f}",
                   f"{mirror['deg'][0]:.2f} +- {mirror['deg'][1]:.2f}", f"{mirror['within_5']:.0f} %"]
                  if mirror else ["n/a"] * 3)
        s = study["adaptive"]
        cells += [f"{s[0]} +- {s[1]} mm, {s[2]} +- {s[3]} deg",
                  f"{study['mirror'][0]} mm, {study['mirror'][2]} deg" if study["mirror"] else "n/a",
                  f"<= {goal[0]} mm, <= {goal[1]} deg", f">= {floor[0]:.2f} mm, >= {floor[1]:.2f} deg"]
        lines.append("| " + " | ".join(cells) + " |")
        for value, target, least, unit in ((adaptive["mm"][0], goal[0], floor[0], "mm"),
                                           (adaptive["deg"][0], goal[1], floor[1], "deg")):
            below = f" (the goal is below this atlas's floor, {least:.2f} {unit})" if target < least else ""
            checks.append((f"{category}: adaptive {value:.2f} {unit} <= {target} {unit}{below}", value <= target))
        checks.append((f"{category}: {adaptive['within_5']:.0f} % of fragments within 5 mm and 5 deg >= 95 %",
                       adaptive["within_5"] >= 95.0))
        if mirror:
            checks.append((f"{category}: adaptive {adaptive['mm'][0]:.2f} mm < mirror {mirror['mm'][0]:.2f} mm",
                           adaptive["mm"][0] < mirror["mm"][0]))
    lines += ["", "Floor of this atlas: a lower bound on any planner's mean error, from the generator's rotations "
              "that nothing in a case observes (`information_floor`: each innominate's own turn about its "
              "sacroiliac-symphysis axis, SD 2 deg; with both innominates dislocated also the sacrum's nod "
              "against them, SD 4 deg with the innominates' shared 1.5 deg), at the reference bone centroid; "
              "free motions and joint gaps left out. A goal below it cannot be met on this atlas by any method.",
              "", "Percentiles of the adaptive error (median / 90 %):", ""]
    for category in CATEGORIES:
        rows = [f for r in records if r["category"] == category for f in r["adaptive"]["fragments"]]
        if rows:
            s = summary(rows)
            lines.append(f"- {category}: {s['median'][0]:.2f} / {s['p90'][0]:.2f} mm, "
                         f"{s['median'][1]:.2f} / {s['p90'][1]:.2f} deg; worst {max(r['mm'] for r in rows):.2f} mm, "
                         f"{max(r['deg'] for r in rows):.2f} deg")
    seconds = np.array([r["adaptive"]["seconds"] for r in records])

    def cpu(rows):
        values = [r["cpu_seconds"] for r in rows if "cpu_seconds" in r]
        return f"{np.mean(values):.1f} / {np.max(values):.1f}" if values else "not recorded"
    lines += ["", "## Time and memory", "",
              "Wall clock on the shared machine (other jobs ran beside it), and this process's CPU time where "
              "recorded.", "", "| planner | wall mean / max s | CPU mean / max s |", "|---|---|---|",
              f"| adaptive | {seconds.mean():.1f} / {seconds.max():.1f} | {cpu([r['adaptive'] for r in records])} |"]
    mirror_rows = [r["mirror"] for r in records if "mirror" in r]
    if mirror_rows:
        wall = np.array([r["seconds"] for r in mirror_rows])
        lines.append(f"| mirror | {wall.mean():.1f} / {wall.max():.1f} | {cpu(mirror_rows)} |")
    for category in CATEGORIES:
        rows = [r["adaptive"] for r in records if r["category"] == category]
        if rows:
            wall = np.array([r["seconds"] for r in rows])
            lines.append(f"| adaptive, {category} | {wall.mean():.1f} / {wall.max():.1f} | {cpu(rows)} |")
    rss = max(r["max_rss_mb"] for r in records)
    lines += ["", f"Peak resident memory of the benchmark process: {rss:.0f} MB. Study: 42.3 +- 10.9 min per plan."]
    checks.append((f"adaptive time {seconds.max():.1f} s <= 60 s per case (max; shared machine)", seconds.max() <= 60))
    checks.append((f"memory {rss:.0f} MB <= 4096 MB", rss <= 4096))
    lines += ["", "## Dislocation detection", ""]
    for name, rows in (("planning runs", records), ("detection runs (`--detection`)", detection)):
        if rows:
            agree = sum(sorted(r["detected"]["truth"]) == sorted(r["detected"]["found"]) for r in rows)
            versions = sorted({r.get("criterion", "contact 5 mm over >= 1 mL (first version)") for r in rows})
            lines.append(f"- {name}: `detect_dislocated` agreed with the simulation in {agree} of {len(rows)} "
                         f"cases; criterion: {'; '.join(versions)}.")
    warned = sum(bool(r["adaptive"]["warnings"]) for r in records)
    lines += ["", f"Adaptive plans with a warning: {warned} of {len(records)}.", ""]
    lines += NOTES
    lines += ["", "## Checks (issue 6)", ""]
    lines += [f"- {'PASS' if ok else 'FAIL'}: {text}" for text, ok in checks]
    return "\n".join(lines) + "\n"


NOTES = [
    "## Where the error comes from (diagnostic runs, not regenerated by this script)", "",
    "Subject 1, unilateral-2, the same pipeline but the dislocated innominate's template pose replaced by "
    "psi fitted to the subject's healthy innominate (an oracle): fragment errors 0.18 mm / 0.14 deg and "
    "0.54 mm / 1.16 deg, against 2.3 mm / 4.1 deg and 6.4 mm / 4.7 deg with the pose from the pose model "
    "and the joints. Fragment-to-template registration is not the limit; the dislocated bone's target "
    "pose is. That pose (template posed by the planner against psi fitted to the healthy bone):", "",
    "| case | Eq. 7 posterior only | posterior + joint refinement |", "|---|---|---|",
    "| subject 1, unilateral-2 | 5.06 mm, 4.86 deg | 3.35 mm, 3.92 deg |",
    "| subject 3, unilateral-2 | 1.50 mm, 1.39 deg | 1.95 mm, 1.20 deg |",
    "| subject 0 (test case, short settings) | 2.73 mm, 4.90 deg | 2.19 mm, 4.30 deg |", "",
    "The template benchmark (results/template.md) measures the same limit for the pose model alone: a "
    "hidden innominate inferred from the other bones errs by 3.5 mm / 2.8 deg on average on this atlas, "
    "because the generator turns each innominate about its own sacroiliac-symphysis axis (SD 2 deg) "
    "independently of the other bones, and that turn barely moves the joints. Observed poses from the "
    "planner's own similarity fit (:func:`planning.fit_bone_pose`) or from the template's elastix fit "
    "(`template.fit_to_labels`) give the same posterior: subject 1, right innominate hidden, 4.03 mm / "
    "4.34 deg and 4.16 mm / 3.96 deg (the planner's fit scales ~1 % smaller than elastix's).", "",
    "## Session 5 (2026-12-15): the joints' fixed side, measured and not changed",
    '',
    "`refine_at_joints` puts the dislocated bone's facets at the template's gaps from the bones that stay. Those",
    'bones enter as the signed distance of their segmented fragments. A variant took it from the fitted',
    'template bones (their SSM shape at their fitted pose) instead. The aim was that a piece of the dislocated',
    'bone that the segmentation gave the sacrum would not move the joints. Adaptive plan error of the dislocated',
    'fragments (planned with 2 cores idle; each row is one run, CMA-ES noise included):',
    '',
    "| joints' fixed side | study CMF labels, unilateral-2 0-21 + unilateral-3 0-5 (62 fragments), mean / median mm | ground-truth labels, unilateral-2 0-11 (24), mean / median mm | test phantom with 6 mL of the dislocated iliac wing labelled sacrum, fragments 11 / 12, mm |",
    '|---|---|---|---|',
    '| segmented fragments (unchanged) | 6.34 / 4.70 | 3.85 / 3.8 | 2.3 / 3.3 |',
    '| fitted template bones | 5.64 / 4.65 | 3.86 / 3.3 | 6.8 / 6.1 |',
    '',
    'The study cases gain on average, from a few outliers (014 unilateral-2: 11.7 -> 5.8 mm; 006: 7.6 -> 2.3;',
    '021: 23 -> 14). One new flip appears (005 unilateral-2 fragment 12: 3.6 mm / 3.9 deg -> 10.3 mm / 46.5 deg),',
    'and the phantom gets worse, so the code was not changed. 021 unilateral-2 errs 23 mm with CMF labels and',
    '2.8 mm with the ground truth. Its CMF segmentation gave 23 mL of the dislocated left innominate to the sacrum',
    'and 9 mL of the right innominate to fragment 11.',
    '',
    '## Session 6 (2026-12-15): two dislocated innominates refined together',
    '',
    "In a bilateral fracture neither innominate stays, so the joints' refinement saw only the sacrum, and the two",
    'symphyseal faces were placed independently. `refine_at_joints` now refines every dislocated bone in one',
    "CMA-ES search: a joint point that faces another dislocated bone is compared with that bone's template",
    "(mean shape) at its candidate pose, so the two innominates must meet at the template's symphysis gap. With",
    'one dislocated bone the search is the one before. Ground-truth labels, bilateral-2, subjects 1-12 (48',
    'fragments), 2 cores, each row one run:',
    '',
    "| innominates' joints | mean mm / deg | median mm / deg | within 5 mm and 5 deg |",
    '|---|---|---|---|',
    '| each against the sacrum (session 5) | 5.57 / 4.90 | 5.19 / 4.62 | 33% |',
    '| together, meeting at the symphysis | 5.34 / 4.94 | 5.04 / 4.61 | 35% |',
    '',
    '10 of the 12 cases improve (mean per case -0.23 mm, SD over fragments 0.95 mm). The rotation does not: the',
    "generator's sacral nod (SD 4 deg, a turn of the sacrum about the left-right axis through its sacroiliac",
    'joints, relative to both innominates) moves neither sacroiliac gap, and with both innominates dislocated',
    'nothing else in the case observes it, so the inferred innominates share that error (5 deg mean).',
    '']


def parse_subjects(text: str) -> list[int]:
    subjects = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        subjects += list(range(int(low), int(high or low) + 1))
    return subjects


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", default="1-39")
    parser.add_argument("--categories", default=",".join(CATEGORIES))
    parser.add_argument("--spacing", type=float, default=2.0)
    parser.add_argument("--minutes", type=float, default=80.0, help="stop starting new subjects after this")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--detection", metavar="SUBJECTS", help="only score dislocation detection on these subjects")
    parser.add_argument("--templates", type=Path, default=Path(tempfile.gettempdir()) / "bench-planning-templates")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    store = RESULTS / "planning.json"
    data = json.loads(store.read_text()) if store.exists() else {"records": []}
    meta = data.setdefault("meta", {})
    detection_store = RESULTS / "planning_detection.json"  # its own file: it may run beside the planning runs
    detection = json.loads(detection_store.read_text()) if detection_store.exists() else []
    if args.detection:
        atlas_dir = builtin_atlas()
        atlas = load_atlas(atlas_dir)
        for subject in parse_subjects(args.detection):
            for category in args.categories.split(","):
                detection.append(run_case(atlas_dir, atlas, subject, category, args.spacing, args.templates, True))
                print(subject, category, detection[-1]["detected"], flush=True)
                io.write_json(detection_store, detection, overwrite=True)
        return 0
    if not args.report_only:
        atlas_dir = builtin_atlas()
        atlas = load_atlas(atlas_dir)
        meta.update(spacing=args.spacing, cores=os.cpu_count(), machine=describe(), load_before=round(os.getloadavg()[0], 1),
                    argv=" ".join(sys.argv[1:]))
        done = {(r["subject"], r["category"]) for r in data["records"]}
        started = time.perf_counter()
        for subject in parse_subjects(args.subjects):
            if time.perf_counter() - started > 60 * args.minutes:
                break
            for category in args.categories.split(","):
                if (subject, category) in done:
                    continue
                try:
                    record = run_case(atlas_dir, atlas, subject, category, args.spacing, args.templates)
                except RuntimeError as error:  # the simulator found no admissible fracture
                    log.warning("subject %d %s: %s", subject, category, error)
                    continue
                data["records"].append(record)
                meta["load_after"] = round(os.getloadavg()[0], 1)
                io.write_json(store, data, overwrite=True)
                a = record["adaptive"]["fragments"]
                print(f"subject {subject:2d} {category}: adaptive "
                      + ", ".join(f"{f['mm']:.1f} mm {f['deg']:.1f} deg" for f in a)
                      + f" ({record['adaptive']['seconds']:.0f} s)"
                      + (" | mirror " + ", ".join(f"{f['mm']:.1f} mm {f['deg']:.1f} deg"
                                                  for f in record["mirror"]["fragments"])
                         if "mirror" in record else ""),
                      flush=True)
    meta.setdefault("load_after", round(os.getloadavg()[0], 1))
    io.write_text(RESULTS / "planning.md", report(data["records"], meta, detection), overwrite=True)
    print((RESULTS / "planning.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
