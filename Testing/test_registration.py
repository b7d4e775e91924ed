"""3D-2D registration building blocks: splatted DRRs, gradient orientation, guidance algebra."""

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic.geometry import apply_transform, compose, invert, rigid_matrix
from fracture_reduction.logic.projection import hu_to_attenuation, line_integrals, nominal_view
from fracture_reduction.logic import registration as reg


@pytest.fixture(scope="module")
def phantom():
    """A CT of two bony blocks in water, 1.5 mm voxels, oblique direction, and its label map."""
    from scipy.spatial.transform import Rotation
    ct = np.zeros((60, 70, 80), np.float32)
    labels = np.zeros(ct.shape, np.uint8)
    labels[15:45, 20:40, 15:45] = 1
    labels[20:40, 25:50, 50:70] = 2
    ct[labels > 0] = 700.0
    ct[22:38, 25:35, 20:40] = 1500.0  # an inner dense bar, so the body has internal edges
    images = []
    for array in (ct, labels):
        image = sitk.GetImageFromArray(array)
        image.SetSpacing((1.5, 1.5, 1.5))
        image.SetOrigin((-60.0, -50.0, -45.0))
        image.SetDirection(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix().ravel().tolist())
        images.append(image)
    return images


def test_splatted_drr_matches_ray_cast_drr(phantom):
    ct, labels = phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(96, 96), pixel_size_mm=2.4)
    bone_only = hu_to_attenuation(ct) * sitk.Cast(labels > 0, sitk.sitkFloat32)  # HU 0 outside would be water
    reference = line_integrals(bone_only, geometry)
    body = reg.sample_body(labels, [1, 2], 1.5, ct)
    splatted = reg.splat_drrs([body], np.eye(4)[None, None], geometry.projection_matrix, geometry.shape, geometry.pixel_size)[0]
    blurred = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(reference), 1.0))
    smooth_splat = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(splatted), 1.0))
    assert np.corrcoef(blurred.ravel(), smooth_splat.ravel())[0, 1] > 0.98
    assert smooth_splat.sum() == pytest.approx(blurred.sum(), rel=0.05)


def test_population_drrs_equal_one_by_one(phantom):
    ct, labels = phantom
    geometry = nominal_view("inlet", (0.0, 0.0, 0.0), shape=(48, 48), pixel_size_mm=4.8)
    bodies = [reg.sample_body(labels, [v], 3.0, ct, v) for v in (1, 2)]
    rng = np.random.default_rng(0)
    poses = np.stack([np.stack([rigid_matrix(rng.normal(0, [3, 3, 3, 0.05, 0.05, 0.05]), b.centroid) for b in bodies])
                      for _ in range(5)])
    together = reg.splat_drrs(bodies, poses, geometry.projection_matrix, geometry.shape, geometry.pixel_size)
    for k in range(5):
        single = sum(reg.splat_drrs([b], poses[k:k + 1, i:i + 1], geometry.projection_matrix, geometry.shape, geometry.pixel_size)[0]
                     for i, b in enumerate(bodies))
        np.testing.assert_allclose(together[k], single, rtol=1e-6, atol=1e-9)


def test_gradient_orientation_peaks_at_the_true_pose(phantom):
    ct, labels = phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(128, 128), pixel_size_mm=1.8)
    fixed_image = line_integrals(hu_to_attenuation(ct) * sitk.Cast(labels > 0, sitk.sitkFloat32), geometry)
    fixed_image = fixed_image + np.random.default_rng(1).normal(0, 0.01, fixed_image.shape)
    settings = reg.RegistrationSettings()
    level = reg.Level(2, 1.5, 10, 1.0, 1.0, 10)
    view = reg.prepare_view(fixed_image, geometry, level, settings)
    body = [reg.sample_body(labels, [1, 2], level.sample_mm, ct)]
    view.moving_threshold = reg._moving_threshold(view, body, settings)
    shifts = [np.zeros(6), np.array([3.0, 0, 0, 0, 0, 0]), np.array([0, 0, 3.0, 0, 0, 0]),
              np.array([0, 0, 0, 0, np.radians(4), 0])]
    poses = np.stack([rigid_matrix(s, body[0].centroid)[None] for s in shifts])
    scores = reg._score([view], body, poses, [view.geometry.projection_matrix], settings.smoothing_px)
    assert scores[0] > 0.5
    assert np.all(scores[0] > scores[1:] + 0.02), scores


def test_guidance_brings_the_fragment_from_its_intraoperative_pose_to_the_plan():
    centroid = np.array([60.0, 10.0, -20.0])
    dislocation = rigid_matrix([8.0, -5.0, 6.0, 0.1, -0.05, 0.08], centroid)  # healthy -> preoperative
    preop_centroid = apply_transform(dislocation, centroid)[0]
    intraoperative = rigid_matrix([-3.0, 2.0, -2.0, -0.04, 0.02, -0.03], preop_centroid)
    plan = invert(dislocation)  # a perfect plan
    remaining = reg.guidance(intraoperative, plan)
    np.testing.assert_allclose(compose(remaining, intraoperative, dislocation), np.eye(4), atol=1e-12)
    terms = reg.guidance_terms(intraoperative, plan, preop_centroid)
    current = apply_transform(intraoperative, preop_centroid)[0]
    np.testing.assert_allclose(terms["translation_mm"], centroid - current, atol=1e-3)
    # the reference bone moved too (patient motion): the plan moves with it
    patient = rigid_matrix([5.0, 0.0, 0.0, 0.0, 0.0, 0.05], (0.0, 0.0, 0.0))
    moved_remaining = reg.guidance(compose(patient, intraoperative), plan, patient)
    np.testing.assert_allclose(compose(moved_remaining, patient, intraoperative, dislocation), patient, atol=1e-12)


def test_registration_error_splits_in_and_out_of_plane():
    truth = rigid_matrix([1.0, 2.0, 3.0, 0.0, 0.0, 0.0])
    estimate = compose(rigid_matrix([0.0, 4.0, 3.0, 0.0, 0.0, 0.0]), truth)
    error = reg.registration_error(estimate, truth, np.zeros(3), [np.array([0.0, -1.0, 0.0])])
    assert error["translation_mm"] == pytest.approx(5.0)
    assert error["views"][0]["out_of_plane_mm"] == pytest.approx(4.0)
    assert error["views"][0]["in_plane_mm"] == pytest.approx(3.0)
