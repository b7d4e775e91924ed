"""Adaptive template (issue 5) on the built-in 40-subject atlas: build time, leave-one-out shape fit
(Dice) and hidden-innominate pose inference, the pose model's SD against the atlas's spread.

    python3 benchmarks/bench_template.py [--cold] [--shape-every 4] [--with-reference] [--out DIR]

- build: the full template (all 40 members) from the registration cache (``--cold``: a fresh cache,
  which measures the full registration cost), then one leave-one-out template per held-out member
  from the cache (``exclude=[K]``). Member 0 is the reference: holding it out needs a new reference
  and 39 new registrations, so it joins the set only with ``--with-reference``.
- shape: for every ``--shape-every``-th held-out member, each bone of it fitted by its leave-one-out
  template's SSM (:func:`template.fit_to_labels`: similarity of psi to the bone, then v, twice), Dice
  to the member's own 1 mm label map, against the mean shape alone (same registration, v = 0).
- pose: each innominate of each held-out member hidden in turn; its pose inferred from the other two
  bones (Eqs. 7a-d) against the mean configuration placed on them. The observed poses are the
  registrations of the reference bones to the member (what the planner would see); the truth is the
  generator's ground truth (atlas.json). Errors at the bone's centroid (mm) and rotation angle (deg).

Checks the issue's criteria (exit code 1 if one fails) and writes ``benchmarks/results/template.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic import template as tm
from fracture_reduction.logic.geometry import apply_transform, invert, transform_error, voxel_centers
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE
from fracture_reduction.logic.simulation.atlas import builtin_atlas, load_atlas
from machine import describe
from fracture_reduction.logic.metrics import dice

RESULTS = Path(__file__).resolve().parent / "results" / "template.md"
log = logging.getLogger("bench_template")


def pose_error(estimate, truth, centroid) -> tuple[float, float]:
    """(mm at the true centroid, deg) of an estimated template -> subject motion against the truth."""
    error = transform_error(estimate @ invert(truth), apply_transform(truth, centroid)[0])
    return error["translation_mm"], error["rotation_deg"]


def ground_truth_poses(atlas: dict, member: int, reference: int, template: tm.Template) -> dict:
    """{bone: 4x4} template space -> member, from the generator's ground truth: the reference bone
    moved back to the generator's reference (P_r^-1), then to the member (P_K)."""
    poses = {}
    for bone in template.bones:
        name = BONE_NAMES[bone]
        p_member = np.array(atlas["subjects"][member]["poses"][name]["matrix"])
        p_reference = np.array(atlas["subjects"][reference]["poses"][name]["matrix"])
        poses[bone] = p_member @ invert(p_reference) @ invert(template.shapes[bone].mean_pose)
    return poses


def measured_poses(template: tm.Template, pairwise: dict) -> dict:
    """{bone: 4x4} template space -> member from the pairwise registrations (reference -> member)."""
    return {bone: pairwise[bone]["similarity"] @ invert(template.shapes[bone].mean_pose) for bone in template.bones}


def pairwise_registrations(atlas: dict, members, reference: int, cache: Path, settings) -> dict:
    """{member: the build's registration of the reference bones to it} (from the cache when present)."""
    reference_path = atlas["subjects"][reference]["labels"]
    reference_labels = io.read_image(reference_path)
    references = {b: tm.bone_distance(reference_labels, b, 2.0, settings.margin_mm, settings.band_mm)
                  for b in tm.BONES}
    reference_sha = tm.file_sha256(reference_path)
    result = {}
    for member in members:
        path = atlas["subjects"][member]["labels"]
        key = tm._cache_key(reference_sha, tm.file_sha256(path), 2.0, settings)
        result[member] = tm._member_task(path, f"subject_{member:03d}", references, 2.0, settings,
                                         str(cache / f"{key}.npz"), None)
    return result


def regression_floor(atlas: dict, held_out, reference_points: list, columns=slice(None)) -> np.ndarray:
    """Leave-one-out linear regression of the hidden innominate's pose relative to the sacrum on the
    other innominate's pose relative to the sacrum and the sacrum's scale (the 8 inputs t, r, log s and
    the sacrum's log s; ``columns`` picks some), from the ground truth: what a pose-only linear predictor
    can reach on this atlas. (cases, 2): mm at the centroid, deg."""
    count = len(atlas["subjects"])
    poses = np.array([[np.array(atlas["subjects"][k]["poses"][BONE_NAMES[b]]["matrix"]) for b in tm.BONES]
                      for k in range(count)])
    centres = [p.mean(0) for p in reference_points]
    sacrum = tm.BONES.index(tm.SACRUM)
    errors = []
    for hidden, other in ((tm.BONES.index(RIGHT_INNOMINATE), tm.BONES.index(LEFT_INNOMINATE)),
                          (tm.BONES.index(LEFT_INNOMINATE), tm.BONES.index(RIGHT_INNOMINATE))):
        x = np.c_[tm.centred_log(invert(poses[:, sacrum]) @ poses[:, other], centres[sacrum]),
                  tm.centred_log(poses[:, sacrum], centres[sacrum])[:, 6:]][:, columns]
        y = tm.centred_log(invert(poses[:, sacrum]) @ poses[:, hidden], centres[sacrum])
        for k in held_out:
            keep = [a for a in range(count) if a != k]
            design = np.c_[x[keep], np.ones(len(keep))]
            coefficients = np.linalg.lstsq(design, y[keep], rcond=None)[0]
            predicted = poses[k, sacrum] @ tm.centred_exp(np.r_[x[k], 1.0] @ coefficients, centres[sacrum])
            errors.append(pose_error(predicted, poses[k, hidden], centres[hidden]))
    return np.array(errors)


def shape_check(template: tm.Template, labels: sitk.Image, settings) -> dict:
    """Per bone: Dice of the fitted SSM and of the mean shape to the member's label map (its grid)."""
    result = {}
    for bone in template.bones:
        crop = crop_around(labels, bone, 10.0)
        points = voxel_centers(crop)
        truth = sitk.GetArrayFromImage(crop).ravel() == bone
        fit = tm.fit_to_labels(template, bone, labels, settings)
        fitted = tm.psi_at(template, bone, fit["v"], points, fit["pose"]) < 0
        mean = tm.psi_at(template, bone, None, points, fit["mean_shape_pose"]) < 0
        result[bone] = (dice(fitted, truth), dice(mean, truth))
    return result


def crop_around(labels: sitk.Image, bone: int, margin_mm: float) -> sitk.Image:
    """The label map cut to a bone's bounding box plus a margin (its own grid)."""
    lower, upper = tm.bone_box(labels, bone)
    corners = [labels.TransformPhysicalPointToIndex(p.tolist()) for p in (lower - margin_mm, upper + margin_mm)]
    lo = np.clip(np.min(corners, axis=0), 0, None)
    hi = np.minimum(np.max(corners, axis=0) + 1, labels.GetSize())
    return sitk.RegionOfInterest(labels, (hi - lo).tolist(), lo.tolist())


def generation_spread(atlas: dict, members: list[int], template_points: list) -> dict:
    """The atlas's own pose spread, per bone: SD (per LPS axis) of the ground-truth poses relative to
    their mean, as raw vectors about each bone's centroid (with the patient-positioning motion) and
    after the same Procrustes alignment as the pose model (what the model should recover)."""
    similarities = np.array([[np.array(atlas["subjects"][k]["poses"][BONE_NAMES[b]]["matrix"]) for b in tm.BONES]
                             for k in members])
    model, mean_poses = tm.build_pose_model(similarities, template_points, variance=1.0)
    aligned = tm.pose_model_sd(model)
    raw = {}
    for k, bone in enumerate(tm.BONES):
        centre = template_points[k].mean(0)
        vectors = tm.centred_log(similarities[:, k] @ invert(tm.lie_mean(similarities[:, k], centre)),
                                 apply_transform(tm.lie_mean(similarities[:, k], centre), centre)[0])
        raw[BONE_NAMES[bone]] = {"translation_mm": vectors[:, :3].std(0, ddof=1).round(3).tolist(),
                                 "rotation_deg": np.degrees(vectors[:, 3:6].std(0, ddof=1)).round(3).tolist()}
    return {"procrustes": aligned, "raw": raw}


def reference_bone_points(atlas: dict, reference: int) -> list:
    labels = io.read_image(atlas["subjects"][reference]["labels"])
    array = sitk.GetArrayFromImage(labels)
    rng = np.random.default_rng(0)
    points = []
    for bone in tm.BONES:
        inside = voxel_centers(labels, array == bone)
        points.append(inside[rng.choice(len(inside), tm.POSE_POINTS, replace=False)])
    return points


def fmt(values, digits=2) -> str:
    return ", ".join(f"{v:.{digits}f}" for v in values)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cold", action="store_true", help="build the full template with a fresh cache")
    parser.add_argument("--shape-every", type=int, default=4, help="shape check on every N-th held-out member")
    parser.add_argument("--with-reference", action="store_true", help="also hold out member 0 (the reference)")
    parser.add_argument("--out", default=None, help="work folder (default: a temporary folder)")
    parser.add_argument("--cache", default=None, help="registration cache (default: the user cache)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("fracture_reduction").setLevel(logging.WARNING)

    atlas_dir = builtin_atlas()
    atlas = load_atlas(atlas_dir)
    count = len(atlas["subjects"])
    work = Path(args.out or tempfile.mkdtemp(prefix="bench_template."))
    work.mkdir(parents=True, exist_ok=True)
    settings = tm.RegistrationSettings()
    cache = Path(tempfile.mkdtemp(prefix="cold-cache.", dir=work)) if args.cold else \
        Path(args.cache) if args.cache else tm.default_cache_dir()
    load_before = os.getloadavg()

    started = time.perf_counter()
    logging.getLogger("fracture_reduction").setLevel(logging.INFO)
    full = tm.build_template(atlas_dir, work / "full", cache_dir=cache, overwrite=True)
    logging.getLogger("fracture_reduction").setLevel(logging.WARNING)
    full_seconds = time.perf_counter() - started
    full_meta = io.read_json(full / "template.json")
    template_full = tm.load_template(full)
    log.info("full template: %.1f s (%d registrations computed)", full_seconds,
             full_meta["provenance"]["registrations_computed"])

    held_out = list(range(0 if args.with_reference else 1, count))
    pairwise = pairwise_registrations(atlas, [k for k in held_out if k != 0], 0, cache, settings)
    loo_seconds, poses, poses_gt_obs, shapes = [], [], [], []
    for k in held_out:
        started = time.perf_counter()
        out = tm.build_template(atlas_dir, work / f"loo_{k:03d}", exclude=[k], cache_dir=cache, overwrite=True)
        loo_seconds.append(time.perf_counter() - started)
        template = tm.load_template(out)
        reference = next(m["index"] for m in io.read_json(out / "template.json")["provenance"]["members"])
        truth = ground_truth_poses(atlas, k, reference, template)
        if reference != 0:  # member 0 held out: its template's reference is member 1
            pairwise.update(pairwise_registrations(atlas, [k], reference, cache, settings))
        measured = measured_poses(template, pairwise[k])
        for hidden in (RIGHT_INNOMINATE, LEFT_INNOMINATE):
            centroid = template.shapes[hidden].centroid
            for observations, store in ((measured, poses), (truth, poses_gt_obs)):
                observed = {b: observations[b] for b in template.bones if b != hidden}
                estimate = tm.infer_poses(template, observed)
                baseline = tm.mean_configuration(template, observed)
                store.append(pose_error(estimate.matrices[hidden], truth[hidden], centroid)
                             + pose_error(baseline[hidden], truth[hidden], centroid))
        if (k - held_out[0]) % args.shape_every == 0:
            labels = io.read_image(atlas["subjects"][k]["labels"])
            result = shape_check(template, labels, settings)
            shapes.append(result)
            log.info("member %d: build %.1f s, Dice fit/mean %s", k, loo_seconds[-1],
                     "; ".join(f"{BONE_NAMES[b]} {f:.3f}/{m:.3f}" for b, (f, m) in result.items()))
        else:
            log.info("member %d: build %.1f s", k, loo_seconds[-1])

    poses, poses_gt_obs = np.array(poses), np.array(poses_gt_obs)
    points = reference_bone_points(atlas, 0)
    spread = generation_spread(atlas, list(range(count)), points)
    floor = regression_floor(atlas, held_out, points)
    # three inputs leave little room for estimation noise with 39 members: the atlas's own limit
    floor_rotation = regression_floor(atlas, held_out, points, slice(3, 6))
    model_sd = tm.pose_model_sd(template_full.pose)
    dice = {b: np.array([s[b] for s in shapes]) for b in tm.BONES}

    lines = [
        "# Adaptive template (issue 5): benchmark",
        "",
        f"`python3 benchmarks/bench_template.py{' --cold' if args.cold else ''}` on the built-in atlas "
        f"({count} subjects, 1 mm label maps), template at 2 mm; {describe()}, load average "
        f"{load_before[0]:.1f} before the run, {os.getloadavg()[0]:.1f} after (the machine is shared).",
        "",
        "## Build",
        "",
        "| template | seconds | registrations computed / cached |",
        "|---|---|---|",
        f"| full (40 members) | {full_seconds:.0f} | {full_meta['provenance']['registrations_computed']} / "
        f"{full_meta['provenance']['registrations_cached']} |",
        f"| leave-one-out (`exclude=[K]`, K = {held_out[0]}-{held_out[-1]}), mean | {np.mean(loo_seconds):.1f} "
        "| 0 / 38 |",
        "",
        "Stage times of the full build (s): " + ", ".join(f"{k.replace('template: ', '')} {v:.1f}"
                                                        for k, v in full_meta["seconds"].items()),
        "",
        "## Shape: SSM fitted to a held-out member's bone (Dice to its own 1 mm label map)",
        "",
        f"Members {', '.join(str(held_out[i]) for i in range(0, len(held_out), args.shape_every))}; each with "
        "its leave-one-out template. Modes kept (>= 95 % variance) in the full template: " +
        ", ".join(f"{BONE_NAMES[b]} {template_full.shapes[b].modes.shape[1]}" for b in tm.BONES) + ".",
        "",
        "| bone | fitted SSM: mean (min) | mean shape alone: mean (min) | fit better in |",
        "|---|---|---|---|",
    ]
    for bone in tm.BONES:
        d = dice[bone]
        lines.append(f"| {BONE_NAMES[bone]} | {d[:, 0].mean():.3f} ({d[:, 0].min():.3f}) | "
                     f"{d[:, 1].mean():.3f} ({d[:, 1].min():.3f}) | {int((d[:, 0] > d[:, 1]).sum())}/{len(d)} |")
    lines += [
        "",
        "## Pose: hidden innominate inferred from the sacrum and the other innominate (Eqs. 7a-d)",
        "",
        f"{len(held_out)} held-out members x 2 innominates = {len(poses)} cases; error of the hidden bone's pose "
        "against the generator's ground truth, at its centroid.",
        "",
        "| observed poses from | posterior (7a-d): mm | deg | mean configuration: mm | deg |",
        "|---|---|---|---|---|",
        f"| registration (the planner's view) | {poses[:, 0].mean():.2f} | {poses[:, 1].mean():.2f} | "
        f"{poses[:, 2].mean():.2f} | {poses[:, 3].mean():.2f} |",
        f"| ground truth | {poses_gt_obs[:, 0].mean():.2f} | {poses_gt_obs[:, 1].mean():.2f} | "
        f"{poses_gt_obs[:, 2].mean():.2f} | {poses_gt_obs[:, 3].mean():.2f} |",
        f"| ground truth, linear regression of the hidden bone on the others (leave-one-out) | "
        f"{floor[:, 0].mean():.2f} | {floor[:, 1].mean():.2f} | | |",
        f"| ground truth, the same on the other innominate's rotation alone (3 inputs) | "
        f"{floor_rotation[:, 0].mean():.2f} | {floor_rotation[:, 1].mean():.2f} | | |",
        "",
        "The last two rows are the reach of a pose-only linear predictor on this atlas; with three inputs "
        "the 39 members leave little estimation noise, so it is the atlas's own limit, above the 2 mm / 2 deg "
        "goal: each innominate's own rotation about its sacroiliac-symphysis axis and the generator's "
        "joint-gap corrections (driven by the shapes at the joints and random gap widths) are independent "
        "of the other bones' poses.",
        "",
        f"Percentiles (registration rows, posterior): 50 % {np.percentile(poses[:, 0], 50):.2f} mm / "
        f"{np.percentile(poses[:, 1], 50):.2f} deg, 90 % {np.percentile(poses[:, 0], 90):.2f} mm / "
        f"{np.percentile(poses[:, 1], 90):.2f} deg.",
        "",
        "## Pose model SD per bone against the atlas's generated spread",
        "",
        "SD per LPS axis (left-right, anterior-posterior, superior-inferior): centroid translation (mm) and "
        "rotation (deg). 'Atlas, aligned' is the generator's ground truth after the same Procrustes alignment as "
        "the model (the spread the model should recover); 'atlas, raw' keeps the patient-positioning motion "
        f"({atlas['parameters']['positioning_translation_sd_mm']} mm, "
        f"{atlas['parameters']['positioning_rotation_sd_deg']} deg SD). Generator: sacrum nod "
        f"{atlas['parameters']['sacrum_nod_sd_deg']} deg, innominates shared / own "
        f"{atlas['parameters']['innominate_shared_sd_deg']} / {atlas['parameters']['innominate_own_sd_deg']} deg, "
        f"free {atlas['parameters']['free_translation_sd_mm']} mm / {atlas['parameters']['free_rotation_sd_deg']} deg, "
        f"scale {100 * atlas['parameters']['scale_sd']:.0f} % "
        f"(+ {100 * atlas['parameters']['bone_scale_sd']:.0f} % per bone).",
        "",
        "| bone | pose model: mm | deg | atlas, aligned: mm | deg | atlas, raw: mm | deg |",
        "|---|---|---|---|---|---|---|",
    ]
    for bone in tm.BONES:
        name = BONE_NAMES[bone]
        m, a, r = model_sd[name], spread["procrustes"][name], spread["raw"][name]
        lines.append(f"| {name} | {fmt(m['translation_mm'], 1)} | {fmt(m['rotation_deg'], 1)} | "
                     f"{fmt(a['translation_mm'], 1)} | {fmt(a['rotation_deg'], 1)} | "
                     f"{fmt(r['translation_mm'], 1)} | {fmt(r['rotation_deg'], 1)} |")
    lines += ["", f"Pose model: {template_full.pose.modes.shape[1]} modes, "
              f"sigma^2 = {template_full.pose.sigma2:.3g} mm^2.",
              "Source study (section 3.2.1): innominates 1.5-2.6 mm and 1-3 deg, sacrum up to 5 mm and 5 deg "
              "(sagittal).",
              ""]
    checks = []
    for bone in tm.BONES:
        fitted, mean = dice[bone][:, 0].mean(), dice[bone][:, 1].mean()
        checks.append((f"{BONE_NAMES[bone]}: fitted SSM Dice {fitted:.3f} >= 0.90", fitted >= 0.90))
        checks.append((f"{BONE_NAMES[bone]}: fitted SSM Dice {fitted:.3f} > mean shape {mean:.3f}", fitted > mean))
    error, baseline = poses[:, :2].mean(0), poses[:, 2:].mean(0)
    checks += [(f"hidden innominate: {error[0]:.2f} mm <= 2 mm", error[0] <= 2.0),
               (f"hidden innominate: {error[1]:.2f} deg <= 2 deg", error[1] <= 2.0),
               (f"hidden innominate: {error[0]:.2f} mm < mean configuration {baseline[0]:.2f} mm",
                error[0] < baseline[0]),
               (f"hidden innominate: {error[1]:.2f} deg < mean configuration {baseline[1]:.2f} deg",
                error[1] < baseline[1])]
    lines += ["## Checks (issue 5)", ""] + [f"- {'PASS' if ok else 'FAIL'}: {text}" for text, ok in checks] + [""]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0 if all(ok for _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
