"""Synthetic atlas of healthy pelvises: shape and pose variations of the reference pelvis, with CTs.

Each subject k of a seed is drawn from ``numpy.random.default_rng([seed, k])``:
- shape, per bone: a smooth cubic B-spline deformation (control points every ``control_spacing_mm``,
  displacement SD ``shape_sd_mm``), left and right drawn independently;
- size: one scale for the whole pelvis (SD ``scale_sd``) and a small one per bone (``bone_scale_sd``);
- pose, per bone, in the Lie algebra about the reference configuration, built from joint-centred
  rotations so the ring stays closed: the sacrum nods about the left-right axis through its
  sacroiliac joints (its large sagittal spread in the source study), both innominates nod together
  about that axis, and each turns about the axis through its sacroiliac joint and the symphysis; small
  free motions are added, and the whole pelvis gets a
  patient-positioning rigid motion. Draws whose bones overlap by more than ``max_overlap_fraction`` of
  the smaller bone, or whose sacroiliac / symphysis gaps leave ``gap_range_mm``, are drawn again.

``atlas.json`` records each subject's per-bone ground-truth similarity (reference -> subject, 4x4 LPS,
and its sim(3) 7-vector) together with the measured joint gaps.
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction import __version__
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import (affine_transform, apply_transform, compose, invert, rigid_matrix, sim3_log,
                                                similarity_matrix, translation_matrix)
from fracture_reduction.logic.simulation.anatomy import (BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE,
                                                         SACRUM, bone_signed_distances, reference_labels)
from fracture_reduction.logic.simulation.ct import synthesize_ct

log = logging.getLogger(__name__)
GENERATOR_VERSION = 2  # 2: truth includes the half-bone voxels (labels_from_distances)
JOINTS = {"left_sacroiliac": (SACRUM, LEFT_INNOMINATE), "right_sacroiliac": (SACRUM, RIGHT_INNOMINATE),
          "pubic_symphysis": (RIGHT_INNOMINATE, LEFT_INNOMINATE)}


@dataclass(frozen=True)
class AtlasParameters:
    """What varies between subjects, and by how much (SDs; mm, degrees, fractions)."""
    spacing_mm: float = 1.0
    margin_mm: float = 30.0
    control_spacing_mm: float = 40.0
    shape_sd_mm: float = 3.0
    scale_sd: float = 0.05
    bone_scale_sd: float = 0.01
    sacrum_nod_sd_deg: float = 4.0
    innominate_shared_sd_deg: float = 1.5
    innominate_own_sd_deg: float = 2.0
    free_translation_sd_mm: float = 0.8
    free_rotation_sd_deg: float = 0.5
    positioning_translation_sd_mm: float = 3.0
    positioning_rotation_sd_deg: float = 1.5
    si_opening_mm: float = 2.5
    max_overlap_fraction: float = 0.005
    gap_range_mm: tuple = (1.0, 4.0)
    max_draws: int = 20


@dataclass
class Reference:
    """The reference pelvis prepared once per atlas: signed distances, centroids, joint centres."""
    labels: sitk.Image
    distances: dict
    centroids: dict
    joint_centers: dict = field(default_factory=dict)

    @property
    def spacing(self) -> float:
        return float(min(self.labels.GetSpacing()))


def prepare_reference(labels: sitk.Image | None = None) -> Reference:
    """The reference of an atlas drawn from ``labels`` (default: the built-in reference pelvis, prepared
    once per process and shared, so callers must not modify it)."""
    if labels is None:
        return _builtin_reference()
    distances = bone_signed_distances(labels)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(labels)
    centroids = {bone: np.array(stats.GetCentroid(bone)) for bone in BONE_NAMES}
    reference = Reference(labels, distances, centroids)
    for joint, (a, b) in JOINTS.items():
        reference.joint_centers[joint] = _contact_center(labels, a, b, distances[b])
    return reference


@functools.lru_cache(maxsize=1)
def _builtin_reference() -> Reference:
    return prepare_reference(reference_labels())


def _contact_center(labels: sitk.Image, a: int, b: int, distance_b: sitk.Image, within_mm: float = 8.0) -> np.ndarray:
    """Centre (LPS) of the voxels of bone ``a`` within ``within_mm`` of bone ``b``.

    ``distance_b``: b's signed distance on a crop of ``labels`` whose margin exceeds ``within_mm``, so
    every voxel that near b lies in the crop, with the distance it has on the whole grid."""
    lower = np.round(labels.TransformPhysicalPointToContinuousIndex(distance_b.GetOrigin())).astype(int)
    box = tuple(slice(lo, lo + n) for lo, n in zip(lower[::-1], distance_b.GetSize()[::-1]))
    near_b = sitk.GetArrayFromImage(distance_b) < within_mm
    kji = np.argwhere(near_b & (sitk.GetArrayViewFromImage(labels)[box] == a)) + lower[::-1]
    if len(kji) == 0:
        raise ValueError(f"bones {BONE_NAMES[a]} and {BONE_NAMES[b]} do not meet within {within_mm} mm")
    index = kji.mean(0)[::-1]
    return np.array(labels.TransformContinuousIndexToPhysicalPoint(index.tolist()))


def _rotation_about(rotvec_deg, center) -> np.ndarray:
    return rigid_matrix(np.concatenate([[0, 0, 0], np.radians(rotvec_deg)]), center)


def draw_poses(reference: Reference, params: AtlasParameters, rng, shrink: float = 1.0) -> dict:
    """Per-bone similarity (reference -> subject) for one subject; ``shrink`` scales every spread."""
    c = reference.joint_centers
    pelvis_center = np.mean(list(reference.centroids.values()), axis=0)
    global_scale = similarity_matrix(np.exp(rng.normal(0, params.scale_sd)), [0, 0, 0], [0, 0, 0], pelvis_center)
    positioning = rigid_matrix(np.concatenate([
        rng.normal(0, shrink * params.positioning_translation_sd_mm, 3),
        np.radians(rng.normal(0, shrink * params.positioning_rotation_sd_deg, 3))]), pelvis_center)
    si_axis_center = 0.5 * (c["left_sacroiliac"] + c["right_sacroiliac"])
    symphysis = c["pubic_symphysis"]
    # Both innominates nod together about the left-right axis through the sacroiliac joints (the pubes
    # move as one), and each turns about the axis through its sacroiliac joint and the symphysis: the
    # ring stays closed, as the ligaments keep it.
    shared = _rotation_about([rng.normal(0, shrink * params.innominate_shared_sd_deg), 0, 0], si_axis_center)
    poses = {}
    for bone in BONE_NAMES:
        if bone == SACRUM:
            joint = _rotation_about([rng.normal(0, shrink * params.sacrum_nod_sd_deg), 0, 0], si_axis_center)
        else:
            side = c["left_sacroiliac"] if bone == LEFT_INNOMINATE else c["right_sacroiliac"]
            axis = (symphysis - side) / np.linalg.norm(symphysis - side)
            own = _rotation_about(axis * rng.normal(0, shrink * params.innominate_own_sd_deg), side)
            joint = compose(shared, own, _opening(side, symphysis, params.si_opening_mm))
        free = rigid_matrix(np.concatenate([
            rng.normal(0, shrink * params.free_translation_sd_mm, 3),
            np.radians(rng.normal(0, shrink * params.free_rotation_sd_deg, 3))]), reference.centroids[bone])
        bone_scale = similarity_matrix(np.exp(rng.normal(0, params.bone_scale_sd)), [0, 0, 0], [0, 0, 0],
                                       reference.centroids[bone])
        poses[bone] = compose(positioning, global_scale, free, joint, bone_scale)
    return poses


def _opening(joint_center, symphysis, opening_mm) -> np.ndarray:
    """Rotation about the anterior-posterior axis through the symphysis that moves the sacroiliac joint
    centre laterally by ``opening_mm``: the reference's joints touch, real ones have 1-4 mm of cartilage."""
    arm = joint_center - symphysis
    # about +y, a positive angle moves a point above the axis (+z) toward +x
    angle = np.sign(arm[0]) * np.sign(arm[2]) * opening_mm / np.hypot(arm[0], arm[2])
    return _rotation_about(np.degrees([0.0, angle, 0.0]), symphysis)


def draw_deformation(distance: sitk.Image, params: AtlasParameters, rng) -> sitk.BSplineTransform:
    """A smooth random cubic B-spline displacement over ``distance``'s domain (the bone's crop)."""
    physical = np.array(distance.GetSize()) * np.array(distance.GetSpacing())
    mesh = np.maximum(np.round(physical / params.control_spacing_mm).astype(int), 1)
    transform = sitk.BSplineTransformInitializer(distance, mesh.tolist(), 3)
    coefficients = rng.normal(0, params.shape_sd_mm, len(transform.GetParameters()))
    transform.SetParameters(coefficients.tolist())
    return transform


def subject_bone_distances(reference: Reference, poses: dict, deformations: dict,
                           grid: sitk.Image, outside_mm: float = 50.0) -> dict[int, np.ndarray]:
    """Each bone's signed distance (z, y, x array, mm; ``outside_mm`` far from it) on ``grid`` after
    deformation and pose.

    A point y of the subject comes from ``D^-1(S^-1 y)`` of the reference; the random field stands for
    D^-1 directly, so the resampling transform is S^-1 followed by the B-spline. Only the bone's own
    region of ``grid`` is resampled, through the transform tabulated as a 4 mm displacement field:
    trilinear lookups instead of cubic B-spline sums, for a map that varies over 40 mm."""
    distances = {}
    for bone, distance in reference.distances.items():
        transform = sitk.CompositeTransform(3)
        transform.AddTransform(deformations[bone])
        transform.AddTransform(affine_transform(invert(poses[bone])))  # ITK applies the last added first
        lower, size = _region_of(distance, poses[bone], grid)
        array = np.full(grid.GetSize()[::-1], outside_mm, np.float32)
        if min(size) > 0:
            region = sitk.Image(size, sitk.sitkFloat32)
            region.SetSpacing(grid.GetSpacing())
            region.SetDirection(grid.GetDirection())
            region.SetOrigin(grid.TransformIndexToPhysicalPoint(lower))
            field_spacing = 4.0
            field_size = [int(np.ceil(n * grid.GetSpacing()[0] / field_spacing)) + 2 for n in size]
            field = sitk.TransformToDisplacementField(
                transform, sitk.sitkVectorFloat64, field_size,
                (np.array(region.GetOrigin()) - field_spacing).tolist(), [field_spacing] * 3,
                grid.GetDirection())
            tabulated = sitk.DisplacementFieldTransform(field)
            resampled = sitk.Resample(distance, region, tabulated, sitk.sitkLinear, outside_mm, sitk.sitkFloat32)
            box = tuple(slice(lo, lo + n) for lo, n in zip(lower[::-1], size[::-1]))
            array[box] = sitk.GetArrayFromImage(resampled)
        distances[bone] = array
    return distances


def _region_of(distance: sitk.Image, pose: np.ndarray, grid: sitk.Image, slack_mm: float = 12.0):
    """Index range (lower, size) of ``grid`` covering the crop ``distance`` moved by ``pose``."""
    corners = _corners(distance) @ pose[:3, :3].T + pose[:3, 3]
    index = np.array([grid.TransformPhysicalPointToContinuousIndex(c.tolist()) for c in corners])
    slack = slack_mm / np.array(grid.GetSpacing())
    lower = np.clip(np.floor(index.min(0) - slack), 0, grid.GetSize()).astype(int)
    upper = np.clip(np.ceil(index.max(0) + slack) + 1, 0, grid.GetSize()).astype(int)
    return lower.tolist(), (upper - lower).tolist()


def _corners(image: sitk.Image) -> np.ndarray:
    size = np.array(image.GetSize()) - 1
    index = np.stack(np.meshgrid(*[[0, n] for n in size], indexing="ij"), -1).reshape(-1, 3)
    return np.array([image.TransformIndexToPhysicalPoint(i.tolist()) for i in index])


def labels_from_distances(distances: dict[int, np.ndarray]) -> np.ndarray:
    """Label array: each voxel to the bone it is deepest inside, where its distance is <= 0 (0 where
    outside every bone).

    ``<= 0`` is the truth of the CT that :func:`ct.synthesize_ct` makes from the same distances: the
    voxels it shows at least half bone. The reference's distances are 0 on its boundary voxels, so a
    sheet of bone one or two voxels thick is 0 throughout; the CT shows it at half bone (~700 HU), and
    a strict ``< 0`` left it out of the truth."""
    shape = next(iter(distances.values())).shape
    labels = np.zeros(shape, np.uint8)
    deepest = np.full(shape, np.inf, np.float32)
    for bone in sorted(distances):
        inside = (distances[bone] <= 0) & (distances[bone] < deepest)
        labels[inside] = bone
        deepest[inside] = distances[bone][inside]
    return labels


def joint_measures(distances: dict[int, np.ndarray], reference_spacing: float = 1.0) -> dict:
    """Gap (mm, min over voxels of d_a + d_b outside both) and overlap fraction for each joint."""
    measures = {}
    for joint, (a, b) in JOINTS.items():
        near = (distances[a] < 10.0) & (distances[b] < 10.0)  # the joint's neighbourhood
        da, db = distances[a][near], distances[b][near]
        overlap = np.count_nonzero((da < 0) & (db < 0)) / max(1, min(np.count_nonzero(distances[a] < 0),
                                                                    np.count_nonzero(distances[b] < 0)))
        # Distances are to the reference bones' boundary voxel centres, so two bones with one reference
        # voxel of tissue between them have d_a + d_b = 2 voxels there, and a gap of one voxel; any grid
        # that samples the space between them sees about the same minimum.
        between = (da >= 0) & (db >= 0)
        gap = float(np.min(da[between] + db[between])) - reference_spacing if between.any() else 0.0
        measures[joint] = {"gap_mm": round(max(gap, 0.0), 3),
                           "overlap_fraction": float(overlap)}
    return measures


def _grid_around(reference: Reference, poses: dict, spacing: float, margin: float) -> sitk.Image:
    corners = np.concatenate([_corners(d) @ poses[b][:3, :3].T + poses[b][:3, 3]
                              for b, d in reference.distances.items()])
    lower, upper = corners.min(0) - margin, corners.max(0) + margin
    grid = sitk.Image(np.ceil((upper - lower) / spacing).astype(int).tolist(), sitk.sitkUInt8)
    grid.SetSpacing([spacing] * 3)
    grid.SetOrigin(lower.tolist())
    return grid


def _crop(image: sitk.Image, labels: np.ndarray, margin_mm: float) -> tuple:
    kji = np.argwhere(labels > 0)
    pad = int(np.ceil(margin_mm / image.GetSpacing()[0]))
    lower = np.maximum(kji.min(0) - pad, 0)
    upper = np.minimum(kji.max(0) + pad + 1, labels.shape)
    return lower[::-1].tolist(), (upper - lower)[::-1].tolist()


def generate_subject(reference: Reference, index: int, seed: int, params: AtlasParameters,
                     with_ct: bool = True) -> dict:
    """One subject: ``labels`` and ``ct`` (sitk images on one grid) and its ground truth ``record``."""
    rng = np.random.default_rng([seed, index])
    for draw in range(1, params.max_draws + 1):
        poses = draw_poses(reference, params, rng)
        deformations = {bone: draw_deformation(reference.distances[bone], params, rng) for bone in BONE_NAMES}
        poses = close_joints(reference, poses, deformations, params, rng.uniform(*params.gap_range_mm, 3))
        if poses is None:
            continue
        grid = _grid_around(reference, poses, params.spacing_mm, params.margin_mm + 10.0)
        distances = subject_bone_distances(reference, poses, deformations, grid)
        if _acceptable(joint_measures(distances, reference.spacing), params):
            break
    else:
        raise RuntimeError(f"subject {index}: no admissible pose in {params.max_draws} draws")
    labels_array = labels_from_distances(distances)
    lower, size = _crop(grid, labels_array, params.margin_mm)
    box = tuple(slice(lo, lo + n) for lo, n in zip(lower[::-1], size[::-1]))
    labels = sitk.GetImageFromArray(labels_array[box])
    labels.SetSpacing(grid.GetSpacing())
    labels.SetOrigin(grid.TransformIndexToPhysicalPoint(lower))
    measures = joint_measures({b: d[box] for b, d in distances.items()}, reference.spacing)
    record = {"index": index, "draws": draw, "joints": measures,
              "poses": {BONE_NAMES[b]: {"matrix": np.round(m, 6).tolist(), "lie": np.round(sim3_log(m), 6).tolist()}
                        for b, m in poses.items()}}
    result = {"labels": labels, "record": record}
    if with_ct:
        result["ct"] = synthesize_ct({b: d[box] for b, d in distances.items()}, labels, rng)
    return result


def close_joints(reference: Reference, poses: dict, deformations: dict, params: AtlasParameters,
                 targets, iterations: int = 5) -> dict | None:
    """Adjust the innominates by millimetres until the joint gaps are near ``targets`` (left SI, right
    SI, symphysis; mm), checked on a 2 mm grid; None if they do not settle within the range.

    Shape deformations move the joint surfaces by a millimetre or two, enough to close or open a 1-4 mm
    joint; real joints keep their cartilage gap, so each innominate is turned about the symphysis
    (moves its sacroiliac surface, not the symphysis) and shifted laterally (opens the symphysis)."""
    poses = dict(poses)
    symphysis = reference.joint_centers["pubic_symphysis"]
    for _ in range(iterations):
        coarse = _grid_around(reference, poses, 2.0, 4.0)
        measures = joint_measures(subject_bone_distances(reference, poses, deformations, coarse), reference.spacing)
        if _acceptable(measures, params, tolerance_mm=-0.3):
            return poses
        gaps = {j: (m["gap_mm"] if m["overlap_fraction"] == 0 else -1.0) for j, m in measures.items()}
        symphysis_shift = 0.5 * (targets[2] - gaps["pubic_symphysis"])
        for bone, joint, target in ((LEFT_INNOMINATE, "left_sacroiliac", targets[0]),
                                    (RIGHT_INNOMINATE, "right_sacroiliac", targets[1])):
            side = np.sign(reference.joint_centers[joint][0] - symphysis[0])
            center = apply_transform(poses[bone], symphysis)[0]
            joint_center = apply_transform(poses[bone], reference.joint_centers[joint])[0]
            # the sacroiliac surface faces mostly, not only, laterally: ~0.65 mm of gap per mm moved
            opening = _opening(joint_center, center, (target - gaps[joint]) / 0.65 - symphysis_shift)
            poses[bone] = compose(translation_matrix([side * symphysis_shift, 0, 0]), opening, poses[bone])
    return None


def _acceptable(measures: dict, params: AtlasParameters, tolerance_mm: float = 0.0) -> bool:
    """Overlap within bounds and every gap within the range widened by ``tolerance_mm``."""
    low, high = params.gap_range_mm
    return all(m["overlap_fraction"] <= params.max_overlap_fraction and
               (m["overlap_fraction"] > 0 or low - tolerance_mm <= m["gap_mm"] <= high + tolerance_mm)
               for m in measures.values())


def subject_names(count: int) -> list[str]:
    return [f"subject_{k:03d}" for k in range(count)]


def generate_atlas(out, subjects: int = 40, seed: int = 0, params: AtlasParameters = AtlasParameters(),
                   overwrite: bool = False, with_ct: bool = True, workers: int | None = None) -> Path:
    """Write an atlas folder: ``subject_KKK_labels.nii.gz``, ``subject_KKK_ct.nii.gz``, ``atlas.json``.

    Subjects are independent and drawn in ``workers`` processes (default: one per core)."""
    if subjects < 1:
        raise InputError(f"--subjects {subjects}: need at least one subject")
    out = Path(out)
    with io.atomic_directory(out, overwrite) as folder:
        jobs = [(k, seed, params, with_ct, str(folder)) for k in range(subjects)]
        workers = workers or min(os.cpu_count() or 1, subjects)
        if workers > 1:
            import multiprocessing
            with multiprocessing.get_context("spawn").Pool(workers, _init_worker, (1,)) as pool:
                records = pool.starmap(_generate_and_write, jobs)
        else:
            records = [_generate_and_write(*job) for job in jobs]
        io.write_json(folder / "atlas.json", {
            "format": "fracture-reduction atlas", "generator_version": GENERATOR_VERSION,
            "software_version": __version__, "seed": seed, "parameters": asdict(params),
            "labels": {str(k): v for k, v in BONE_NAMES.items()},
            "subjects": [dict(r, name=name, labels=f"{name}_labels.nii.gz",
                              **({"ct": f"{name}_ct.nii.gz"} if with_ct else {}))
                         for r, name in zip(records, subject_names(subjects))]})
    return out


def _init_worker(threads: int):
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)  # the pool already uses every core


def _generate_and_write(index, seed, params, with_ct, folder) -> dict:
    subject = generate_subject(prepare_reference(), index, seed, params, with_ct)
    name = subject_names(index + 1)[index]
    sitk.WriteImage(subject["labels"], os.path.join(folder, f"{name}_labels.nii.gz"), True, 1)
    if with_ct:
        sitk.WriteImage(subject["ct"], os.path.join(folder, f"{name}_ct.nii.gz"), True, 1)
    log.info("atlas: %s (%d draws)", name, subject["record"]["draws"])
    return subject["record"]


def load_atlas(folder) -> dict:
    """Read ``atlas.json`` of an atlas folder; paths in it become absolute."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: atlas folder does not exist")
    if not (folder / "atlas.json").exists():
        raise InputError(f"{folder}: no atlas.json (not an atlas folder, or empty)")
    atlas = io.read_json(folder / "atlas.json")
    if not atlas.get("subjects"):
        raise InputError(f"{folder}/atlas.json: lists no subjects")
    for subject in atlas["subjects"]:
        for key in ("labels", "ct"):
            if key in subject:
                subject[key] = str(folder / subject[key])
    atlas["folder"] = str(folder)
    return atlas


def cache_dir() -> Path:
    """The user's cache folder for built-in data ($FRACTURE_REDUCTION_CACHE, else XDG cache)."""
    root = os.environ.get("FRACTURE_REDUCTION_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "fracture-reduction")
    return Path(root)


def builtin_atlas(subjects: int = 40, seed: int = 0, spacing_mm: float = 1.0) -> Path:
    """The built-in atlas folder, generated once into the cache (keyed by generator version, seed,
    size and spacing)."""
    spacing = f"-{spacing_mm:g}mm" if spacing_mm != 1.0 else ""
    folder = cache_dir() / f"atlas-v{GENERATOR_VERSION}-seed{seed}-n{subjects}{spacing}"
    if not (folder / "atlas.json").exists():
        # Label maps only: templates need no CT, and a case regenerates its subject's CT exactly.
        log.info("generating the built-in atlas (%d subjects) into %s", subjects, folder)
        generate_atlas(folder, subjects, seed, AtlasParameters(spacing_mm=spacing_mm), overwrite=True,
                       with_ct=False)
    return folder
