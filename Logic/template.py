"""Adaptive template of the healthy pelvis: B-spline statistical shape model (SSM) per bone and a
statistical pose model (SPM) of the three bones (source study section 3.2.1, Eqs. 3-8b).

Build (:func:`build_template`, command ``atlas build``) from an atlas folder, then use (:func:`load_template`):

- ``psi``: a bone's reference shape deformed by the B-spline control points ``c = c_mean + P v``
  (Eqs. 3-4), as signed distance (mm, negative inside) or a soft mask, on an image grid
  (:func:`psi_image`) or at fixed points (:func:`prepare_points` once, then :func:`psi_points` per
  call: a small matrix product and a trilinear lookup, with the Jacobian d psi / d v).
- poses: ``B = B_mean + Q v`` (Eq. 5), ``T(l) = expm([B]_l)`` (Eq. 6, :func:`spm_matrices`), and the
  posterior inference of unobserved bones from observed ones (Eqs. 7a-d, :func:`infer_poses`).
- the template image ``sum_l T(l)(psi_l(v_l))`` (Eq. 8b, :func:`template_image`, :func:`template_points`).

Frames. Each bone's shape lives in its *reference frame*: the physical space of the atlas member
chosen as reference (the first one not excluded). ``mean_pose`` (4x4) moves it to the *template
space*, the mean configuration of the atlas after removing each member's global rigid placement
(generalised Procrustes over the three bones). A pose ``T(l)`` moves bone l from its mean pose in
template space to a subject: the points ``y`` of the subject's bone are ``T(l) mean_pose(l) x`` of the
reference frame. Pose 7-vectors ``b = [t, r, log s]`` are taken about the bone's mean-configuration
centroid ``c_l``: ``T(l) = C_l sim3_exp(b_l) C_l^-1`` with ``C_l`` the translation by ``c_l``, so rotations
do not leak into translations. For the PCA and the posterior, rotation and log-scale are multiplied by
the bone's radius of gyration (mm): every component is then a displacement in mm, so eigenvalues and
sigma^2 compare like with like. ``Q`` is stored in raw units (B = B_mean + Q v holds as written); its
columns are orthonormal in the weighted metric and ``v_i`` has variance ``lambda_i`` (mm^2).

Modes kept: the SSM keeps the fewest modes explaining >= 95 % of each bone's control-point variance.
The SPM keeps all 21 (leave-one-out on the built-in atlas: truncating to 95 % or 99 % made the
inferred pose worse), with sigma^2 = the PPCA noise (mean of the discarded eigenvalues, Albrecht et al.
2013) but at least :data:`POSE_NOISE_MM`^2, the accuracy of a pose measured by registration.

Atlas folder (input). ``atlas.json`` plus label maps::

    {"format": "fracture-reduction atlas",
     "subjects": [{"name": "case01", "labels": "case01_labels.nii.gz"}, ...]}

each label map a 3D image (NIfTI, NRRD, MetaImage; any spacing, origin, direction; members need not
share a grid) with CTPelvic1K labels 1 sacrum, 2 right innominate, 3 left innominate (4, lumbar spine,
and anything else ignored). ``ct`` entries and ground-truth ``poses`` (the built-in generator writes
them) are optional. :mod:`fracture_reduction.logic.atlas_import` writes this format from
TotalSegmentator masks (hip_left, hip_right, sacrum).

Template folder (output), versioned by ``template.json``'s ``format`` / ``version``::

    template.json                     format, version, bones, file checksums, models' summary, provenance
    <bone>_reference.nii.gz           reference signed distance (mm, float32) in the bone's reference frame
    <bone>_shape.npz                  B-spline grid, c_mean, modes P, eigenvalues, mean_pose, member scores
    pose_model.npz                    B_mean, Q, eigenvalues, weights, sigma2, centroids, Procrustes points,
                                      member pose vectors

Pairwise registrations (reference bone -> member bone: similarity, then B-spline) are cached as one
``.npz`` per member, keyed by both label files' SHA-256 and the registration settings, so a
leave-one-out template (``exclude``) only redoes the statistics (unless it excludes the reference).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import sparse
from scipy.optimize import lsq_linear, minimize
from scipy.spatial.transform import Rotation

from fracture_reduction import __version__
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import (apply_transform, index_to_physical_matrix, invert, resample_image,
                                                rigid_matrix, sim3_exp, sim3_log, translation_matrix, voxel_centers)
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM
from fracture_reduction.logic.timing import StageTimer, progress

log = logging.getLogger(__name__)

FORMAT = "fracture-reduction template"
FORMAT_VERSION = 1
CACHE_VERSION = 1
BONES = (SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE)
MIN_MEMBERS = 5
VARIANCE_KEPT = 0.95
POSE_POINTS = 256  # per bone, for the Procrustes alignment of configurations
# Observed poses come from registrations: on the built-in atlas the build's similarity registrations
# differ from the generator's truth by ~1 mm and ~1 deg (~1 mm at a bone's radius of gyration).
POSE_NOISE_MM = 1.0


@dataclass(frozen=True)
class RegistrationSettings:
    """Pairwise registration and image preparation (mm, iterations). Part of the cache key.

    Defaults measured on the built-in atlas (reference -> member, Dice at the member's 1 mm grid):
    similarity alone 0.91-0.95, then this B-spline 0.96-0.97, the same as 3 levels x 300 iterations
    x 4096 samples at a quarter of the time."""
    margin_mm: float = 15.0          # crop around each bone
    band_mm: float = 12.0            # signed distances clipped to +-band: flat far away, smooth near the surface
    similarity_resolutions: int = 2
    similarity_iterations: int = 200
    bspline_grid_mm: float = 20.0    # final control-point spacing
    bspline_resolutions: int = 2     # grid spacing 40 mm, then 20 mm
    bspline_iterations: int = 150
    samples: int = 2048
    # elastix's default ("Original") step-size estimation costs ~1 s per level for a B-spline;
    # "DisplacementDistribution" (Qiao et al. 2016) a fraction of that, stable with steps <= 0.2 mm
    step_estimation: str = "DisplacementDistribution"
    bspline_max_step_mm: float = 0.2
    seed: int = 0


@dataclass(frozen=True)
class BSplineGrid:
    """Control-point lattice of a cubic B-spline (ITK / elastix convention): node (i, j, k) sits at
    ``origin + direction @ ([i, j, k] * spacing)``; coefficients are displacements (mm), all x first,
    then y, then z, node index i fastest."""
    size: tuple
    origin: tuple
    spacing: tuple
    direction: tuple = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

    @property
    def nodes(self) -> int:
        return int(np.prod(self.size))


@dataclass(frozen=True)
class ShapeModel:
    """One bone's SSM: reference signed distance (z, y, x array on an axis-aligned grid of the
    reference frame), B-spline grid, c = mean + modes @ v, and the pose of the reference in template space."""
    bone: int
    reference: np.ndarray
    reference_origin: np.ndarray
    reference_spacing: np.ndarray
    band_mm: float
    grid: BSplineGrid
    mean: np.ndarray            # (3 * nodes,)
    modes: np.ndarray           # (3 * nodes, m), orthonormal columns
    eigenvalues: np.ndarray     # (m,), mm^2
    variance_explained: float
    mean_pose: np.ndarray       # 4x4, reference frame -> template space
    centroid: np.ndarray        # bone centroid in template space (mm)
    total_variance: float = 0.0  # of the control-point vectors, all modes (mm^2)

    @property
    def name(self) -> str:
        return BONE_NAMES[self.bone]

    @property
    def bounds(self) -> np.ndarray:
        """|v_i| <= 3 sqrt(lambda_i)."""
        return 3.0 * np.sqrt(self.eigenvalues)


@dataclass(frozen=True)
class PoseModel:
    """SPM over the bones in ``bones`` order: B (7 per bone, [t, r, log s] about each bone's centroid)
    = mean + modes @ v, v_i ~ N(0, eigenvalues_i); ``weights`` convert B to mm for the statistics."""
    bones: tuple
    mean: np.ndarray            # (7L,)
    modes: np.ndarray           # (7L, m), raw units
    eigenvalues: np.ndarray     # (m,), mm^2 (weighted metric)
    weights: np.ndarray         # (7L,): 1 for t, radius of gyration (mm) for r and log s
    sigma2: float               # PPCA noise variance (mm^2): mean of the discarded eigenvalues
    centroids: np.ndarray       # (L, 3) template space
    points: np.ndarray          # (L, P, 3) template space, for Procrustes alignment
    member_vectors: np.ndarray  # (A, 7L) raw units

    def slice(self, bone: int) -> slice:
        k = self.bones.index(bone)
        return slice(7 * k, 7 * k + 7)


@dataclass(frozen=True)
class Template:
    shapes: dict                # bone -> ShapeModel
    pose: PoseModel
    provenance: dict = field(default_factory=dict)
    path: str = ""

    @property
    def bones(self) -> tuple:
        return self.pose.bones


# --- atlas input ------------------------------------------------------------------------------------

def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atlas_members(atlas_dir, exclude=()) -> list[dict]:
    """The atlas subjects kept for a template: ``[{index, name, labels, sha256, record}]``.

    ``exclude`` holds positions in atlas.json's subject list (subject_KKK of the built-in atlas is K).
    Raises InputError for an unknown position or fewer than :data:`MIN_MEMBERS` members left."""
    from fracture_reduction.logic.simulation.atlas import load_atlas
    atlas = load_atlas(atlas_dir)
    subjects = atlas["subjects"]
    exclude = sorted({int(k) for k in exclude})
    for k in exclude:
        if not 0 <= k < len(subjects):
            raise InputError(f"--exclude {k}: atlas {atlas_dir} has subjects 0-{len(subjects) - 1}")
    members = []
    for index, subject in enumerate(subjects):
        if index in exclude:
            continue
        if "labels" not in subject:
            raise InputError(f"{atlas_dir}/atlas.json: subject {index} has no 'labels' file")
        path = Path(subject["labels"])
        if not path.exists():
            raise InputError(f"{path}: label map of subject {index} is missing")
        members.append({"index": index, "name": subject.get("name", f"subject_{index:03d}"), "labels": str(path),
                        "record": subject})
    if len(members) < MIN_MEMBERS:
        raise InputError(f"{atlas_dir}: {len(members)} atlas members left after excluding {exclude}; "
                         f"a template needs at least {MIN_MEMBERS}")
    return members


def check_member_bones(labels: sitk.Image, name: str) -> None:
    """Raise InputError naming the member and bone if a bone label is absent."""
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(sitk.Cast(labels, sitk.sitkUInt8) if labels.GetPixelID() != sitk.sitkUInt8 else labels)
    missing = [f"{BONE_NAMES[b]} (label {b})" for b in BONES if not stats.HasLabel(b)]
    if missing:
        raise InputError(f"{name}: label map holds no {', '.join(missing)} "
                         f"(expected CTPelvic1K labels 1 sacrum, 2 right innominate, 3 left innominate)")


# --- bone images --------------------------------------------------------------------------------------

def axis_aligned_grid(lower, upper, spacing: float) -> sitk.Image:
    """An empty float image with identity direction covering the box [lower, upper] (mm)."""
    lower = np.asarray(lower, dtype=float)
    size = np.ceil((np.asarray(upper, dtype=float) - lower) / spacing).astype(int) + 1
    grid = sitk.Image([int(n) for n in size], sitk.sitkFloat32)
    grid.SetSpacing([float(spacing)] * 3)
    grid.SetOrigin(lower.tolist())
    return grid


def bone_box(labels: sitk.Image, bone: int) -> tuple[np.ndarray, np.ndarray]:
    """Physical (LPS) bounding box (lower, upper corners, mm) of a label's voxel centres."""
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(sitk.Cast(labels == bone, sitk.sitkUInt8))
    if not stats.HasLabel(1):
        raise InputError(f"label map holds no {BONE_NAMES.get(bone, 'label')} (label {bone})")
    box = np.array(stats.GetBoundingBox(1))
    lo, hi = box[:3], box[:3] + box[3:] - 1
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], float)
    points = apply_transform(index_to_physical_matrix(labels), corners)
    return points.min(0), points.max(0)


def bone_distance(labels: sitk.Image, bone: int, spacing: float, margin_mm: float, band_mm: float) -> sitk.Image:
    """Signed distance (mm, negative inside, clipped to +-band) of one bone on an axis-aligned grid of
    ``spacing`` around it (+ margin). The mask is smoothed before resampling (anti-aliasing a finer
    label map) and the distance is shifted by half a voxel so that its zero level lies between the
    inside and outside voxel centres: ``distance < 0`` reproduces the mask."""
    lower, upper = bone_box(labels, bone)
    grid = axis_aligned_grid(lower - margin_mm, upper + margin_mm, spacing)
    # crop the input to the grid's region before smoothing: a full 1 mm volume is ~20 M voxels
    corners = np.array([grid.TransformIndexToPhysicalPoint([int(i * (n - 1)) for i, n in zip(c, grid.GetSize())])
                        for c in np.ndindex(2, 2, 2)])
    index = np.array([labels.TransformPhysicalPointToContinuousIndex(c.tolist()) for c in corners])
    lo = np.clip(np.floor(index.min(0)) - 2, 0, np.array(labels.GetSize()) - 1).astype(int)
    hi = np.clip(np.ceil(index.max(0)) + 3, 1, labels.GetSize()).astype(int)
    crop = sitk.RegionOfInterest(labels, (hi - lo).tolist(), lo.tolist())
    mask = sitk.Cast(crop == bone, sitk.sitkFloat32)
    sigma = 0.5 * np.sqrt(max(spacing ** 2 - min(labels.GetSpacing()) ** 2, 0.0))
    if sigma > 0.05:
        mask = sitk.SmoothingRecursiveGaussian(mask, float(sigma))
    fraction = sitk.Resample(mask, grid, sitk.Transform(), sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    distance = sitk.SignedMaurerDistanceMap(fraction >= 0.5, insideIsPositive=False, squaredDistance=False,
                                            useImageSpacing=True)
    return sitk.Clamp(sitk.Cast(distance, sitk.sitkFloat32) - 0.5 * spacing, sitk.sitkFloat32, -band_mm, band_mm)


def mask_centroid_volume(distance: sitk.Image) -> tuple[np.ndarray, float]:
    """Centroid (mm) and volume (mm^3) of ``distance < 0``."""
    inside = sitk.GetArrayFromImage(distance) < 0
    points = voxel_centers(distance, inside)
    return points.mean(0), float(len(points) * np.prod(distance.GetSpacing()))


# --- pairwise registration (elastix) ------------------------------------------------------------------

def _itk_image(image: sitk.Image):
    import itk
    result = itk.image_from_array(np.ascontiguousarray(sitk.GetArrayFromImage(image), dtype=np.float32))
    result.SetSpacing(image.GetSpacing())
    result.SetOrigin(image.GetOrigin())
    result.SetDirection(itk.matrix_from_array(np.array(image.GetDirection()).reshape(3, 3)))
    return result


def _elastix(fixed: sitk.Image, moving: sitk.Image, parameters: dict, threads: int | None):
    import itk
    parameter_object = itk.ParameterObject.New()
    parameter_object.AddParameterMap({k: [str(v)] if not isinstance(v, (list, tuple)) else [str(x) for x in v]
                                      for k, v in parameters.items()})
    kwargs = {"number_of_threads": threads} if threads else {}
    _, result = itk.elastix_registration_method(_itk_image(fixed), _itk_image(moving),
                                                parameter_object=parameter_object, log_to_console=False, **kwargs)
    return result.GetParameterMap(0)


def _common_parameters(settings: RegistrationSettings, resolutions: int, iterations: int) -> dict:
    return {"Registration": "MultiResolutionRegistration", "Metric": "AdvancedMeanSquares",
            "Optimizer": "AdaptiveStochasticGradientDescent", "AutomaticParameterEstimation": "true",
            "ASGDParameterEstimationMethod": settings.step_estimation,
            "FixedImagePyramid": "FixedSmoothingImagePyramid", "MovingImagePyramid": "MovingSmoothingImagePyramid",
            "NumberOfResolutions": resolutions, "MaximumNumberOfIterations": iterations,
            "ImageSampler": "RandomCoordinate", "NumberOfSpatialSamples": settings.samples,
            "NewSamplesEveryIteration": "true", "RandomSeed": 12345 + settings.seed,
            "Interpolator": "LinearInterpolator", "ResampleInterpolator": "FinalLinearInterpolator",
            "Resampler": "DefaultResampler", "DefaultPixelValue": settings.band_mm,
            "WriteResultImage": "false", "HowToCombineTransforms": "Compose"}


def elastix_similarity(fixed: sitk.Image, moving: sitk.Image, settings: RegistrationSettings,
                       threads: int | None = None) -> np.ndarray:
    """Similarity (rotation, translation, isotropic scale) by elastix, mean squares metric.

    Returns the 4x4 matrix T with ``moving(T x) ~ fixed(x)`` (elastix's fixed -> moving mapping)."""
    parameters = _common_parameters(settings, settings.similarity_resolutions, settings.similarity_iterations)
    # the displacement-distribution step estimate overshoots with the scale parameter: keep the default
    # Started from centroids and volumes, only a few mm and degrees remain: small steps keep the
    # scale parameter from overshooting; the displacement-distribution step estimate overshoots here.
    parameters.update({"Transform": "SimilarityTransform", "AutomaticScalesEstimation": "true",
                       "AutomaticTransformInitialization": "false", "ASGDParameterEstimationMethod": "Original",
                       "MaximumStepLength": 0.5, "NumberOfSpatialSamples": max(settings.samples, 4096)})
    result = _elastix(fixed, moving, parameters, threads)
    p = np.array([float(x) for x in result["TransformParameters"]])
    center = np.array([float(x) for x in result["CenterOfRotationPoint"]])
    versor = p[:3]
    rotation = Rotation.from_quat([*versor, np.sqrt(max(0.0, 1.0 - versor @ versor))]).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = p[6] * rotation
    matrix[:3, 3] = center + p[3:6] - matrix[:3, :3] @ center
    return matrix


def elastix_bspline(fixed: sitk.Image, moving: sitk.Image, settings: RegistrationSettings,
                    threads: int | None = None) -> tuple[BSplineGrid, np.ndarray]:
    """Cubic B-spline free-form deformation (Eq. 3) by elastix, mean squares metric.

    Returns the control grid and coefficients c (mm) with ``moving(x + u_c(x)) ~ fixed(x)``."""
    levels = settings.bspline_resolutions
    parameters = _common_parameters(settings, levels, settings.bspline_iterations)
    parameters.update({"Transform": "BSplineTransform", "BSplineTransformSplineOrder": 3,
                       "MaximumStepLength": settings.bspline_max_step_mm,
                       "FinalGridSpacingInPhysicalUnits": settings.bspline_grid_mm,
                       "GridSpacingSchedule": [2 ** (levels - 1 - k) for k in range(levels)]})
    result = _elastix(fixed, moving, parameters, threads)
    if any(int(i) != 0 for i in result["GridIndex"]):
        raise RuntimeError(f"unexpected B-spline GridIndex {result['GridIndex']}")
    grid = BSplineGrid(size=tuple(int(x) for x in result["GridSize"]),
                       origin=tuple(float(x) for x in result["GridOrigin"]),
                       spacing=tuple(float(x) for x in result["GridSpacing"]),
                       direction=tuple(float(x) for x in result["GridDirection"]))
    return grid, np.array([float(x) for x in result["TransformParameters"]])


def register_bone(reference: sitk.Image, target: sitk.Image, settings: RegistrationSettings,
                  deformable: bool = True, threads: int | None = None) -> dict:
    """Register one reference bone (signed distance, reference frame) to a target bone (signed
    distance, any frame): similarity, then B-spline on the target resampled into the reference frame.

    Returns ``similarity`` (4x4 motion reference frame -> target, initialised by centroids and volumes),
    and if ``deformable`` ``grid`` and ``coefficients``: the target bone is where
    ``reference(x + u_c(x)) < 0`` with ``x = similarity^-1 y``."""
    ref_centroid, ref_volume = mask_centroid_volume(reference)
    target_centroid, target_volume = mask_centroid_volume(target)
    scale = np.cbrt(target_volume / ref_volume)
    initial = translation_matrix(target_centroid) @ np.diag([scale, scale, scale, 1.0]) @ \
        translation_matrix(-ref_centroid)
    # fixed image: the target seen from the reference frame through the current estimate
    aligned = resample_image(target, invert(initial), reference, sitk.sitkLinear, settings.band_mm)
    refinement = elastix_similarity(aligned, reference, settings, threads)
    similarity = initial @ invert(refinement)
    result = {"similarity": similarity}
    if deformable:
        aligned = resample_image(target, invert(similarity), reference, sitk.sitkLinear, settings.band_mm)
        result["grid"], result["coefficients"] = elastix_bspline(aligned, reference, settings, threads)
    return result


def _member_task(labels_path: str, name: str, references: dict, spacing: float, settings: RegistrationSettings,
                 cache_file: str | None, threads: int | None) -> dict:
    """Register every reference bone to one member (or read the cached result)."""
    if cache_file and os.path.exists(cache_file):
        try:
            with np.load(cache_file, allow_pickle=False) as data:
                return _unpack_pairwise(data)
        except (OSError, ValueError, KeyError):
            log.warning("%s: unreadable cache entry, registering again", cache_file)
    labels = io.read_image(labels_path)
    check_member_bones(labels, name)
    result = {}
    for bone, reference in references.items():
        target = bone_distance(labels, bone, spacing, settings.margin_mm, settings.band_mm)
        result[bone] = register_bone(reference, target, settings, threads=threads)
    if cache_file:
        _write_npz(cache_file, _pack_pairwise(result))
    return result


def _pack_pairwise(result: dict) -> dict:
    packed = {}
    for bone, entry in result.items():
        packed[f"{bone}_similarity"] = entry["similarity"]
        packed[f"{bone}_coefficients"] = entry["coefficients"]
        g = entry["grid"]
        packed[f"{bone}_grid"] = np.concatenate([g.size, g.origin, g.spacing, g.direction]).astype(float)
    return packed


def _unpack_pairwise(data) -> dict:
    result = {}
    for bone in BONES:
        g = data[f"{bone}_grid"]
        result[bone] = {"similarity": data[f"{bone}_similarity"], "coefficients": data[f"{bone}_coefficients"],
                        "grid": _grid_from_vector(g)}
    return result


def _grid_from_vector(g) -> BSplineGrid:
    g = np.asarray(g, dtype=float)
    return BSplineGrid(tuple(int(round(x)) for x in g[:3]), tuple(g[3:6]), tuple(g[6:9]), tuple(g[9:18]))


def _write_npz(path, arrays: dict) -> None:
    with io.atomic_path(path, overwrite=True) as temporary:
        with open(temporary, "wb") as handle:
            np.savez(handle, **arrays)


_WORKER: dict = {}


def _init_worker(references, spacing, settings):
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)  # the pool already uses every core
    _WORKER.update(references=references, spacing=spacing, settings=settings)


def _worker_task(job):
    labels_path, name, cache_file = job
    return _member_task(labels_path, name, _WORKER["references"], _WORKER["spacing"], _WORKER["settings"],
                        cache_file, threads=1)


# --- cubic B-spline evaluation ---------------------------------------------------------------------------

def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """(..., 4) cubic B-spline weights of nodes floor(g)-1 .. floor(g)+2 for fractional parts t."""
    t2, t3 = t * t, t * t * t
    return np.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], axis=-1) / 6.0


def bspline_matrix(grid: BSplineGrid, points) -> sparse.csr_matrix:
    """Sparse (N, nodes) matrix W of cubic B-spline weights: the displacement at the points is
    ``W @ C`` for coefficients C (nodes, 3). Points whose 4x4x4 support leaves the grid get zero rows
    (ITK returns no displacement there)."""
    points = np.asarray(points, dtype=float)
    if not np.all(np.isfinite(points)):  # NaN would turn into wrapped-around integer node indices
        raise ValueError("bspline_matrix: points are not all finite (a degenerate pose upstream?)")
    direction = np.asarray(grid.direction, dtype=float).reshape(3, 3)
    g = (points - np.asarray(grid.origin)) @ direction / np.asarray(grid.spacing)
    base = np.floor(g).astype(int) - 1
    size = np.asarray(grid.size)
    valid = np.all((base >= 0) & (base + 3 <= size - 1), axis=1)
    weights = _cubic_weights(g - np.floor(g))                               # (N, 3 axes, 4)
    offsets = np.arange(4)
    ix = base[:, 0, None] + offsets                                         # (N, 4)
    iy = base[:, 1, None] + offsets
    iz = base[:, 2, None] + offsets
    columns = (ix[:, None, None, :] + size[0] * (iy[:, None, :, None] + size[1] * iz[:, :, None, None]))
    values = (weights[:, 0, None, None, :] * weights[:, 1, None, :, None] * weights[:, 2, :, None, None])
    rows = np.flatnonzero(valid)
    return sparse.csr_matrix((values[valid].ravel(), (np.repeat(rows, 64), columns[valid].ravel())),
                             shape=(len(points), grid.nodes))


def coefficient_columns(coefficients: np.ndarray, nodes: int) -> np.ndarray:
    """Elastix parameter vector(s) (3 * nodes, ...) -> (nodes, 3, ...) per-node displacements."""
    coefficients = np.asarray(coefficients)
    return np.moveaxis(coefficients.reshape(3, nodes, *coefficients.shape[1:]), 0, 1)


def trilinear(array: np.ndarray, origin, spacing, points, fill: float, gradient: bool = False):
    """Trilinear interpolation of a (z, y, x) array on an axis-aligned grid at (N, 3) LPS points;
    ``fill`` outside. With ``gradient`` also the interpolant's exact gradient (N, 3) in 1/mm units."""
    g = (np.asarray(points, dtype=float) - origin) / spacing
    base = np.floor(g).astype(np.int64)
    shape = np.array(array.shape[::-1])
    inside = np.all((base >= 0) & (base <= shape - 2), axis=1)
    f = g[inside] - base[inside]
    b = base[inside]
    flat = array.ravel()
    stride = np.array([1, shape[0], shape[0] * shape[1]])
    start = b @ stride
    c = {}
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                c[dx, dy, dz] = flat[start + dx * stride[0] + dy * stride[1] + dz * stride[2]]
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    c00 = c[0, 0, 0] + fx * (c[1, 0, 0] - c[0, 0, 0])
    c10 = c[0, 1, 0] + fx * (c[1, 1, 0] - c[0, 1, 0])
    c01 = c[0, 0, 1] + fx * (c[1, 0, 1] - c[0, 0, 1])
    c11 = c[0, 1, 1] + fx * (c[1, 1, 1] - c[0, 1, 1])
    c0 = c00 + fy * (c10 - c00)
    c1 = c01 + fy * (c11 - c01)
    values = np.full(len(g), fill, dtype=float)
    values[inside] = c0 + fz * (c1 - c0)
    if not gradient:
        return values
    grad = np.zeros((len(g), 3))
    d00 = c[1, 0, 0] - c[0, 0, 0]
    d10 = c[1, 1, 0] - c[0, 1, 0]
    d01 = c[1, 0, 1] - c[0, 0, 1]
    d11 = c[1, 1, 1] - c[0, 1, 1]
    dx0 = d00 + fy * (d10 - d00)
    dx1 = d01 + fy * (d11 - d01)
    grad_inside = np.stack([dx0 + fz * (dx1 - dx0), (c10 - c00) + fz * ((c11 - c01) - (c10 - c00)), c1 - c0], axis=1)
    grad[inside] = grad_inside / spacing
    return values, grad


# --- statistics ---------------------------------------------------------------------------------------------

def pca(samples: np.ndarray, variance: float = VARIANCE_KEPT) -> dict:
    """PCA of (A, D) samples: ``mean``, orthonormal ``modes`` (D, m) and ``eigenvalues`` (m,) of the
    fewest modes explaining >= ``variance`` of the total, and ``all_eigenvalues``."""
    samples = np.asarray(samples, dtype=float)
    mean = samples.mean(0)
    _, singular, vt = np.linalg.svd(samples - mean, full_matrices=False)
    eigenvalues = singular ** 2 / max(len(samples) - 1, 1)
    total = eigenvalues.sum()
    if total <= 0:
        count = 0
    else:
        count = int(np.searchsorted(np.cumsum(eigenvalues) / total, variance - 1e-12) + 1)
        count = min(count, int(np.sum(eigenvalues > 1e-12 * total)))
    return {"mean": mean, "modes": vt[:count].T.copy(), "eigenvalues": eigenvalues[:count].copy(),
            "all_eigenvalues": eigenvalues, "explained": float(eigenvalues[:count].sum() / total) if total > 0 else 1.0}


def centred_log(matrices, centre) -> np.ndarray:
    """sim(3) 7-vector(s) of similarity matrix(es) expressed about ``centre``: log(C^-1 M C)."""
    c = translation_matrix(centre)
    return sim3_log(invert(c) @ np.asarray(matrices, dtype=float) @ c)


def centred_exp(vectors, centre) -> np.ndarray:
    """Inverse of :func:`centred_log`: C exp(b) C^-1."""
    c = translation_matrix(centre)
    return c @ sim3_exp(vectors) @ invert(c)


def lie_mean(matrices: np.ndarray, centre, iterations: int = 4) -> np.ndarray:
    """Karcher mean of similarity matrices (K, 4, 4) in sim(3), logs taken about ``centre`` (of the
    source space)."""
    matrices = np.asarray(matrices, dtype=float)
    mean = centred_exp(centred_log(matrices, centre).mean(0), centre)
    for _ in range(iterations):
        # residuals act in the target space: centre them at the mean's image of the centre
        image = apply_transform(mean, centre)[0]
        step = centred_log(matrices @ invert(mean), image).mean(0)
        mean = centred_exp(step, image) @ mean
        if np.abs(step).max() < 1e-10:
            break
    return mean


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid 4x4 matrix G minimising sum |G source_i - target_i|^2 (no scale, no reflection)."""
    cs, ct = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - cs).T @ (target - ct))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = ct - rotation @ cs
    return matrix


def align_configurations(similarities: np.ndarray, points: list, iterations: int = 10) -> tuple:
    """Generalised Procrustes over configurations of bones.

    ``similarities`` (A, L, 4, 4): each member's per-bone motion from the reference frame of bone l;
    ``points`` [L x (P, 3)]: sample points of each bone in its reference frame. Returns rigid ``G``
    (A, 4, 4), template space -> member, and ``mean_poses`` (L, 4, 4), reference frame -> template
    space, such that ``G_a mean_pose_l ~ S_al``; the template space is the average placement (mean of
    the G is the identity)."""
    similarities = np.asarray(similarities, dtype=float)
    count, bones = similarities.shape[:2]
    centres = [p.mean(0) for p in points]
    g = np.tile(np.eye(4), (count, 1, 1))
    means = None
    for _ in range(iterations):
        inverse = invert(g)
        means = np.array([lie_mean(inverse @ similarities[:, l], centres[l]) for l in range(bones)])
        source = np.concatenate([apply_transform(means[l], points[l]) for l in range(bones)])
        new = np.array([kabsch(source, np.concatenate([apply_transform(similarities[a, l], points[l])
                                                        for l in range(bones)])) for a in range(count)])
        change = np.abs(new - g).max()
        g = new
        if change < 1e-9:
            break
    # gauge: the template space is the members' average placement
    source = np.concatenate([apply_transform(means[l], points[l]) for l in range(bones)])
    average = lie_mean(g, source.mean(0))
    g = g @ invert(average)
    inverse = invert(g)
    means = np.array([lie_mean(inverse @ similarities[:, l], centres[l]) for l in range(bones)])
    return g, means


def relative_pose_vectors(similarities: np.ndarray, g: np.ndarray, mean_poses: np.ndarray,
                          centroids: np.ndarray) -> np.ndarray:
    """(A, 7L) pose vectors: member a's bone l relative to the mean configuration after removing its
    placement, ``log(C_l^-1 G_a^-1 S_al mean_pose_l^-1 C_l)``."""
    inverse = invert(g)
    return np.concatenate([centred_log(inverse @ similarities[:, l] @ invert(mean_poses[l]), centroids[l])
                           for l in range(similarities.shape[1])], axis=1)


def build_pose_model(similarities: np.ndarray, points: list, bones=BONES, variance: float = 1.0,
                     noise_mm: float = POSE_NOISE_MM) -> tuple[PoseModel, np.ndarray]:
    """SPM (Eq. 5) from per-member per-bone similarities (A, L, 4, 4), reference frame -> member,
    and per-bone sample points in the reference frames. Keeps the fewest modes explaining
    ``variance`` of the (weighted) pose variance; sigma^2 is the PPCA noise (mean of the discarded
    eigenvalues, Albrecht et al. 2013) but at least ``noise_mm``^2, the accuracy of an observed pose.
    Returns the :class:`PoseModel` and the mean poses (L, 4, 4), reference frame -> template space."""
    g, mean_poses = align_configurations(similarities, points)
    template_points = np.array([apply_transform(mean_poses[l], points[l]) for l in range(len(points))])
    centroids = template_points.mean(1)
    radii = np.sqrt(((template_points - centroids[:, None]) ** 2).sum(-1).mean(1))
    weights = np.concatenate([np.r_[1.0, 1.0, 1.0, r, r, r, r] for r in radii])
    vectors = relative_pose_vectors(similarities, g, mean_poses, centroids)
    stats = pca(vectors * weights, variance)
    discarded = stats["all_eigenvalues"][len(stats["eigenvalues"]):]
    dimension = vectors.shape[1]
    # Tipping & Bishop / Albrecht et al.: sigma^2 = mean of the discarded eigenvalues (of all D)
    sigma2 = float(discarded.sum() / max(dimension - len(stats["eigenvalues"]), 1))
    sigma2 = max(sigma2, noise_mm ** 2, 1e-9)
    model = PoseModel(bones=tuple(int(b) for b in bones), mean=stats["mean"] / weights,
                      modes=stats["modes"] / weights[:, None], eigenvalues=stats["eigenvalues"], weights=weights,
                      sigma2=sigma2, centroids=centroids, points=template_points, member_vectors=vectors)
    return model, mean_poses


# --- build ----------------------------------------------------------------------------------------------------

def _cache_key(reference_sha: str, member_sha: str, spacing: float, settings: RegistrationSettings) -> str:
    text = json.dumps({"cache": CACHE_VERSION, "reference": reference_sha, "member": member_sha,
                       "spacing": float(spacing), "settings": asdict(settings)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def default_cache_dir() -> Path:
    from fracture_reduction.logic.simulation.atlas import cache_dir
    return cache_dir() / "template-registrations"


def build_template(atlas_dir, out, exclude=(), spacing_mm: float = 2.0, cache_dir=None, overwrite: bool = False,
                   settings: RegistrationSettings = RegistrationSettings(), workers: int | None = None) -> Path:
    """Build the adaptive template from an atlas folder and write it to the folder ``out``.

    ``exclude``: atlas subject positions left out (leave-one-out). ``spacing_mm``: working voxel size of
    the registrations and of the stored reference images. ``cache_dir``: pairwise registrations
    (default: the user cache, see :func:`default_cache_dir`; ``False`` disables it). ``workers``:
    processes for the registrations (default: one per core, at most 4; ~1 GB each). ``settings``:
    registration parameters (tests use shorter ones). Returns ``out``.

    Raises InputError for an unknown ``exclude`` position, fewer than 5 members left, a member
    without one of the three bones, or an existing ``out`` without ``overwrite``."""
    timer = StageTimer()
    started = time.perf_counter()
    out = Path(out)
    io.check_output(out, overwrite)
    if spacing_mm <= 0:
        raise InputError(f"spacing {spacing_mm}: must be positive (mm)")
    with timer.stage("template: read atlas"):
        members = atlas_members(atlas_dir, exclude)
        for member in members:
            member["sha256"] = file_sha256(member["labels"])
        reference_member = members[0]
        reference_labels = io.read_image(reference_member["labels"])
        check_member_bones(reference_labels, reference_member["name"])
        references = {bone: bone_distance(reference_labels, bone, spacing_mm, settings.margin_mm, settings.band_mm)
                      for bone in BONES}
    cache = None if cache_dir is False else Path(cache_dir) if cache_dir else default_cache_dir()
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    jobs, cached = [], 0
    for member in members[1:]:
        cache_file = None
        if cache is not None:
            key = _cache_key(reference_member["sha256"], member["sha256"], spacing_mm, settings)
            cache_file = str(cache / f"{key}.npz")
            cached += os.path.exists(cache_file)
        jobs.append((member["labels"], member["name"], cache_file))
    if cached < len(jobs):
        with timer.stage("template: check members"):  # fail before the long part, not in a worker
            for member, job in zip(members[1:], jobs):
                if not (job[2] and os.path.exists(job[2])):
                    check_member_bones(io.read_image(member["labels"]), member["name"])
    log.info("template: %d members, reference %s, %d of %d registrations cached", len(members),
             reference_member["name"], cached, len(jobs))
    with timer.stage("template: register"):
        results = _run_jobs(jobs, references, spacing_mm, settings, workers, cached)
    with timer.stage("template: models"):
        shapes, similarities = {}, np.zeros((len(members), len(BONES), 4, 4))
        similarities[0] = np.eye(4)
        pose_points = []
        for k, bone in enumerate(BONES):
            grid = results[0][bone]["grid"]
            for member, result in zip(members[1:], results):
                if result[bone]["grid"] != grid:
                    raise RuntimeError(f"{member['name']}: B-spline grid of {BONE_NAMES[bone]} differs from the others")
            coefficients = np.stack([np.zeros(3 * grid.nodes)] + [r[bone]["coefficients"] for r in results])
            similarities[1:, k] = [r[bone]["similarity"] for r in results]
            shapes[bone] = (grid, pca(coefficients), coefficients)
            pose_points.append(_sample_points(references[bone], POSE_POINTS, seed=bone))
        pose, mean_poses = build_pose_model(similarities, pose_points)
    with timer.stage("template: write"):
        models, scores = {}, {}
        for k, bone in enumerate(BONES):
            grid, stats, coefficients = shapes[bone]
            reference = references[bone]
            centroid, _ = mask_centroid_volume(reference)
            models[bone] = ShapeModel(
                bone=bone, reference=sitk.GetArrayFromImage(reference),
                reference_origin=np.array(reference.GetOrigin()), reference_spacing=np.array(reference.GetSpacing()),
                band_mm=settings.band_mm, grid=grid, mean=stats["mean"], modes=stats["modes"],
                eigenvalues=stats["eigenvalues"], variance_explained=stats["explained"], mean_pose=mean_poses[k],
                centroid=apply_transform(mean_poses[k], centroid)[0],
                total_variance=float(stats["all_eigenvalues"].sum()))
            scores[bone] = (coefficients - stats["mean"]) @ stats["modes"]
        provenance = {
            "software_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "atlas": str(Path(atlas_dir).resolve()), "excluded": sorted(int(k) for k in exclude),
            "members": [{"index": m["index"], "name": m["name"], "labels": Path(m["labels"]).name,
                         "sha256": m["sha256"]} for m in members],
            "reference_member": reference_member["name"], "spacing_mm": spacing_mm,
            "registration": asdict(settings), "registrations_cached": cached,
            "registrations_computed": len(jobs) - cached}
        write_template(out, models, pose, provenance, scores, overwrite=overwrite,
                       seconds=dict(timer.seconds, total=time.perf_counter() - started))
    log.info("template written to %s (%.1f s)", out, time.perf_counter() - started)
    return out


def _run_jobs(jobs, references, spacing, settings, workers, cached) -> list:
    """Each job's registrations: cached ones read here, the others in ``workers`` processes."""
    results = [None] * len(jobs)
    todo = [i for i, job in enumerate(jobs) if not (job[2] and os.path.exists(job[2]))]
    for i in set(range(len(jobs))) - set(todo):
        results[i] = _member_task(*jobs[i][:2], references, spacing, settings, jobs[i][2], None)
    # each process holds elastix and ITK (~1 GB resident): at most 4 unless asked
    workers = max(1, min(workers or min(os.cpu_count() or 1, 4), len(todo)))
    if workers == 1:
        for i in progress(todo, "template: registered members"):
            results[i] = _member_task(*jobs[i][:2], references, spacing, settings, jobs[i][2], None)
        return results
    import multiprocessing
    # spawn, not fork: elastix and SimpleITK keep thread pools that a fork would copy mid-flight
    with multiprocessing.get_context("spawn").Pool(workers, _init_worker, (references, spacing, settings)) as pool:
        for done, (i, result) in enumerate(zip(todo, pool.imap(_worker_task, [jobs[i] for i in todo])), 1):
            results[i] = result
            log.info("template: registered members %d/%d", done, len(todo))
        pool.close()
        pool.join()
    return results


def _sample_points(distance: sitk.Image, count: int, seed: int) -> np.ndarray:
    """``count`` voxel centres inside the bone, deterministic."""
    points = voxel_centers(distance, sitk.GetArrayFromImage(distance) < 0)
    choice = np.random.default_rng(seed).choice(len(points), size=min(count, len(points)), replace=False)
    return points[np.sort(choice)]


# --- persistence ---------------------------------------------------------------------------------------------

def write_template(out, shapes: dict, pose: PoseModel, provenance: dict, member_scores: dict | None = None,
                   overwrite: bool = False, seconds: dict | None = None) -> Path:
    """Write a template folder (layout in the module docstring), atomically."""
    out = Path(out)
    with io.atomic_directory(out, overwrite) as folder:
        files, shape_summary = {}, {}
        for bone, model in shapes.items():
            name = BONE_NAMES[bone]
            image = sitk.GetImageFromArray(model.reference.astype(np.float32))
            image.SetOrigin(model.reference_origin.tolist())
            image.SetSpacing(model.reference_spacing.tolist())
            sitk.WriteImage(image, str(folder / f"{name}_reference.nii.gz"), True)
            g = model.grid
            arrays = {"grid": np.concatenate([g.size, g.origin, g.spacing, g.direction]).astype(float),
                      "mean": model.mean, "modes": model.modes, "eigenvalues": model.eigenvalues,
                      "mean_pose": model.mean_pose, "centroid": model.centroid,
                      "band_mm": np.array(model.band_mm), "variance_explained": np.array(model.variance_explained),
                      "total_variance": np.array(model.total_variance)}
            if member_scores is not None:
                arrays["member_scores"] = member_scores[bone]
            _write_npz(folder / f"{name}_shape.npz", arrays)
            shape_summary[name] = {"label": bone, "reference": f"{name}_reference.nii.gz", "model": f"{name}_shape.npz",
                                   "modes": int(model.modes.shape[1]), "variance_explained": model.variance_explained,
                                   "control_points": list(g.size), "control_spacing_mm": list(g.spacing),
                                   # RMS over the lattice of each control point's SD (3D): the study's ~3.3 mm
                                   "control_point_sd_mm": round(float(np.sqrt(model.total_variance / g.nodes)), 3),
                                   "sd_per_mode_mm": np.sqrt(model.eigenvalues).round(3).tolist()}
        _write_npz(folder / "pose_model.npz", {
            "bones": np.array(pose.bones), "mean": pose.mean, "modes": pose.modes, "eigenvalues": pose.eigenvalues,
            "weights": pose.weights, "sigma2": np.array(pose.sigma2), "centroids": pose.centroids,
            "points": pose.points, "member_vectors": pose.member_vectors})
        for path in sorted(folder.iterdir()):
            files[path.name] = file_sha256(path)
        io.write_json(folder / "template.json", {
            "format": FORMAT, "version": FORMAT_VERSION, "bones": {BONE_NAMES[b]: b for b in pose.bones},
            "files": files, "shape_models": shape_summary,
            "pose_model": {"file": "pose_model.npz", "modes": int(pose.modes.shape[1]), "sigma2": pose.sigma2,
                           "sd": pose_model_sd(pose)},
            "provenance": provenance, "seconds": seconds or {}})
    return out


def load_template(path) -> Template:
    """Read a template folder written by :func:`build_template`; no atlas needed.

    Raises InputError if it is missing, of another format or version, or any file is damaged."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: template folder does not exist")
    header = path / "template.json"
    if not header.exists():
        raise InputError(f"{path}: no template.json (not a template folder)")
    meta = io.read_json(header)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise InputError(f"{header}: not a {FORMAT} (format {found!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise InputError(f"{header}: template version {meta.get('version')!r}, this software reads version "
                         f"{FORMAT_VERSION}; rebuild it with 'fracture-reduction atlas build'")
    for name, digest in meta.get("files", {}).items():
        file = path / name
        if not file.exists():
            raise InputError(f"{file}: missing from the template")
        if file_sha256(file) != digest:
            raise InputError(f"{file}: damaged (checksum differs from template.json); rebuild the template")
    try:
        with np.load(path / "pose_model.npz", allow_pickle=False) as data:
            pose = PoseModel(bones=tuple(int(b) for b in data["bones"]), mean=data["mean"], modes=data["modes"],
                             eigenvalues=data["eigenvalues"], weights=data["weights"], sigma2=float(data["sigma2"]),
                             centroids=data["centroids"], points=data["points"], member_vectors=data["member_vectors"])
        shapes = {}
        for name, entry in meta["shape_models"].items():
            bone = int(entry["label"])
            image = sitk.ReadImage(str(path / entry["reference"]))
            with np.load(path / entry["model"], allow_pickle=False) as data:
                shapes[bone] = ShapeModel(
                    bone=bone, reference=sitk.GetArrayFromImage(image).astype(np.float32),
                    reference_origin=np.array(image.GetOrigin()), reference_spacing=np.array(image.GetSpacing()),
                    band_mm=float(data["band_mm"]), grid=_grid_from_vector(data["grid"]), mean=data["mean"],
                    modes=data["modes"], eigenvalues=data["eigenvalues"],
                    variance_explained=float(data["variance_explained"]), mean_pose=data["mean_pose"],
                    centroid=data["centroid"], total_variance=float(data["total_variance"]))
    except (OSError, KeyError, ValueError, RuntimeError) as error:
        raise InputError(f"{path}: damaged template ({type(error).__name__}: {error})") from None
    if set(shapes) != set(pose.bones):
        raise InputError(f"{path}: shape models {sorted(shapes)} do not match the pose model's bones {pose.bones}")
    return Template(shapes=shapes, pose=pose, provenance=meta.get("provenance", {}), path=str(path))


# --- shapes: psi (Eqs. 3-4) ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class ShapeSampler:
    """psi of one bone at fixed points, precomputed: reference-frame points ``x``, the mean
    displacement ``u0`` (N, 3) and the displacement per unit v, ``du`` (N, 3, m)."""
    bone: int
    x: np.ndarray
    u0: np.ndarray
    du: np.ndarray
    model: ShapeModel


def _model(template_or_model, bone: int | None) -> ShapeModel:
    return template_or_model.shapes[bone] if isinstance(template_or_model, Template) else template_or_model


def reference_points(model: ShapeModel, points, pose=None) -> np.ndarray:
    """Points (template space, or a subject's space if ``pose`` moves the bone there) -> reference frame."""
    motion = model.mean_pose if pose is None else np.asarray(pose, dtype=float) @ model.mean_pose
    return apply_transform(invert(motion), points)


def prepare_points(template, bone: int, points, pose=None) -> ShapeSampler:
    """Precompute psi at fixed LPS points: in template space, or in a subject's space where the
    4x4 ``pose`` (e.g. an SPM ``T(l)``) moves the template bone. One sparse product per mode, once."""
    model = _model(template, bone)
    x = reference_points(model, points, pose)
    mean = coefficient_columns(model.mean, model.grid.nodes)                      # (nodes, 3)
    modes = coefficient_columns(model.modes, model.grid.nodes)                    # (nodes, 3, m)
    m = modes.shape[2]
    u0 = np.zeros((len(x), 3))
    du = np.zeros((len(x), 3, m), np.float32)
    for start in range(0, len(x), 50_000):  # the sparse weights hold 64 entries per point
        weights = bspline_matrix(model.grid, x[start:start + 50_000])
        u0[start:start + 50_000] = weights @ mean
        du[start:start + 50_000] = (weights @ modes.reshape(model.grid.nodes, 3 * m)).reshape(-1, 3, m)
    return ShapeSampler(bone=model.bone, x=x, u0=u0, du=du, model=model)


def _to_values(distance, gradient, kind: str, softness_mm: float):
    if kind == "distance":
        return distance, gradient
    if kind != "mask":
        raise InputError(f"kind {kind!r}: expected 'distance' or 'mask'")
    mask = 0.5 * (1.0 - np.tanh(0.5 * distance / softness_mm))   # logistic 1 / (1 + exp(d / softness))
    if gradient is None:
        return mask, None
    return mask, gradient * (-mask * (1.0 - mask) / softness_mm)[:, None]


def psi_points(sampler: ShapeSampler, v=None, jacobian: bool = False, kind: str = "distance",
               softness_mm: float = 1.0):
    """psi(c_mean + P v) at the sampler's points: signed distance (mm) or a soft mask
    (``1 / (1 + exp(d / softness))``, 0.5 on the surface). With ``jacobian`` also d values / d v (N, m)."""
    model = sampler.model
    v = np.zeros(sampler.du.shape[2]) if v is None else np.asarray(v, dtype=float)
    # du is float32 (it is the big array): multiply in float32 rather than converting it every call
    u = sampler.u0 + sampler.du @ v.astype(sampler.du.dtype) if len(v) else sampler.u0
    if not jacobian:
        values = trilinear(model.reference, model.reference_origin, model.reference_spacing, sampler.x + u,
                           model.band_mm)
        return _to_values(values, None, kind, softness_mm)[0]
    values, grad = trilinear(model.reference, model.reference_origin, model.reference_spacing, sampler.x + u,
                             model.band_mm, gradient=True)
    values, grad = _to_values(values, grad, kind, softness_mm)
    return values, np.einsum("na,nam->nm", grad.astype(sampler.du.dtype), sampler.du).astype(float)


def bspline_field(grid: BSplineGrid, coefficients, origin, spacing, shape) -> np.ndarray:
    """Cubic B-spline displacement (z, y, x, 3) at the nodes of an axis-aligned image grid (``origin``,
    ``spacing`` in x, y, z; ``shape`` in z, y, x), by separable sums over the axes: exact at the
    nodes, a few tensor products instead of 64 weights per voxel. Needs an axis-aligned B-spline grid."""
    if not np.allclose(np.asarray(grid.direction).reshape(3, 3), np.eye(3)):
        raise ValueError("bspline_field: the B-spline grid must be axis-aligned")
    matrices = []
    for axis in range(3):
        count = shape[2 - axis]
        g = (origin[axis] + spacing[axis] * np.arange(count) - grid.origin[axis]) / grid.spacing[axis]
        base = np.floor(g).astype(int) - 1
        valid = (base >= 0) & (base + 3 <= grid.size[axis] - 1)  # else no displacement, as in ITK
        matrix = np.zeros((count, grid.size[axis]))
        rows = np.flatnonzero(valid)
        weights = _cubic_weights(g[valid] - np.floor(g[valid]))
        for k in range(4):
            matrix[rows, base[valid] + k] = weights[:, k]
        matrices.append(matrix)
    nodes = np.asarray(coefficients, dtype=float).reshape(3, grid.size[2], grid.size[1], grid.size[0])
    field = np.einsum("xi,dkji->dkjx", matrices[0], nodes)
    field = np.einsum("yj,dkjx->dkyx", matrices[1], field)
    field = np.einsum("zk,dkyx->zyxd", matrices[2], field)
    return field


def displacement_table(model: ShapeModel, v=None) -> np.ndarray:
    """(z, y, x, 3) displacement for c = c_mean + P v (Eq. 3) on the bone's reference grid."""
    v = np.zeros(model.modes.shape[1]) if v is None else np.asarray(v, dtype=float)
    return bspline_field(model.grid, model.mean + model.modes @ v, model.reference_origin, model.reference_spacing,
                         model.reference.shape)


def psi_at(template, bone: int, v, points, pose=None, kind: str = "distance", softness_mm: float = 1.0) -> np.ndarray:
    """psi(v) of one bone at arbitrary LPS points (template space, or a subject's via ``pose``).

    For many points that move (images, changing poses): the displacement is tabulated on the
    reference grid and interpolated (within ~0.01 mm of the exact B-spline sum for a 20 mm lattice
    on a 2 mm grid); points off the bone's reference box get the outside value directly. For fixed
    points and many v, :func:`prepare_points` is exact and faster per call."""
    model = _model(template, bone)
    x = reference_points(model, points, pose)
    values = np.full(len(x), model.band_mm)
    lower = model.reference_origin
    upper = lower + model.reference_spacing * (np.array(model.reference.shape[::-1]) - 1)
    near = np.flatnonzero(np.all((x >= lower) & (x <= upper), axis=1))
    if len(near):
        table = displacement_table(model, v)
        x = x[near]
        u = np.stack([trilinear(table[..., d], lower, model.reference_spacing, x, 0.0) for d in range(3)], axis=1)
        values[near] = trilinear(model.reference, lower, model.reference_spacing, x + u, model.band_mm)
    return _to_values(values, None, kind, softness_mm)[0]


def _image_on(grid: sitk.Image, values: np.ndarray) -> sitk.Image:
    image = sitk.GetImageFromArray(values.reshape(grid.GetSize()[::-1]).astype(np.float32))
    image.CopyInformation(grid)
    return image


def psi_image(template, bone: int, v, grid: sitk.Image, pose=None, kind: str = "distance",
              softness_mm: float = 1.0) -> sitk.Image:
    """psi(v) of one bone as a float image on ``grid`` (its spacing, origin, direction honoured)."""
    return _image_on(grid, psi_at(template, bone, v, voxel_centers(grid), pose, kind, softness_mm))


def reference_grid(template, bone: int, spacing: float | None = None) -> sitk.Image:
    """An image grid covering a bone's reference crop, moved to template space (axis-aligned there only
    if the mean pose is)."""
    model = _model(template, bone)
    spacing = spacing or float(model.reference_spacing[0])
    lower = model.reference_origin
    upper = lower + model.reference_spacing * (np.array(model.reference.shape[::-1]) - 1)
    corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1])
                        for z in (lower[2], upper[2])])
    corners = apply_transform(model.mean_pose, corners)
    return axis_aligned_grid(corners.min(0), corners.max(0), spacing)


def fit_shape(template, bone: int, points, values, pose=None, kind: str = "distance", v0=None,
              softness_mm: float = 1.0, max_iterations: int = 200) -> np.ndarray:
    """v minimising the mean squared difference between psi(v) and ``values`` at ``points`` (a
    subject's space; ``pose`` moves the template bone there), with |v_i| <= 3 sqrt(lambda_i)
    (L-BFGS-B, analytic gradient)."""
    sampler = prepare_points(template, bone, points, pose)
    values = np.asarray(values, dtype=float)
    model = sampler.model
    m = model.modes.shape[1]
    if m == 0:
        return np.zeros(0)

    def cost(v):
        predicted, jac = psi_points(sampler, v, jacobian=True, kind=kind, softness_mm=softness_mm)
        residual = predicted - values
        return float(residual @ residual / len(values)), 2.0 * (residual @ jac) / len(values)

    start = np.zeros(m) if v0 is None else np.asarray(v0, dtype=float)
    bounds = list(zip(-model.bounds, model.bounds))
    result = minimize(cost, start, jac=True, method="L-BFGS-B", bounds=bounds,
                      options={"maxiter": max_iterations})
    return result.x


def psi_reference_image(template, bone: int, v=None) -> sitk.Image:
    """psi(v) as a signed-distance image on the bone's reference grid, in its reference frame."""
    model = _model(template, bone)
    image = sitk.GetImageFromArray(model.reference)
    image.SetOrigin(model.reference_origin.tolist())
    image.SetSpacing(model.reference_spacing.tolist())
    x = voxel_centers(image) + displacement_table(model, v).reshape(-1, 3)
    return _image_on(image, trilinear(model.reference, model.reference_origin, model.reference_spacing, x,
                                      model.band_mm))


def fit_to_labels(template, bone: int, labels: sitk.Image, settings: RegistrationSettings = RegistrationSettings(),
                  rounds: int = 2, band_mm: float = 6.0, max_points: int = 40_000) -> dict:
    """Fit one template bone to the same bone in a label map (any grid): a similarity of psi(v) to
    it (elastix, as in the build), then v by :func:`fit_shape` on signed distances within ``band_mm``
    of its surface, ``rounds`` times. Returns ``pose`` (4x4, template space -> the label map's space),
    ``v``, and ``mean_shape_pose``: the first round's pose, of the mean shape alone."""
    model = _model(template, bone)
    spacing = float(model.reference_spacing.min())
    target = bone_distance(labels, bone, spacing, settings.margin_mm, model.band_mm)
    values = sitk.GetArrayFromImage(target).ravel()
    near = np.flatnonzero(np.abs(values) < band_mm)
    near = near[::max(1, len(near) // max_points)]  # the band holds ~10^5 voxels: plenty for m modes
    points = voxel_centers(target)[near]
    v = np.zeros(model.modes.shape[1])
    result = {}
    for round_ in range(rounds):
        similarity = register_bone(psi_reference_image(template, bone, v), target, settings, deformable=False)
        pose = similarity["similarity"] @ invert(model.mean_pose)
        if round_ == 0:
            result["mean_shape_pose"] = pose
        v = fit_shape(template, bone, points, values[near], pose, v0=v)
    result.update(pose=pose, v=v)
    return result


# --- poses: Eqs. (5)-(7) ----------------------------------------------------------------------------------------

def _pose(template_or_model) -> PoseModel:
    return template_or_model.pose if isinstance(template_or_model, Template) else template_or_model


def spm_matrices(template, v=None, vector=None, alignment=None) -> dict:
    """Eq. (6): {bone: 4x4} moving each template bone from its mean pose, for ``B = B_mean + Q v``
    (or a given pose ``vector`` B), then by the rigid ``alignment`` (template space -> subject)."""
    pose = _pose(template)
    if vector is None:
        v = np.zeros(pose.modes.shape[1]) if v is None else np.asarray(v, dtype=float)
        vector = pose.mean + pose.modes @ v
    alignment = np.eye(4) if alignment is None else np.asarray(alignment, dtype=float)
    return {bone: alignment @ centred_exp(vector[pose.slice(bone)], pose.centroids[k])
            for k, bone in enumerate(pose.bones)}


def pose_vector(template, matrices: dict, alignment=None) -> dict:
    """Inverse of Eq. (6) per bone: {bone: 7-vector} of {bone: 4x4} (template -> subject, after
    removing ``alignment``)."""
    pose = _pose(template)
    inverse = np.eye(4) if alignment is None else invert(alignment)
    return {bone: centred_log(inverse @ np.asarray(matrix, dtype=float), pose.centroids[pose.bones.index(bone)])
            for bone, matrix in matrices.items()}


@dataclass(frozen=True)
class PoseEstimate:
    """Result of :func:`infer_poses`. ``matrices``: {bone: 4x4}, observed bones as given and the
    others inferred (Eq. 7d); ``model_matrices``: the posterior model's fit for every bone;
    ``mean`` / ``covariance``: posterior mean (7b) and covariance (7c) of B (raw units, normalised
    frame); ``v``: the constrained fit (7a), |v_i| <= 3 sqrt(``eigenvalues``_i) (posterior, mm^2);
    ``alignment``: rigid template space -> subject."""
    matrices: dict
    model_matrices: dict
    mean: np.ndarray
    covariance: np.ndarray
    v: np.ndarray
    eigenvalues: np.ndarray
    alignment: np.ndarray
    observed: tuple


def placement_jacobian(pose: PoseModel, bones) -> np.ndarray:
    """(7 |bones|, 6) first-order change of the bones' pose vectors under a small rigid motion
    ``[t, w]`` of the whole configuration about the template centre (``geometry.rigid_matrix``):
    a bone centred at c gets translation ``t + w x (c - centre)``, rotation ``w``, no scale."""
    centre = pose.points.reshape(-1, 3).mean(0)
    rows = []
    for bone in bones:
        arm = pose.centroids[pose.bones.index(bone)] - centre
        cross = np.array([[0, -arm[2], arm[1]], [arm[2], 0, -arm[0]], [-arm[1], arm[0], 0]])
        rows.append(np.block([[np.eye(3), -cross], [np.zeros((3, 3)), np.eye(3)], [np.zeros((1, 6))]]))
    return np.concatenate(rows) if rows else np.zeros((0, 6))


def posterior(pose: PoseModel, observed_vectors: dict, placement: bool = False) -> dict:
    """Posterior of the SPM given observed bones' pose vectors (Albrecht et al. 2013), in the weighted
    metric where the model is B = mean + Q v with orthonormal Q and v_i ~ N(0, lambda_i):

    7b  B_c = B_mean + W (W_O^T W_O + s2 I)^-1 W_O^T (B_O - [B_mean]_O),  W = Q Lambda^1/2
    7c  Sigma_c = s2 W (W_O^T W_O + s2 I)^-1 W^T = Q_c Lambda_c Q_c^T (posterior PCA)
    7a  v = argmin |B_O - [B_c]_O - [Q_c]_O v|^2 + s2 |Lambda_c^-1/2 v|^2,  |v_i| <= 3 sqrt(lambda_c,i)
    7d  B = B_c + Q_c v

    7a keeps the model's own prior term: plain least squares is ill-posed (directions that barely
    touch the observed bones would absorb the residual up to their bounds and swing the unobserved
    bone). With ``placement`` the observation also holds an unknown small rigid motion g of the whole
    configuration, B_O = [B]_O + J g with a flat prior (:func:`placement_jacobian`): the component of
    the observation that g explains is projected out of 7a-c, and ``placement_step`` returns g.

    Returns ``vector`` (7d, raw units), ``mean`` (7b), ``covariance`` (7c; raw units), ``v`` and the
    posterior ``eigenvalues`` lambda_c (mm^2) that bound it."""
    w = pose.weights
    mean = pose.mean * w
    modes = pose.modes * w[:, None]
    bones = [int(b) for b in observed_vectors]
    index = np.concatenate([np.arange(pose.slice(b).start, pose.slice(b).stop) for b in bones]) \
        if bones else np.zeros(0, int)
    y = np.concatenate([np.asarray(observed_vectors[b], dtype=float) for b in observed_vectors]) * w[index] \
        if bones else np.zeros(0)
    root = np.sqrt(pose.eigenvalues)
    scaled = modes * root                                  # W
    m = len(root)
    projector = np.eye(len(index))
    if placement and bones:
        jacobian = placement_jacobian(pose, bones) * w[index][:, None]
        basis, _ = np.linalg.qr(jacobian)
        projector = projector - basis @ basis.T
    residual = projector @ (y - mean[index])
    observed_modes = projector @ scaled[index]
    normal = observed_modes.T @ observed_modes + pose.sigma2 * np.eye(m)
    alpha = np.linalg.solve(normal, observed_modes.T @ residual)
    mean_c = mean + scaled @ alpha
    sigma_alpha = pose.sigma2 * np.linalg.inv(normal)
    kernel = root[:, None] * sigma_alpha * root[None, :]
    lambda_c, rotation = np.linalg.eigh(0.5 * (kernel + kernel.T))
    lambda_c = np.clip(lambda_c, 0.0, None)
    q_c = modes @ rotation
    v = np.zeros(m)
    if len(index) and m:
        bound = 3.0 * np.sqrt(lambda_c) + 1e-12
        prior = np.sqrt(pose.sigma2) / np.sqrt(np.maximum(lambda_c, 1e-12 * lambda_c.max() + 1e-300))
        design = np.vstack([projector @ q_c[index], np.diag(prior)])
        target = np.concatenate([projector @ (y - mean_c[index]), np.zeros(m)])
        v = lsq_linear(design, target, bounds=(-bound, bound)).x
    vector = mean_c + q_c @ v
    result = {"vector": vector / w, "mean": mean_c / w, "v": v, "eigenvalues": lambda_c,
              "covariance": ((q_c * lambda_c) @ q_c.T) / np.outer(w, w)}
    if placement and bones:
        result["placement_step"] = np.linalg.lstsq(jacobian, y - vector[index], rcond=None)[0]
    return result


def infer_poses(template, observed: dict, align: bool = True, iterations: int = 30) -> PoseEstimate:
    """Target poses of the unobserved bones given the observed bones' poses (Eqs. 7a-d).

    ``observed``: {bone: 4x4} moving the template bone from its mean pose to its place in the
    subject (e.g. registration of psi to the subject's undislocated bone). The model describes the
    bones relative to each other, so with ``align`` the subject's rigid placement G (template space ->
    subject) is estimated jointly: G starts from a Procrustes fit of the mean configuration to the
    observed bones and moves by Gauss-Newton steps of the placement in :func:`posterior`."""
    pose = _pose(template)
    observed = {int(b): np.asarray(m, dtype=float) for b, m in observed.items()}
    unknown = [b for b in observed if b not in pose.bones]
    if unknown:
        raise InputError(f"observed bones {unknown}: not in the template ({list(pose.bones)})")
    align = align and bool(observed)
    alignment = _procrustes_placement(pose, observed) if align else np.eye(4)
    centre = pose.points.reshape(-1, 3).mean(0)
    for _ in range(iterations if align else 1):
        estimate = posterior(pose, pose_vector(pose, observed, alignment), placement=align)
        if not align or np.abs(estimate["placement_step"]).max() < 1e-9:
            break
        alignment = alignment @ rigid_matrix(estimate["placement_step"], centre)
    else:
        if align:  # not converged: the estimate of the last placement
            estimate = posterior(pose, pose_vector(pose, observed, alignment), placement=True)
    fitted = spm_matrices(pose, vector=estimate["vector"], alignment=alignment)
    matrices = {b: observed.get(b, fitted[b]) for b in pose.bones}
    return PoseEstimate(matrices=matrices, model_matrices=fitted, mean=estimate["mean"],
                        covariance=estimate["covariance"], v=estimate["v"], eigenvalues=estimate["eigenvalues"],
                        alignment=alignment, observed=tuple(observed))


def _procrustes_placement(pose: PoseModel, observed: dict) -> np.ndarray:
    """Rigid G placing the mean configuration's observed bones on the observed ones (Procrustes)."""
    mean = spm_matrices(pose)
    points = [pose.points[pose.bones.index(int(b))] for b in observed]
    source = np.concatenate([apply_transform(mean[int(b)], p) for b, p in zip(observed, points)])
    target = np.concatenate([apply_transform(np.asarray(m, dtype=float), p) for m, p in zip(observed.values(), points)])
    return kabsch(source, target)


def mean_configuration(template, observed: dict | None = None) -> dict:
    """{bone: 4x4} of the mean configuration (B = B_mean), rigidly placed on the ``observed`` bones
    ({bone: 4x4}, as for :func:`infer_poses`) by Procrustes: the baseline without the posterior, and
    a starting T_SPM for the planner."""
    pose = _pose(template)
    return spm_matrices(pose, alignment=_procrustes_placement(pose, observed) if observed else None)


def pose_model_sd(pose: PoseModel) -> dict:
    """Per bone, the model's SD of the centroid translation (mm) and rotation (deg) about the
    left-right, anterior-posterior and superior-inferior axes, and of the scale (%)."""
    covariance = (pose.modes * pose.eigenvalues) @ pose.modes.T
    sd = np.sqrt(np.clip(np.diag(covariance), 0, None))
    return {BONE_NAMES[b]: {"translation_mm": sd[pose.slice(b)][:3].round(3).tolist(),
                            "rotation_deg": np.degrees(sd[pose.slice(b)][3:6]).round(3).tolist(),
                            "scale_percent": float(round(100 * sd[pose.slice(b)][6], 3))}
            for b in pose.bones}


# --- the template image: Eq. (8b) ---------------------------------------------------------------------------

def template_points(template: Template, points, v_ssm: dict | None = None, poses: dict | None = None,
                    kind: str = "mask", softness_mm: float = 1.0) -> np.ndarray:
    """I_template = sum_l T(l)(psi_l(v_l)) at LPS points (Eq. 8b). ``v_ssm``: {bone: v} (default mean
    shapes); ``poses``: {bone: 4x4 T(l)} (default the mean configuration). Distances combine by min."""
    points = np.asarray(points, dtype=float)
    v_ssm = v_ssm or {}
    poses = poses or {}
    total = np.zeros(len(points)) if kind == "mask" else np.full(len(points), np.inf)
    for bone in template.bones:
        values = psi_at(template, bone, v_ssm.get(bone), points, poses.get(bone), kind, softness_mm)
        total = total + values if kind == "mask" else np.minimum(total, values)
    return total


def template_image(template: Template, grid: sitk.Image, v_ssm: dict | None = None, poses: dict | None = None,
                   kind: str = "mask", softness_mm: float = 1.0) -> sitk.Image:
    """Eq. (8b) as a float image on ``grid``."""
    return _image_on(grid, template_points(template, voxel_centers(grid), v_ssm, poses, kind, softness_mm))


def template_grid(template: Template, spacing: float = 2.0, margin_mm: float = 10.0) -> sitk.Image:
    """An axis-aligned grid around the mean configuration of all bones (template space)."""
    corners = []
    for bone in template.bones:
        g = reference_grid(template, bone)
        corners += [g.GetOrigin(), g.TransformIndexToPhysicalPoint([n - 1 for n in g.GetSize()])]
    corners = np.array(corners)
    return axis_aligned_grid(corners.min(0) - margin_mm, corners.max(0) + margin_mm, spacing)


def label_map(template: Template, grid: sitk.Image, v_ssm: dict | None = None, poses: dict | None = None) -> sitk.Image:
    """Template as a CTPelvic1K label map on ``grid``: each voxel to the bone it is deepest inside."""
    points = voxel_centers(grid)
    best = np.zeros(len(points))
    labels = np.zeros(len(points), np.uint8)
    for bone in template.bones:
        d = psi_at(template, bone, (v_ssm or {}).get(bone), points, (poses or {}).get(bone))
        inside = d < best
        labels[inside] = bone
        best[inside] = d[inside]
    image = sitk.GetImageFromArray(labels.reshape(grid.GetSize()[::-1]))
    image.CopyInformation(grid)
    return image


# --- the built-in template ------------------------------------------------------------------------------------

SHIPPED_TEMPLATE_EXCLUDES = (0,)  # Resources/template is built without subject 0, the demo's default case


def shipped_template() -> Path:
    """The template shipped in ``Resources/template``: the built-in atlas without subject 0
    (rebuild: ``fracture-reduction atlas build builtin --exclude 0 --out Resources/template --overwrite``)."""
    from importlib.resources import files
    return Path(str(files("fracture_reduction.resources") / "template"))


def builtin_template(exclude=(), subjects: int = 40, seed: int = 0, spacing_mm: float = 2.0) -> Path:
    """A template of the built-in atlas leaving out the subjects ``exclude``: the shipped one when it
    matches, else built once into the cache (the pairwise registrations are cached too, so each further
    leave-one-out template costs seconds)."""
    from fracture_reduction.logic.simulation.atlas import GENERATOR_VERSION, builtin_atlas, cache_dir
    exclude = tuple(sorted(int(k) for k in exclude))
    shipped = shipped_template()
    if (subjects, seed, spacing_mm, exclude) == (40, 0, 2.0, SHIPPED_TEMPLATE_EXCLUDES) and \
            (shipped / "template.json").exists():
        return shipped
    tag = "-".join(str(k) for k in exclude) or "none"
    folder = cache_dir() / (f"template-v{FORMAT_VERSION}-atlas-v{GENERATOR_VERSION}-seed{seed}-n{subjects}-"
                            f"{spacing_mm:g}mm-exclude-{tag}")
    if not (folder / "template.json").exists():
        build_template(builtin_atlas(subjects, seed), folder, exclude=exclude, spacing_mm=spacing_mm,
                       overwrite=True)
    return folder
