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
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.optimise import cma_minimise
from fracture_reduction.logic.geometry import (apply_transform, index_to_physical_matrix, invert, mirror_matrix,
                                                resample_image, rigid_matrix, voxel_centers)
from fracture_reduction.logic.simulation.anatomy import (BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM,
                                                         bone_of_fragment, signed_distance)

log = logging.getLogger(__name__)


@dataclass
class SoftImage:
    """A soft occupancy in [0, 1] on a grid, sampled at LPS points by trilinear interpolation."""
    array: np.ndarray  # (z, y, x) float32
    to_index: np.ndarray  # 4x4 LPS -> continuous (i, j, k)

    def sample(self, points: np.ndarray, matrices: np.ndarray | None = None) -> np.ndarray:
        """Occupancy at LPS ``points`` (N, 3), or at the points moved by each of ``matrices`` (K, 4, 4)
        -> (K, N); 0 outside the grid."""
        matrices = np.eye(4)[None] if matrices is None else matrices
        to_index = self.to_index @ matrices  # one affine per candidate: points straight to indices
        index = np.matmul(points[None], np.swapaxes(to_index[:, :3, :3], 1, 2)) + to_index[:, None, :3, 3]
        values = ndimage.map_coordinates(self.array, index.reshape(-1, 3)[:, ::-1].T, order=1,
                                         mode="constant", cval=0.0)
        return values.reshape(len(matrices), len(points))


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
        image = sitk.GetImageFromArray(mask.astype(np.uint8))
        image.CopyInformation(labels)
        fragments.append(Fragment(value, bone_of_fragment(value), points,
                                  np.count_nonzero(mask) * np.prod(labels.GetSpacing()) / 1e3 / len(points),
                                  voxel_centers(labels, mask).mean(0), soft_occupancy(image, width_mm, sample_mm)))
    return fragments


def plan_cost(target: SoftImage, fragments: list[Fragment], poses: np.ndarray, overlap_weight: float = 1.0) -> np.ndarray:
    """Eq. (8) up to a constant (module doc), in mL, for poses (K, N, 4, 4) of the N fragments."""
    cost = np.zeros(poses.shape[0])
    for i, fragment in enumerate(fragments):
        cost -= 2.0 * fragment.weight * target.sample(fragment.points, poses[:, i]).sum(axis=1)
        for j in range(i + 1, len(fragments)):
            # fragment j's occupancy at fragment i's moved samples, read in j's preoperative frame
            relative = np.matmul(invert(poses[:, j]), poses[:, i])
            overlap = fragments[j].occupancy.sample(fragment.points, relative).sum(axis=1)
            cost += (2.0 + overlap_weight) * fragment.weight * overlap
    return cost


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
    objective = lambda x: plan_cost(target, fragments, poses_of(x), settings.overlap_weight)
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


def register_in_order_of_size(target: SoftImage, fragments: list[Fragment], initial: np.ndarray,
                              settings: OptimiserSettings = OptimiserSettings()) -> tuple[np.ndarray, float]:
    """The study's initialisation, then stage 1: each fragment alone to the target left by the larger
    ones already placed (largest first), then all of them jointly with a quarter of the step size."""
    poses = initial.copy()
    order = sorted(range(len(fragments)), key=lambda i: -len(fragments[i].points))
    for count, index in enumerate(order, start=1):
        placed = order[:count]
        subset_poses, _ = register_fragments(target, [fragments[i] for i in placed], poses[placed], settings,
                                             moving=[count - 1])
        poses[placed] = subset_poses
    fine = replace(settings, sigma_mm=settings.sigma_mm / 4, sigma_deg=settings.sigma_deg / 4)
    return register_fragments(target, fragments, poses, fine)


def plan_mirror(labels: sitk.Image, settings: OptimiserSettings = OptimiserSettings(), sample_mm: float = 3.0) -> dict:
    """Mirror baseline: the fractured innominate's fragments registered to the mirrored contralateral
    innominate. Returns {label: 4x4 plan (preoperative -> planned)}; other fragments get identity."""
    fragments = fragments_of(labels, sample_mm)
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
