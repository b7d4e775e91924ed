"""Bones, label conventions and the shipped reference pelvis (subject 2007_5028 of gias3.examples)."""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic.errors import InputError
from fracture_reduction.resources import resource_path

# Healthy-atlas labels, CTPelvic1K convention.
SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE = 1, 2, 3
BONE_NAMES = {SACRUM: "sacrum", RIGHT_INNOMINATE: "right_innominate", LEFT_INNOMINATE: "left_innominate"}
BONE_LABELS = {name: label for label, name in BONE_NAMES.items()}

# Fragment labels, PENGWIN convention: the tens say the bone.
FRAGMENT_BASE = {SACRUM: 1, LEFT_INNOMINATE: 11, RIGHT_INNOMINATE: 21}


def bone_of_fragment(label: int) -> int:
    """Atlas bone label (1 sacrum, 2 right, 3 left innominate) of a PENGWIN fragment label."""
    if 1 <= label <= 10:
        return SACRUM
    if 11 <= label <= 20:
        return LEFT_INNOMINATE
    if 21 <= label <= 30:
        return RIGHT_INNOMINATE
    raise InputError(f"fragment label {label} is outside the PENGWIN ranges 1-10, 11-20, 21-30")


def reference_labels() -> sitk.Image:
    """The reference pelvis as a 1 mm label map (CTPelvic1K labels, LPS, origin near the pelvis centre)."""
    return sitk.ReadImage(str(resource_path("pelvis_reference_labels.nii.gz")))


def signed_distance(mask: sitk.Image) -> sitk.Image:
    """Signed Euclidean distance (mm) to the mask's boundary: negative inside, positive outside."""
    return sitk.SignedMaurerDistanceMap(mask, insideIsPositive=False, squaredDistance=False,
                                        useImageSpacing=True)


def bone_signed_distances(labels: sitk.Image, margin_mm: float = 12.0) -> dict[int, sitk.Image]:
    """Per bone, the signed distance map on a crop of ``labels`` around that bone (plus ``margin_mm``)."""
    array = sitk.GetArrayFromImage(labels)
    spacing = np.array(labels.GetSpacing())
    distances = {}
    for label in BONE_NAMES:
        kji = np.argwhere(array == label)
        if len(kji) == 0:
            raise ValueError(f"label map holds no voxel of {BONE_NAMES[label]} (label {label})")
        pad = np.ceil(margin_mm / spacing).astype(int)
        lower = np.maximum(kji.min(0)[::-1] - pad, 0)
        upper = np.minimum(kji.max(0)[::-1] + pad + 1, labels.GetSize())
        crop = sitk.RegionOfInterest(labels == label, (upper - lower).tolist(), lower.tolist())
        distances[label] = sitk.Cast(signed_distance(crop), sitk.sitkFloat32)
    return distances


def centroids(labels: sitk.Image, values=tuple(BONE_NAMES)) -> dict[int, np.ndarray]:
    """LPS centroid (mm) of each label value present in ``labels``."""
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(labels)
    return {value: np.array(stats.GetCentroid(value)) for value in values if stats.HasLabel(value)}
