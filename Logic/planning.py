"""Reduction planning: multi-body registration of fragments to a target pelvis (source study section
3.2.2, Eq. 8), and the contralateral-mirror baseline (Eq. 10).

The cost of Eq. (8), ``||I_target - sum_n T(n) S(n)||^2 + lambda sum_{i<j} ||T(i)S(i) . T(j)S(j)||``, is
evaluated on the fragments' own voxel samples rather than on a grid. With soft occupancies (a sigmoid
of the signed distance, so the cost is smooth and a small overlap at the fracture surface is cheap):

    ||I - sum S_n||^2 = ||I||^2 - 2 sum_n <I, T_n S_n> + sum_n ||S_n||^2 + 2 sum_{i<j} <T_i S_i, T_j S_j>

Under rigid motion ||S_n||^2 does not change, so the cost is, up to a constant,
``-2 sum_n <I, T_n S_n> + (2 + lambda) sum_{i<j} <T_i S_i, T_j S_j>``: the target sampled at each moved
fragment's samples, and each fragment's occupancy sampled at the others' samples. That is exact, needs
no resampling of volumes, and vectorises over a whole CMA-ES population.

The adaptive planner (:class:`AdaptivePlanner`, :func:`plan`), in the patient's space:

1. Bones that stay (the sacrum, an innominate with a fragment at its sacroiliac joint): the template
   bone psi is placed on them by a similarity fit (:func:`fit_bone_pose`, CMA-ES on the same squared
   difference) alternated with its SSM fit (stage 2, ``template.fit_shape``, |v_i| <= 3 sqrt(lambda_i)).
   A fractured one (sacral fracture; an innominate fractured but not dislocated) first has the mean
   shape fitted rigidly to the fragment that stays, and its other fragments registered to it by size.
2. Dislocated bones (given, or :func:`detect_dislocated`): their template pose from the pose model's
   posterior given the bones that stay (stage 3, Eq. 7, ``template.infer_poses``), refined where the
   bones meet them and, two dislocated innominates, each other at the symphysis (:func:`refine_at_joints`,
   all dislocated bones in one search: the posterior as prior, the template's joint gaps as data).
3. Their fragments, largest first, registered to the template left by the others (the study's
   initialisation), then Table 1's loop: stage 2 for the dislocated bones, stage 1 for every moving
   fragment jointly, until Eq. (8) (with its constant terms) improves by less than ``tolerance``.

The template image I = sum_l T(l) psi_l(v_l) (Eq. 8b) is tabulated once per shape on a 2 mm grid
(:func:`render`), so a CMA-ES generation costs one trilinear lookup per fragment sample.

Output (:func:`plan_files`): PLAN_DIR with ``plan.json`` (:func:`plan_record`: method, seconds,
dislocated bones, warnings, and per fragment its label, bone, 4x4 LPS ``matrix`` preoperative ->
planned, ``translation_mm`` / ``rotation_deg`` in anatomical terms, its ``.tfm``), ``fragment_LL.tfm``
per fragment and ``planned_labels.nii.gz``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numba
import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.logic import io
from fracture_reduction.logic import template as tm
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.optimise import cma_minimise
from fracture_reduction.logic.geometry import (ANATOMICAL_AXES, anatomical_terms, apply_transform, bounding_box, box_image,
                                                index_to_physical_matrix, invert, mirror_matrix, resample_image,
                                                rigid_matrix, translation_matrix, voxel_centers)
from fracture_reduction.logic.simulation.anatomy import (BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM,
                                                         bone_of_fragment, signed_distance)

log = logging.getLogger(__name__)


@dataclass
class SoftImage:
    """A soft occupancy in [0, 1] (or any field) on a grid, sampled at LPS points by trilinear interpolation."""
    array: np.ndarray  # (z, y, x) float32
    to_index: np.ndarray  # 4x4 LPS -> continuous (i, j, k)
    fill: float = 0.0  # value outside the grid

    def sample(self, points: np.ndarray, matrices: np.ndarray | None = None) -> np.ndarray:
        """Occupancy at LPS ``points`` (N, 3), or at the points moved by each of ``matrices`` (K, 4, 4)
        -> (K, N); ``fill`` outside the grid."""
        matrices = np.eye(4)[None] if matrices is None else matrices
        to_index = self.to_index @ matrices  # one affine per candidate: points straight to indices
        values = np.empty((len(to_index), len(points)), np.float64)
        _sample_trilinear(self.array, np.ascontiguousarray(to_index, np.float64),
                          np.ascontiguousarray(points, np.float64), float(self.fill), values)
        return values


@numba.njit(cache=True)
def _sample_trilinear(array, to_index, points, fill, values):
    """values[k, n] = ``array`` (z, y, x) at continuous index ``to_index[k] @ points[n]`` (i, j, k order),
    trilinear inside the grid, ``fill`` outside it (``map_coordinates(order=1, mode="constant")``)."""
    nz, ny, nx = array.shape
    for k in range(to_index.shape[0]):
        m = to_index[k]
        for n in range(points.shape[0]):
            px, py, pz = points[n, 0], points[n, 1], points[n, 2]
            x = m[0, 0] * px + m[0, 1] * py + m[0, 2] * pz + m[0, 3]
            y = m[1, 0] * px + m[1, 1] * py + m[1, 2] * pz + m[1, 3]
            z = m[2, 0] * px + m[2, 1] * py + m[2, 2] * pz + m[2, 3]
            if x < 0 or y < 0 or z < 0 or x > nx - 1 or y > ny - 1 or z > nz - 1:
                values[k, n] = fill
                continue
            i, j, l = min(int(x), max(nx - 2, 0)), min(int(y), max(ny - 2, 0)), min(int(z), max(nz - 2, 0))
            fx, fy, fz = x - i, y - j, z - l
            i1, j1, l1 = min(i + 1, nx - 1), min(j + 1, ny - 1), min(l + 1, nz - 1)
            c00 = array[l, j, i] + fx * (array[l, j, i1] - array[l, j, i])
            c10 = array[l, j1, i] + fx * (array[l, j1, i1] - array[l, j1, i])
            c01 = array[l1, j, i] + fx * (array[l1, j, i1] - array[l1, j, i])
            c11 = array[l1, j1, i] + fx * (array[l1, j1, i1] - array[l1, j1, i])
            c0 = c00 + fy * (c10 - c00)
            c1 = c01 + fy * (c11 - c01)
            values[k, n] = c0 + fz * (c1 - c0)


def soft_occupancy(mask: sitk.Image, width_mm: float = 1.0, spacing_mm: float | None = None) -> SoftImage:
    """Soft occupancy ``1 / (1 + exp(d / width))`` of a binary mask from its signed distance d (mm),
    optionally on a coarser grid of ``spacing_mm``."""
    if spacing_mm:
        factors = [max(1, int(round(spacing_mm / s))) for s in mask.GetSpacing()]
        distance = sitk.BinShrink(signed_distance(mask), factors)
    else:
        distance = signed_distance(mask)
    array = 1.0 / (1.0 + np.exp(np.clip(sitk.GetArrayFromImage(distance) / width_mm, -50, 50)))
    return SoftImage(array.astype(np.float32), invert(index_to_physical_matrix(distance)))


@dataclass
class Fragment:
    label: int
    bone: int
    points: np.ndarray  # (N, 3) LPS voxel samples
    weight: float  # volume per sample, mL
    centroid: np.ndarray
    occupancy: SoftImage

    @property
    def volume_ml(self) -> float:
        return self.weight * len(self.points)

    @cached_property  # read by the overlap test of every cost call
    def radius(self) -> float:
        """Largest distance of a sample from the centroid (mm)."""
        return float(np.sqrt(np.max(np.sum((self.points - self.centroid) ** 2, axis=1))))


def fragments_of(labels: sitk.Image, sample_mm: float = 3.0, width_mm: float = 1.0) -> list[Fragment]:
    """Every fragment of a PENGWIN label map: voxel samples every ~``sample_mm`` and its soft occupancy."""
    array = sitk.GetArrayFromImage(labels)
    values = [int(v) for v in np.unique(array) if v]
    if not values:
        raise InputError("label map holds no fragment")
    stride = [max(1, int(round(sample_mm / s))) for s in labels.GetSpacing()[::-1]]
    fragments = []
    for value in values:
        mask = array == value
        sub = np.zeros_like(mask)
        sub[::stride[0], ::stride[1], ::stride[2]] = True
        points = voxel_centers(labels, mask & sub)
        if len(points) < 10:
            points = voxel_centers(labels, mask)
        fragments.append(Fragment(value, bone_of_fragment(value), points,
                                  np.count_nonzero(mask) * np.prod(labels.GetSpacing()) / 1e3 / len(points),
                                  voxel_centers(labels, mask).mean(0),
                                  soft_occupancy(cropped_mask(labels, mask), width_mm, sample_mm)))
    return fragments


def cropped_mask(labels: sitk.Image, mask: np.ndarray, margin_mm: float = 12.0) -> sitk.Image:
    """``mask`` (z, y, x) as a binary image on ``labels``' grid cropped to its box plus ``margin_mm``
    (a distance map of the whole image per fragment is wasted work)."""
    box = bounding_box(mask, pad=np.ceil(margin_mm / np.array(labels.GetSpacing()[::-1])).astype(int))
    return box_image(mask[box].astype(np.uint8), labels, box)


def plan_cost(target, fragments: list[Fragment], poses: np.ndarray, overlap_weight: float = 1.0,
              moving=None) -> np.ndarray:
    """Eq. (8) up to a constant (module doc), in mL, for poses (K, N, 4, 4) of the N fragments.

    ``target``: anything with SoftImage's ``sample``. ``moving``: indices of the fragments whose poses
    vary across the K candidates (default all); terms involving none of them are constant and skipped."""
    moving = set(range(len(fragments)) if moving is None else moving)
    cost = np.zeros(poses.shape[0])
    for i, fragment in enumerate(fragments):
        if i in moving:
            cost -= 2.0 * fragment.weight * target.sample(fragment.points, poses[:, i]).sum(axis=1)
        for j in range(i + 1, len(fragments)):
            if (i not in moving and j not in moving) or _apart(fragments[i], fragments[j], poses[0, i], poses[0, j]):
                continue
            # <T_i S_i, T_j S_j>: the smaller fragment's moved samples in the other's occupancy, read
            # in the other's preoperative frame
            a, b = (i, j) if len(fragments[i].points) <= len(fragments[j].points) else (j, i)
            relative = np.matmul(invert(poses[:, b]), poses[:, a])
            overlap = fragments[b].occupancy.sample(fragments[a].points, relative).sum(axis=1)
            cost += (2.0 + overlap_weight) * fragments[a].weight * overlap
    return cost


def _apart(first: Fragment, second: Fragment, pose_first, pose_second, slack_mm: float = 25.0) -> bool:
    """True if two fragments' bounding spheres, at these poses, are more than ``slack_mm`` apart (a
    CMA-ES population spreads by a few mm): their overlap is zero for every candidate."""
    gap = np.linalg.norm(apply_transform(pose_first, first.centroid)[0] -
                         apply_transform(pose_second, second.centroid)[0])
    return gap > first.radius + second.radius + slack_mm


@dataclass(frozen=True)
class OptimiserSettings:
    population: int = 40
    sigma_mm: float = 5.0
    sigma_deg: float = 5.0
    max_generations: int = 150
    overlap_weight: float = 1.0
    seed: int = 0


def register_fragments(target: SoftImage, fragments: list[Fragment], initial: np.ndarray,
                       settings: OptimiserSettings = OptimiserSettings(), moving=None) -> tuple[np.ndarray, float]:
    """Stage 1: CMA-ES over the 6-DoF of the ``moving`` fragments (indices; default all), jointly, from
    ``initial`` poses (N, 4, 4); returns the poses and the final cost."""
    moving = list(range(len(fragments))) if moving is None else list(moving)
    centers = [apply_transform(initial[i], fragments[i].centroid)[0] for i in range(len(fragments))]

    def poses_of(x):
        poses = np.repeat(initial[None], len(x), axis=0)
        x = x.reshape(len(x), len(moving), 6)
        for slot, i in enumerate(moving):
            poses[:, i] = np.einsum("kij,jl->kil", rigid_matrix(x[:, slot], centers[i]), initial[i])
        return poses

    stds = ([settings.sigma_mm] * 3 + [np.radians(settings.sigma_deg)] * 3) * len(moving)
    objective = lambda x: plan_cost(target, fragments, poses_of(x), settings.overlap_weight, moving)
    best_x, best, _ = cma_minimise(objective, 6 * len(moving), stds, settings.population,
                                   settings.max_generations, settings.seed, tolfun=1e-4)
    return poses_of(best_x[None])[0], best


# --- the contralateral-mirror baseline (Eq. 10) --------------------------------------------------

def sacral_midline_plane(labels: sitk.Image, sample_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Mid-sagittal plane (unit normal toward patient left, point) of the sacrum: the plane whose
    reflection best maps the sacrum onto itself, searched from the left-right plane through its centroid."""
    from scipy.optimize import minimize
    array = sitk.GetArrayFromImage(labels)
    sacrum = (array >= 1) & (array <= 10)
    if not sacrum.any():
        raise InputError("the mirror method needs the sacrum (labels 1-10) in the label map")
    mask = sitk.GetImageFromArray(sacrum.astype(np.uint8))
    mask.CopyInformation(labels)
    occupancy = soft_occupancy(mask, 1.0, sample_mm / 1.5)
    stride = [max(1, int(round(sample_mm / s))) for s in labels.GetSpacing()[::-1]]
    grid = np.zeros_like(sacrum)
    grid[::stride[0], ::stride[1], ::stride[2]] = True
    points = voxel_centers(labels, sacrum & grid)
    center = points.mean(0)

    def plane(x):
        normal = np.array([1.0, x[0], x[1]])
        return normal / np.linalg.norm(normal), center + x[2] * np.array([1.0, 0.0, 0.0])

    def cost(x):
        normal, point = plane(x)
        return -occupancy.sample(apply_transform(mirror_matrix(normal, point), points)).mean()

    best = minimize(cost, np.zeros(3), method="Powell", options={"xtol": 1e-3, "ftol": 1e-5})
    return plane(best.x)


def mirror_target(labels: sitk.Image, fractured_bone: int, width_mm: float = 1.0,
                  spacing_mm: float = 2.0) -> tuple[SoftImage, np.ndarray]:
    """Soft occupancy of the unfractured contralateral innominate mirrored about the sacral midline,
    and the mirror matrix."""
    other = {LEFT_INNOMINATE: 21, RIGHT_INNOMINATE: 11}.get(fractured_bone)
    array = sitk.GetArrayFromImage(labels)
    if other is None or not np.any(array == other) or np.any(array == other + 1):
        raise InputError(f"the mirror method needs the unfractured contralateral innominate (label {other})")
    normal, point = sacral_midline_plane(labels)
    mirror = mirror_matrix(normal, point)
    mask = sitk.GetImageFromArray((array == other).astype(np.uint8))
    mask.CopyInformation(labels)
    mirrored = resample_image(mask, mirror, interpolator=sitk.sitkNearestNeighbor)
    return soft_occupancy(mirrored, width_mm, spacing_mm), mirror


def register_in_order_of_size(target, fragments: list[Fragment], initial: np.ndarray,
                              settings: OptimiserSettings = OptimiserSettings(),
                              moving=None) -> tuple[np.ndarray, float]:
    """The study's initialisation, then stage 1: each of the ``moving`` fragments (default all) alone
    to the target left by the larger ones already placed and by the fragments that do not move
    (largest first), then all moving ones jointly with a quarter of the step size."""
    moving = list(range(len(fragments))) if moving is None else list(moving)
    still = [i for i in range(len(fragments)) if i not in moving]
    poses = initial.copy()
    order = sorted(moving, key=lambda i: -fragments[i].weight * len(fragments[i].points))
    for count, index in enumerate(order, start=1):
        present = still + order[:count]
        subset_poses, _ = register_fragments(target, [fragments[i] for i in present], poses[present], settings,
                                             moving=[len(present) - 1])
        poses[present] = subset_poses
    fine = replace(settings, sigma_mm=settings.sigma_mm / 4, sigma_deg=settings.sigma_deg / 4)
    return register_fragments(target, fragments, poses, fine, moving)


def mirror_inapplicable(dislocated) -> str | None:
    """Why the mirror baseline does not apply to a case whose dislocated bones (names) are
    ``dislocated``, or None when it does: Eq. (10) mirrors the intact contralateral innominate, and with
    both innominates dislocated there is none (the study's Table 2: n/a)."""
    if len({"left_innominate", "right_innominate"} & set(dislocated or ())) > 1:
        return "both innominates dislocated"
    return None


def plan_mirror(labels: sitk.Image, settings: OptimiserSettings = OptimiserSettings(), sample_mm: float = 3.0,
                fragments: list[Fragment] | None = None) -> dict:
    """Mirror baseline: the fractured innominate's fragments registered to the mirrored contralateral
    innominate. Returns {label: 4x4 plan (preoperative -> planned)}; other fragments get identity."""
    fragments = fragments_of(labels, sample_mm) if fragments is None else fragments
    fractured = sorted({f.bone for f in fragments if f.bone != SACRUM and
                        sum(g.bone == f.bone for g in fragments) > 1})
    if len(fractured) != 1:
        raise InputError(f"the mirror method needs exactly one fractured innominate, found {len(fractured)}")
    target, _ = mirror_target(labels, fractured[0], spacing_mm=sample_mm)
    moving = [i for i, f in enumerate(fragments) if f.bone == fractured[0]]
    chosen = [fragments[i] for i in moving]
    poses, cost = register_in_order_of_size(target, chosen, np.tile(np.eye(4), (len(chosen), 1, 1)), settings)
    plans = {f.label: np.eye(4) for f in fragments}
    for fragment, pose in zip(chosen, poses):
        plans[fragment.label] = pose
    return plans


# --- input ---------------------------------------------------------------------------------------

MAX_LABEL = 30  # PENGWIN: 1-10 sacrum, 11-20 left innominate, 21-30 right innominate


def check_label_map(labels: sitk.Image, name: str = "label map") -> np.ndarray:
    """The (z, y, x) integer array of a PENGWIN fragment label map; InputError if it is not one."""
    array = sitk.GetArrayFromImage(labels)
    if labels.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"{name}: not a label map ({labels.GetNumberOfComponentsPerPixel()} components per voxel)")
    if not np.issubdtype(array.dtype, np.integer):
        if not np.all(np.isfinite(array)) or np.any(array != np.round(array)):
            raise InputError(f"{name}: not a label map (non-integer voxel values; is it a CT?)")
        array = array.astype(np.int32)
    if array.min() < 0 or array.max() > MAX_LABEL:  # the values themselves only for the message
        outside = sorted(int(v) for v in np.unique(array) if v < 0 or v > MAX_LABEL)
        shown = ", ".join(map(str, outside[:5])) + (" ..." if len(outside) > 5 else "")
        raise InputError(f"{name}: labels {shown} are outside the PENGWIN ranges 1-10, 11-20, 21-30")
    if not np.any(array):
        raise InputError(f"{name}: holds no fragment (all voxels are 0)")
    return array


def bone_of(value) -> int:
    """Atlas bone label of a bone name ('left_innominate') or label (1, 2, 3); InputError otherwise."""
    names = {name: label for label, name in BONE_NAMES.items()}
    if isinstance(value, str) and value in names:
        return names[value]
    if isinstance(value, (int, np.integer)) and int(value) in BONE_NAMES:
        return int(value)
    raise InputError(f"dislocated bone {value!r}: expected one of {', '.join(names)} (or 1, 2, 3)")


# --- the adaptive template in the patient's space (Eq. 8b) -----------------------------------------

@dataclass
class SoftSum:
    """A sum of soft occupancies sampled like one :class:`SoftImage` (the template's bones, Eq. 8b)."""
    parts: list

    def sample(self, points: np.ndarray, matrices: np.ndarray | None = None) -> np.ndarray:
        return sum(part.sample(points, matrices) for part in self.parts)


def posed(image: SoftImage, motion: np.ndarray) -> SoftImage:
    """``image`` moved by the 4x4 ``motion`` (rigid or similarity): the same array, read through motion^-1."""
    return replace(image, to_index=image.to_index @ invert(motion))


def voxel_ml(image: SoftImage) -> float:
    """Volume of one voxel of ``image`` (mL)."""
    return abs(float(np.linalg.det(invert(image.to_index)[:3, :3]))) / 1e3


def template_bone(template: tm.Template, bone: int, v=None, width_mm: float = 1.0) -> SoftImage:
    """psi(v) of one bone (Eqs. 3-4) as a soft occupancy in template space: its reference grid,
    read through the bone's mean pose."""
    distance = tm.psi_reference_image(template, bone, v)
    array = 1.0 / (1.0 + np.exp(np.clip(sitk.GetArrayFromImage(distance) / width_mm, -50, 50)))
    to_physical = template.shapes[bone].mean_pose @ index_to_physical_matrix(distance)
    return SoftImage(array.astype(np.float32), invert(to_physical))


def render(target, grid: sitk.Image) -> SoftImage:
    """``target`` (SoftSum or SoftImage) tabulated on ``grid``: one lookup per sample afterwards.
    Each part is resampled by one affine map of indices (no per-voxel point arrays)."""
    to_physical = index_to_physical_matrix(grid)
    shape = grid.GetSize()[::-1]
    flip = np.eye(4)[[2, 1, 0, 3]]  # (i, j, k) <-> the arrays' (z, y, x) order
    values = np.zeros(shape, np.float32)
    for part in (target.parts if isinstance(target, SoftSum) else [target]):
        matrix = flip @ part.to_index @ to_physical @ flip
        values += ndimage.affine_transform(part.array, matrix[:3, :3], matrix[:3, 3], output_shape=shape,
                                           order=1, mode="constant", cval=0.0)
    return SoftImage(values, invert(to_physical))


def grid_around(points: np.ndarray, spacing_mm: float, margin_mm: float) -> sitk.Image:
    """An axis-aligned LPS grid covering ``points`` plus ``margin_mm``."""
    return tm.axis_aligned_grid(points.min(0) - margin_mm, points.max(0) + margin_mm, spacing_mm)


def _scaling(log_scale: np.ndarray, center) -> np.ndarray:
    """(K, 4, 4) isotropic scalings by exp(log_scale) about ``center``."""
    scale = np.exp(np.asarray(log_scale, dtype=float))
    matrices = np.tile(np.eye(4), (len(scale), 1, 1))
    matrices[:, :3, :3] *= scale[:, None, None]
    matrices[:, :3, 3] = (1.0 - scale)[:, None] * np.asarray(center, dtype=float)
    return matrices


def fit_bone_pose(bone_image: SoftImage, points: np.ndarray, weight: float, initial: np.ndarray,
                  settings: OptimiserSettings, scale: bool = True) -> np.ndarray:
    """Similarity T (template space -> patient) placing a template bone on a patient's bone given by
    its samples ``points`` (``weight`` mL each): CMA-ES on ``||S - T psi||^2 = const - 2 <S, T psi> +
    s^3 ||psi||^2``, about the samples' centroid from ``initial``. Without ``scale`` only rigid motion
    (a partial bone, e.g. one fragment, cannot fix the scale)."""
    centre = points.mean(0)
    norm = float(np.sum(bone_image.array.astype(float) ** 2)) * voxel_ml(bone_image)

    def similarities(x):
        motion = rigid_matrix(x[:, :6], centre)
        if scale:
            motion = motion @ _scaling(x[:, 6], centre)
        return motion @ initial

    def objective(x):
        matrices = similarities(x)
        volume = np.linalg.det(matrices[:, :3, :3])
        return -2.0 * weight * bone_image.sample(points, invert(matrices)).sum(axis=1) + volume * norm

    stds = [settings.sigma_mm] * 3 + [np.radians(settings.sigma_deg)] * 3 + ([0.03] if scale else [])
    best, _, _ = cma_minimise(objective, len(stds), stds, settings.population, settings.max_generations,
                              settings.seed, tolfun=1e-4)
    return similarities(best[None])[0]


def moved_union(labels: sitk.Image, array: np.ndarray, members: list, spacing_mm: float,
                margin_mm: float) -> sitk.Image:
    """Binary image (an axis-aligned ``spacing_mm`` grid around them) of the union of fragments moved by
    their plans. ``members``: [(label, 4x4)]."""
    moved_corners, masks = [], []
    for label, matrix in members:
        mask = cropped_mask(labels, array == label, margin_mm=2 * spacing_mm)
        masks.append((sitk.Cast(mask, sitk.sitkFloat32), matrix))
        last = np.array(mask.GetSize()) - 1
        corners = np.array([mask.TransformIndexToPhysicalPoint([int(i), int(j), int(k)])
                            for i in (0, last[0]) for j in (0, last[1]) for k in (0, last[2])])
        moved_corners.append(apply_transform(matrix, corners))
    grid = grid_around(np.concatenate(moved_corners), spacing_mm, margin_mm)
    union = np.zeros(grid.GetSize()[::-1], bool)
    for mask, matrix in masks:
        union |= sitk.GetArrayFromImage(resample_image(mask, matrix, reference=grid)) >= 0.5
    image = sitk.GetImageFromArray(union.astype(np.uint8))
    image.CopyInformation(grid)
    return image


def reduced_bone_samples(labels: sitk.Image, array: np.ndarray, members: list, spacing_mm: float = 2.0,
                         band_mm: float = 6.0, max_points: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (mm) of the union of fragments moved by their plans, at up to ``max_points``
    points within ``band_mm`` of its surface: what stage 2 fits psi to. ``members``: [(label, 4x4)]."""
    distance = signed_distance(moved_union(labels, array, members, spacing_mm, band_mm + spacing_mm))
    values = sitk.GetArrayFromImage(distance)
    near = np.abs(values) < band_mm
    if np.count_nonzero(near) > max_points:
        thinning = np.zeros(near.size, bool)
        thinning[::np.count_nonzero(near) // max_points] = True
        near &= thinning.reshape(near.shape)
    return voxel_centers(distance, near), values[near]


def union_distance(labels: sitk.Image, array: np.ndarray, members: list, spacing_mm: float = 2.0,
                   margin_mm: float = 30.0) -> SoftImage:
    """Signed distance (mm) of the union of moved fragments as a sampler (``margin_mm`` outside the grid)."""
    distance = signed_distance(moved_union(labels, array, members, spacing_mm, margin_mm))
    return SoftImage(sitk.GetArrayFromImage(distance).astype(np.float32), invert(index_to_physical_matrix(distance)),
                     fill=margin_mm)


# --- joints: where the dislocated bone must meet the bones that stay ---------------------------------

JOINT_PATCHES = 20


@dataclass
class JointPoints:
    """Surface points of a template bone (template space) facing other bones across joints, with the
    gap (mm) the template's mean configuration has there and the bone each point faces."""
    points: np.ndarray
    gaps: np.ndarray
    faces: np.ndarray


def joint_points(template: tm.Template, bone: int, others, within_mm: float = 6.0, step: int = 2) -> JointPoints:
    """The template bone's surface voxels (every ``step``-th) within ``within_mm`` of one of ``others``
    (bones) in the mean configuration: its sacroiliac facet, and its symphysis if the other innominate
    is among ``others``; each point faces the nearest of ``others``."""
    model = template.shapes[bone]
    distance = tm.psi_reference_image(template, bone)
    values = sitk.GetArrayFromImage(distance)
    surface = np.abs(values) < 0.6 * float(model.reference_spacing.min())
    thinning = np.zeros(surface.shape, bool)
    thinning[::step, ::step, ::step] = True
    points = apply_transform(model.mean_pose, voxel_centers(distance, surface & thinning))
    others = list(others)
    to_each = np.array([tm.psi_at(template, other, None, points) for other in others])
    gaps = to_each.min(axis=0)
    near = gaps < within_mm
    faces = np.array(others)[np.argmin(to_each, axis=0)]
    return JointPoints(points[near], np.clip(gaps[near], 0.0, None), faces[near])


def template_distance(template: tm.Template, bone: int, v=None, fill_mm: float = 30.0) -> SoftImage:
    """psi(v) of one bone as a signed distance (mm) in template space: its reference grid, read through
    the bone's mean pose."""
    distance = tm.psi_reference_image(template, bone, v)
    to_physical = template.shapes[bone].mean_pose @ index_to_physical_matrix(distance)
    return SoftImage(sitk.GetArrayFromImage(distance).astype(np.float32), invert(to_physical), fill=fill_mm)


def refine_at_joints(poses: dict, joints: dict, fixed_distance: SoftImage, partners: dict, prior_mm: float,
                     prior_deg: float, noise_mm: float, settings: OptimiserSettings) -> dict:
    """MAP of the dislocated bones' template poses, jointly: the SPM's estimates (Eq. 7, ``poses``
    {bone: 4x4}) as Gaussian priors (SD ``prior_mm`` and ``prior_deg`` per axis, about each bone's joint
    points' centre) times a joint-gap likelihood: each joint point (``joints`` {bone: JointPoints}),
    moved, should lie at the template's gap from the bone it faces: the bones that stay through
    ``fixed_distance`` (their signed distance, mm), another dislocated bone through its template
    distance ``partners[bone]`` (:func:`template_distance`) at that bone's candidate pose (so two
    dislocated innominates meet at the symphysis). Residual SD ``noise_mm`` (truncated at 5 mm); the
    points of one bone are not independent: their mean squared residual counts as ``JOINT_PATCHES``
    observations. Bones with fewer than 10 joint points keep their estimate."""
    bones = [b for b in poses if len(joints[b].points) >= 10]
    if not bones:
        return dict(poses)
    moved = {b: apply_transform(poses[b], joints[b].points) for b in bones}
    centres = {b: moved[b].mean(0) for b in bones}
    scale = np.array([prior_mm] * 3 + [np.radians(prior_deg)] * 3)

    def objective(x):
        x = x.reshape(len(x), len(bones), 6)
        motions = {b: rigid_matrix(x[:, n], centres[b]) for n, b in enumerate(bones)}
        total = np.sum((x / scale) ** 2, axis=(1, 2))
        for b in bones:
            residual = np.empty((len(x), len(moved[b])))
            for other in np.unique(joints[b].faces):
                facing = joints[b].faces == other
                if other in partners:  # a dislocated partner: its template, where its candidate puts it
                    pose = motions[other] @ poses[other] if other in motions else poses[other][None]
                    size = np.cbrt(np.linalg.det(pose[:, :3, :3]))[:, None]
                    distance = size * partners[other].sample(moved[b][facing], invert(pose) @ motions[b])
                else:
                    distance = fixed_distance.sample(moved[b][facing], motions[b])
                residual[:, facing] = distance - joints[b].gaps[facing]
            total += JOINT_PATCHES * np.mean(np.minimum(residual ** 2, 25.0), axis=1) / noise_mm ** 2
        return total

    best, _, _ = cma_minimise(objective, 6 * len(bones), scale.tolist() * len(bones), settings.population,
                              settings.max_generations, settings.seed, tolfun=1e-4)
    refined = dict(poses)
    for n, b in enumerate(bones):
        refined[b] = rigid_matrix(best[6 * n:6 * n + 6], centres[b]) @ poses[b]
    return refined


# --- the adaptive planner (section 3.2.2, Table 1) ----------------------------------------------------

@dataclass(frozen=True)
class PlanSettings:
    """Adaptive planning. ``adapt_shape`` / ``adapt_pose``: stages 2 / 3 (the study's special cases 1
    and 2 skip them); ``rounds``: shape / pose alternations for the bones that stay (their fragments do
    not move, so their stages 2 and 3 converge in the initialisation); ``max_rounds``: Table 1's loop,
    left when the cost improves by less than ``tolerance`` (relative)."""
    sample_mm: float = 3.0
    width_mm: float = 1.0
    grid_mm: float = 2.0
    adapt_shape: bool = True
    adapt_pose: bool = True
    rounds: int = 2
    max_rounds: int = 2
    tolerance: float = 1e-3
    contact_mm: float = 6.0
    min_contact_ml: float = 1.0
    min_fragment_ml: float = 1.0  # smaller fragments are left in place, with a warning
    joint_rms_mm: float = 2.5  # detect(): a sacroiliac facet further off than this is dislocated
    joints: bool = True  # refine the dislocated bones' SPM poses at their joints (refine_at_joints)
    joint_prior_mm: float = 2.0
    joint_prior_deg: float = 2.0
    joint_noise_mm: float = 1.0
    optimiser: OptimiserSettings = OptimiserSettings(population=30, max_generations=120)
    pose_optimiser: OptimiserSettings = OptimiserSettings(population=16, sigma_mm=6.0, sigma_deg=4.0,
                                                          max_generations=80)


@dataclass
class PlanResult:
    """A reduction plan: ``matrices`` {label: 4x4 LPS, preoperative -> planned}, ``bones`` {label: atlas
    bone}, ``centroids`` {label: preoperative centroid}, the ``dislocated`` bones, the template's bones
    in the patient (``template_poses`` {bone: 4x4}, ``shapes`` {bone: v}), the cost after each round
    (mL, Eq. 8 with all terms), ``warnings``, wall-clock ``seconds`` and ``cpu_seconds``."""
    method: str
    matrices: dict
    bones: dict
    centroids: dict
    dislocated: tuple = ()
    template_poses: dict = field(default_factory=dict)
    shapes: dict = field(default_factory=dict)
    cost: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # this process's CPU time (the wall clock also counts other jobs)


def sacral_contact_ml(labels: sitk.Image, array: np.ndarray, fragments: list[Fragment], contact_mm: float) -> dict:
    """{fragment label: volume (mL) of the fragment within ``contact_mm`` (plus a voxel) of the sacrum}."""
    sacrum = (array >= 1) & (array <= 10)
    if not sacrum.any():
        return {f.label: 0.0 for f in fragments}
    # distances run between boundary voxel centres: a joint gap of g mm reads as g plus about one voxel
    contact_mm = contact_mm + max(labels.GetSpacing())
    distance = signed_distance(cropped_mask(labels, sacrum, margin_mm=contact_mm + 5.0))
    near = SoftImage((sitk.GetArrayFromImage(distance) < contact_mm).astype(np.float32),
                     invert(index_to_physical_matrix(distance)))
    return {f.label: float(np.count_nonzero(near.sample(f.points)[0] > 0.5) * f.weight) for f in fragments}


def detect_dislocated(labels: sitk.Image, array: np.ndarray, fragments: list[Fragment],
                      settings: PlanSettings = PlanSettings()) -> list[int]:
    """Innominates none of whose fragments stays at its sacroiliac joint: less than ``min_contact_ml``
    of any fragment within ``contact_mm`` of the sacrum."""
    contact = sacral_contact_ml(labels, array, fragments, settings.contact_mm)
    bones = sorted({f.bone for f in fragments if f.bone != SACRUM})
    return [b for b in bones if max(contact[f.label] for f in fragments if f.bone == b) < settings.min_contact_ml]


def _anchor(bone: int, members: list[int], fragments: list[Fragment], contact: dict) -> int:
    """The fragment of a bone that stays: the sacrum's largest; an innominate's one at its sacroiliac joint."""
    if bone == SACRUM:
        return max(members, key=lambda i: fragments[i].weight * len(fragments[i].points))
    return max(members, key=lambda i: (contact[fragments[i].label], len(fragments[i].points)))


def _moved_points(fragments, poses, indices) -> tuple[np.ndarray, float]:
    """Samples of fragments ``indices`` at their poses, and the mean volume per sample (mL)."""
    points = np.concatenate([apply_transform(poses[i], fragments[i].points) for i in indices])
    weights = np.concatenate([np.full(len(fragments[i].points), fragments[i].weight) for i in indices])
    return points, float(weights.mean())


def full_cost(target: SoftImage, fragments: list[Fragment], poses: np.ndarray, overlap_weight: float) -> float:
    """Eq. (8) with its constant terms (mL): comparable across templates (stage 2 changes ||I||^2)."""
    template_norm = float(np.sum(target.array.astype(float) ** 2)) * voxel_ml(target)
    fragment_norm = sum(f.weight * len(f.points) for f in fragments)  # ~binary occupancies
    return template_norm + fragment_norm + float(plan_cost(target, fragments, poses[None], overlap_weight)[0])


class AdaptivePlanner:
    """One adaptive plan (Table 1): build with the label map and template, then :meth:`run`."""

    def __init__(self, labels: sitk.Image, template: tm.Template, dislocated=None,
                 settings: PlanSettings = PlanSettings()):
        self.labels, self.template, self.settings = labels, template, settings
        self.array = check_label_map(labels)
        self.warnings = []
        fragments = fragments_of(labels, settings.sample_mm, settings.width_mm)
        lacking = [f.label for f in fragments if f.bone not in template.bones]
        if lacking:
            self.warnings.append(f"fragments {lacking}: their bone is not in the template; left in place")
        # a speck (a segmentation that kept little more than its seed) has no shape to fit a bone to
        specks = [f.label for f in fragments if f.bone in template.bones and f.volume_ml < settings.min_fragment_ml]
        if specks:
            self.warnings.append(f"fragments {specks}: smaller than {settings.min_fragment_ml:g} mL, too small to "
                                 f"plan; left in place")
        self.fragments = [f for f in fragments if f.bone in template.bones and f.label not in specks]
        if not self.fragments:
            raise InputError("label map: no fragment of a bone the template models")
        planned = {f.label for f in self.fragments}
        self.skipped = [f for f in fragments if f.label not in planned]
        self.by_bone = {}
        for index, fragment in enumerate(self.fragments):
            self.by_bone.setdefault(fragment.bone, []).append(index)
        self.contact = sacral_contact_ml(labels, self.array, self.fragments, settings.contact_mm)
        self.dislocated, self.staying = None, []
        if dislocated is not None:
            self._set_dislocated(sorted({bone_of(b) for b in dislocated}))
        self.joint_rms = {}  # innominate -> joint residual (mm) found by detect()
        self.poses = np.tile(np.eye(4), (len(self.fragments), 1, 1))
        self.template_poses, self.shapes = {}, {}
        self._bone_images = {}
        self._fixed_distance = None  # signed distance of the bones that stay, for the joints
        self.reduced = []  # fragments of bones that stay, registered to their bone's fragment that stays

    def _set_dislocated(self, bones: list[int]) -> None:
        absent = [BONE_NAMES[b] for b in bones if b not in self.by_bone]
        if absent:
            raise InputError(f"dislocated bones {absent}: no fragment of them in the label map")
        if SACRUM in bones:
            raise InputError("the sacrum cannot be dislocated: it is the reference the innominates are planned to")
        self.dislocated = bones
        self.staying = [b for b in (SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE) if b in self.by_bone and b not in bones]
        if not self.staying:
            raise InputError("label map: every bone is dislocated; the plan needs a bone that stays (the sacrum)")

    def detect(self) -> list[int]:
        """The dislocated innominates, as in the study's initialisation: the template is placed on the
        sacrum, the innominate's mean shape where the pose model puts it; the innominate's fragment at
        the sacroiliac joint is registered into it, which says where that fragment holds the bone; the
        bone is dislocated if its template's sacroiliac facet, so placed, misses the sacrum's by more
        than ``joint_rms_mm`` (RMS against the template's joint gaps). Without a sacrum: the contact
        test of :func:`detect_dislocated`."""
        s = self.settings
        if SACRUM not in self.by_bone:
            return detect_dislocated(self.labels, self.array, self.fragments, s)
        if SACRUM not in self.template_poses:
            self._fit_staying(SACRUM)
        predicted = tm.infer_poses(self.template, {SACRUM: self.template_poses[SACRUM]}).matrices
        sacrum = union_distance(self.labels, self.array, [(self.fragments[i].label, self.poses[i])
                                                          for i in self.by_bone[SACRUM]], s.grid_mm)
        found = []
        for bone in (RIGHT_INNOMINATE, LEFT_INNOMINATE):
            if bone not in self.by_bone:
                continue
            fragment = self.fragments[_anchor(bone, self.by_bone[bone], self.fragments, self.contact)]
            target = posed(self._bone_image(bone), predicted[bone])  # no shape fitted yet: the mean
            into, _ = register_fragments(target, [fragment], np.eye(4)[None], s.optimiser)
            joints = joint_points(self.template, bone, [SACRUM])
            residual = sacrum.sample(apply_transform(invert(into[0]) @ predicted[bone], joints.points))[0] - joints.gaps
            self.joint_rms[bone] = float(np.sqrt(np.mean(np.minimum(residual ** 2, 100.0))))
            if self.joint_rms[bone] > s.joint_rms_mm:
                found.append(bone)
        return found

    def _bone_image(self, bone: int) -> SoftImage:
        """psi of a bone at its current shape, computed once per shape."""
        v = self.shapes.get(bone)
        key = (bone, None if v is None else np.asarray(v).tobytes())
        if key not in self._bone_images:
            self._bone_images[key] = template_bone(self.template, bone, v, self.settings.width_mm)
        return self._bone_images[key]

    def _fit_staying(self, bone: int) -> None:
        """Place the template bone on a bone that stays, alternating pose and shape ``rounds`` times;
        a fractured one (sacral fracture, or an innominate fractured but not dislocated) first gets
        its other fragments registered to the template bone fitted to the fragment that stays."""
        s = self.settings
        members = self.by_bone[bone]
        anchor = _anchor(bone, members, self.fragments, self.contact)
        initial = translation_matrix(self.fragments[anchor].centroid - self.template.shapes[bone].centroid)
        if len(members) > 1:
            pose = fit_bone_pose(self._bone_image(bone), self.fragments[anchor].points, self.fragments[anchor].weight,
                                 initial, s.pose_optimiser, scale=False)
            others = [i for i in members if i != anchor]
            subset = [anchor] + others
            poses, _ = register_in_order_of_size(posed(self._bone_image(bone), pose),
                                                 [self.fragments[i] for i in subset], self.poses[subset],
                                                 s.optimiser, moving=range(1, len(subset)))
            self.poses[subset] = poses
            self.reduced += others
            initial = pose
        points, weight = _moved_points(self.fragments, self.poses, members)
        pose = initial
        for _ in range(max(1, s.rounds)):
            pose = fit_bone_pose(self._bone_image(bone), points, weight, pose, s.pose_optimiser)
            if s.adapt_shape:
                self._fit_shape(bone, pose)
        self.template_poses[bone] = pose

    def _fit_shape(self, bone: int, pose: np.ndarray) -> None:
        """Stage 2 for one bone: v, |v_i| <= 3 sqrt(lambda_i), fitted to its fragments as planned."""
        members = [(self.fragments[i].label, self.poses[i]) for i in self.by_bone[bone]]
        points, values = reduced_bone_samples(self.labels, self.array, members, self.settings.grid_mm)
        self.shapes[bone] = tm.fit_shape(self.template, bone, points, values, pose, v0=self.shapes.get(bone))

    def _infer_dislocated(self) -> None:
        """Stage 3 (Eq. 7): the dislocated bones' poses from those of the bones that stay (without
        ``adapt_pose``: the mean configuration placed on them); then, with ``joints``, refined together
        where they meet the bones that stay and each other (:func:`refine_at_joints`).

        Its input, the bones that stay, converges in the initialisation (their fragments do not move),
        so Table 1's stage 3 would return the same poses every round: it runs once."""
        s = self.settings
        observed = {b: self.template_poses[b] for b in self.staying}
        estimate = tm.infer_poses(self.template, observed).matrices if s.adapt_pose else \
            tm.mean_configuration(self.template, observed)
        if s.joints and self._fixed_distance is None:
            members = [(self.fragments[i].label, self.poses[i]) for b in self.staying for i in self.by_bone[b]]
            self._fixed_distance = union_distance(self.labels, self.array, members, s.grid_mm)
        poses = {bone: estimate[bone] for bone in self.dislocated}
        if s.joints:
            partners = [b for b in self.dislocated if b != SACRUM]  # two innominates meet at the symphysis
            partners = partners if len(partners) > 1 else []
            joints = {b: joint_points(self.template, b, list(self.staying) + [o for o in partners if o != b])
                      for b in self.dislocated}
            distances = {b: template_distance(self.template, b, self.shapes.get(b)) for b in partners}
            poses = refine_at_joints(poses, joints, self._fixed_distance, distances, s.joint_prior_mm,
                                     s.joint_prior_deg, s.joint_noise_mm, s.pose_optimiser)
        self.template_poses.update(poses)

    def _target(self, grid: sitk.Image) -> SoftImage:
        bones = [b for b in self.template.bones if b in self.by_bone]
        return render(SoftSum([posed(self._bone_image(b), self.template_poses[b]) for b in bones]), grid)

    def run(self) -> PlanResult:
        started, cpu = time.perf_counter(), time.process_time()
        s = self.settings
        history = []
        if self.dislocated is None:
            self._set_dislocated(self.detect())
        if not self.dislocated and all(len(self.by_bone[b]) == 1 for b in self.staying):
            self.warnings.append("nothing to reduce: no bone is dislocated or fractured; identity plan for "
                                 "every fragment")
        else:
            for bone in self.staying:
                if bone not in self.template_poses:  # detect() may have placed the sacrum
                    self._fit_staying(bone)
            moving = [i for b in self.dislocated for i in self.by_bone[b]] + self.reduced
            self._infer_dislocated()
            everything = np.concatenate([f.points for f in self.fragments])
            grid = grid_around(everything, s.grid_mm, 40.0)
            target = self._target(grid)
            dislocated = [i for b in self.dislocated for i in self.by_bone[b]]
            if dislocated:
                self.poses, _ = register_in_order_of_size(target, self.fragments, self.poses, s.optimiser,
                                                          moving=dislocated)
            history.append(full_cost(target, self.fragments, self.poses, s.optimiser.overlap_weight))
            fine = replace(s.optimiser, sigma_mm=s.optimiser.sigma_mm / 4, sigma_deg=s.optimiser.sigma_deg / 4)
            for _ in range(s.max_rounds):
                saved = (self.poses.copy(), dict(self.shapes))
                if s.adapt_shape:  # stage 2
                    for bone in self.dislocated:
                        self._fit_shape(bone, self.template_poses[bone])
                target = self._target(grid)
                self.poses, _ = register_fragments(target, self.fragments, self.poses, fine, moving)  # stage 1
                history.append(full_cost(target, self.fragments, self.poses, s.optimiser.overlap_weight))
                if history[-1] > history[-2]:  # worse: keep the previous round
                    self.poses, self.shapes = saved
                    history.pop()
                    target = self._target(grid)
                    break
                if history[-2] - history[-1] < s.tolerance * abs(history[-2]):
                    break
            self._check_overlap(target, moving)
        matrices = {f.label: self.poses[i] for i, f in enumerate(self.fragments)}
        matrices.update({f.label: np.eye(4) for f in self.skipped})
        every = self.fragments + self.skipped
        return PlanResult("adaptive", matrices, {f.label: f.bone for f in every},
                          {f.label: f.centroid for f in every}, tuple(self.dislocated),
                          dict(self.template_poses), dict(self.shapes), history, self.warnings,
                          time.perf_counter() - started, time.process_time() - cpu)

    def _check_overlap(self, target: SoftImage, moving: list[int]) -> None:
        """Warn about moved fragments that ended mostly outside the template (a stray label, a bone
        the template's region does not reach)."""
        for i in moving:
            inside = float(np.mean(target.sample(apply_transform(self.poses[i], self.fragments[i].points))[0]))
            if inside < 0.3:
                self.warnings.append(f"fragment {self.fragments[i].label}: only {inside:.0%} inside the template "
                                     f"after planning; check its label")


def plan(labels: sitk.Image, template=None, method: str = "adaptive", dislocated=None,
         settings: PlanSettings = PlanSettings()) -> PlanResult:
    """Reduction plan of a PENGWIN fragment label map: ``method`` "adaptive" (template: a Template or
    its folder) or "mirror" (Eq. 10; no template). ``dislocated``: bones (names or labels), or None to
    detect them."""
    started, cpu = time.perf_counter(), time.process_time()
    if method == "adaptive":
        if template is None:
            raise InputError("the adaptive method needs a template (build one with 'fracture-reduction atlas build')")
        template = template if isinstance(template, tm.Template) else tm.load_template(template)
        return AdaptivePlanner(labels, template, dislocated, settings).run()
    if method != "mirror":
        raise InputError(f"method {method!r}: expected 'adaptive' or 'mirror'")
    check_label_map(labels)
    fragments = fragments_of(labels, settings.sample_mm, settings.width_mm)
    matrices = plan_mirror(labels, settings.optimiser, settings.sample_mm, fragments)
    fractured = tuple(sorted({f.bone for f in fragments if not np.allclose(matrices[f.label], np.eye(4))}))
    return PlanResult("mirror", matrices, {f.label: f.bone for f in fragments},
                      {f.label: f.centroid for f in fragments}, fractured, seconds=time.perf_counter() - started,
                      cpu_seconds=time.process_time() - cpu)


# --- the plan folder ---------------------------------------------------------------------------------

PLAN_FORMAT = "fracture-reduction plan"
PLAN_VERSION = 1


def planned_labels(labels: sitk.Image, array: np.ndarray, matrices: dict) -> sitk.Image:
    """The label map with every fragment moved by its plan (on the input grid; a voxel claimed by two
    fragments goes to the one deeper inside, by trilinear weight)."""
    best = np.zeros(array.shape, np.float32)
    out = np.zeros(array.shape, np.uint8)
    for label, matrix in matrices.items():
        mask = sitk.Cast(cropped_mask(labels, array == label, margin_mm=2.0), sitk.sitkFloat32)
        weight = sitk.GetArrayFromImage(resample_image(mask, matrix, reference=labels))
        claim = (weight >= 0.5) & (weight > best)
        out[claim], best[claim] = label, weight[claim]
    image = sitk.GetImageFromArray(out)
    image.CopyInformation(labels)
    return image


def plan_record(result: PlanResult, labels_path=None, template_path=None) -> dict:
    """plan.json's content: method, seconds, dislocated bones, warnings and per fragment its label,
    bone, matrix (4x4 LPS, preoperative -> planned) and the reduction in anatomical terms."""
    fragments = []
    for label in sorted(result.matrices):
        matrix = np.asarray(result.matrices[label], dtype=float)
        terms = anatomical_terms(matrix, result.centroids[label])
        fragments.append({"label": int(label), "bone": BONE_NAMES[result.bones[label]],
                          "matrix": np.round(matrix, 9).tolist(),
                          "centroid_mm": np.round(result.centroids[label], 3).tolist(),
                          "translation_mm": terms["translation_mm"], "rotation_deg": terms["rotation_deg"],
                          "transform": f"fragment_{int(label):02d}.tfm"})
    return {"format": PLAN_FORMAT, "version": PLAN_VERSION, "method": result.method,
            "seconds": round(float(result.seconds), 3), "cpu_seconds": round(float(result.cpu_seconds), 3),
            "labels": str(labels_path) if labels_path else None,
            "template": str(template_path) if template_path else None,
            "dislocated": [BONE_NAMES[b] for b in result.dislocated], "cost_ml": [round(c, 4) for c in result.cost],
            "warnings": list(result.warnings), "axes": list(ANATOMICAL_AXES), "fragments": fragments}


def plan_files(labels_path, template_path, out_dir, method: str = "adaptive", overwrite: bool = False,
               dislocated=None, settings: PlanSettings = PlanSettings()) -> Path:
    """Plan a fragment label map file and write PLAN_DIR atomically: ``plan.json`` (:func:`plan_record`),
    ``fragment_LL.tfm`` per fragment (io.write_transform) and ``planned_labels.nii.gz``. Returns PLAN_DIR.

    ``template_path`` may be None for the mirror method. InputError for bad input, before any output."""
    started = time.perf_counter()
    out_dir = io.check_output(out_dir, overwrite)
    labels = io.read_image(labels_path)
    array = check_label_map(labels, str(labels_path))
    # plan() checks the method and loads (or asks for) the template
    result = plan(labels, template_path if method == "adaptive" else None, method, dislocated, settings)
    for warning in result.warnings:
        log.warning("%s: %s", labels_path, warning)
    result.seconds = time.perf_counter() - started
    with io.atomic_directory(out_dir, overwrite) as folder:
        record = plan_record(result, labels_path, template_path if method == "adaptive" else None)
        for entry in record["fragments"]:
            io.write_transform(folder / entry["transform"], result.matrices[entry["label"]])
        io.write_image(folder / "planned_labels.nii.gz", planned_labels(labels, array, result.matrices))
        io.write_json(folder / "plan.json", record)
    return Path(out_dir)
