"""Multi-body 3D-2D registration of fragments to fluoroscopy, and guidance relative to the plan.

Source study section 3.3, Eqs. (9a-b):
1. geometry: each view's C-arm pose is solved with the reference (undislocated) bodies, which stay
   where the preoperative CT has them: a 6-DoF rigid search, then a 9-DoF refinement (source position,
   detector position, detector rotation) of :meth:`CArmGeometry.perturbed`;
2. bodies: every dislocated body's 6-DoF pose T_3D2D(n) (preoperative -> intraoperative) is solved
   jointly over all views with that geometry.
Both steps are CMA-ES (pycma) searches over a resolution pyramid, maximising gradient orientation (GO)
between the fluoroscopy image and a DRR. A whole population's DRRs are made in one vectorised call by
splatting the bodies' voxel samples onto the detector (:func:`splat_drrs`).

Gradient orientation (after De Silva et al. 2016): with image gradients g_F of the fluoroscopy image
and g_M of the DRR (both Gaussian-smoothed by ``smoothing_px``), a pixel counts when
|g_F| > t_F and |g_M| > t_M, and contributes cos^2 of the angle between g_F and g_M (parallel and
anti-parallel alike). GO = sum of contributions / number of pixels with |g_F| > t_F, in [0, 1].
Thresholds: t_F is the ``fixed_percentile`` (default 75th) percentile of |g_F| over the detector, so the
strongest quarter of the fluoroscopy edges is matched; t_M is ``moving_fraction`` (5%) of the largest
|g_M| of the unmoved DRR, which drops the flat inside of the bone and the splatting ripple.

Matrices compose right to left (README): the guidance for fragment n with reference bone o is
``G(n) = T_3D2D(o) @ T(n) @ inverse(T_3D2D(n))``, the motion still to apply to the fragment at its
intraoperative position, i.e. the study's product T_3D2D(n)^-1 T(n) T_3D2D(o) read in the order the
transforms act.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.optimise import cma_minimise
from fracture_reduction.logic.geometry import (anatomical_terms, apply_transform, compose, invert, rigid_matrix,
                                                transform_error, voxel_centers)
from fracture_reduction.logic.projection import CArmGeometry, bin_pixels, hu_to_attenuation
from fracture_reduction.logic.timing import StageTimer

log = logging.getLogger(__name__)
BONE_ATTENUATION = 0.04  # per mm, for binary (segmentation-only) DRRs: ~ cortical/trabecular mix


@dataclass(frozen=True)
class Level:
    """One pyramid level: detector binning, sample spacing in the bodies, CMA-ES settings."""
    downsample: int
    sample_mm: float
    population: int
    sigma_mm: float
    sigma_deg: float
    max_generations: int


@dataclass(frozen=True)
class RegistrationSettings:
    levels: tuple = (Level(8, 3.0, 60, 4.0, 4.0, 80), Level(4, 1.5, 24, 1.0, 1.0, 40))
    smoothing_px: float = 1.0
    fixed_percentile: float = 75.0
    moving_fraction: float = 0.05
    geometry_sigma_mm: float = 10.0
    geometry_sigma_deg: float = 3.0
    refine_geometry: bool = True
    seed: int = 0


@dataclass
class Body:
    """A rigid body: voxel samples (N, 3) LPS with attenuation-volume weights (N,), and its centroid."""
    label: int
    points: np.ndarray
    weights: np.ndarray
    centroid: np.ndarray


def sample_body(labels: sitk.Image, values, spacing_mm: float, ct: sitk.Image | None = None,
                label: int | None = None) -> Body:
    """Voxel samples of the union of label ``values``: blocks of about ``spacing_mm`` averaged into one
    weighted point (attenuation x volume; from ``ct`` inside the body, or a constant bone value)."""
    array = np.isin(sitk.GetArrayFromImage(labels), list(values))
    if not array.any():
        raise InputError(f"label(s) {sorted(values)}: no voxels in the label map")
    mu = hu_to_attenuation(sitk.GetArrayFromImage(ct)) if ct is not None else BONE_ATTENUATION
    density = sitk.GetImageFromArray((array * mu).astype(np.float32))
    density.CopyInformation(labels)
    factors = [max(1, int(round(spacing_mm / s))) for s in labels.GetSpacing()]
    shrunk = sitk.BinShrink(density, factors)  # block means
    values_array = sitk.GetArrayFromImage(shrunk)
    keep = values_array > 0
    points = voxel_centers(shrunk, keep)
    weights = values_array[keep] * np.prod(shrunk.GetSpacing())
    centroid = np.average(points, axis=0, weights=weights)
    return Body(label if label is not None else min(values), points.astype(np.float32),
                weights.astype(np.float32), centroid)


def splat_drrs(bodies: list[Body], poses: np.ndarray, projection: np.ndarray, shape,
               pixel_size: float) -> np.ndarray:
    """DRRs (K, rows, cols) of ``bodies`` at ``poses`` (K, B, 4, 4), projected by ``projection``
    ((3, 4) or one per candidate (K, 3, 4)) onto ``shape`` pixels of ``pixel_size`` mm, by bilinear
    splatting of the weighted samples.

    A sample of attenuation-volume w at homogeneous depth w_h (1 on the detector) adds
    w / (w_h * pixel_size)^2: its attenuation spread over the pixel's back-projected area, so the
    DRR approximates line integrals."""
    rows, cols = shape
    count = poses.shape[0]
    projection = np.broadcast_to(projection, (count, 3, 4))
    image = np.zeros(count * rows * cols, np.float64)
    for index, body in enumerate(bodies):
        # (K, 3, 4) @ pose (K, 4, 4) -> per-candidate projection of the body's points
        combined = np.einsum("kij,kjl->kil", projection, poses[:, index])
        h = np.einsum("nj,kij->kni", body.points, combined[:, :, :3]) + combined[:, None, :, 3]
        depth = h[..., 2]
        c, r = h[..., 0] / depth, h[..., 1] / depth
        weight = body.weights[None, :] / (depth * pixel_size) ** 2
        c0, r0 = np.floor(c), np.floor(r)
        fc, fr = c - c0, r - r0
        c0, r0 = c0.astype(np.int64), r0.astype(np.int64)
        offset = (np.arange(count, dtype=np.int64) * rows * cols)[:, None]
        for dc, dr, share in ((0, 0, (1 - fc) * (1 - fr)), (1, 0, fc * (1 - fr)),
                              (0, 1, (1 - fc) * fr), (1, 1, fc * fr)):
            cc, rr = c0 + dc, r0 + dr
            inside = (cc >= 0) & (cc < cols) & (rr >= 0) & (rr < rows)
            image += np.bincount((offset + rr * cols + cc)[inside], (weight * share)[inside],
                                 minlength=count * rows * cols)
    return image.reshape(count, rows, cols)


def _gradients(images: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-derivative gradients (gx along columns, gy along rows) of (..., rows, cols) images."""
    axes = images.ndim
    smooth = [0.0] * (axes - 2) + [sigma, sigma]
    gx = ndimage.gaussian_filter(images, smooth, order=[0] * (axes - 1) + [1])
    gy = ndimage.gaussian_filter(images, smooth, order=[0] * (axes - 2) + [1, 0])
    return gx, gy


@dataclass
class FixedView:
    """One fluoroscopy view at one pyramid level, prepared for GO: gradients and their mask."""
    geometry: CArmGeometry
    gx: np.ndarray
    gy: np.ndarray
    mask: np.ndarray
    background: np.ndarray | None = None  # DRR of the bodies held fixed at this step
    moving_threshold: float = 0.0


def prepare_view(image: np.ndarray, geometry: CArmGeometry, level: Level, settings: RegistrationSettings) -> FixedView:
    binned = bin_pixels(image, level.downsample)
    coarse = geometry.downsampled(level.downsample)
    gx, gy = _gradients(binned.astype(np.float64), settings.smoothing_px)
    magnitude = np.hypot(gx, gy)
    mask = magnitude > np.percentile(magnitude, settings.fixed_percentile)
    return FixedView(coarse, gx / np.maximum(magnitude, 1e-12), gy / np.maximum(magnitude, 1e-12), mask)


def gradient_orientation(view: FixedView, drrs: np.ndarray, smoothing_px: float) -> np.ndarray:
    """GO similarity (K,) of DRRs (K, rows, cols) against a prepared fixed view (module doc)."""
    gx, gy = _gradients(drrs, smoothing_px)
    magnitude2 = gx ** 2 + gy ** 2
    dot = gx * view.gx + gy * view.gy
    counted = view.mask & (magnitude2 > view.moving_threshold ** 2)
    cos2 = np.where(counted, dot ** 2 / np.maximum(magnitude2, 1e-30), 0.0)
    return cos2.sum(axis=(1, 2)) / max(int(view.mask.sum()), 1)


def _score(views: list[FixedView], bodies: list[Body], poses: np.ndarray, projections, smoothing: float) -> np.ndarray:
    score = np.zeros(poses.shape[0])
    for view, projection in zip(views, projections):
        drrs = splat_drrs(bodies, poses, projection, view.geometry.shape, view.geometry.pixel_size)
        if view.background is not None:
            drrs += view.background[None]
        score += gradient_orientation(view, drrs, smoothing)
    return score / len(views)


def _rigid_stds(count: int, sigma_mm: float, sigma_deg: float) -> list[float]:
    return ([sigma_mm] * 3 + [np.radians(sigma_deg)] * 3) * count


def solve_rigid(views_fixed: list[FixedView], bodies: list[Body], initial: np.ndarray, level: Level,
                settings: RegistrationSettings, sigma_mm: float, sigma_deg: float, seed: int):
    """Jointly optimise the rigid poses of ``bodies`` (starting at ``initial`` (B, 4, 4)) for GO over
    ``views_fixed``. Returns poses (B, 4, 4), final GO, starting GO."""
    count = len(bodies)
    centers = [apply_transform(initial[b], bodies[b].centroid)[0] for b in range(count)]

    def poses_of(x):
        x = x.reshape(len(x), count, 6)
        return np.stack([np.einsum("kij,jl->kil", rigid_matrix(x[:, b], centers[b]), initial[b])
                         for b in range(count)], axis=1)

    projections = [v.geometry.projection_matrix for v in views_fixed]
    objective = lambda x: -_score(views_fixed, bodies, poses_of(x), projections, settings.smoothing_px)
    best, value, start = cma_minimise(objective, 6 * count, _rigid_stds(count, sigma_mm, sigma_deg), level.population,
                              level.max_generations, seed)
    return poses_of(best[None])[0], -value, -start


def solve_geometry_9dof(view: FixedView, bodies: list[Body], level: Level, settings: RegistrationSettings,
                        seed: int) -> tuple[CArmGeometry, float, float]:
    """Refine one view's geometry over the 9 DoF of :meth:`CArmGeometry.perturbed` with the reference
    bodies fixed at their CT poses; source and detector offsets are searched at ``level.sigma_mm``."""
    identity = np.tile(np.eye(4), (1, len(bodies), 1, 1))
    stds = [level.sigma_mm * 2] * 6 + [np.radians(level.sigma_deg)] * 3

    def objective(x):
        score = np.empty(len(x))
        projections = np.stack([view.geometry.perturbed(p).projection_matrix for p in x])
        drrs = splat_drrs(bodies, np.repeat(identity, len(x), axis=0), projections, view.geometry.shape,
                          view.geometry.pixel_size)
        score[:] = gradient_orientation(view, drrs, settings.smoothing_px)
        return -score

    best, value, start = cma_minimise(objective, 9, stds, level.population, level.max_generations, seed)
    return view.geometry.perturbed(best), -value, -start


@dataclass
class RegistrationResult:
    geometries: list  # solved CArmGeometry per view (full resolution)
    poses: dict  # label -> 4x4 preoperative -> intraoperative
    reliable: dict  # label -> bool
    scores: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def register(labels: sitk.Image, views: list[tuple[np.ndarray, CArmGeometry]], reference_labels,
             ct: sitk.Image | None = None, settings: RegistrationSettings = RegistrationSettings()) -> RegistrationResult:
    """Register every fragment of ``labels`` to one or two fluoroscopy views (Eqs. 9a-b).

    ``views``: (image array (rows, cols), nominal geometry) pairs. ``reference_labels``: the fragments
    that did not move since the CT (the undislocated bone(s)); they fix the geometry and get identity."""
    if not 1 <= len(views) <= 4:
        raise InputError(f"expected one or two fluoroscopy views, got {len(views)}")
    for number, (image, geometry) in enumerate(views, start=1):
        if np.asarray(image).ndim != 2:
            raise InputError(f"view {number}: fluoroscopy image must be 2D, got shape {np.shape(image)}")
        if np.asarray(image).shape != geometry.shape:
            raise InputError(f"view {number}: image shape {np.shape(image)} differs from its geometry {geometry.shape}")
    present = sorted(int(v) for v in np.unique(sitk.GetArrayFromImage(labels)) if v)
    reference = [v for v in present if v in set(reference_labels)]
    if not reference:
        raise InputError(f"no reference fragment among {present} (reference labels {sorted(reference_labels)})")
    moving = [v for v in present if v not in reference]
    timer = StageTimer()
    result = RegistrationResult([g for _, g in views], {v: np.eye(4) for v in present}, {v: True for v in present})
    geometries = [g for _, g in views]
    for number, level in enumerate(settings.levels):
        with timer.stage(f"geometry, {level.downsample}x"):
            ref_body = [sample_body(labels, reference, level.sample_mm, ct)]
            for k, (image, _) in enumerate(views):
                fixed = prepare_view(image, geometries[k], level, settings)
                fixed.moving_threshold = _moving_threshold(fixed, ref_body, settings)
                sigma = (settings.geometry_sigma_mm, settings.geometry_sigma_deg) if number == 0 else \
                    (level.sigma_mm, level.sigma_deg)
                pose, after, before = solve_rigid([fixed], ref_body, np.eye(4)[None], level, settings,
                                                  *sigma, settings.seed + 10 * k + number)
                # the bodies did not move: the C-arm did, by the inverse
                geometries[k] = _full_resolution(fixed.geometry.moved(invert(pose[0])), level.downsample)
                result.scores[f"geometry_{k}_{level.downsample}x"] = (before, after)
        if settings.refine_geometry and number == len(settings.levels) - 1:
            with timer.stage("geometry, 9-DoF refinement"):
                for k, (image, _) in enumerate(views):
                    fixed = prepare_view(image, geometries[k], level, settings)
                    fixed.moving_threshold = _moving_threshold(fixed, ref_body, settings)
                    refined, after, before = solve_geometry_9dof(fixed, ref_body, replace(level, sigma_mm=0.5,
                                                                 sigma_deg=0.3), settings, settings.seed + 100 + k)
                    if after > before:
                        geometries[k] = _full_resolution(refined, level.downsample)
    result.geometries = geometries
    if moving:
        initial = np.stack([result.poses[v] for v in moving])
        for number, level in enumerate(settings.levels):
            with timer.stage(f"bodies, {level.downsample}x"):
                bodies = [sample_body(labels, [v], level.sample_mm, ct, v) for v in moving]
                ref_body = [sample_body(labels, reference, level.sample_mm, ct)]
                fixed_views = []
                for k, (image, _) in enumerate(views):
                    fixed = prepare_view(image, geometries[k], level, settings)
                    fixed.background = splat_drrs(ref_body, np.eye(4)[None, None], fixed.geometry.projection_matrix,
                                                  fixed.geometry.shape, fixed.geometry.pixel_size)[0]
                    fixed.moving_threshold = _moving_threshold(fixed, ref_body + bodies, settings)
                    fixed_views.append(fixed)
                initial, after, before = solve_rigid(fixed_views, bodies, initial, level, settings,
                                                     level.sigma_mm, level.sigma_deg, settings.seed + 1000 + number)
                result.scores[f"bodies_{level.downsample}x"] = (before, after)
        for index, label in enumerate(moving):
            result.poses[label] = initial[index]
        gains = [after - before for key, (before, after) in result.scores.items() if key.startswith("bodies")]
        if gains[0] <= 1e-4 or min(gains) < -1e-4:
            result.warnings.append("registration of the moving fragments ended no better than it started")
            for label in moving:
                result.reliable[label] = False
    for label in present:
        if not _projects_inside(sample_body(labels, [label], 4.0, None, label), result.poses[label], geometries):
            result.warnings.append(f"fragment {label} projects outside every detector")
            result.reliable[label] = False
    result.seconds = dict(timer.seconds, total=timer.total)
    return result


def _moving_threshold(view: FixedView, bodies: list[Body], settings: RegistrationSettings) -> float:
    drr = splat_drrs(bodies, np.tile(np.eye(4), (1, len(bodies), 1, 1)), view.geometry.projection_matrix,
                     view.geometry.shape, view.geometry.pixel_size)
    if view.background is not None:
        drr = drr + view.background[None]
    gx, gy = _gradients(drr, settings.smoothing_px)
    return settings.moving_fraction * float(np.sqrt(gx ** 2 + gy ** 2).max())


def _full_resolution(coarse: CArmGeometry, factor: int) -> CArmGeometry:
    return replace(coarse, pixel_size=coarse.pixel_size / factor,
                   shape=(coarse.shape[0] * factor, coarse.shape[1] * factor))


def _projects_inside(body: Body, pose: np.ndarray, geometries: list[CArmGeometry]) -> bool:
    points = apply_transform(pose, body.points)
    for geometry in geometries:
        pixels = geometry.project(points)
        rows, cols = geometry.shape
        if np.mean((pixels[:, 0] >= 0) & (pixels[:, 0] < cols) & (pixels[:, 1] >= 0) & (pixels[:, 1] < rows)) > 0.2:
            return True
    return False


# --- guidance and errors ------------------------------------------------------------------------

def guidance(registration: np.ndarray, plan: np.ndarray, reference_registration: np.ndarray = np.eye(4)) -> np.ndarray:
    """G(n) = T_3D2D(o) @ T(n) @ inverse(T_3D2D(n)): the motion still to apply to fragment n at its
    intraoperative position to reach its planned pose (which moves with the reference bone o)."""
    return compose(reference_registration, plan, invert(registration))


def guidance_terms(registration: np.ndarray, plan: np.ndarray, centroid_preop, reference_registration=np.eye(4)) -> dict:
    """The guidance in anatomical terms about the fragment's intraoperative centroid."""
    current = apply_transform(registration, centroid_preop)[0]
    return anatomical_terms(guidance(registration, plan, reference_registration), current)


def registration_error(estimate: np.ndarray, truth: np.ndarray, centroid_preop, view_directions) -> dict:
    """Error of an estimated T_3D2D against the true one: residual estimate @ truth^-1 at the fragment's
    intraoperative centroid, with the in-plane / out-of-plane split for each view direction."""
    residual = compose(estimate, invert(truth))
    center = apply_transform(truth, centroid_preop)[0]
    error = transform_error(residual, center)
    error["views"] = [transform_error(residual, center, d) for d in view_directions]
    return error
