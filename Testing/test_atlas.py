"""The synthetic atlas generator: determinism, admissible poses, CT and labels on one grid."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.simulation import atlas as atlas_module
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM

COARSE = atlas_module.AtlasParameters(spacing_mm=2.0, margin_mm=20.0)


@pytest.fixture(scope="module")
def reference():
    return atlas_module.prepare_reference()


@pytest.fixture(scope="module")
def subject(reference):
    return atlas_module.generate_subject(reference, 3, 7, COARSE)


def test_generation_is_deterministic_for_a_seed(reference, subject):
    again = atlas_module.generate_subject(reference, 3, 7, COARSE)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(again["labels"]), sitk.GetArrayFromImage(subject["labels"]))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(again["ct"]), sitk.GetArrayFromImage(subject["ct"]))
    other = atlas_module.generate_subject(reference, 4, 7, COARSE, with_ct=False)
    assert not np.array_equal(other["record"]["poses"]["sacrum"]["matrix"], subject["record"]["poses"]["sacrum"]["matrix"])


def test_subject_has_three_bones_with_admissible_joints(subject):
    labels = sitk.GetArrayFromImage(subject["labels"])
    assert set(np.unique(labels)) == {0, SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE}
    for joint, measure in subject["record"]["joints"].items():
        assert measure["overlap_fraction"] <= COARSE.max_overlap_fraction, joint
    assert io.same_grid(subject["labels"], subject["ct"])


def test_left_and_right_shapes_are_not_mirror_images(reference):
    rng = np.random.default_rng(0)
    left = atlas_module.draw_deformation(reference.distances[LEFT_INNOMINATE], COARSE, rng)
    right = atlas_module.draw_deformation(reference.distances[RIGHT_INNOMINATE], COARSE, rng)
    assert not np.allclose(np.abs(left.GetParameters()[:50]), np.abs(right.GetParameters()[:50]))


def test_pose_spread_matches_the_study_measurements(reference):
    """Source study section 3.2.1: innominates vary by 1-3 deg, the sacrum by up to 5 deg in the
    sagittal plane (about the left-right axis), relative to the rest of the pelvis."""
    rng = np.random.default_rng(1)
    poses = [atlas_module.draw_poses(reference, COARSE, rng) for _ in range(300)]

    def relative_rotation_sd(a, b):
        return np.array([np.degrees(_rotvec(p[a] @ np.linalg.inv(p[b]))) for p in poses]).std(0)

    for innominate in (LEFT_INNOMINATE, RIGHT_INNOMINATE):
        sacrum = relative_rotation_sd(SACRUM, innominate)
        assert 3.0 < sacrum[0] < 6.0 and sacrum[1:].max() < 2.5, sacrum
    between_innominates = relative_rotation_sd(LEFT_INNOMINATE, RIGHT_INNOMINATE)
    assert 0.8 < between_innominates.min() and between_innominates.max() < 3.5, between_innominates


def _rotvec(matrix):
    from scipy.spatial.transform import Rotation
    linear = matrix[:3, :3] / np.cbrt(np.linalg.det(matrix[:3, :3]))
    return Rotation.from_matrix(linear).as_rotvec()


def test_synthetic_ct_intensities(subject):
    ct = sitk.GetArrayFromImage(subject["ct"]).astype(float)
    labels = sitk.GetArrayFromImage(subject["labels"])
    bone = labels > 0
    assert 200 < np.median(ct[bone]) < 900
    assert np.percentile(ct[bone], 95) > 700
    soft = ~ndimage_dilate(bone, 3) & (ct > -300)
    assert -80 < np.median(ct[soft]) < 80
    assert (ct < -900).any()  # air around the body
    # A single threshold does not reproduce the bones.
    threshold = ct > 200
    dice = 2 * np.count_nonzero(threshold & bone) / (np.count_nonzero(threshold) + np.count_nonzero(bone))
    assert dice < 0.95


def test_truth_holds_every_voxel_that_the_ct_shows_at_least_half_bone():
    """A plate two voxels thick beside a thick block, through the atlas' own distances: the plate's
    signed distance is 0 throughout (its voxels are all boundary), the CT shows it at half bone, and the
    truth must hold it too, while keeping the soft tissue out."""
    from fracture_reduction.logic.simulation.anatomy import signed_distance
    from fracture_reduction.logic.simulation.ct import synthesize_ct
    mask = np.zeros((40, 40, 40), np.uint8)
    mask[10:30, 10:30, 8:18] = 1   # a block, 10 voxels thick
    mask[10:30, 10:30, 24:26] = 1  # a plate, 2 voxels thick, 6 voxels of tissue away from it
    image = sitk.GetImageFromArray(mask)
    distance = sitk.GetArrayFromImage(signed_distance(image)).astype(np.float32)
    assert np.all(distance[10:30, 10:30, 24:26] == 0)
    labels = atlas_module.labels_from_distances({SACRUM: distance})
    np.testing.assert_array_equal(labels == SACRUM, mask == 1)
    ct = sitk.GetArrayFromImage(synthesize_ct({SACRUM: distance}, image, np.random.default_rng(0))).astype(float)
    plate = ct[12:28, 12:28, 24:26]
    assert np.median(plate) > 500  # what the truth calls bone, the CT shows as bone
    assert np.median(ct[12:28, 12:28, 20]) < 150  # the tissue between plate and block


def ndimage_dilate(mask, iterations):
    from scipy import ndimage
    return ndimage.binary_dilation(mask, iterations=iterations)


def test_generate_atlas_writes_folder_and_atlas_json(tmp_path):
    folder = atlas_module.generate_atlas(tmp_path / "atlas", subjects=2, seed=3, params=COARSE, workers=1)
    atlas = atlas_module.load_atlas(folder)
    assert [s["name"] for s in atlas["subjects"]] == ["subject_000", "subject_001"]
    for record in atlas["subjects"]:
        labels, ct = io.read_image(record["labels"]), io.read_image(record["ct"])
        assert io.same_grid(labels, ct)
        for bone in BONE_NAMES.values():
            assert np.asarray(record["poses"][bone]["matrix"]).shape == (4, 4)
    assert json.loads((folder / "atlas.json").read_text())["generator_version"] == atlas_module.GENERATOR_VERSION


def test_bad_atlas_arguments(tmp_path):
    with pytest.raises(InputError, match="at least one subject"):
        atlas_module.generate_atlas(tmp_path / "a", subjects=0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no atlas.json"):
        atlas_module.load_atlas(tmp_path / "empty")
    with pytest.raises(InputError, match="does not exist"):
        atlas_module.load_atlas(tmp_path / "missing")
