"""Multi-body 3D-2D registration of fragments to fluoroscopy, and guidance relative to the plan.

Source study section 3.3, Eqs. (9a-b):
1. geometry (9a): each view's C-arm pose is solved with the reference (undislocated) bodies, which stay
   where the preoperative CT has them: per pyramid level a rigid motion of the C-arm (the bodies' best
   rigid motion, inverted; ``geometry_searches``: GO at the coarse levels, GC at the last), optionally
   followed by a 9-DoF refinement (source position, detector position, detector rotation:
   :meth:`CArmGeometry.perturbed`). The pixels around the fragments that moved are left out of this
   step's mask;
2. bodies (9b): the dislocated bodies' 6-DoF poses T_3D2D(n) (preoperative -> intraoperative) over all
   views: jointly in the first ``joint_levels`` levels (none by default), else each body on its own
   (largest first, the others held at their current poses as DRR background), since a small fragment
   weighs little in a joint score. A body solved on its own may not pass into the others: the share of
   its samples deep inside them is penalised (:class:`Obstacles`), which rules out poses where a small
   fragment's edges happen to line up with GO but its bone lies inside a neighbour.
Both steps are CMA-ES searches (:func:`optimise.cma_minimise`) over a resolution pyramid (``Level``:
detector binning, sample spacing, population, sigma mm / deg, generations), maximising a gradient
similarity between the fluoroscopy image and a DRR: gradient orientation (GO) for the geometry's coarse
levels, gradient correlation (GC) for its last and for the bodies (``geometry_searches``, ``body_searches``,
below). A whole population's DRRs are made in one
vectorised call by splatting the bodies' weighted voxel samples onto the detector (:func:`splat_drrs`),
on a region of interest around the optimised bodies only.

Resolution: a splatted DRR is only as fine as its samples; its gradients show the sample grid
(ripple) unless both images are smoothed by about half the projected sample spacing
(:func:`smoothing_px`). That smoothing is what makes GO peak at the true pose. The X-ray image is also
blurred by what the DRR of point samples leaves out (a real C-arm's focal spot and detector; in the
simulated cases the interpolations that moved the fragments and cast the rays), so the DRR's gradients
are smoothed by ``image_blur_mm`` more than the image's. Without it the similarity peaked away from the
truth: searched from the true pose with the geometry known, fragments under 50 mL came to rest 0.70 deg
away on average, 0.52 with 0.4 mm (benchmark notes, session 16).

Partial volume: a label map holds the voxels at least half bone, but the X-ray also sees the bone in
the voxels just outside. Every body is therefore sampled with that rim (:func:`sample_body` ``rim``,
the :class:`Sampler`'s default), a moved fragment as well as the bones that stayed: without it the
DRR's edges sit inside the image's, and the C-arm geometry solved from the reference bones was off by
0.56 mm mean reprojection instead of 0.33 (benchmark notes).

Gradient orientation (after De Silva et al. 2016): with Gaussian-derivative gradients g_F of the
fluoroscopy image and g_M of the DRR of the optimised bodies (same sigma), a pixel of the mask counts when |g_M| > t_M and
contributes cos(2 angle) between g_F and g_M: +1 for parallel or anti-parallel edges, 0 on average for
unrelated ones, -1 for crossing ones (so a DRR with more edges does not score higher by chance).
GO = sum of contributions / number of mask pixels, at most 1. Mask and thresholds: the mask holds the
pixels within ``margin_mm`` of the optimised bodies' footprint (away from bodies of unknown pose) whose
|g_F| exceeds the ``fixed_percentile`` (50th) percentile there: the bone edges those bodies can explain,
not the skin line, the table or other bones; t_M is ``moving_fraction`` (5%) of the largest |g_M| of
the starting DRR, which drops the flat inside of the bone.

Gradient correlation (after Penney et al. 1998; :func:`gradient_correlation`): the normalised
cross-correlation of g_F's components with g_M's over the same mask. GO counts an edge by its direction
only, so a small fragment (15-25 mL) could score higher lying with its edges along some other edge than
at its true pose: at the last level GO 0.279 at the pose found 22 mm / 11 deg away against 0.246 at the
truth (case_020's fragment 22). GC also asks that a strong edge of the image be met by a strong edge of
the fragment, and scored the truth higher in all three such failures of the benchmark (0.63 against
0.30 there). GC's capture range is narrower, though: from 12 mm off, three of four GC searches at the
8x level ended 19-31 mm away where GO's found the fragment. So each body is searched at the coarsest
level with both, and GC keeps the better result; the finer levels search with GC (``body_searches``).
On the 40-case benchmark this took the mean error from 0.79 mm / 0.83 deg (GO) to 0.55 / 0.51 and
success from 97% to 99% (benchmark notes, session 12; with 20 generations at 2x, 0.54 / 0.50, 100%).
The geometry step keeps GO, which solves it to 0.3 mm, and so does the reliability check.

What the optimised bodies are compared with: the fixed image first loses its Gaussian blur of
``highpass_mm`` (10 mm at the bodies), so the smooth ramps of soft tissue (the body outline) carry no
coherent gradient; then, where other bodies are held still, their DRR's gradient, scaled to the image
by least squares (:func:`_intensity_scale`), is subtracted from g_F (the DRR is linear in the samples).
GO thus compares a fragment's edges with the edges nothing else explains. Without these two steps a
small fragment (15-75 ml) scored higher lying along the body outline or along the still bones' edges
than at its true pose (case_008 of the benchmark: GO 0.27 there against 0.15 at the truth), and the
search left a nearly correct start for poses 10-20 mm away. With a CT the background also holds the
soft tissue's DRR (``tissue_background``: :meth:`Sampler.tissue`, :class:`TissueDRR`): the CT less
the bodies, where a moving fragment's old place has filled with the tissue around it. Fat against
muscle makes edges the high-pass keeps; searched from the truth with the geometry known, fragments
under 50 mL came to rest 0.52 deg away without it, 0.37 with it (benchmark notes, session 17).

Run time: splatting and the GO sum are compiled loops (numba) over the population's candidates, shared
out among the cores (``NUMBA_NUM_THREADS``; the study's workers set it to their share of the cores).
Independent searches (the views' geometries, a body's searches by each similarity) run at once on
that many threads (:func:`~fracture_reduction.logic.parallel.concurrently`), each with its own random
generator, so the results are those of running them one after the other. A
ray cannot tell apart the voxels along it, so where the views share a depth axis the voxel blocks are
longer along it (``depth_block``): half the samples at the finest level.

Matrices compose right to left (README): the guidance for fragment n with reference bone o is
``G(n) = T_3D2D(o) @ T(n) @ inverse(T_3D2D(n))``, the motion still to apply to the fragment at its
intraoperative position, i.e. the study's product T_3D2D(n)^-1 T(n) T_3D2D(o) read in the order the
transforms act.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from pathlib import Path

import numba
import numpy as np
import SimpleITK as sitk
from scipy import ndimage, signal

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import (anatomical_terms, apply_transform, check_rigid, compose, face_closing,
                                                face_erosion, index_to_physical_matrix, invert, partial_volume_rim,
                                                rigid_matrix, transform_error)
from fracture_reduction.logic.optimise import cma_minimise
from fracture_reduction.logic.parallel import concurrently
from fracture_reduction.logic.planning import check_label_map
from fracture_reduction.logic.projection import CArmGeometry, bin_pixels, hu_to_attenuation, line_integrals
from fracture_reduction.logic.simulation.anatomy import SACRUM, bone_of_fragment, centroids
from fracture_reduction.logic.timing import StageTimer

log = logging.getLogger(__name__)
BONE_ATTENUATION = 0.04  # per mm, for binary (segmentation-only) DRRs: ~ cortical/trabecular mix


@dataclass(frozen=True)
class Level:
    """One pyramid level: detector binning of the fluoroscopy image, spacing of the bodies' samples
    (mm), and the CMA-ES population, initial step (mm, deg) and generation limit."""
    downsample: int
    sample_mm: float
    population: int
    sigma_mm: float
    sigma_deg: float
    max_generations: int


@dataclass(frozen=True)
class GeometrySearch:
    """How step 1 searches each view's C-arm motion at one level: the :func:`similarity`, the CMA-ES
    generations (None: the level's), and how many searches (seeds apart, from the same start), the one
    of the highest similarity kept."""
    similarity: str = "go"
    generations: int | None = None
    starts: int = 1


@dataclass(frozen=True)
class RegistrationSettings:
    """All knobs of :func:`register` (module doc). The first geometry level searches with the C-arm
    placement uncertainty (``geometry_sigma_*``) instead of the level's sigma; ``geometry_searches``:
    per level, step 1's :class:`GeometrySearch` (levels beyond the tuple take its last). At the last
    level GC peaks closer to the true C-arm than GO (searched from it: 0.04 mm / 0.02 deg against 0.16
    mm / 0.08 deg), and 20 generations left the searches short of either optimum (benchmark notes,
    session 18). Step 1 records GO whatever it searched with, for the reliability check; ``margin_mm``
    bounds how far a body may have moved from its starting pose (it sizes the fixed-image mask around the bodies'
    footprint); ``highpass_mm``: the fixed image
    loses its Gaussian blur of this scale (soft tissue's smooth ramps, e.g. the body outline, whose
    coherent gradients a small fragment's edges could otherwise align with); ``refine_geometry``: the level of the final 9-DoF geometry search (None: rigid C-arm
    motion only); ``known_geometry``: the views' geometries are exact (a calibrated or tracked C-arm), so
    step 1 only scores the reference bodies at them; a fragment is ``reliable`` when its own final GO is at least ``reliable_go`` and not
    below its starting GO, and its motion is inside 90% of the bound. The first ``joint_levels`` levels
    solve all moving bodies jointly, the others (at least the last) each body on its own. Each body's motion from its
    preoperative pose is confined to ``max_translation_mm`` / ``max_rotation_deg`` (a penalty outside;
    the range of intraoperative motion), so a fragment cannot drift onto a look-alike pose far away. Fragments
    do not pass through each other or the still bones: a body solved on its own pays ``overlap_weight``
    times the fraction of its samples deep inside the others (:class:`Obstacles`) beyond
    ``overlap_tolerance``. ``body_searches``: per level (levels beyond the tuple take its last), the
    similarities (:func:`similarity`: "go", "gc" or "go+gc") step 2 searches each body with, one search
    each; the first one's objective keeps the best result. The reliability check uses GO.
    ``depth_block``: where every view's central ray runs within 35 deg of one voxel axis
    (:func:`depth_axis`), the bodies' voxel blocks are at least this many voxels long along it (1:
    cubic blocks): at the finest level, where a block is one voxel, half the samples to splat for
    DRRs a ray cannot tell apart (benchmark notes: longer blocks at the coarser levels cost accuracy).
    ``image_blur_mm``: the fluoroscopy's own blur (Gaussian sigma, mm at the bodies) that a DRR of point
    samples lacks; the DRRs' gradients are taken with that much more smoothing than the image's.
    At the last level a fragment smaller than ``small_fragment_ml`` is searched for up to
    ``small_fragment_generations`` generations, and once more with the wider step
    ``small_fragment_sigma`` (mm, deg), the better by the level's first similarity kept: its pose is
    the least determined, its search the slowest to converge, the coarser levels leave its rotation
    the furthest off (up to 5 deg), and its samples are the fewest. ``tissue_background`` (with a
    CT): the background a body is seen against holds, beside the other bodies, the soft tissue's DRR
    (module doc), ray cast on the detector binned by ``tissue_downsample`` once the geometry is
    close, before step 1's last level, and used from there on. ``chunk``: candidates whose DRRs are
    held in memory at once."""
    levels: tuple = (Level(8, 3.0, 40, 4.0, 4.0, 20), Level(4, 2.0, 20, 1.0, 1.0, 20), Level(2, 1.0, 12, 0.5, 0.5, 20))
    geometry_sigma_mm: float = 8.0
    geometry_sigma_deg: float = 2.0
    geometry_searches: tuple = (GeometrySearch(), GeometrySearch(generations=30), GeometrySearch("gc", 30))
    margin_mm: float = 15.0
    fixed_percentile: float = 50.0
    highpass_mm: float = 10.0
    moving_fraction: float = 0.05
    refine_geometry: Level | None = None
    known_geometry: bool = False
    reliable_go: float = 0.2
    joint_levels: int = 0
    max_translation_mm: float = 25.0
    max_rotation_deg: float = 15.0
    overlap_weight: float = 5.0
    overlap_tolerance: float = 0.005
    body_searches: tuple = (("gc", "go"), ("gc",))
    depth_block: int = 2
    image_blur_mm: float = 0.4
    small_fragment_ml: float = 50.0
    small_fragment_generations: int = 60
    small_fragment_sigma: tuple = (1.0, 2.0)
    tissue_background: bool = True
    tissue_downsample: int = 4
    chunk: int = 25
    seed: int = 0

    def __post_init__(self):
        if not 0 <= self.joint_levels < len(self.levels):  # the last level's own views judge each body
            raise ValueError(f"joint_levels {self.joint_levels}: must leave the last of the {len(self.levels)} "
                             "levels to each body on its own")

    def geometry_search_at(self, number: int) -> GeometrySearch:
        """Step 1's search at level ``number`` (0 = coarsest)."""
        return self.geometry_searches[min(number, len(self.geometry_searches) - 1)]

    def searches_at(self, number: int) -> tuple:
        """The similarities the bodies are searched with at level ``number`` (0 = coarsest)."""
        return self.body_searches[min(number, len(self.body_searches) - 1)]


@dataclass
class Body:
    """A rigid body: weighted point samples (N, 3) LPS (attenuation above soft tissue x volume, (N,)),
    and its centroid."""
    label: int
    points: np.ndarray
    weights: np.ndarray
    centroid: np.ndarray
    spacing_mm: float = 0.0  # the largest side of the voxel blocks a sample stands for, across the depth axis
    volume_ml: float = 0.0  # of the voxels the samples stand for


def sample_body(labels: sitk.Image, values, spacing_mm: float, ct: sitk.Image | None = None,
                label: int | None = None, within: tuple | None = None, rim: bool = True,
                depth: tuple[int, int] | None = None) -> Body:
    """Samples of the union of label ``values``: voxel blocks of about ``spacing_mm`` each become one
    point at the block's density-weighted mean position, weighted by its attenuation x volume (the
    CT's attenuation above soft tissue inside the body, or a constant bone value without a CT). The
    mean position (not the block centre) keeps a partly filled block's point where its voxels are.
    ``rim`` (with a CT): the body also takes its partial-volume rim, which a label map of voxels at
    least half bone leaves out but an X-ray sees: the unlabelled voxels that share a face with it and
    with no other label, weighted by their own attenuation above soft tissue (none below). Without it
    the DRR's edges sit inside the image's (module doc).
    ``within``: (k, j, i) slices known to hold every voxel of ``values`` (only they are searched).
    ``depth``: (array axis, n): blocks at least n voxels long along that axis (:func:`depth_axis`)."""
    index, density = body_voxels(labels, values, ct, within, rim)
    return block_samples(labels, index, density, spacing_mm, label if label is not None else min(values), depth)


def body_voxels(labels: sitk.Image, values, ct: sitk.Image | None = None, within: tuple | None = None,
                rim: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The voxels :func:`sample_body` samples: their (k, j, i) indices (N, 3) and densities (N,)."""
    array = sitk.GetArrayViewFromImage(labels)
    within = tuple(slice(max(w.indices(n)[0] - 1, 0), min(w.indices(n)[1] + 1, n))  # one voxel more: the rim
                   for w, n in zip(within or (slice(None),) * 3, array.shape))
    inside = np.isin(array[within], list(values))
    if not inside.any():
        raise InputError(f"label(s) {sorted(values)}: no voxels in the label map")
    candidates = inside
    if rim and ct is not None:
        candidates = inside | partial_volume_rim(inside, (array[within] != 0) & ~inside)
    index = np.argwhere(candidates)
    if ct is None:
        return index + [w.start for w in within], np.full(len(index), BONE_ATTENUATION)
    # densities at the candidates only: the box around a whole pelvis holds millions of voxels
    contrast = hu_to_attenuation(sitk.GetArrayViewFromImage(ct)[within][candidates]) - hu_to_attenuation(0.0)
    own = inside[candidates]
    density = np.where(own, np.maximum(contrast, 0.1 * BONE_ATTENUATION), contrast)
    taken = own | (density > 0)
    return index[taken] + [w.start for w in within], density[taken].astype(np.float64)


def block_samples(labels: sitk.Image, index: np.ndarray, density: np.ndarray, spacing_mm: float,
                  label: int, depth: tuple[int, int] | None = None) -> Body:
    """The :class:`Body` of voxels ``index`` (N, 3) (k, j, i) of ``labels``' grid with ``density`` (N,),
    one sample per block of about ``spacing_mm``; with ``depth`` = (array axis, n), blocks at least n
    voxels long along that axis (:func:`sample_body`)."""
    factors = np.array([max(1, int(round(spacing_mm / s))) for s in labels.GetSpacing()][::-1])  # (k, j, i)
    sides = factors * np.array(labels.GetSpacing()[::-1])
    if depth is not None:
        sides[depth[0]] = 0.0  # the spacing that matters (smoothing_px) is the one across the rays
        factors[depth[0]] = max(factors[depth[0]], depth[1])
    columns = [np.ascontiguousarray(index[:, a]) for a in range(3)]  # column-wise work is several times faster
    blocks = [(c - c.min()) // f if f > 1 else c - c.min() for c, f in zip(columns, factors)]
    extent = [int(b.max()) + 1 for b in blocks]
    block = _rank((blocks[0] * extent[1] + blocks[1]) * extent[2] + blocks[2], int(np.prod(extent)))
    total = np.bincount(block, density)
    mean_kji = np.stack([np.bincount(block, density * c) for c in columns], axis=1) / total[:, None]
    points = apply_transform(index_to_physical_matrix(labels), mean_kji[:, ::-1])
    weights = total * np.prod(labels.GetSpacing())
    centroid = weights @ points / weights.sum()
    return Body(label, points.astype(np.float32), weights.astype(np.float32), centroid, float(np.max(sides)),
                len(index) * float(np.prod(labels.GetSpacing())) / 1000.0)


def _rank(key: np.ndarray, size: int) -> np.ndarray:
    """For integer keys (N,) in [0, size): each key's rank among the distinct keys (``np.unique``'s
    inverse) without sorting where that is cheaper: voxels come in index order, so at one voxel per
    block the keys are already distinct and increasing, and a coarser grid of blocks is small."""
    if len(key) < 2 or np.all(key[1:] > key[:-1]):
        return np.arange(len(key))
    if size <= 8 * len(key) + (1 << 20):
        present = np.zeros(size, bool)
        present[key] = True
        return (np.cumsum(present) - 1)[key]
    return np.unique(key, return_inverse=True)[1]


def depth_axis(image: sitk.Image, geometries: list[CArmGeometry], max_angle_deg: float = 35.0) -> int | None:
    """The array axis (0 = k, 1 = j, 2 = i) of ``image``'s grid that lies within ``max_angle_deg`` of
    every view's central ray, or None. A DRR cannot tell apart voxels on one ray, so along this axis
    voxel blocks may be longer than across it (:class:`Sampler` ``depth``): for AP and inlet (30 deg
    apart) the posterior-anterior axis. At 35 deg from a ray, two neighbours along the axis project
    0.57 voxel apart, about the finest level's smoothing (half a sample)."""
    axes = np.asarray(image.GetDirection(), float).reshape(3, 3).T[::-1]  # rows: physical directions of k, j, i
    cosines = np.abs(axes @ np.array([g.view_direction for g in geometries]).T).min(axis=1)
    best = int(np.argmax(cosines))
    return best if cosines[best] >= np.cos(np.radians(max_angle_deg)) - 1e-9 else None


class Sampler:
    """:func:`sample_body` of one label map (and CT) with memory: several steps sample the same bodies
    at the same spacing, and the same bodies at several spacings (their voxels are found once).
    ``sampler(values, spacing_mm, label=None, weighted=True, rim=True)``: every body of a CT-weighted DRR
    carries its rim, moved or not (the X-ray sees all of a bone). ``depth``: (array axis, n) along which
    every block is at least n voxels long (:func:`depth_axis`; None: cubic blocks)."""

    def __init__(self, labels: sitk.Image, ct: sitk.Image | None = None, depth: tuple[int, int] | None = None):
        self.labels, self.ct, self.depth, self.cache, self.voxels = labels, ct, depth, {}, {}
        # each label's bounding box, found in one pass, so a body is looked for only where it is
        self.boxes = {label: box for label, box in enumerate(ndimage.find_objects(sitk.GetArrayViewFromImage(labels)),
                                                             start=1) if box is not None}
        self.present = sorted(self.boxes)  # the labels in the map

    def __call__(self, values, spacing_mm: float, label: int | None = None, weighted: bool = True,
                 rim: bool = True) -> Body:
        values = tuple(sorted(values))
        key = (values, float(spacing_mm), label, weighted, rim)
        if key not in self.cache:
            self.cache[key] = block_samples(self.labels, *self.voxels_of(values, weighted, rim), spacing_mm,
                                            label if label is not None else min(values), self.depth)
        return self.cache[key]

    def voxels_of(self, values, weighted: bool = True, rim: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:func:`body_voxels` of the union of label ``values`` (found once): (k, j, i) indices, densities."""
        values = tuple(sorted(values))
        if (values, weighted, rim) not in self.voxels:
            boxes = [self.boxes[v] for v in values if v in self.boxes]
            within = tuple(slice(min(b[a].start for b in boxes), max(b[a].stop for b in boxes))
                           for a in range(3)) if boxes else None
            self.voxels[values, weighted, rim] = body_voxels(self.labels, values, self.ct if weighted else None,
                                                             within, rim)
        return self.voxels[values, weighted, rim]

    def tissue(self, still, moving=(), fill_mm: float = 5.0) -> sitk.Image:
        """The CT's attenuation (per mm) that the bodies' samples leave out: the soft tissue.
        ``still`` and ``moving``: the bodies (lists of labels, each sampled as one body). A body's
        samples take their contrast above water from the CT, so the CT less the bodies' densities
        leaves water where a body is and the soft tissue elsewhere. A moving body's place will have
        filled with the soft tissue around it, so there the water becomes that tissue (a Gaussian-
        weighted mean of radius ``fill_mm``): the place it left has no edges of its own. The tissue's
        DRR (:class:`TissueDRR`) plus the bodies' models the whole image."""
        if self.ct is None:
            raise ValueError("Sampler.tissue: needs a CT")
        water = float(hu_to_attenuation(0.0))
        attenuation = hu_to_attenuation(sitk.GetArrayViewFromImage(self.ct))
        bodies = [self.voxels_of(values) for values in list(still) + list(moving)]
        for index, density in bodies:
            attenuation[index[:, 0], index[:, 1], index[:, 2]] -= density.astype(np.float32)
        if moving:
            vacated = np.concatenate([index for index, _ in bodies[len(still):]])
            self._fill(attenuation, vacated, [index for index, _ in bodies], fill_mm, water)
        volume = sitk.GetImageFromArray(attenuation)
        volume.CopyInformation(self.ct)
        return volume

    def _fill(self, attenuation: np.ndarray, vacated: np.ndarray, occupied: list, fill_mm: float, water: float):
        """Put the soft tissue around them into the ``vacated`` voxels (N, 3) of ``attenuation`` (in
        place): a Gaussian-weighted mean over the voxels of no body (``occupied``: index arrays), no
        bone and no air, computed on every second voxel (it is smooth) and interpolated linearly."""
        sigma = fill_mm / np.array(self.ct.GetSpacing()[::-1])  # voxels, (k, j, i)
        pad = np.ceil(3 * sigma).astype(int) + 2
        low = np.maximum(vacated.min(axis=0) - pad, 0)
        high = np.minimum(vacated.max(axis=0) + pad + 1, attenuation.shape)
        box = tuple(slice(a, b, 2) for a, b in zip(low, high))
        values = attenuation[box].astype(np.float64)
        source = (values > float(hu_to_attenuation(-500.0))) & (values < float(hu_to_attenuation(150.0)))
        for index in occupied:  # the bodies' voxels on the coarse grid are no source
            local = index - low
            on_grid = np.all((local >= 0) & (local % 2 == 0) & (local < high - low), axis=1)
            source[tuple((local[on_grid] // 2).T)] = False
        weight = ndimage.gaussian_filter(source.astype(np.float64), sigma / 2)
        around = ndimage.gaussian_filter(np.where(source, values, 0.0), sigma / 2) / np.maximum(weight, 1e-6)
        around[weight <= 1e-6] = water
        at = ndimage.map_coordinates(around, ((vacated - low) / 2.0).T, order=1, mode="nearest")
        attenuation[tuple(vacated.T)] += (at - water).astype(np.float32)


@dataclass(frozen=True)
class PackedSamples:
    """The samples of a list of bodies as the splatting kernel reads them: coordinates as separate
    contiguous arrays (x, y, z), weights, and body b's samples at ``starts[b]:starts[b + 1]``."""
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    weights: np.ndarray
    starts: np.ndarray


def pack_samples(bodies: list[Body]) -> PackedSamples:
    points = np.concatenate([b.points for b in bodies]).astype(np.float32)
    starts = np.concatenate([[0], np.cumsum([len(b.points) for b in bodies])]).astype(np.int64)
    return PackedSamples(*(np.ascontiguousarray(points[:, a]) for a in range(3)),
                         np.concatenate([b.weights for b in bodies]).astype(np.float32), starts)


def splat_drrs(bodies: list[Body] | PackedSamples, poses: np.ndarray, projection: np.ndarray, shape,
               pixel_size: float, out: np.ndarray | None = None) -> np.ndarray:
    """DRRs (K, rows, cols) of ``bodies`` (or their :func:`pack_samples`) at ``poses`` (K, B, 4, 4),
    projected by ``projection`` ((3, 4) or one per candidate (K, 3, 4)) onto ``shape`` pixels of
    ``pixel_size`` mm, by bilinear splatting of the weighted samples.

    A sample of attenuation-volume w at homogeneous depth w_h (1 on the detector) adds
    w / (w_h * pixel_size)^2: its attenuation spread over the pixel's back-projected area, so the
    DRR approximates line integrals. The image is as fine as the samples: smooth it by about half the
    projected sample spacing (:func:`smoothing_px`) before taking gradients. ``out``: a float32 array
    (at least K, rows, cols) to render into (its first K images are returned), so that a search that
    renders every generation reuses its memory instead of having fresh pages mapped and zeroed."""
    packed = bodies if isinstance(bodies, PackedSamples) else pack_samples(bodies)
    count = poses.shape[0]
    projection = np.broadcast_to(projection, (count, 3, 4))
    # (K, 3, 4) @ pose (K, B, 4, 4) -> per candidate and body, the projection of the body's points
    combined = np.einsum("kij,kbjl->kbil", projection, poses).astype(np.float32)
    if out is None:
        out = np.empty((count, shape[0], shape[1]), np.float32)
    elif out.dtype != np.float32 or out.shape[0] < count or out.shape[1:] != tuple(shape):
        raise ValueError(f"splat_drrs: out {out.dtype} {out.shape} cannot hold {count} images of {tuple(shape)}")
    images = out[:count]
    _splat(packed.x, packed.y, packed.z, packed.weights / np.float32(pixel_size ** 2), packed.starts, combined,
           images)
    return images


_SPLAT_BLOCK = 1024  # samples projected at once before they are spread (keeps both loops in cache)


@numba.njit(cache=True, fastmath=True, parallel=True, nogil=True)
def _splat(xs, ys, zs, weights, starts, combined, images):
    """The splatting loop of :func:`splat_drrs`: each sample's four bilinear corners receive w / w_h^2
    (``weights`` already divided by the pixel area). Candidates are shared out among the cores; each
    zeroes and writes only its own image. Per body and block of samples, a first loop projects (it
    vectorises), a second spreads; samples within a pixel of the border take the checked path."""
    rows, cols = images.shape[1], images.shape[2]
    for k in numba.prange(images.shape[0]):
        image = images[k]
        image[:] = 0.0
        columns = np.empty(_SPLAT_BLOCK, np.float32)
        lines = np.empty(_SPLAT_BLOCK, np.float32)
        amounts = np.empty(_SPLAT_BLOCK, np.float32)
        for b in range(starts.shape[0] - 1):
            m = combined[k, b]
            m00, m01, m02, m03 = m[0, 0], m[0, 1], m[0, 2], m[0, 3]
            m10, m11, m12, m13 = m[1, 0], m[1, 1], m[1, 2], m[1, 3]
            m20, m21, m22, m23 = m[2, 0], m[2, 1], m[2, 2], m[2, 3]
            for first in range(starts[b], starts[b + 1], _SPLAT_BLOCK):
                count = min(_SPLAT_BLOCK, starts[b + 1] - first)
                for i in range(count):
                    x, y, z = xs[first + i], ys[first + i], zs[first + i]
                    inverse_h = np.float32(1.0) / (m20 * x + m21 * y + m22 * z + m23)
                    columns[i] = (m00 * x + m01 * y + m02 * z + m03) * inverse_h
                    lines[i] = (m10 * x + m11 * y + m12 * z + m13) * inverse_h
                    amounts[i] = weights[first + i] * inverse_h * inverse_h
                for i in range(count):
                    c, r, w = columns[i], lines[i], amounts[i]
                    if 0.0 <= c < cols - 1 and 0.0 <= r < rows - 1:
                        c0, r0 = int(c), int(r)
                        fc, fr = c - c0, r - r0
                        upper, lower = w * (1 - fr), w * fr
                        image[r0, c0] += upper * (1 - fc)
                        image[r0, c0 + 1] += upper * fc
                        image[r0 + 1, c0] += lower * (1 - fc)
                        image[r0 + 1, c0 + 1] += lower * fc
                    elif -1.0 <= c < cols and -1.0 <= r < rows:
                        c0, r0 = int(np.floor(c)), int(np.floor(r))
                        fc, fr = c - c0, r - r0
                        if r0 >= 0:
                            if c0 >= 0:
                                image[r0, c0] += w * (1 - fc) * (1 - fr)
                            if c0 + 1 < cols:
                                image[r0, c0 + 1] += w * fc * (1 - fr)
                        if r0 + 1 < rows:
                            if c0 >= 0:
                                image[r0 + 1, c0] += w * (1 - fc) * fr
                            if c0 + 1 < cols:
                                image[r0 + 1, c0 + 1] += w * fc * fr


def _gradients(images: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-derivative gradients (gx along columns, gy along rows) of (..., rows, cols) images."""
    images = np.asarray(images, dtype=np.float32)
    along_rows = ndimage.gaussian_filter1d(images, sigma, axis=-2, truncate=3.0)
    along_cols = ndimage.gaussian_filter1d(images, sigma, axis=-1, truncate=3.0)
    gx = ndimage.gaussian_filter1d(along_rows, sigma, axis=-1, order=1, truncate=3.0)
    gy = ndimage.gaussian_filter1d(along_cols, sigma, axis=-2, order=1, truncate=3.0)
    return gx, gy


def magnification(geometry: CArmGeometry, point) -> float:
    """Source-detector distance over the source-``point`` depth: detector mm per mm at the point."""
    depth = float((np.asarray(point) - geometry.source) @ geometry.detector_normal)
    return geometry.source_to_detector_mm / depth


def smoothing_px(sample_mm: float, geometry: CArmGeometry, point) -> float:
    """Gaussian sigma (pixels of ``geometry``, the binned detector) for both images' gradients: half the
    sample spacing projected from ``point`` (at least 1 px), which removes the splatting ripple of
    :func:`splat_drrs` (its period is the sample spacing) and gives the fixed image the same resolution."""
    return max(1.0, 0.5 * sample_mm * magnification(geometry, point) / geometry.pixel_size)


@dataclass
class FixedView:
    """One fluoroscopy view at one pyramid level, cropped to the region of interest (ROI) around the
    optimised bodies: unit fixed gradients, the GO mask, the DRR of the bodies held still."""
    geometry: CArmGeometry            # the binned detector (whole)
    offset: tuple                     # (col, row) of the ROI's first pixel
    shape: tuple                      # ROI (rows, cols)
    sigma_px: float                   # of the DRRs' gradients (the image's: less by its own blur)
    gx: np.ndarray
    gy: np.ndarray
    mask: np.ndarray
    background_scale: float = 0.0     # image / DRR units of the background's DRR taken out of gx, gy
    moving_threshold: float = 0.0
    magnitude: np.ndarray | None = None  # of the fixed gradients (gx, gy are unit); None: 1
    _scratch: dict = field(default_factory=dict, repr=False)  # per thread: searches may run concurrently

    @cached_property
    def mask_pixels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows, columns, fixed unit gradients (gx, gy) and gradient magnitude of the mask's pixels, as
        the similarity kernel reads them; taken at the first call, when :func:`prepare_view` has
        finished the view."""
        rows, cols = np.nonzero(self.mask)
        magnitude = np.ones(len(rows)) if self.magnitude is None else self.magnitude[rows, cols]
        return (rows.astype(np.int64), cols.astype(np.int64), self.gx[rows, cols].astype(np.float32),
                self.gy[rows, cols].astype(np.float32), magnitude.astype(np.float32))

    def scratch(self, count: int) -> np.ndarray:
        """A float32 array (at least ``count``, rows, cols) kept with the view, one per calling thread,
        for rendering DRRs into (:func:`splat_drrs` ``out``); its contents are overwritten by each use."""
        thread = threading.get_ident()
        if thread not in self._scratch or len(self._scratch[thread]) < count:
            self._scratch[thread] = np.empty((count,) + tuple(self.shape), np.float32)
        return self._scratch[thread]

    @cached_property
    def taps(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_gaussian_taps` of ``sigma_px`` (float32): the similarity kernel's filters."""
        return tuple(taps.astype(np.float32) for taps in _gaussian_taps(self.sigma_px))

    @cached_property
    def mask_row_starts(self) -> np.ndarray:
        """(rows + 1,): the mask pixels of row r are ``mask_pixels[...][row_starts[r]:row_starts[r + 1]]``
        (they come in row-major order)."""
        return np.searchsorted(self.mask_pixels[0], np.arange(self.shape[0] + 1)).astype(np.int64)

    @cached_property
    def fixed_statistics(self) -> tuple[int, float, float]:
        """Count, sum and variance x count of the fixed gradient components (magnitude x unit gx, gy
        at the mask's pixels) that GC correlates with the DRR's."""
        _, _, gx, gy, magnitude = self.mask_pixels
        a = np.concatenate([gx * magnitude, gy * magnitude]).astype(np.float64)
        count = max(len(a), 1)
        return count, float(a.sum()), max(float(np.sum(a ** 2) - a.sum() ** 2 / count), 0.0)

    def projection(self, geometry: CArmGeometry | None = None) -> np.ndarray:
        """The 3x4 projection of ``geometry`` (default: this view's) onto the ROI's pixels."""
        shift = np.array([[1.0, 0.0, -self.offset[0]], [0.0, 1.0, -self.offset[1]], [0.0, 0.0, 1.0]])
        return shift @ (geometry or self.geometry).projection_matrix


def _footprint(bodies: list[Body], poses: np.ndarray, geometry: CArmGeometry, closing: int = 2) -> np.ndarray:
    """Boolean detector image of where ``bodies`` at ``poses`` (B, 4, 4) project (``geometry``'s pixels),
    gaps between the samples' pixels closed by ``closing`` iterations."""
    image = np.zeros(geometry.shape, bool)
    rows, cols = geometry.shape
    for body, pose in zip(bodies, poses):
        matrix = geometry.projection_matrix @ pose  # one product per body, not a transform then a projection
        homogeneous = body.points @ matrix[:, :3].T + matrix[:, 3]
        front = homogeneous[:, 2] > 0
        pixels = np.round(homogeneous[front, :2] / homogeneous[front, 2:]).astype(np.int64)
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < cols) & (pixels[:, 1] >= 0) & (pixels[:, 1] < rows)
        image[pixels[inside, 1], pixels[inside, 0]] = True
    # the closing of a window that holds every pixel it can reach equals the whole image's
    return _in_window(image, 2 * closing + 1, lambda part: face_closing(part, closing))


def _near(mask: np.ndarray, distance_px: float) -> np.ndarray:
    """Pixels within ``distance_px`` of a true pixel of ``mask``."""
    if not mask.any():
        return mask
    return _in_window(mask, int(np.ceil(distance_px)) + 1,
                      lambda part: ndimage.distance_transform_edt(~part) <= distance_px)


def _in_window(image: np.ndarray, pad: int, operation) -> np.ndarray:
    """``operation`` (image -> image of the same shape) applied to the window of ``image``'s nonzero
    pixels grown by ``pad``, zero (false) outside it: the whole image's result at the window's cost, for
    operations whose output is zero farther than ``pad`` from the input's nonzero pixels and reads no
    farther than the window's edge for the pixels inside."""
    rows, cols = np.flatnonzero(image.any(axis=1)), np.flatnonzero(image.any(axis=0))
    if not len(rows):
        return operation(image)
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, image.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, image.shape[1])
    part = operation(image[r0:r1, c0:c1])
    out = np.zeros(image.shape, part.dtype)
    out[r0:r1, c0:c1] = part
    return out


def prepare_view(binned: np.ndarray, geometry: CArmGeometry, level: Level, settings: RegistrationSettings,
                 moving: list[Body], poses: np.ndarray, still: list[Body] = (), hidden: list[Body] = (),
                 tissue: np.ndarray | None = None, tissue_scale: float | None = None) -> FixedView | None:
    """Prepare one view for GO at one level (None if the ``moving`` bodies project outside this
    detector). ``binned``: the fluoroscopy image binned by ``level.downsample`` (:func:`bin_pixels`,
    made once per level by :func:`image_pyramid`); ``geometry``: its full-resolution C-arm geometry.
    ``moving`` bodies start at ``poses`` (B, 4, 4) and are optimised; ``still`` bodies stay where they
    are (identity) and form the DRR background; ``hidden`` bodies are somewhere unknown near their CT
    pose, so the pixels around them are left out of the mask; ``tissue``: the DRR of what no body
    models (:meth:`TissueDRR.at` this level), part of the background: with ``tissue_scale`` (its
    units in the image's, :attr:`TissueDRR.scale`) taken out of the image before the filters, else
    scaled like the other bodies' DRR (:attr:`FixedView.background_scale`).

    The mask (GO's denominator) holds the pixels within ``margin_mm`` of the moving bodies' footprint,
    away from the hidden ones, whose fixed gradient magnitude is above the ``fixed_percentile``
    percentile of that region: edges the moving bodies can explain, not the skin line or other bones."""
    coarse = geometry.downsampled(level.downsample)
    for name, image in (("image", binned), ("tissue DRR", tissue)):
        if image is not None and image.shape != coarse.shape:
            raise ValueError(f"prepare_view: {name} {image.shape} is not the {level.downsample}x-binned detector "
                             f"{coarse.shape}")
    center = np.average([apply_transform(p, b.centroid)[0] for b, p in zip(moving, poses)], axis=0,
                        weights=[b.weights.sum() for b in moving])
    # the samples' true spacing: voxel blocks are whole voxels, so it can differ from level.sample_mm
    sigma = smoothing_px(max(max(b.spacing_mm for b in moving), level.sample_mm), coarse, center)
    # a DRR of point samples lacks the image's own blur: its gradients are smoothed by that much more
    sigma_drr = float(np.hypot(sigma, settings.image_blur_mm * magnification(coarse, center) / coarse.pixel_size))
    margin = settings.margin_mm * magnification(coarse, center) / coarse.pixel_size
    region = _near(_footprint(moving, poses, coarse), margin)
    if hidden:
        away = ~_near(_footprint(hidden, np.tile(np.eye(4), (len(hidden), 1, 1)), coarse), margin)
        if (region & away).sum() > 0.2 * region.sum():  # else the hidden bodies cover this view
            region &= away
    if not region.any():
        return None
    rows_any, cols_any = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    pad = int(np.ceil(3 * sigma_drr))
    r0, r1 = max(rows_any[0] - pad, 0), min(rows_any[-1] + pad + 1, coarse.shape[0])
    c0, c1 = max(cols_any[0] - pad, 0), min(cols_any[-1] + pad + 1, coarse.shape[1])
    # filter a window around the ROI wide enough for both filters' taps: the ROI's values are the whole image's
    scale_px = settings.highpass_mm * magnification(coarse, center) / coarse.pixel_size
    reach = _radius(sigma) + (_radius(scale_px) if settings.highpass_mm else 0)
    w_r0, w_c0 = max(r0 - reach, 0), max(c0 - reach, 0)
    window = (slice(w_r0, min(r1 + reach, coarse.shape[0])), slice(w_c0, min(c1 + reach, coarse.shape[1])))
    roi = (slice(r0 - w_r0, r1 - w_r0), slice(c0 - w_c0, c1 - w_c0))

    def edges(image):  # soft tissue's smooth ramps (the body outline) are no bone edges
        if settings.highpass_mm:
            image = image - _wide_gaussian(image, scale_px)
        gx, gy = _gradients(image, sigma)
        return gx[roi], gy[roi]

    known_tissue = tissue is not None and tissue_scale is not None
    gx, gy = edges(binned[window] - tissue_scale * tissue[window] if known_tissue else binned[window])
    region = region[r0:r1, c0:c1]
    view = FixedView(coarse, (c0, r0), (r1 - r0, c1 - c0), sigma_drr, gx, gy, region)
    moving_drr = splat_drrs(moving, poses[None], view.projection(), view.shape, coarse.pixel_size)[0]
    gxm, gym = _gradients(moving_drr, sigma_drr)
    view.moving_threshold = settings.moving_fraction * float(np.hypot(gxm, gym).max())
    background = []  # gradients of the DRRs of what the optimised bodies are not, in the image's units
    if still:
        drr = splat_drrs(list(still), np.tile(np.eye(4), (1, len(still), 1, 1)), view.projection(),
                         view.shape, coarse.pixel_size)[0]
        background.append(_gradients(drr, sigma_drr))
    if tissue is not None and not known_tissue:  # ray cast like the image, so filtered like it
        background.append(edges(tissue[window]))
    if background:
        bx, by = sum(b[0] for b in background), sum(b[1] for b in background)
        # the DRR's units in the image's, fitted on bone edges where they are known: the still bodies';
        # else the optimised ones' where they start (the soft tissue's alone include bone outlines,
        # water against tissue, whose sign is opposite to the bone's edge in the image)
        fit = (bx, by) if still else (bx + gxm, by + gym)
        view.background_scale = _intensity_scale(gx, gy, *fit, region)
        gx, gy = gx - view.background_scale * bx, gy - view.background_scale * by
    magnitude = np.hypot(gx, gy)
    view.mask = region & (magnitude > np.percentile(magnitude[region], settings.fixed_percentile))
    view.gx, view.gy = gx / np.maximum(magnitude, 1e-12), gy / np.maximum(magnitude, 1e-12)
    view.magnitude = magnitude
    return view


def _wide_gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    """``ndimage.gaussian_filter(image, sigma, truncate=3.0)`` (2D, reflected borders) by overlap-add
    FFT convolution of the same taps, row and column: its cost does not grow with sigma (the high-pass's
    sigma is some 30 pixels at the finest level, where the direct filter took 65 ms a window and this
    25 ms; the two agree to 1e-14 of the image's range)."""
    taps = _gaussian_taps(sigma)[0]
    padded = np.pad(image, len(taps) // 2, mode="symmetric")  # scipy's "reflect"
    rows = signal.oaconvolve(padded, taps[None, :], mode="valid", axes=1)
    return signal.oaconvolve(rows, taps[:, None], mode="valid", axes=0)


def _intensity_scale(gx, gy, bx, by, region) -> float:
    """Least-squares factor s of fixed-image gradients ~ s x DRR gradients, fitted where the still
    bodies' DRR has its stronger edges (the DRR's units against the image's log-intensity)."""
    strength = np.hypot(bx, by)
    edges = region & (strength > np.percentile(strength[region], 50.0))
    denominator = float(np.sum(bx[edges] ** 2 + by[edges] ** 2))
    if denominator <= 0:
        return 0.0
    return max(float(np.sum(gx[edges] * bx[edges] + gy[edges] * by[edges])) / denominator, 0.0)


def gradient_orientation(view: FixedView, drrs: np.ndarray) -> np.ndarray:
    """GO similarity (K,) of DRRs (K, rows, cols) (on the view's ROI) against a prepared fixed view
    (module doc)."""
    return _similarities(view, drrs)[0]


def gradient_correlation(view: FixedView, drrs: np.ndarray) -> np.ndarray:
    """Gradient correlation (K,) (after Penney et al. 1998): the normalised cross-correlation, over the
    mask's pixels, of the fixed image's gradient components (gx and gy together) with the DRR's. Unlike
    GO it weighs each pixel by the strength of both edges, so an edge of the image must be matched by an
    edge of the fragment of like contrast, not only of like direction."""
    return _similarities(view, drrs)[1]


def similarity(view: FixedView, drrs: np.ndarray, measure: str = "go") -> np.ndarray:
    """The score (K,) ``measure`` names: GO ("go"), GC ("gc") or their mean ("go+gc")."""
    go, gc = _similarities(view, drrs)
    return {"go": go, "gc": gc, "go+gc": 0.5 * (go + gc)}[measure]


def _similarities(view: FixedView, drrs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GO and GC (K,) each of DRRs (K, rows, cols). The same Gaussian-derivative gradients as
    :func:`_gradients` (reflected borders), computed only in the rows that hold mask pixels and summed
    at those pixels in the same pass."""
    smooth, derivative = view.taps
    rows, cols, fixed_gx, fixed_gy, magnitude = view.mask_pixels
    go, moving = np.zeros(len(drrs)), np.zeros((len(drrs), 3))
    _similarity_kernel(np.ascontiguousarray(drrs, dtype=np.float32), smooth, derivative, view.mask_row_starts, cols,
                       fixed_gx, fixed_gy, magnitude, np.float32(view.moving_threshold ** 2), go, moving)
    # GC from the sums of the DRR's components b against the fixed ones a (2n values each)
    count, sum_a, variance_a = view.fixed_statistics
    sum_b, sum_bb, sum_ab = moving.T
    covariance = sum_ab - sum_a * sum_b / count
    variance_b = np.maximum(sum_bb - sum_b ** 2 / count, 0.0)
    gc = np.where(variance_b > 0, covariance / np.sqrt(np.maximum(variance_a * variance_b, 1e-300)), 0.0)
    return go / max(len(rows), 1), gc


def _radius(sigma: float, truncate: float = 3.0) -> int:
    """Radius (pixels) of scipy's Gaussian filters' taps: int(truncate sigma + 0.5)."""
    return int(truncate * sigma + 0.5)


def _gaussian_taps(sigma: float, truncate: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Correlation taps (2h + 1,) of a unit Gaussian and of its first derivative (as scipy's
    ``gaussian_filter1d(..., truncate=3)``, radius h = :func:`_radius`), float64."""
    radius = _radius(sigma, truncate)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    phi = np.exp(-0.5 * x ** 2 / sigma ** 2)
    phi /= phi.sum()
    return phi, x / sigma ** 2 * phi


@numba.njit(cache=True, fastmath=True, parallel=True, nogil=True)
def _similarity_kernel(drrs, smooth, derivative, row_starts, cols, fixed_gx, fixed_gy, magnitude, threshold2, scores,
                       moving):
    """For each DRR, row by row: its Gaussian-derivative gradients with scipy.ndimage's "reflect"
    borders, gx = d/dcol (G_row * I) and gy = G_col * (d/drow I); then, at the row's mask pixels
    (``cols[row_starts[r]:row_starts[r + 1]]``), cos(2 angle) to the fixed unit gradient where |g|^2
    exceeds ``threshold2`` (GO), and for GC the sums of the DRR's gradient components, their squares
    and their products with the fixed gradient (``moving`` (K, 3)). Every pass runs along a contiguous
    row held in cache, so it vectorises (gathering filter taps at the mask pixels instead took twice as
    long); rows without mask pixels are skipped, and each row is filtered only from its first to its
    last mask pixel (the pass across rows within the filter's radius of them). DRRs are shared out
    among the cores."""
    count, height, width = drrs.shape
    taps = smooth.shape[0]
    radius = taps // 2
    source_row = np.empty(height + 2 * radius, np.int64)  # the row a padded row reflects
    for p in range(height + 2 * radius):
        q = p - radius
        source_row[p] = min(max(q, -q - 1), 2 * height - q - 1)
    for k in numba.prange(count):
        drr = drrs[k]
        # across rows: the Gaussian (for gx) and its derivative (for gy), padded by reflected columns
        smoothed = np.empty(width + 2 * radius, np.float32)
        derived = np.empty(width + 2 * radius, np.float32)
        gx = np.empty(width, np.float32)
        gy = np.empty(width, np.float32)
        total = 0.0
        sum_b = 0.0
        sum_bb = 0.0
        sum_ab = 0.0
        for r in range(height):
            if row_starts[r] == row_starts[r + 1]:
                continue
            lo, hi = cols[row_starts[r]], cols[row_starts[r + 1] - 1]
            first, stop = max(lo - radius, 0), min(hi + radius + 1, width)
            # (loops over slices from 0: numba then knows the indices are not negative, and vectorises)
            smoothed_part, derived_part = smoothed[radius + first:radius + stop], derived[radius + first:radius + stop]
            smoothed_part[:] = 0.0
            derived_part[:] = 0.0
            for t in range(taps):
                line, ws, wd = drr[source_row[r + t], first:stop], smooth[t], derivative[t]
                for c in range(stop - first):
                    smoothed_part[c] += ws * line[c]
                for c in range(stop - first):
                    derived_part[c] += wd * line[c]
            for p in range(radius):
                left, right = radius - p - 1, radius + width + p  # padded column and the one it reflects
                smoothed[left], derived[left] = smoothed[radius + p], derived[radius + p]
                mirror = radius + width - p - 1
                smoothed[right], derived[right] = smoothed[mirror], derived[mirror]
            # along the row: the derivative of the smoothed row (gx) and the smoothing of the derived one (gy)
            span = hi + 1 - lo
            gx_part, gy_part = gx[lo:hi + 1], gy[lo:hi + 1]
            gx_part[:] = 0.0
            gy_part[:] = 0.0
            for t in range(taps):
                wd, ws = derivative[t], smooth[t]
                smoothed_taps, derived_taps = smoothed[lo + t:lo + t + span], derived[lo + t:lo + t + span]
                for c in range(span):
                    gx_part[c] += wd * smoothed_taps[c]
                for c in range(span):
                    gy_part[c] += ws * derived_taps[c]
            for n in range(row_starts[r], row_starts[r + 1]):
                x, y = gx[cols[n]], gy[cols[n]]
                magnitude2 = x * x + y * y
                dot = x * fixed_gx[n] + y * fixed_gy[n]
                if magnitude2 > threshold2 and magnitude2 > 1e-30:
                    total += 2.0 * dot * dot / magnitude2 - 1.0
                sum_b += x + y
                sum_bb += magnitude2
                sum_ab += dot * magnitude[n]
        scores[k] = total
        moving[k, 0] = sum_b
        moving[k, 1] = sum_bb
        moving[k, 2] = sum_ab


def _score(views: list[FixedView], bodies: list[Body] | PackedSamples, poses: np.ndarray, projections,
           chunk: int, measure: str = "go") -> np.ndarray:
    """Mean :func:`similarity` ``measure`` over ``views`` of candidates ``poses`` (K, B, 4, 4);
    ``projections``: per view (3, 4) or (K, 3, 4). Candidates are rendered ``chunk`` at a time to bound
    memory."""
    packed = bodies if isinstance(bodies, PackedSamples) else pack_samples(bodies)
    score = np.zeros(poses.shape[0])
    for view, projection in zip(views, projections):
        projection = np.broadcast_to(projection, (poses.shape[0], 3, 4))
        for start in range(0, poses.shape[0], chunk):
            part = slice(start, start + chunk)
            drrs = splat_drrs(packed, poses[part], projection[part], view.shape, view.geometry.pixel_size,
                              view.scratch(min(chunk, poses.shape[0])))
            score[part] += similarity(view, drrs, measure)
    return score / len(views)


@dataclass
class Obstacles:
    """Where other bodies are: an occupancy grid (z, y, x) of ``spacing_mm`` voxels from ``origin``,
    made from their samples (:meth:`of`), for the fraction of a body's samples that would lie inside
    them (:meth:`fraction`)."""
    occupied: np.ndarray
    origin: np.ndarray
    spacing_mm: float

    @classmethod
    def of(cls, bodies: list[Body], spacing_mm: float = 2.0) -> Obstacles:
        """The bodies' samples marked on a grid at least as coarse as their spacing, closed by one voxel
        so that sparse samples still fill the inside, then eroded by one: only a sample more than a
        voxel deep inside counts, not one at a contact surface (touching fragments, label borders)."""
        points = np.concatenate([b.points for b in bodies]).astype(np.float64)
        spacing = max(spacing_mm, max(b.spacing_mm for b in bodies))
        origin = points.min(axis=0) - 2 * spacing
        index = np.floor((points - origin) / spacing).astype(np.int64)[:, ::-1]
        occupied = np.zeros(tuple(index.max(axis=0) + 3), bool)
        occupied[tuple(index.T)] = True
        return cls(face_erosion(face_closing(occupied)), origin, spacing)

    def fraction(self, points: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(K,): the fraction of ``points`` (N, 3) moved by each of ``poses`` (K, 4, 4) that is occupied."""
        # the poses in grid units: continuous (x, y, z) index = (pose @ point - origin) / spacing
        to_grid = np.asarray(poses, np.float64).copy()
        to_grid[:, :3, 3] -= self.origin
        to_grid[:, :3] /= self.spacing_mm
        fraction = np.zeros(len(to_grid))
        _occupied_fraction(self.occupied, to_grid, np.ascontiguousarray(points, np.float64), fraction)
        return fraction


@numba.njit(cache=True, parallel=True, nogil=True)
def _occupied_fraction(occupied, to_grid, points, fraction):
    """fraction[k] = the share of ``points`` whose grid voxel under ``to_grid[k]`` is ``occupied``."""
    nz, ny, nx = occupied.shape
    for k in numba.prange(to_grid.shape[0]):
        m = to_grid[k]
        hits = 0
        for n in range(points.shape[0]):
            x, y, z = points[n, 0], points[n, 1], points[n, 2]
            i = int(np.floor(m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]))
            j = int(np.floor(m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]))
            l = int(np.floor(m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]))
            if 0 <= i < nx and 0 <= j < ny and 0 <= l < nz and occupied[l, j, i]:
                hits += 1
        fraction[k] = hits / max(points.shape[0], 1)


def _rigid_stds(count: int, sigma_mm: float, sigma_deg: float) -> list[float]:
    return ([sigma_mm] * 3 + [np.radians(sigma_deg)] * 3) * count


def solve_rigid(views: list[FixedView], bodies: list[Body], initial: np.ndarray, level: Level,
                settings: RegistrationSettings, sigma_mm: float, sigma_deg: float, seed: int, bound=None,
                obstacles: Obstacles | None = None, measure: str = "go"):
    """Jointly optimise the rigid poses of ``bodies`` (starting at ``initial`` (B, 4, 4)), each a
    rotation about its current centroid then a translation, for the mean :func:`similarity` ``measure``
    over ``views`` less :func:`penalties` (``bound``, ``obstacles``). Returns poses (B, 4, 4), final objective,
    starting objective."""
    count = len(bodies)
    centers = [apply_transform(initial[b], bodies[b].centroid)[0] for b in range(count)]

    def poses_of(x):
        x = x.reshape(len(x), count, 6)
        return np.stack([np.einsum("kij,jl->kil", rigid_matrix(x[:, b], centers[b]), initial[b])
                         for b in range(count)], axis=1)

    projections = [v.projection() for v in views]
    packed = pack_samples(bodies)

    def objective(x):
        poses = poses_of(x)
        return -_score(views, packed, poses, projections, settings.chunk, measure) + penalties(
            poses, bodies, settings, bound, obstacles)

    best, value, start = cma_minimise(objective, 6 * count, _rigid_stds(count, sigma_mm, sigma_deg),
                                      level.population, level.max_generations, seed)
    return poses_of(best[None])[0], -value, -start


def penalties(poses: np.ndarray, bodies: list[Body], settings: RegistrationSettings, bound=None,
              obstacles: Obstacles | None = None) -> np.ndarray:
    """What :func:`solve_rigid` subtracts from the similarity of candidates ``poses`` (K, B, 4, 4):
    ``bound`` (mm, deg): each body's motion (the pose itself: centroid displacement and rotation angle)
    beyond it, in proportion to the excess; ``obstacles`` (one body only): ``overlap_weight`` times
    the share of its samples inside the other bodies beyond ``overlap_tolerance``."""
    total = np.zeros(len(poses))
    if bound is not None:
        centroids = np.stack([b.centroid for b in bodies])
        moved = np.einsum("kbij,bj->kbi", poses[..., :3, :3], centroids) + poses[..., :3, 3] - centroids
        cosine = np.clip((np.trace(poses[..., :3, :3], axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        total += (np.maximum(np.linalg.norm(moved, axis=-1) / bound[0] - 1, 0) +
                  np.maximum(np.degrees(np.arccos(cosine)) / bound[1] - 1, 0)).sum(axis=1)
    if obstacles is not None:
        probes = bodies[0].points[::max(1, len(bodies[0].points) // 2000)]  # enough to measure a share
        inside = obstacles.fraction(probes, poses[:, 0])
        total += settings.overlap_weight * np.maximum(inside - settings.overlap_tolerance, 0.0)
    return total


def solve_geometry_9dof(view: FixedView, bodies: list[Body], level: Level, settings: RegistrationSettings,
                        seed: int) -> tuple[CArmGeometry, float, float]:
    """Refine one view's (binned) geometry over the 9 DoF of :meth:`CArmGeometry.perturbed` with
    ``bodies`` fixed at their CT poses: source and detector offsets searched at ``level.sigma_mm``,
    the detector rotation at ``level.sigma_deg``. Returns the geometry, final GO, starting GO."""
    identity = np.tile(np.eye(4), (1, len(bodies), 1, 1))
    stds = [level.sigma_mm] * 6 + [np.radians(level.sigma_deg)] * 3
    packed = pack_samples(bodies)

    def objective(x):
        projections = np.stack([view.projection(view.geometry.perturbed(p)) for p in x])
        return -_score([view], packed, np.repeat(identity, len(x), axis=0), [projections], settings.chunk)

    best, value, start = cma_minimise(objective, 9, stds, level.population, level.max_generations, seed)
    return view.geometry.perturbed(best), -value, -start


@dataclass
class RegistrationResult:
    geometries: list  # solved CArmGeometry per view (full resolution)
    poses: dict  # label -> 4x4 preoperative -> intraoperative
    reliable: dict  # label -> bool
    scores: dict = field(default_factory=dict)  # stage -> (GO before, GO after); fragment GO per label
    seconds: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def _check_views(views) -> None:
    if not 1 <= len(views) <= 4:
        raise InputError(f"expected one or two fluoroscopy views, got {len(views)}")
    for number, (image, geometry) in enumerate(views, start=1):
        if np.asarray(image).ndim != 2:
            raise InputError(f"view {number}: fluoroscopy image must be 2D, got shape {np.shape(image)}")
        if np.asarray(image).shape != geometry.shape:
            raise InputError(f"view {number}: image shape {np.shape(image)} differs from its geometry {geometry.shape}")
        if not np.all(np.isfinite(image)):
            raise InputError(f"view {number}: fluoroscopy image holds non-finite values")


def _full_resolution(coarse: CArmGeometry, factor: int) -> CArmGeometry:
    return replace(coarse, pixel_size=coarse.pixel_size / factor,
                   shape=(coarse.shape[0] * factor, coarse.shape[1] * factor))


def image_pyramid(image: np.ndarray, settings: RegistrationSettings) -> dict[int, np.ndarray]:
    """{binning factor: the fluoroscopy image (rows, cols) binned by it (:func:`bin_pixels`, float64)}
    for every level of ``settings`` (and the 9-DoF refinement's): each view is binned once."""
    levels = settings.levels + ((settings.refine_geometry,) if settings.refine_geometry else ())
    image = np.asarray(image, dtype=np.float64)
    return {level.downsample: bin_pixels(image, level.downsample) for level in levels}


@dataclass
class TissueDRR:
    """The soft tissue's DRR (:meth:`Sampler.tissue`) for one view: ray cast once on ``geometry`` (a
    binned detector), then seen from the geometries near it by :meth:`at`."""
    image: np.ndarray
    geometry: CArmGeometry
    center: np.ndarray  # LPS: the plane through it, normal to the central ray, carries the image to other geometries
    scale: float | None = None  # its units in the image's, once fitted (step 1's last level)
    _seen: dict = field(default_factory=dict, repr=False)

    @classmethod
    def cast(cls, volume: sitk.Image, geometry: CArmGeometry, factor: int, center) -> TissueDRR:
        """Cast ``volume`` at ``geometry`` binned by ``factor`` (planes 2 mm apart: soft tissue has no
        finer detail in depth)."""
        binned = geometry.downsampled(factor)
        return cls(line_integrals(volume, binned, step_mm=2.0).astype(np.float64), binned, np.asarray(center, float))

    def at(self, geometry: CArmGeometry, downsample: int) -> np.ndarray:
        """The DRR on ``geometry.downsampled(downsample)``'s pixels: each takes the value (linear
        interpolation) where its ray crosses the plane through ``center`` projects in the cast. At the
        cast's own geometry that resamples its pixels (binning them at coarser levels); for a C-arm
        moved a little (the geometry step's last corrections) the error is the parallax of depth:
        a point 100 mm off the plane shifts by 100 mm x the angle the C-arm turned (0.2 deg: 0.35 mm)."""
        key = (geometry.projection_matrix.tobytes(), downsample)
        if key not in self._seen:
            target = geometry.downsampled(downsample)
            rays = target.pixel_positions() - target.source
            normal = target.view_direction
            depth = ((self.center - target.source) @ normal) / (rays @ normal)
            pixels = self.geometry.project((target.source + depth[..., None] * rays).reshape(-1, 3))
            self._seen[key] = ndimage.map_coordinates(self.image, [pixels[:, 1], pixels[:, 0]], order=1,
                                                      mode="nearest").reshape(target.shape)
        return self._seen[key]


def _tissue_arguments(tissues: list[TissueDRR] | None, k: int, geometry: CArmGeometry, level: Level) -> dict:
    """:func:`prepare_view`'s ``tissue`` and ``tissue_scale`` for view ``k`` at ``level`` (none without
    ``tissues``)."""
    if not tissues:
        return {}
    return dict(tissue=tissues[k].at(geometry, level.downsample), tissue_scale=tissues[k].scale)


def _reference_views(sample: Sampler, pyramids, geometries, level: Level, settings, reference, moving,
                     tissues=None) -> tuple:
    """The reference bodies sampled for ``level``, and every view (``pyramids``: :func:`image_pyramid`)
    prepared for them at ``geometries`` (the pixels around the moving fragments, where the CT has them,
    left out of the masks; ``tissues``: each view's :class:`TissueDRR` as background, or None)."""
    body = [sample(reference, level.sample_mm)]
    hidden = [sample(moving, max(level.sample_mm, 3.0), weighted=False)] if moving else []
    views = _prepare_views(pyramids, geometries, level, settings, tissues, body, np.eye(4)[None], hidden=hidden)
    return body, [_require(view, k, reference) for k, view in enumerate(views)]


def _prepare_views(pyramids, geometries, level: Level, settings, tissues, moving, poses, still=(),
                   hidden=()) -> list[FixedView | None]:
    """:func:`prepare_view` of every view (``pyramids``: :func:`image_pyramid`) at ``level``, at once,
    with its :class:`TissueDRR` (``tissues``, or None) as background."""
    return concurrently([partial(prepare_view, pyramid[level.downsample], geometries[k], level, settings, moving,
                                 poses, still, hidden, **_tissue_arguments(tissues, k, geometries[k], level))
                         for k, pyramid in enumerate(pyramids)])


def _fit_tissue_scales(tissues, fixed_views) -> None:
    """Each view's tissue DRR takes the scale its first views fitted (with the reference bones), once."""
    for tissue, view in zip(tissues or (), fixed_views):
        if tissue.scale is None:
            tissue.scale = view.background_scale


def solve_geometries(sample: Sampler, pyramids, nominal: list[CArmGeometry], reference: list[int],
                     moving: list[int], settings, timer: StageTimer, scores: dict,
                     tissue: sitk.Image | None = None) -> tuple[list[CArmGeometry], list[TissueDRR] | None]:
    """Step 1 (Eq. 9a): each view's geometry from the reference bodies at their CT poses: a rigid
    C-arm motion per level (the bodies' best rigid motion, inverted), then optionally the 9-DoF
    refinement at the last level, kept only if it raises GO. With ``settings.known_geometry`` the
    given geometries stay, and the reference bodies' GO at them is recorded for the reliability check.
    ``pyramids``: each view's :func:`image_pyramid`; ``nominal``: its starting geometry. ``tissue``:
    the soft tissue (:meth:`Sampler.tissue`), cast for each view (:class:`TissueDRR`) once the geometry
    is close, before the last level, and part of the background from then on. Returns the geometries
    and the views' :class:`TissueDRR` (None without ``tissue``)."""
    geometries = list(nominal)
    identity = np.eye(4)[None]
    tissues = None

    def cast():  # each view's TissueDRR at the current geometries (None without a tissue)
        if tissue is None:
            return None
        with timer.stage("soft tissue DRRs"):
            center = sample(reference, settings.levels[-1].sample_mm).centroid
            return concurrently([partial(TissueDRR.cast, tissue, g, settings.tissue_downsample, center)
                                 for g in geometries])
    if settings.known_geometry:
        level = settings.levels[-1]
        tissues = cast()
        with timer.stage("geometry, known: scored"):
            body, fixed_views = _reference_views(sample, pyramids, geometries, level, settings, reference, moving,
                                                 tissues)
            _fit_tissue_scales(tissues, fixed_views)
            for k, fixed in enumerate(fixed_views):
                score = float(_score([fixed], body, identity[None], [fixed.projection()], settings.chunk)[0])
                scores[f"geometry_{k}_{level.downsample}x"] = (score, score)
        return geometries, tissues
    for number, level in enumerate(settings.levels):
        if number == len(settings.levels) - 1:
            tissues = cast()
        with timer.stage(f"geometry, {level.downsample}x"):
            body, fixed_views = _reference_views(sample, pyramids, geometries, level, settings, reference, moving,
                                                 tissues)
            _fit_tissue_scales(tissues, fixed_views)
            sigma = (settings.geometry_sigma_mm, settings.geometry_sigma_deg) if number == 0 else \
                (level.sigma_mm, level.sigma_deg)
            search = settings.geometry_search_at(number)
            searched = replace(level, max_generations=search.generations or level.max_generations)
            solved = concurrently([partial(solve_rigid, [fixed], body, identity, searched, settings, *sigma,
                                           settings.seed + 10 * k + number + 1000 * start, measure=search.similarity)
                                   for k, fixed in enumerate(fixed_views) for start in range(search.starts)])
            for k, fixed in enumerate(fixed_views):
                pose, _, _ = max(solved[k * search.starts:(k + 1) * search.starts], key=lambda found: found[1])
                # the bodies did not move: the C-arm did, by the inverse
                geometries[k] = _full_resolution(fixed.geometry.moved(invert(pose[0])), level.downsample)
                before, after = _score([fixed], body, np.stack([identity, pose]), [fixed.projection()],
                                       settings.chunk)
                scores[f"geometry_{k}_{level.downsample}x"] = (float(before), float(after))
    if settings.refine_geometry is not None:
        level = settings.refine_geometry
        with timer.stage("geometry, 9-DoF refinement"):
            body, fixed_views = _reference_views(sample, pyramids, geometries, level, settings, reference, moving,
                                                 tissues)
            for k, fixed in enumerate(fixed_views):
                refined, after, before = solve_geometry_9dof(fixed, body, level, settings, settings.seed + 100 + k)
                scores[f"geometry_{k}_9dof"] = (before, after)
                if after > before:
                    geometries[k] = _full_resolution(refined, level.downsample)
    return geometries, tissues


def register(labels: sitk.Image, views: list[tuple[np.ndarray, CArmGeometry]], reference_labels,
             ct: sitk.Image | None = None, settings: RegistrationSettings = RegistrationSettings(),
             sample: Sampler | None = None) -> RegistrationResult:
    """Register every fragment of ``labels`` to one or two fluoroscopy views (Eqs. 9a-b).

    ``views``: (image array (rows, cols), nominal geometry) pairs. ``reference_labels``: the fragments
    that did not move since the CT (the undislocated bone(s)); they fix the geometry and keep the
    identity. Every other fragment's pose (preoperative -> intraoperative) is solved over all views,
    started at its preoperative pose (module doc). ``ct``: CT-weighted DRRs (else binary). ``sample``:
    a :class:`Sampler` of ``labels`` and ``ct`` to share the bodies' samples with the caller."""
    _check_views(views)
    sample = sample or Sampler(labels, ct, _depth(labels, [g for _, g in views], settings))
    present = sample.present
    reference = [v for v in present if v in set(reference_labels)]
    if not reference:
        raise InputError(f"no reference fragment among {present} (reference labels {sorted(reference_labels)})")
    moving = [v for v in present if v not in reference]
    timer = StageTimer()
    result = RegistrationResult([], {v: np.eye(4) for v in present}, {v: True for v in present})
    pyramids = [image_pyramid(image, settings) for image, _ in views]
    tissue = None
    if settings.tissue_background and sample.ct is not None:
        with timer.stage("soft tissue"):
            tissue = sample.tissue([reference], [[v] for v in moving])
    geometries, tissues = solve_geometries(sample, pyramids, [g for _, g in views], reference, moving, settings,
                                           timer, result.scores, tissue)
    result.geometries = geometries
    final = [after for key, (_, after) in result.scores.items()
             if key.endswith(f"_{settings.levels[-1].downsample}x") and key.startswith("geometry")]
    if max(final) < settings.reliable_go:  # no view's geometry explains the reference bones
        result.warnings.append(f"geometry unreliable: final GO {max(final):.3f} of the reference fragments")
        result.reliable.update({v: False for v in reference})
    if moving:
        poses = np.stack([result.poses[v] for v in moving])
        bound = (settings.max_translation_mm, settings.max_rotation_deg)
        for number, level in enumerate(settings.levels):
            bodies = [sample([v], level.sample_mm, v) for v in moving]
            still = [sample(reference, level.sample_mm)]
            seed = settings.seed + 1000 + 10 * number
            if number < settings.joint_levels:
                with timer.stage(f"bodies jointly, {level.downsample}x"):
                    fixed = _seen(_prepare_views(pyramids, geometries, level, settings, tissues, bodies, poses, still))
                    if not fixed:
                        continue
                    poses, after, before = solve_rigid(fixed, bodies, poses, level, settings, level.sigma_mm,
                                                       level.sigma_deg, seed, bound,
                                                       measure=settings.searches_at(number)[0])
                    result.scores[f"bodies_{level.downsample}x"] = (before, after)
                continue
            with timer.stage(f"each body, {level.downsample}x"):
                for index in sorted(range(len(moving)), key=lambda i: -bodies[i].weights.sum()):
                    current = dict(zip(moving, poses))
                    others = _others(sample, reference, moving, current, moving[index], level.sample_mm)
                    fixed = _seen(_prepare_views(pyramids, geometries, level, settings, tissues, [bodies[index]],
                                                 poses[index][None], others))
                    if not fixed:  # outside every detector: left where it was, flagged below
                        continue
                    # the others as obstacles, from samples no finer than the obstacles' 2 mm grid
                    obstacles = Obstacles.of(_others(sample, reference, moving, current, moving[index],
                                                     max(level.sample_mm, 2.0))) if settings.overlap_weight else None
                    # a search per similarity of the level; the first one's objective picks among them
                    searches = settings.searches_at(number)
                    runs = [(measure, level.sigma_mm, level.sigma_deg, seed + index) for measure in searches]
                    search = level
                    if number == len(settings.levels) - 1 and bodies[index].volume_ml < settings.small_fragment_ml:
                        search = replace(level, max_generations=max(level.max_generations,
                                                                    settings.small_fragment_generations))
                        runs.append((searches[0], *settings.small_fragment_sigma, seed + index + 500))
                    solved = concurrently([partial(solve_rigid, fixed, [bodies[index]], poses[index][None], search,
                                                   settings, sigma_mm, sigma_deg, run_seed, bound, obstacles, measure)
                                           for measure, sigma_mm, sigma_deg, run_seed in runs])
                    found = np.stack([pose for pose, _, _ in solved])
                    projections = [view.projection() for view in fixed]
                    values = _score(fixed, [bodies[index]], found, projections, settings.chunk,
                                    searches[0]) - penalties(found, [bodies[index]], settings, bound, obstacles)
                    pose, after, before = found[int(np.argmax(values))], float(np.max(values)), solved[0][2]
                    poses[index] = pose[0]
                    result.scores[f"body_{moving[index]}_{level.downsample}x"] = (before, after)
                    if number == len(settings.levels) - 1:  # the reliability check's GO, in the same views
                        start, final = _score(fixed, [bodies[index]], np.stack([np.eye(4), pose[0]])[:, None],
                                              projections, settings.chunk)
                        result.scores[f"fragment_{moving[index]}"] = (float(start), float(final))
        for index, label in enumerate(moving):
            result.poses[label] = poses[index]
        _judge_fragments(result, dict(zip(moving, bodies)), settings)  # the last level's bodies
    for label in moving:  # a reference bone keeps its known pose even if it is out of view
        if not _projects_inside(sample([label], 4.0, label, weighted=False), result.poses[label], geometries):
            result.warnings.append(f"fragment {label} projects outside every detector")
            result.reliable[label] = False
    result.seconds = dict(timer.seconds, total=timer.total)
    return result


def _depth(labels: sitk.Image, geometries: list[CArmGeometry], settings: RegistrationSettings):
    """The :class:`Sampler`'s ``depth`` for these views: (:func:`depth_axis`, ``settings.depth_block``)."""
    axis = depth_axis(labels, geometries)
    return None if axis is None or settings.depth_block == 1 else (axis, settings.depth_block)


def _require(view: FixedView | None, index: int, reference) -> FixedView:
    if view is None:
        raise InputError(f"view {index + 1}: the reference fragments {reference} project outside the detector")
    return view


def _seen(views: list) -> list[FixedView]:
    """The prepared views in which the optimised bodies project onto the detector."""
    return [view for view in views if view is not None]


def _moved(body: Body, pose: np.ndarray) -> Body:
    """``body`` with its samples moved by ``pose``: a still body of the DRR background."""
    return Body(body.label, apply_transform(pose, body.points).astype(np.float32), body.weights,
                apply_transform(pose, body.centroid)[0], body.spacing_mm)


def _others(sample: Sampler, reference, moving, poses: dict, label: int, spacing_mm: float) -> list[Body]:
    """Every body but moving fragment ``label`` where it stands, sampled at ``spacing_mm``: the reference
    bones at their CT pose, the other moving fragments moved by ``poses`` {label: 4x4}."""
    return [sample(reference, spacing_mm)] + [_moved(sample([v], spacing_mm, v), poses[v]) for v in moving
                                              if v != label]


def _judge_fragments(result: RegistrationResult, bodies: dict, settings) -> None:
    """Per moving fragment (``bodies``: label -> :class:`Body`): reliable when its own GO (scores
    ``fragment_LABEL``: at its start and final pose, in the views of its last-level search: mask around
    its footprint, the others as background) ends at least ``reliable_go`` and no lower than it started,
    and its motion stays inside 90% of the bound. A fragment without that score was in no view."""
    for label, body in bodies.items():
        if f"fragment_{label}" not in result.scores:
            result.reliable[label] = False
            continue
        start, final = result.scores[f"fragment_{label}"]
        if final < settings.reliable_go or final < start:
            result.reliable[label] = False
            result.warnings.append(f"fragment {label}: registration unreliable (GO {start:.3f} -> {final:.3f})")
        motion = transform_error(result.poses[label], body.centroid)
        if motion["translation_mm"] > 0.9 * settings.max_translation_mm or \
                motion["rotation_deg"] > 0.9 * settings.max_rotation_deg:
            result.reliable[label] = False
            result.warnings.append(f"fragment {label}: registration unreliable (at the motion bound: "
                                   f"{motion['translation_mm']:.1f} mm, {motion['rotation_deg']:.1f} deg)")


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



def projection_distance_error(points, estimate: np.ndarray, truth: np.ndarray, solved: CArmGeometry,
                              true: CArmGeometry) -> float:
    """2D projection distance error (PDE, mm on the detector, mean over ``points``): preoperative
    landmark points (N, 3) moved by the estimated pose and projected with the solved geometry, against
    the same points moved by the true pose and projected with the true geometry."""
    points = np.asarray(points, dtype=float)
    seen = solved.project(apply_transform(estimate, points))
    expected = true.project(apply_transform(truth, points))
    return float(np.linalg.norm(seen - expected, axis=1).mean() * true.pixel_size)

# --- files: registration.json, guidance and overlays ---------------------------------------------

REGISTRATION_FORMAT = "fracture-reduction registration"
# Overlay colour per fragment, in label order (RGB).
PALETTE = ((230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178), (213, 94, 0),
           (204, 121, 167), (255, 255, 255))


def reference_fragments(present, plan: dict | None = None) -> list[int]:
    """The fragments that fix the geometry: with a plan, those it leaves in place (identity: the
    undislocated bones); else those of unfractured bones (a bone with one fragment); else the sacrum's."""
    if plan:
        still = [label for label in present if label in plan and np.allclose(plan[label], np.eye(4), atol=1e-6)]
        if still and len(still) < len(present):
            return still
    by_bone = {}
    for label in present:
        by_bone.setdefault(bone_of_fragment(label), []).append(label)
    whole = [labels[0] for labels in by_bone.values() if len(labels) == 1]
    return sorted(whole) if whole and len(whole) < len(present) else sorted(by_bone.get(SACRUM, present[:1]))


def read_plan(plan_dir) -> dict[int, np.ndarray]:
    """Label -> plan matrix (preoperative -> planned) from PLAN_DIR/plan.json; InputError if malformed."""
    path = Path(plan_dir) / "plan.json"
    record = io.read_json(path)
    fragments = record.get("fragments") if isinstance(record, dict) else None
    if not isinstance(fragments, list) or not fragments:
        raise InputError(f"{path}: expected a 'fragments' list of {{label, matrix}}")
    plan = {}
    for entry in fragments:
        if not isinstance(entry, dict) or "label" not in entry or "matrix" not in entry:
            raise InputError(f"{path}: every fragment needs 'label' and 'matrix'")
        plan[int(entry["label"])] = check_rigid(io.read_matrix(entry["matrix"], f"{path}: fragment {entry['label']}"),
                                                f"{path}: fragment {entry['label']} matrix")
    return plan


def guidance_records(poses: dict, plan: dict, centroids: dict, reference: list[int]) -> list[dict]:
    """Per planned fragment: the guidance G(n) (:func:`guidance`) with the first reference fragment's
    registration as T_3D2D(o), and its anatomical terms about the fragment's intraoperative centroid."""
    reference_pose = poses[reference[0]]
    records = []
    for label in sorted(plan):
        if label not in poses:
            continue
        matrix = guidance(poses[label], plan[label], reference_pose)
        terms = guidance_terms(poses[label], plan[label], centroids[label], reference_pose)
        records.append({"label": label, "matrix": np.round(matrix, 9).tolist(), **terms})
    return records


def _window(image: np.ndarray) -> np.ndarray:
    """Fluoroscopy look (bone dark) as uint8 RGB, windowed between the 0.5 and 99.5 percentiles."""
    low, high = np.percentile(image, (0.5, 99.5))
    gray = np.round(255 * (1 - np.clip((image - low) / max(high - low, 1e-12), 0, 1))).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=-1)


def _fragment_drr(body: Body, pose: np.ndarray, geometry: CArmGeometry, factor: int, level: Level) -> np.ndarray:
    """Smoothed DRR of one body at ``pose`` on the ``factor``-binned detector of ``geometry``."""
    coarse = geometry.downsampled(factor)
    drr = splat_drrs([body], pose[None, None], coarse.projection_matrix, coarse.shape, coarse.pixel_size)[0]
    sigma = smoothing_px(max(body.spacing_mm, level.sample_mm), coarse, apply_transform(pose, body.centroid)[0])
    # the blur of zeros is zero: filter only the window where it can reach the fragment
    return _in_window(drr, _radius(sigma, 4.0), lambda part: ndimage.gaussian_filter(part, sigma))


_CANNY_REACH = 16  # pixels: well beyond the reach of its Gaussian (variance 1) and derivative, a few pixels


def _edges(drr: np.ndarray) -> np.ndarray:
    """Canny edges (boolean) of a fragment's DRR normalised to its maximum, found in the window around it."""
    def canny(part):
        scaled = sitk.GetImageFromArray((part / drr.max()).astype(np.float32))
        return sitk.GetArrayFromImage(sitk.CannyEdgeDetection(scaled, 0.02, 0.08, [1.0, 1.0])) > 0
    return _in_window(drr, _CANNY_REACH, canny)


def overlay_image(image: np.ndarray, geometry: CArmGeometry, bodies: dict, poses: dict, planned: dict,
                  level: Level) -> np.ndarray:
    """RGB overlay (rows, cols, 3) uint8: the fluoroscopy image, the plan of each fragment as a
    translucent silhouette in its colour (``planned``: label -> pose in the intraoperative scene) and
    the Canny edges of each registered fragment's DRR in the same colour."""
    rgb = _window(image).astype(np.float64)
    factor = level.downsample
    rows, cols = geometry.shape
    # the full-resolution pixels of coarse pixel (r, c): blocks[r, :, c, :]
    blocks = rgb.reshape(rows // factor, factor, cols // factor, factor, 3)
    for index, label in enumerate(sorted(bodies)):
        colour = np.array(PALETTE[index % len(PALETTE)], float)
        if label in planned:
            drr = _fragment_drr(bodies[label], planned[label], geometry, factor, level)
            if drr.max() > 0:
                r, c = np.nonzero(drr > 0.1 * drr.max())
                blocks[r, :, c, :] = 0.75 * blocks[r, :, c, :] + 0.25 * colour
        drr = _fragment_drr(bodies[label], poses[label], geometry, factor, level)
        if drr.max() <= 0:
            continue
        r, c = np.nonzero(_edges(drr))
        blocks[r, :, c, :] = colour
    return np.round(rgb).astype(np.uint8)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    with io.atomic_path(path, overwrite=True) as temporary:
        # zlib level 2: a quarter of the default's time for a file 17% larger
        sitk.WriteImage(sitk.GetImageFromArray(rgb, isVector=True), str(temporary), True, 2)


def _read_views(views) -> list[tuple[str, np.ndarray, CArmGeometry]]:
    """(name, image array, nominal geometry) per (image path, geometry path); InputError if bad."""
    if not views or len(views) > 4:
        raise InputError(f"--views: expected one or two IMAGE GEOMETRY pairs, got {len(views or [])}")
    loaded = []
    for pair in views:
        if len(pair) != 2:
            raise InputError(f"--views: expected IMAGE GEOMETRY pairs, got {pair!r}")
        image_path, geometry_path = Path(pair[0]), Path(pair[1])
        image = sitk.GetArrayFromImage(io.read_image(image_path, dimension=2)).astype(np.float64)
        geometry = CArmGeometry.load(geometry_path)
        if image.shape != geometry.shape:
            raise InputError(f"{image_path}: image shape {image.shape} differs from {geometry_path} {geometry.shape}")
        if not np.all(np.isfinite(image)):
            raise InputError(f"{image_path}: holds non-finite pixel values")
        name = image_path.name.split(".")[0]
        if name in [n for n, _, _ in loaded]:
            name = f"{name}_{len(loaded)}"
        loaded.append((name, image, geometry))
    return loaded


def register_files(labels_path, views, out_dir, plan_dir=None, ct_path=None, overwrite: bool = False,
                   settings: RegistrationSettings = RegistrationSettings(), reference=None) -> Path:
    """Register a fragment label map to one or two fluoroscopy views and write REG_DIR atomically.

    ``views``: [(image path (2D, -log I/I0), geometry JSON path (nominal C-arm)), ...]. The reference
    fragments (``reference`` labels, default :func:`reference_fragments`) fix each view's geometry;
    the others are solved from their preoperative poses. REG_DIR holds ``registration.json``:
    ``seconds`` (wall time of this call), ``views`` (name, image and the solved geometry,
    :meth:`CArmGeometry.to_dict`), ``fragments`` [{label, matrix (4x4 LPS, preoperative ->
    intraoperative), reliable, go (own GO at the start and the end)}], ``warnings``, and with
    ``plan_dir`` (plan.json: fragments [{label, matrix preoperative -> planned}]) ``guidance``
    [{label, matrix, translation_mm, rotation_deg}] and ``guidance_seconds`` (the guidance from the
    registration and the plan, given the fragments' preoperative centroids); and ``overlay_NAME.png``
    per view (DRR Canny edges of the registered fragments and, with a plan, their planned poses as
    translucent silhouettes, one colour per fragment). InputError for bad input, before any output.
    """
    started = time.perf_counter()
    out_dir = io.check_output(out_dir, overwrite)
    labels = io.read_image(labels_path)
    check_label_map(labels, str(labels_path))
    labels = sitk.Cast(labels, sitk.sitkInt32) if labels.GetPixelID() not in (sitk.sitkUInt8, sitk.sitkInt16,
                                                                             sitk.sitkUInt16, sitk.sitkInt32) else labels
    loaded = _read_views(views)
    ct = None
    if ct_path is not None:
        ct = io.read_image(ct_path)
        io.check_same_grid(ct, labels, str(ct_path), str(labels_path))
    plan = read_plan(plan_dir) if plan_dir is not None else None
    sample = Sampler(labels, ct, _depth(labels, [g for _, _, g in loaded], settings))
    present = sample.present
    if reference is None:
        reference = reference_fragments(present, plan)
    elif not set(reference) & set(present):
        raise InputError(f"reference fragments {sorted(reference)}: none is in {labels_path}")
    reference = sorted(set(reference) & set(present))
    result = register(labels, [(image, geometry) for _, image, geometry in loaded], reference, ct, settings, sample)
    for warning in result.warnings:
        log.warning("%s: %s", labels_path, warning)
    record = {"format": REGISTRATION_FORMAT, "labels": str(labels_path), "reference": reference,
              "views": [{"name": name, "image": str(Path(pair[0])), **geometry.to_dict()}
                        for (name, _, _), pair, geometry in zip(loaded, views, result.geometries)],
              "fragments": [{"label": label, "matrix": np.round(result.poses[label], 9).tolist(),
                             "reliable": bool(result.reliable[label]),
                             "go": [round(x, 4) for x in result.scores.get(f"fragment_{label}", ())]}
                            for label in present],
              "scores": {k: [round(float(x), 4) for x in v] for k, v in result.scores.items()},
              "stage_seconds": {k: round(v, 3) for k, v in result.seconds.items()},
              "warnings": list(result.warnings)}
    planned = {}
    if plan is not None:
        missing = sorted(set(present) - set(plan))
        if missing:
            record["warnings"].append(f"the plan has no matrix for fragment(s) {missing}")
        centroids_preop = centroids(labels, present)  # preoperative data: not part of the guidance time
        guidance_start = time.perf_counter()
        record["guidance"] = guidance_records(result.poses, plan, centroids_preop, reference)
        record["guidance_seconds"] = round(time.perf_counter() - guidance_start, 4)
        # where the plan puts each fragment in the intraoperative scene: G(n) @ T_3D2D(n)
        planned = {g["label"]: compose(np.array(g["matrix"]), result.poses[g["label"]]) for g in record["guidance"]}
    level = settings.levels[-1]
    bodies = {label: sample([label], level.sample_mm, label) for label in present}
    with io.atomic_directory(out_dir, overwrite) as folder:
        def write_overlay(name, image, geometry):
            _write_png(folder / f"overlay_{name}.png", overlay_image(image, geometry, bodies, result.poses, planned,
                                                                   level))
        concurrently([partial(write_overlay, name, image, geometry)
                      for (name, image, _), geometry in zip(loaded, result.geometries)])
        record["overlays"] = [f"overlay_{name}.png" for name, _, _ in loaded]
        record["seconds"] = round(time.perf_counter() - started, 3)
        io.write_json(folder / "registration.json", record)
    return Path(out_dir)
