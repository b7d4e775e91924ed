"""Segmentation accuracy: Dice, Hausdorff distance and its 95th percentile per fragment, and the study's
success criterion (section 5.1: a case succeeds when every fragment has Dice > 0.70).

Functions take label maps either as SimpleITK images (spacing read from them, grids must match) or as
numpy arrays indexed ``[z, y, x]`` with ``spacing`` given in image order ``(x, y, z)`` mm, as
``sitk.Image.GetSpacing()`` returns it.

Surface distances are between the centres of surface voxels (voxels of the mask with a face neighbour
outside it), computed with a Euclidean distance transform over the bounding box of the two masks, so
their cost grows with the fragment, not with the image.
- Hausdorff distance: ``max(max_a d(a, B), max_b d(b, A))`` over surface voxels a of A, b of B.
- HD95: the 95th percentile of the pooled directed distances ``{d(a, B)} U {d(b, A)}`` (the MedPy
  convention).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from .errors import InputError
from .io import check_same_grid

SUCCESS_DICE = 0.70
_FACES = ndimage.generate_binary_structure(3, 1)


def _arrays(reference, test, spacing):
    """(reference array, test array, spacing (x, y, z)) from images or arrays."""
    if isinstance(reference, sitk.Image) or isinstance(test, sitk.Image):
        if not (isinstance(reference, sitk.Image) and isinstance(test, sitk.Image)):
            raise InputError("metrics: give both label maps as images, or both as arrays with spacing")
        check_same_grid(test, reference, "segmentation", "reference")
        # copies: a view would dangle once the caller's rebinding drops the last reference to an image
        return sitk.GetArrayFromImage(reference), sitk.GetArrayFromImage(test), tuple(reference.GetSpacing())
    reference, test = np.asarray(reference), np.asarray(test)
    if reference.shape != test.shape:
        raise InputError(f"metrics: label maps differ in shape {reference.shape} vs {test.shape}")
    if spacing is None:
        spacing = (1.0,) * reference.ndim
    return reference, test, tuple(float(s) for s in spacing)


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice coefficient 2|A n B| / (|A| + |B|) of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    total = np.count_nonzero(a) + np.count_nonzero(b)
    return 1.0 if total == 0 else 2.0 * np.count_nonzero(a & b) / total


def _surface(mask: np.ndarray) -> np.ndarray:
    # border_value=0: a mask touching the box edge has its surface there
    return mask & ~ndimage.binary_erosion(mask, _FACES, border_value=0)


def surface_distances(a: np.ndarray, b: np.ndarray, spacing=None) -> tuple[np.ndarray, np.ndarray]:
    """Directed surface distances (mm): from each surface voxel of A to B's surface, and from B's to A's.

    ``a``, ``b``: boolean arrays [z, y, x], both non-empty; ``spacing`` (x, y, z) mm."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    spacing = (1.0,) * a.ndim if spacing is None else spacing
    if not a.any() or not b.any():
        raise ValueError("surface distances need two non-empty masks")
    kji = np.argwhere(a | b)
    box = tuple(slice(lo, hi + 1) for lo, hi in zip(kji.min(0), kji.max(0)))
    sa, sb = _surface(a[box]), _surface(b[box])
    sampling = np.asarray(spacing, float)[::-1]
    to_b = ndimage.distance_transform_edt(~sb, sampling=sampling)
    to_a = ndimage.distance_transform_edt(~sa, sampling=sampling)
    return to_b[sa], to_a[sb]


def hausdorff(a: np.ndarray, b: np.ndarray, spacing=None) -> tuple[float, float]:
    """(Hausdorff distance, HD95) in mm of two boolean masks; (inf, inf) if exactly one is empty,
    (0, 0) if both are."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if not a.any() and not b.any():
        return 0.0, 0.0
    if not a.any() or not b.any():
        return float("inf"), float("inf")
    d_ab, d_ba = surface_distances(a, b, spacing)
    pooled = np.concatenate([d_ab, d_ba])
    return float(pooled.max()), float(np.percentile(pooled, 95))


def evaluate(reference, test, spacing=None, labels=None) -> dict:
    """Per-fragment accuracy of ``test`` against ``reference`` (label maps, images or arrays).

    ``labels``: fragment labels to score (default: every non-zero label of ``reference``). Returns
    ``{"fragments": {label: {"dice", "hausdorff_mm", "hd95_mm", "voxels_reference", "voxels_test"}},
    "mean_dice", "min_dice", "max_hausdorff_mm", "success"}``; ``success`` is the study's criterion
    (every fragment Dice > 0.70)."""
    reference, test, spacing = _arrays(reference, test, spacing)
    if labels is None:
        labels = [int(v) for v in np.unique(reference) if v != 0]
    # one bounding box per label (find_objects) keeps the per-label work proportional to the fragment
    boxes_ref = ndimage.find_objects(np.asarray(reference, np.int32))
    boxes_test = ndimage.find_objects(np.asarray(test, np.int32))
    fragments = {}
    for label in labels:
        box = _union_box([boxes_ref[label - 1] if label <= len(boxes_ref) else None,
                          boxes_test[label - 1] if label <= len(boxes_test) else None])
        if box is None:
            a = b = np.zeros((1,) * reference.ndim, bool)
        else:
            a, b = reference[box] == label, test[box] == label
        hd, hd95 = hausdorff(a, b, spacing)
        fragments[int(label)] = {"dice": dice(a, b), "hausdorff_mm": hd, "hd95_mm": hd95,
                                 "voxels_reference": int(np.count_nonzero(a)),
                                 "voxels_test": int(np.count_nonzero(b))}
    dices = [f["dice"] for f in fragments.values()]
    return {"fragments": fragments,
            "mean_dice": float(np.mean(dices)) if dices else float("nan"),
            "min_dice": float(np.min(dices)) if dices else float("nan"),
            "max_hausdorff_mm": float(max((f["hausdorff_mm"] for f in fragments.values()), default=float("nan"))),
            "success": success(dices)}


def with_reference_labels(reference, test, spacing=None, groups=None):
    """``test``'s foreground (label > 0) carrying ``reference``'s labels: where ``reference`` has a
    fragment its label, elsewhere the label of the nearest reference fragment voxel (in mm). An image
    if both are images, else an array ([z, y, x], ``spacing`` (x, y, z) mm).

    This is ``test`` with every fragment separated perfectly and only its bone / background boundary
    its own: scored with :func:`evaluate`, it splits a segmentation's error into its boundary's and,
    what the boundary does not explain, its separation's.

    ``groups(label) -> group`` (e.g. the bone of a PENGWIN fragment label): only the labels of the wrong
    group are replaced; a test voxel whose label is of the same group as the reference's there keeps
    it. That is ``test`` with the groups separated perfectly and the separation within each its own."""
    images = isinstance(reference, sitk.Image)
    reference_array, test_array, spacing = _arrays(reference, test, spacing)
    relabelled = np.zeros(test_array.shape, reference_array.dtype)
    kji = np.argwhere((reference_array > 0) | (test_array > 0))
    if len(kji) and np.any(reference_array):
        box = tuple(slice(lo, hi + 1) for lo, hi in zip(kji.min(0), kji.max(0)))
        ref = reference_array[box]
        _, nearest = ndimage.distance_transform_edt(ref == 0, sampling=np.asarray(spacing, float)[::-1],
                                                    return_indices=True)
        target, own = ref[tuple(nearest)], test_array[box]
        if groups is not None:
            codes = {}  # each group as a small integer
            group = np.array([codes.setdefault(groups(v), len(codes)) if v else -1
                              for v in range(int(max(own.max(), ref.max())) + 1)])
            target = np.where(group[own] == group[target], own, target)
        relabelled[box] = np.where(own > 0, target, 0)
    if not images:
        return relabelled
    image = sitk.GetImageFromArray(relabelled)
    image.CopyInformation(test)
    return image


def success(dices, threshold: float = SUCCESS_DICE) -> bool:
    """The study's success criterion: every fragment's Dice exceeds ``threshold`` (0.70)."""
    dices = list(dices.values()) if isinstance(dices, dict) else list(dices)
    return bool(dices) and all(d > threshold for d in dices)


def _union_box(boxes):
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    return tuple(slice(min(b[d].start for b in boxes), max(b[d].stop for b in boxes))
                 for d in range(len(boxes[0])))
