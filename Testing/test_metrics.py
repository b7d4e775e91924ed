"""Segmentation metrics against hand-computed cases."""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.distance import cdist

from fracture_reduction.logic import metrics
from fracture_reduction.logic.errors import InputError


def _cubes(shift: int = 2):
    """Two 10-voxel cubes, the second shifted by ``shift`` voxels along x (the last array axis)."""
    a = np.zeros((20, 20, 24), bool)
    b = np.zeros_like(a)
    a[5:15, 5:15, 5:15] = True
    b[5:15, 5:15, 5 + shift:15 + shift] = True
    return a, b


def _brute_force(a, b, spacing):
    """Surface distances by all pairs of surface-voxel centres (independent of the distance transform)."""
    def surface(mask):
        padded = np.pad(mask, 1)
        core = padded[1:-1, 1:-1, 1:-1]
        inner = core.copy()
        for axis in range(3):
            for step in (-1, 1):
                inner &= np.roll(padded, step, axis)[1:-1, 1:-1, 1:-1]
        return np.argwhere(core & ~inner) * np.asarray(spacing)[::-1]
    pa, pb = surface(a), surface(b)
    d = cdist(pa, pb)
    pooled = np.concatenate([d.min(1), d.min(0)])
    return pooled.max(), np.percentile(pooled, 95)


def test_offset_cubes_isotropic():
    a, b = _cubes(2)
    assert metrics.dice(a, b) == pytest.approx(2 * 10 * 10 * 8 / 2000)  # 0.8
    hd, hd95 = metrics.hausdorff(a, b)
    assert hd == pytest.approx(2.0)  # the x faces are two voxels apart
    assert hd95 == pytest.approx(_brute_force(a, b, (1, 1, 1))[1])


def test_offset_cubes_anisotropic_spacing():
    a, b = _cubes(2)
    spacing = (1.5, 0.8, 2.5)  # (x, y, z) mm, as sitk.Image.GetSpacing()
    hd, hd95 = metrics.hausdorff(a, b, spacing)
    assert hd == pytest.approx(2 * 1.5)  # shift of 2 voxels along x, 1.5 mm each
    expected_hd, expected_hd95 = _brute_force(a, b, spacing)
    assert hd == pytest.approx(expected_hd)
    assert hd95 == pytest.approx(expected_hd95)


def test_single_voxels():
    a = np.zeros((3, 6, 6), bool)
    b = np.zeros_like(a)
    a[1, 0, 0] = True
    b[1, 4, 3] = True  # (x, y) offset (3, 4) voxels -> 5 mm at unit spacing
    assert metrics.dice(a, b) == 0.0
    assert metrics.hausdorff(a, b) == pytest.approx((5.0, 5.0))
    assert metrics.hausdorff(a, a) == (0.0, 0.0)
    assert metrics.hausdorff(a, np.zeros_like(a)) == (float("inf"), float("inf"))


def test_evaluate_images_per_fragment_and_success():
    a, b = _cubes(2)
    reference = np.zeros(a.shape, np.uint8)
    test = np.zeros(a.shape, np.uint8)
    reference[a] = 11
    test[b] = 11
    reference[1:3, 1:3, 1:3] = 21
    test[1:3, 1:3, 1:3] = 21
    images = []
    for array in (reference, test):
        image = sitk.GetImageFromArray(array)
        image.SetSpacing((1.5, 0.8, 2.5))
        images.append(image)
    result = metrics.evaluate(*images)
    assert set(result["fragments"]) == {11, 21}
    assert result["fragments"][11]["dice"] == pytest.approx(0.8)
    assert result["fragments"][11]["hausdorff_mm"] == pytest.approx(3.0)
    assert result["fragments"][21]["dice"] == 1.0
    assert result["success"]
    assert result["min_dice"] == pytest.approx(0.8)
    # a fragment missing from the segmentation: Dice 0, infinite Hausdorff, failure
    test[a | b] = 0
    missing = metrics.evaluate(reference, test, spacing=(1.5, 0.8, 2.5))
    assert missing["fragments"][11]["dice"] == 0.0
    assert missing["fragments"][11]["hausdorff_mm"] == float("inf")
    assert not missing["success"]


def test_success_threshold_is_strict():
    assert metrics.success([0.9, 0.71])
    assert not metrics.success([0.9, 0.70])
    assert not metrics.success([])


def test_grids_must_match():
    one = sitk.Image(4, 4, 4, sitk.sitkUInt8)
    other = sitk.Image(4, 4, 5, sitk.sitkUInt8)
    with pytest.raises(InputError, match="grid differs"):
        metrics.evaluate(one, other)


def test_reference_labels_keep_only_the_boundary_error():
    """Two touching fragments swapped in part, plus bone added beside one: relabelled, the swap is gone
    and the added voxels take the nearest fragment's label; the image keeps its spacing."""
    reference = np.zeros((12, 12, 20), np.uint8)
    reference[2:10, 2:10, 2:10] = 11
    reference[2:10, 2:10, 10:18] = 12
    test = reference.copy()
    test[2:10, 2:10, 8:12] = 12             # the contact moved two voxels into 11
    test[5, 5, 18] = 11                     # added bone beside 12, labelled 11
    test[0, 5, 5] = 11                      # added bone 2 voxels above 11 (y, z at 1 mm)
    test[2:10, 2:10, 2] = 0                 # a face of 11 missed
    spacing = (3.0, 1.0, 1.0)

    def image(array):
        result = sitk.GetImageFromArray(array)
        result.SetSpacing(spacing)
        return result
    relabelled = metrics.with_reference_labels(image(reference), image(test))
    assert relabelled.GetSpacing() == spacing
    array = sitk.GetArrayFromImage(relabelled)
    expected = reference.copy()
    expected[2:10, 2:10, 2] = 0
    expected[5, 5, 18] = 12
    expected[0, 5, 5] = 11
    np.testing.assert_array_equal(array, expected)
    # scored, the separation error is gone (11 keeps 320 of its 512 voxels, plus 2 added) and the
    # boundary's is left
    assert metrics.evaluate(reference, test, spacing)["fragments"][11]["dice"] == pytest.approx(
        2 * 320 / (512 + 322))
    scores = metrics.evaluate(image(reference), relabelled)["fragments"]
    assert scores[11]["dice"] == pytest.approx(2 * 448 / (512 + 449))
    assert scores[12]["dice"] == pytest.approx(2 * 512 / (512 + 513))
    assert scores[11]["hausdorff_mm"] == pytest.approx(3.0)  # the missed face, one x voxel of 3 mm


def test_reference_groups_keep_the_separation_within_each_group():
    """Three fragments, 11 and 12 of one bone and 21 of another: 12 took part of 11, and 21 part of 12.
    With the bones as groups, only the swap across bones is undone."""
    reference = np.zeros((6, 6, 24), np.uint8)
    reference[1:5, 1:5, 1:8], reference[1:5, 1:5, 8:16], reference[1:5, 1:5, 16:23] = 11, 12, 21
    test = reference.copy()
    test[1:5, 1:5, 6:8] = 12       # within the bone
    test[1:5, 1:5, 14:16] = 21     # across bones
    by_bone = metrics.with_reference_labels(reference, test, groups=lambda label: label // 10)
    expected = reference.copy()
    expected[1:5, 1:5, 6:8] = 12
    np.testing.assert_array_equal(by_bone, expected)
    np.testing.assert_array_equal(metrics.with_reference_labels(reference, test), reference)
