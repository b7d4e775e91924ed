import numpy as np
import pytest
import scipy.linalg
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from fracture_reduction.logic import geometry as g
from fracture_reduction.logic.errors import InputError


def _hat(b):
    r = b[3:6]
    algebra = np.zeros((4, 4))
    algebra[:3, :3] = b[6] * np.eye(3) + np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    algebra[:3, 3] = b[:3]
    return algebra


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-4, 0.5, 2.0, np.pi - 1e-6, np.pi - 1e-3])
def test_sim3_exp_matches_matrix_exponential_and_log_inverts_it(angle):
    rng = np.random.default_rng(int(angle * 1e3) + 7)
    axis = rng.normal(size=3)
    b = np.concatenate([rng.normal(0, 20, 3), axis / np.linalg.norm(axis) * angle, [rng.normal(0, 0.1)]])
    matrix = g.sim3_exp(b)
    np.testing.assert_allclose(matrix, scipy.linalg.expm(_hat(b)), atol=1e-9)
    np.testing.assert_allclose(g.sim3_log(matrix), b, atol=1e-7)


def test_sim3_log_at_exactly_180_degrees_round_trips():
    rotation = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = 1.1 * rotation
    matrix[:3, 3] = [5, -3, 2]
    b = g.sim3_log(matrix)
    assert np.isclose(np.linalg.norm(b[3:6]), np.pi)
    np.testing.assert_allclose(g.sim3_exp(b), matrix, atol=1e-9)


def test_sim3_batched_equals_single():
    b = np.random.default_rng(3).normal(0, 0.3, size=(5, 7))
    batch = g.sim3_exp(b)
    for row, matrix in zip(b, batch):
        np.testing.assert_allclose(g.sim3_exp(row), matrix, atol=1e-12)
    np.testing.assert_allclose(g.sim3_log(batch), b, atol=1e-9)


def test_compose_and_invert():
    rng = np.random.default_rng(4)
    a = g.rigid_matrix(rng.normal(0, [10, 10, 10, 0.5, 0.5, 0.5]), center=[1, 2, 3])
    b = g.similarity_matrix(1.2, [0.1, -0.2, 0.3], [4, 5, 6])
    points = rng.normal(0, 50, (20, 3))
    np.testing.assert_allclose(g.apply_transform(g.compose(a, b), points),
                               g.apply_transform(a, g.apply_transform(b, points)), atol=1e-9)
    np.testing.assert_allclose(g.compose(b, g.invert(b)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.invert(np.stack([a, b])), np.stack([np.linalg.inv(a), np.linalg.inv(b)]),
                               atol=1e-12)


def test_rigid_matrix_rotates_about_center_and_params_round_trip():
    center = np.array([10.0, -20.0, 30.0])
    params = np.array([1.0, 2.0, 3.0, 0.2, -0.1, 0.3])
    matrix = g.rigid_matrix(params, center)
    np.testing.assert_allclose(g.apply_transform(matrix, center)[0], center + params[:3], atol=1e-12)
    np.testing.assert_allclose(g.rigid_params(matrix, center), params, atol=1e-12)
    stack = g.rigid_matrix(np.stack([params, -params]), center)
    np.testing.assert_allclose(stack[0], matrix)


def test_point_mapping_matches_simpleitk():
    matrix = g.similarity_matrix(0.9, [0.3, 0.2, -0.5], [12, -7, 3], center=[5, 5, 5])
    transform = g.affine_transform(matrix)
    points = np.random.default_rng(5).normal(0, 80, (10, 3))
    expected = np.array([transform.TransformPoint(tuple(p)) for p in points])
    np.testing.assert_allclose(g.apply_transform(matrix, points), expected, atol=1e-9)


def test_index_to_physical_matches_simpleitk(oblique_image):
    index = np.array([[0, 0, 0], [3.5, 2.0, 7.25], [15, 13, 11]])
    expected = np.array([oblique_image.TransformContinuousIndexToPhysicalPoint(tuple(i)) for i in index])
    np.testing.assert_allclose(g.apply_transform(g.index_to_physical_matrix(oblique_image), index),
                               expected, atol=1e-9)
    np.testing.assert_allclose(g.physical_to_continuous_index(oblique_image, expected), index, atol=1e-9)


def test_resample_image_moves_content_by_the_matrix(oblique_image):
    array = np.zeros((20, 20, 20), np.float32)
    array[5, 6, 7] = 1.0  # (z, y, x) index -> voxel (7, 6, 5)
    image = sitk.GetImageFromArray(array)
    image.SetSpacing((1.0, 1.0, 2.0))
    image.SetDirection(oblique_image.GetDirection())
    source = np.array(image.TransformIndexToPhysicalPoint((7, 6, 5)))
    target_index = (10, 12, 8)
    target = np.array(image.TransformIndexToPhysicalPoint(target_index))
    moved = g.resample_image(image, g.translation_matrix(target - source), interpolator=sitk.sitkNearestNeighbor)
    assert sitk.GetArrayFromImage(moved)[target_index[::-1]] == 1.0
    assert sitk.GetArrayFromImage(moved).sum() == 1.0


def test_transform_error_and_in_plane_split():
    center = np.array([0.0, 50.0, 0.0])
    residual = g.compose(g.translation_matrix([3.0, 4.0, 12.0]), g.rigid_matrix([0, 0, 0, 0, 0, np.radians(2)], center))
    error = g.transform_error(residual, center, view_direction=[0, 0, 1])
    assert error["translation_mm"] == pytest.approx(13.0)
    assert error["rotation_deg"] == pytest.approx(2.0)
    assert error["in_plane_mm"] == pytest.approx(5.0)
    assert error["out_of_plane_mm"] == pytest.approx(12.0)
    assert error["in_plane_deg"] == pytest.approx(2.0)
    assert error["out_of_plane_deg"] == pytest.approx(0.0, abs=1e-9)


def test_anatomical_terms_in_lps():
    center = np.array([80.0, 0.0, 0.0])
    motion = g.rigid_matrix([-5.0, 2.0, 1.0, 0.0, 0.0, np.radians(3.0)], center)
    terms = g.anatomical_terms(motion, center)
    assert terms["translation_mm"] == pytest.approx([-5.0, 2.0, 1.0])
    assert terms["rotation_deg"] == pytest.approx([0.0, 0.0, 3.0])


@pytest.mark.parametrize("bad, reason", [
    (np.diag([1.0, 1.0, 1.1, 1.0]), "not rigid"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "not rigid"),
    (np.eye(3), "4x4"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row"),
])
def test_check_rigid_rejects_non_rigid(bad, reason):
    with pytest.raises(InputError, match=reason):
        g.check_rigid(bad, "plan matrix")
    assert np.array_equal(g.check_rigid(g.rigid_matrix([1, 2, 3, 0.1, 0.2, 0.3])).shape, (4, 4))


def test_mirror_matrix_reflects_across_plane():
    mirror = g.mirror_matrix([1.0, 0.0, 0.0], [2.0, 0.0, 0.0])
    np.testing.assert_allclose(g.apply_transform(mirror, [[5.0, 1.0, 1.0]]), [[-1.0, 1.0, 1.0]])
    assert np.linalg.det(mirror[:3, :3]) == pytest.approx(-1.0)


def test_face_morphology_equals_scipys_default_by_slicing():
    from scipy import ndimage
    rng = np.random.default_rng(3)
    for shape in ((30, 20, 25), (7, 9), (1, 5, 6)):
        mask = rng.random(shape) < 0.5
        np.testing.assert_array_equal(g.face_dilation(mask), ndimage.binary_dilation(mask))
        np.testing.assert_array_equal(g.face_erosion(mask), ndimage.binary_erosion(mask))  # the border erodes
        np.testing.assert_array_equal(g.face_closing(mask, 2), ndimage.binary_closing(mask, iterations=2))
