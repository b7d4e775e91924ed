"""3D-2D registration: splatted DRRs, gradient orientation, the geometry and body steps on a small
simulated scene with known truth, register_files and its guidance, bad input."""

import json
from dataclasses import replace

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.logic import io
from fracture_reduction.logic import registration as reg
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, compose, invert, rigid_matrix
from fracture_reduction.logic.projection import (CArmGeometry, bin_pixels, fluoroscopy_image, hu_to_attenuation,
                                                 line_integrals, nominal_view, simulate_fluoroscopy)
from fracture_reduction.logic.simulation.anatomy import reference_labels
from fracture_reduction.logic.timing import StageTimer

# Small and fast: 2 mm labels, a 160 x 160 detector of 1.92 mm, two pyramid levels, small populations.
FAST = reg.RegistrationSettings(levels=(reg.Level(1, 4.0, 24, 4.0, 4.0, 25), reg.Level(1, 2.0, 20, 1.0, 1.0, 25)),
                                geometry_sigma_mm=6.0, geometry_sigma_deg=1.5, refine_geometry=None,
                                geometry_searches=(reg.GeometrySearch(), reg.GeometrySearch("gc")))
MOTION = [3.0, -4.0, 2.5, 0.03, -0.02, 0.035]           # right innominate: preoperative -> intraoperative
PLACEMENT = [5.0, -3.0, 4.0, 0.012, -0.015, 0.01]       # C-arm placement error about the isocentre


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


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The reference pelvis at 2 mm as PENGWIN fragments (sacrum 1, left 11, right innominate 21), the
    right innominate moved by MOTION, seen in AP and inlet views (160 x 160 px of 1.92 mm) from a C-arm
    placed with the error PLACEMENT; files written as a case would hold them."""
    folder = tmp_path_factory.mktemp("scene")
    atlas = reference_labels()
    grid = sitk.Resample(atlas, [s // 2 for s in atlas.GetSize()], sitk.Transform(), sitk.sitkNearestNeighbor,
                         atlas.GetOrigin(), [2.0] * 3, atlas.GetDirection(), 0, atlas.GetPixelID())
    array = sitk.GetArrayFromImage(grid)
    pengwin = np.select([array == 1, array == 2, array == 3], [1, 21, 11], 0).astype(np.uint8)
    labels = sitk.GetImageFromArray(pengwin)
    labels.CopyInformation(grid)
    centroid = reg.sample_body(labels, [21], 4.0).centroid
    motion = rigid_matrix(MOTION, centroid)
    still, fragment = [sitk.Cast(mask, sitk.sitkFloat32) * reg.BONE_ATTENUATION for mask in (
        (labels > 0) & (labels != 21), labels == 21)]
    isocenter = reg.sample_body(labels, [1, 11, 21], 4.0).centroid
    views, truths = [], []
    rng = np.random.default_rng(0)
    for name in ("ap", "inlet"):
        nominal = nominal_view(name, isocenter, shape=(160, 160), pixel_size_mm=1.92)
        true = nominal.moved(rigid_matrix(PLACEMENT, isocenter))
        # the fragment moved by M seen from C looks as the unmoved one seen from C moved by M^-1
        integrals = line_integrals(still, true, 2.0) + line_integrals(fragment, true.moved(invert(motion)), 2.0)
        image = simulate_fluoroscopy(integrals + 1.0, 1e5, rng)
        io.write_image(folder / f"{name}.mha", fluoroscopy_image(image, true))
        nominal.save(folder / f"{name}_geometry.json")
        views.append((str(folder / f"{name}.mha"), str(folder / f"{name}_geometry.json")))
        truths.append(true)
    io.write_image(folder / "labels.nii.gz", labels)
    plan = rigid_matrix([-6.0, 2.0, -1.0, -0.05, 0.02, 0.0], centroid)  # preoperative -> planned
    (folder / "plan").mkdir()
    io.write_json(folder / "plan" / "plan.json", {"fragments": [
        {"label": 1, "bone": "sacrum", "matrix": np.eye(4).tolist()},
        {"label": 11, "bone": "left_innominate", "matrix": np.eye(4).tolist()},
        {"label": 21, "bone": "right_innominate", "matrix": plan.tolist()}]})
    return {"folder": folder, "labels": labels, "views": views, "truths": truths, "motion": motion,
            "centroid": centroid, "plan": plan}


@pytest.fixture(scope="module")
def registered(scene):
    out = reg.register_files(scene["folder"] / "labels.nii.gz", scene["views"], scene["folder"] / "reg",
                             plan_dir=scene["folder"] / "plan", settings=FAST)
    return json.loads((out / "registration.json").read_text())


def test_splatted_drr_matches_ray_cast_drr(phantom):
    ct, labels = phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(96, 96), pixel_size_mm=2.4)
    contrast = sitk.Cast(labels > 0, sitk.sitkFloat32) * (hu_to_attenuation(ct) - hu_to_attenuation(0.0))
    reference = line_integrals(contrast, geometry)
    body = reg.sample_body(labels, [1, 2], 1.5, ct, rim=False)  # the labels alone, as the reference
    splatted = reg.splat_drrs([body], np.eye(4)[None, None], geometry.projection_matrix, geometry.shape, geometry.pixel_size)[0]
    blurred = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(reference), 1.0))
    smooth_splat = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(splatted), 1.0))
    assert np.corrcoef(blurred.ravel(), smooth_splat.ravel())[0, 1] > 0.98
    assert smooth_splat.sum() == pytest.approx(blurred.sum(), rel=0.05)


def test_samples_sit_at_the_voxels_mean_position(phantom):
    _, labels = phantom
    fine, coarse = reg.sample_body(labels, [1], 1.5), reg.sample_body(labels, [1], 6.0)
    assert len(coarse.points) < len(fine.points) / 30
    np.testing.assert_allclose(coarse.centroid, fine.centroid, atol=1e-3)
    assert coarse.weights.sum() == pytest.approx(fine.weights.sum(), rel=1e-5)
    assert fine.volume_ml == coarse.volume_ml == pytest.approx(30 * 20 * 30 * 1.5 ** 3 / 1000)  # the block of label 1


def test_body_takes_its_partial_volume_rim_from_the_ct(phantom):
    ct, labels = phantom
    label_array = sitk.GetArrayFromImage(labels)
    one = label_array == 1
    rim = ndimage.binary_dilation(one) & ~one  # the voxels sharing a face with label 1
    values = sitk.GetArrayFromImage(ct)
    values[rim] = 350.0  # half bone, as a partial-volume voxel just outside the label
    rimmed = sitk.GetImageFromArray(values)
    rimmed.CopyInformation(ct)
    plain, body = reg.sample_body(labels, [1], 1.5, ct, rim=False), reg.sample_body(labels, [1], 1.5, rimmed)
    contrast = hu_to_attenuation(350.0) - hu_to_attenuation(0.0)
    assert body.weights.sum() - plain.weights.sum() == pytest.approx(contrast * rim.sum() * 1.5 ** 3, rel=1e-4)
    # another label's voxels are its own, and a cleft voxel touching both labels is neither's rim
    other = rim & (np.arange(rim.shape[2]) < 30)
    label_array[other] = 2
    relabelled = sitk.GetImageFromArray(label_array)
    relabelled.CopyInformation(labels)
    shared = reg.sample_body(relabelled, [1], 1.5, rimmed)
    own_rim = rim & ~ndimage.binary_dilation(other)
    assert 0 < own_rim.sum() < (rim & ~other).sum()
    assert shared.weights.sum() - plain.weights.sum() == pytest.approx(contrast * own_rim.sum() * 1.5 ** 3, rel=1e-4)
    # not when declined; tissue below water's attenuation adds nothing; a binary DRR has no rim
    assert reg.sample_body(labels, [1], 1.5, rimmed, rim=False).weights.sum() == pytest.approx(plain.weights.sum(), rel=1e-6)
    values[rim] = -100.0
    fat = sitk.GetImageFromArray(values)
    fat.CopyInformation(ct)
    assert reg.sample_body(labels, [1], 1.5, fat).weights.sum() == pytest.approx(plain.weights.sum(), rel=1e-6)
    assert len(reg.sample_body(labels, [1], 1.5).points) == one.sum()


def test_voxel_blocks_lengthen_along_the_depth_the_views_share(phantom):
    ct, labels = phantom  # index axes turned 17 deg about z: j runs 17 deg from the AP ray
    ap = nominal_view("ap", (0.0, 0.0, 0.0), shape=(96, 96), pixel_size_mm=2.4)
    assert reg.depth_axis(labels, [ap]) == 1
    assert reg.depth_axis(labels, [ap, nominal_view("inlet", (0.0, 0.0, 0.0), tilt_deg=15.0)]) == 1
    assert reg.depth_axis(labels, [ap, nominal_view("lao60", (0.0, 0.0, 0.0))]) is None
    cubic = reg.sample_body(labels, [1], 1.5, ct)
    deep = reg.sample_body(labels, [1], 1.5, ct, depth=(1, 2))
    assert len(deep.points) < 0.55 * len(cubic.points)
    assert deep.weights.sum() == pytest.approx(cubic.weights.sum(), rel=1e-6)
    np.testing.assert_allclose(deep.centroid, cubic.centroid, atol=1e-6)
    assert deep.spacing_mm == cubic.spacing_mm == 1.5  # the spacing across the rays sets the smoothing
    coarse = reg.sample_body(labels, [1], 3.0, ct, depth=(1, 2))  # blocks of two voxels already
    np.testing.assert_array_equal(coarse.points, reg.sample_body(labels, [1], 3.0, ct).points)

    fine = nominal_view("ap", (0.0, 0.0, 0.0), shape=(192, 192), pixel_size_mm=1.2)

    def edges(body):  # the DRR's gradient magnitude, smoothed as the registration smooths it
        drr = reg.splat_drrs([body], np.eye(4)[None, None], fine.projection_matrix, fine.shape, fine.pixel_size)[0]
        return np.hypot(*reg._gradients(drr, reg.smoothing_px(body.spacing_mm, fine, body.centroid)))
    reference = edges(cubic)
    difference = np.abs(edges(deep) - reference).sum() / reference.sum()
    across = np.abs(edges(reg.sample_body(labels, [1], 1.5, ct, depth=(2, 2))) - reference).sum() / reference.sum()
    assert difference < 0.05 and across > 5 * difference  # merged along the ray, the edges barely move


def test_sampler_searches_label_boxes_only_and_samples_the_same(phantom):
    ct, labels = phantom
    sampler = reg.Sampler(labels, ct)
    for values, label in (([1], 1), ([2], 2), ([1, 2], None)):
        for spacing, rim in ((3.0, False), (1.5, False), (3.0, True)):  # a body's voxels are found once
            whole = reg.sample_body(labels, values, spacing, ct, label, rim=rim)
            boxed = sampler(values, spacing, label, rim=rim)
            np.testing.assert_array_equal(boxed.points, whole.points)
            np.testing.assert_array_equal(boxed.weights, whole.weights)
    with pytest.raises(InputError, match="no voxels"):
        sampler([7], 3.0)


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
        np.testing.assert_allclose(together[k], single, rtol=1e-5, atol=1e-7)



def test_obstacles_measure_how_much_of_a_body_lies_inside_the_others(phantom):
    """Block 1 as the obstacle: block 2 where it is overlaps nothing; moved onto block 1's centre it lies
    inside but for what sticks out (block 2 spans 25 voxels in y, block 1 only 20; its x and z spans
    fit) and block 1's rim, a grid voxel deep, that does not count."""
    ct, labels = phantom
    sample = reg.Sampler(labels, ct)
    obstacle, moving = sample([1], 1.5), sample([2], 1.5)
    onto = np.eye(4)
    onto[:3, 3] = obstacle.centroid - moving.centroid
    fraction = reg.Obstacles.of([obstacle]).fraction(moving.points, np.stack([np.eye(4), onto]))
    assert fraction[0] < 0.02, fraction
    assert 0.7 < fraction[1] < 0.9, fraction


def _disc_mask(shape):
    """A disc inside the image (each row's mask pixels span part of it), with a few pixels at the borders."""
    rows, cols = np.indices(shape)
    mask = (rows - 20) ** 2 + (cols - 30) ** 2 < 12 ** 2
    mask[5, :3] = mask[30, -2:] = True
    return mask


@pytest.mark.parametrize("masked", ["random", "disc"])
def test_fused_gradient_orientation_equals_the_scipy_formula(masked):
    # GO written out with scipy's Gaussian-derivative filters (reflected borders) and numpy, on random
    # DRRs, a mask reaching the image border (random, or a disc whose rows the kernel filters only in
    # part), and a moving-gradient threshold that removes some pixels
    from scipy import ndimage
    rng = np.random.default_rng(3)
    drrs = ndimage.gaussian_filter(rng.random((7, 41, 57)), (0, 1.5, 1.5)).astype(np.float32)
    mask = rng.random((41, 57)) > 0.6 if masked == "random" else _disc_mask((41, 57))
    fixed = rng.normal(size=(2, 41, 57))
    fixed /= np.hypot(*fixed)
    sigma = 1.7

    def gradient(axis):  # d/d(axis) of the image smoothed along the other axis
        other = -1 if axis == -2 else -2
        smooth = ndimage.gaussian_filter1d(drrs.astype(float), sigma, axis=other, truncate=3.0)
        return ndimage.gaussian_filter1d(smooth, sigma, axis=axis, order=1, truncate=3.0)[:, mask]

    gx, gy = gradient(-1), gradient(-2)
    threshold = np.percentile(np.hypot(gx, gy), 20)
    cos2 = 2 * (gx * fixed[0][mask] + gy * fixed[1][mask]) ** 2 / (gx ** 2 + gy ** 2) - 1
    expected = np.where(gx ** 2 + gy ** 2 > threshold ** 2, cos2, 0.0).sum(axis=1) / mask.sum()
    view = reg.FixedView(None, (0, 0), mask.shape, sigma, fixed[0], fixed[1], mask, moving_threshold=threshold)
    np.testing.assert_allclose(reg.gradient_orientation(view, drrs), expected, atol=2e-6)
    # gradient correlation: numpy's correlation coefficient of the fixed gradients (unit x magnitude) and the DRR's
    magnitude = rng.uniform(0.5, 2.0, mask.shape)
    view = reg.FixedView(None, (0, 0), mask.shape, sigma, fixed[0], fixed[1], mask, moving_threshold=threshold,
                         magnitude=magnitude)
    fixed_components = np.concatenate([fixed[0][mask] * magnitude[mask], fixed[1][mask] * magnitude[mask]])
    expected_gc = [np.corrcoef(fixed_components, np.concatenate([x, y]))[0, 1] for x, y in zip(gx, gy)]
    np.testing.assert_allclose(reg.gradient_correlation(view, drrs), expected_gc, atol=1e-4)
    np.testing.assert_allclose(reg.similarity(view, drrs, "go+gc"), 0.5 * (expected + np.array(expected_gc)), atol=1e-4)


@pytest.mark.parametrize("shape, sigma", [((90, 70), 9.3), ((30, 25), 12.0)])  # the second: taps wider than it
def test_wide_gaussian_equals_scipy_s_filter(shape, sigma):
    from scipy import ndimage
    image = np.random.default_rng(5).random(shape) * 10
    np.testing.assert_allclose(reg._wide_gaussian(image, sigma), ndimage.gaussian_filter(image, sigma, truncate=3.0),
                               rtol=0, atol=1e-12)


def test_window_operations_equal_the_whole_images():
    # the masks, blurs and edges are made on a window around the bodies: the same pixels as on the detector
    rng = np.random.default_rng(0)
    for corner in [(0, 0), (60, 90), (170, 200)]:  # touching the border, inside, across the far border
        image = np.zeros((200, 240), np.float32)
        patch = (slice(corner[0], corner[0] + 35), slice(corner[1], corner[1] + 50))
        image[patch] = rng.random(image[patch].shape) > 0.4
        image = ndimage.gaussian_filter(image, 1.0) * (image > 0)
        mask = image > 0
        sigma = 2.3
        blurred = ndimage.gaussian_filter(image, sigma)
        np.testing.assert_array_equal(
            reg._in_window(image, reg._radius(sigma, 4.0), lambda part: ndimage.gaussian_filter(part, sigma)), blurred)
        np.testing.assert_array_equal(reg._near(mask, 17.5), ndimage.distance_transform_edt(~mask) <= 17.5)
        np.testing.assert_array_equal(reg._in_window(mask, 5, lambda part: ndimage.binary_closing(part, iterations=2)),
                                      ndimage.binary_closing(mask, iterations=2))
        # edges where the image stops abruptly: Canny reads the zeros beyond
        scaled = sitk.GetImageFromArray((image / image.max()).astype(np.float32))
        edges = sitk.GetArrayFromImage(sitk.CannyEdgeDetection(scaled, 0.02, 0.08, [1.0, 1.0])) > 0
        assert edges.sum() > 50
        np.testing.assert_array_equal(reg._edges(image), edges)


def test_gradient_orientation_peaks_at_the_true_pose(phantom):
    ct, labels = phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(128, 128), pixel_size_mm=1.8)
    fixed_image = line_integrals(hu_to_attenuation(ct) * sitk.Cast(labels > 0, sitk.sitkFloat32), geometry)
    fixed_image = fixed_image + np.random.default_rng(1).normal(0, 0.01, fixed_image.shape)
    level = reg.Level(2, 1.5, 10, 1.0, 1.0, 10)
    body = [reg.sample_body(labels, [1, 2], level.sample_mm, ct)]
    view = reg.prepare_view(bin_pixels(fixed_image, level.downsample), geometry, level, reg.RegistrationSettings(),
                            body, np.eye(4)[None])
    shifts = [np.zeros(6), np.array([3.0, 0, 0, 0, 0, 0]), np.array([0, 0, 3.0, 0, 0, 0]),
              np.array([0, 0, 0, 0, np.radians(4), 0])]
    poses = np.stack([rigid_matrix(s, body[0].centroid)[None] for s in shifts])
    scores = reg._score([view], body, poses, [view.projection()], 10)
    assert scores[0] > 0.5
    assert np.all(scores[0] > scores[1:] + 0.02), scores


def test_drr_gradients_take_on_the_image_s_own_blur(phantom):
    """A DRR of point samples is sharper than an X-ray image: at the true pose the DRR's gradients match
    the image's best (GC 1) when they are smoothed by the image's own blur on top of the shared sigma."""
    ct, labels = phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(128, 128), pixel_size_mm=1.8)
    level = reg.Level(1, 1.5, 10, 1.0, 1.0, 10)
    body = [reg.sample_body(labels, [1, 2], level.sample_mm, ct)]
    identity = np.eye(4)[None, None]
    drr = reg.splat_drrs(body, identity, geometry.projection_matrix, geometry.shape, geometry.pixel_size)[0]
    blur_mm = 1.5
    image = ndimage.gaussian_filter(drr, blur_mm * reg.magnification(geometry, body[0].centroid) / geometry.pixel_size)

    def gc(image_blur_mm):
        settings = reg.RegistrationSettings(image_blur_mm=image_blur_mm, highpass_mm=0.0)
        view = reg.prepare_view(image, geometry, level, settings, body, identity[0])
        return reg._score([view], body, identity, [view.projection()], 1, "gc")[0]
    scores = {b: gc(b) for b in (0.0, 0.75, blur_mm, 3.0)}
    assert scores[blur_mm] > 0.99, scores
    assert scores[0.0] < scores[0.75] < scores[blur_mm] and scores[3.0] < scores[blur_mm], scores


@pytest.fixture(scope="module")
def tissue_phantom(phantom):
    """The phantom's blocks in muscle (40 HU), with partial-volume blur and a bar of fat (-100 HU)
    between them: soft tissue that projects as edges beside the bone."""
    ct, labels = phantom
    array = sitk.GetArrayFromImage(ct)
    array[array == 0] = 40.0
    array[8:52, 5:65, 45:49] = -100.0
    array = ndimage.gaussian_filter(array, 0.7)
    blurred = sitk.GetImageFromArray(array.astype(np.float32))
    blurred.CopyInformation(ct)
    return blurred, labels


def test_soft_tissue_and_the_bodies_add_up_to_the_ct(tissue_phantom):
    ct, labels = tissue_phantom
    sampler = reg.Sampler(labels, ct)
    attenuation = sitk.GetArrayFromImage(hu_to_attenuation(ct))
    taken = sum(sampler.voxels_of([v])[1].sum() for v in (1, 2))  # contrast above water, rims included
    assert taken > 0.5 * (attenuation[sitk.GetArrayViewFromImage(labels) > 0] - hu_to_attenuation(0.0)).sum()
    volume = sampler.tissue([[1], [2]])
    np.testing.assert_allclose(sitk.GetArrayViewFromImage(volume).sum() + taken, attenuation.sum(), rtol=1e-5)
    volume = sitk.GetArrayFromImage(sampler.tissue([[1]], [[2]]))
    np.testing.assert_allclose(volume[8:52, 5:65, 46:48], attenuation[8:52, 5:65, 46:48], rtol=1e-6)  # the fat bar stays
    np.testing.assert_allclose(volume[25:35, 25:35, 25:35], hu_to_attenuation(0.0), rtol=1e-6)  # a still body: water
    # the place a moving body left fills with the tissue around it: muscle, on the side away from the fat
    np.testing.assert_allclose(volume[25:35, 30:45, 66:69], hu_to_attenuation(40.0), rtol=1e-2)  # water: -4%


def test_soft_tissue_edges_are_background(tissue_phantom):
    """The fat bar's edges lie beside a moving block's: seen against the still block alone, the fixed
    image keeps them; with the soft tissue's DRR in the background they are explained away and the
    block's DRR matches the image better (GC) at its true pose."""
    ct, labels = tissue_phantom
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(128, 128), pixel_size_mm=1.8)
    image = line_integrals(hu_to_attenuation(ct), geometry)
    level = reg.Level(1, 1.5, 10, 1.0, 1.0, 10)
    # no high-pass: the image's soft tissue is then all in its DRR
    settings = reg.RegistrationSettings(levels=(level,), image_blur_mm=0.0, highpass_mm=0.0)
    sampler = reg.Sampler(labels, ct)
    moving, still = sampler([2], level.sample_mm, 2), sampler([1], level.sample_mm, 1)
    tissue = reg.TissueDRR.cast(sampler.tissue([[1], [2]]), geometry, 1, moving.centroid).at(geometry, 1)
    identity = np.eye(4)[None]

    def gc(background, scale=None):
        view = reg.prepare_view(image, geometry, level, settings, [moving], identity, [still], tissue=background,
                                tissue_scale=scale)
        return reg._score([view], [moving], identity[None], [view.projection()], 1, "gc")[0], view
    (without, plain), (with_tissue, view) = gc(None), gc(tissue)
    assert with_tissue > without + 0.05, (without, with_tissue)
    assert with_tissue > 0.8, with_tissue
    # its scale known (the image is in line integrals here): taken out of the image before the filters
    assert gc(tissue, 1.0)[0] > with_tissue - 0.02, (with_tissue, gc(tissue, 1.0)[0])
    # without still bodies (the geometry step) the scale is fitted with the optimised bodies' DRR: the
    # tissue's DRR alone has their outlines (water against muscle) as edges of the opposite sign
    both = reg.prepare_view(image, geometry, level, settings, [moving, still], np.stack([np.eye(4)] * 2),
                            tissue=tissue)
    assert 0.8 < both.background_scale < 1.2, both.background_scale
    # the image's edges away from both blocks' footprints are the bar's
    blocks = reg._footprint([moving, still], np.stack([np.eye(4)] * 2), geometry)
    away = ~reg._near(blocks, 3.0)[view.offset[1]:view.offset[1] + view.shape[0],
                                   view.offset[0]:view.offset[0] + view.shape[1]]
    before, after = plain.magnitude[away].sum(), view.magnitude[away].sum()
    assert after < 0.3 * before, (before, after)


def test_a_tissue_drr_is_seen_from_a_nearby_geometry(tissue_phantom):
    """Cast once, the soft tissue's DRR is binned for coarser levels and carried to a C-arm moved by the
    geometry step's last corrections (1 mm, 0.3 deg) with a small error next to the motion's own."""
    ct, labels = tissue_phantom
    sampler = reg.Sampler(labels, ct)
    volume = sampler.tissue([[1]], [[2]])
    geometry = nominal_view("ap", (0.0, 0.0, 0.0), shape=(128, 128), pixel_size_mm=1.8)
    center = sampler([1, 2], 3.0).centroid
    tissue = reg.TissueDRR.cast(volume, geometry, 1, center)
    np.testing.assert_allclose(tissue.at(geometry, 1), tissue.image, atol=1e-5)
    np.testing.assert_allclose(tissue.at(geometry, 2), bin_pixels(tissue.image, 2), atol=1e-5)
    moved = geometry.moved(rigid_matrix([1.0, 0.0, -0.8, 0.0, np.radians(0.3), 0.0], center))
    truth = line_integrals(volume, moved, step_mm=2.0)
    inside = (slice(20, 108), slice(20, 108))  # away from the volume's outline
    error = np.abs(tissue.at(moved, 1) - truth)[inside].mean()
    unmoved = np.abs(tissue.image - truth)[inside].mean()
    assert error < 0.25 * unmoved, (error, unmoved)


def test_geometry_step_recovers_the_c_arm_placement(scene, registered):
    labels = scene["labels"]
    points = reg.sample_body(labels, [1, 11], 4.0).points.astype(float)
    for (_, geometry_path), true, solved in zip(scene["views"], scene["truths"], registered["views"]):
        nominal, solved = CArmGeometry.load(geometry_path), CArmGeometry.from_dict(solved)
        before = np.linalg.norm(nominal.project(points) - true.project(points), axis=1).mean() * true.pixel_size
        after = np.linalg.norm(solved.project(points) - true.project(points), axis=1).mean() * true.pixel_size
        assert before > 8.0
        assert after < 3.0, (before, after)  # mm at the detector: about a pixel


def test_geometry_search_keeps_the_best_of_several_starts(scene):
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    nominal = [CArmGeometry.load(path) for _, path in scene["views"]]
    one_level = replace(FAST, levels=FAST.levels[:1])

    def final_go(settings):
        scores = {}
        reg.solve_geometries(reg.Sampler(scene["labels"]), [reg.image_pyramid(i, settings) for i in images], nominal,
                             [1, 11], [21], settings, StageTimer(), scores)
        return [scores[f"geometry_{k}_1x"][1] for k in range(len(images))]

    # the second start searches with the seed a single search of seed 1000 would use
    first, second = final_go(one_level), final_go(replace(one_level, seed=1000))
    assert first != second
    np.testing.assert_allclose(final_go(replace(one_level, geometry_searches=(reg.GeometrySearch(starts=2),))),
                               np.maximum(first, second))


def test_a_geometry_searched_by_gc_is_recorded_by_its_go(scene):
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    nominal = [CArmGeometry.load(path) for _, path in scene["views"]]
    settings = replace(FAST, levels=FAST.levels[:1], geometry_searches=(reg.GeometrySearch("gc"),))
    sample, pyramids, scores = reg.Sampler(scene["labels"]), [reg.image_pyramid(i, settings) for i in images], {}
    solved, _ = reg.solve_geometries(sample, pyramids, nominal, [1, 11], [21], settings, StageTimer(), scores)
    body, views = reg._reference_views(sample, pyramids, nominal, settings.levels[0], settings, [1, 11], [21])
    for k, view in enumerate(views):
        # GO of the bones still, seen from the solved C-arm: the same as the bones moved by its inverse
        at_start, at_solved = (reg._score([view], body, np.eye(4)[None, None], [view.projection(g)], 25)[0]
                               for g in (nominal[k], solved[k]))
        gc_at_solved = reg._score([view], body, np.eye(4)[None, None], [view.projection(solved[k])], 25, "gc")[0]
        np.testing.assert_allclose(scores[f"geometry_{k}_1x"], (at_start, at_solved), rtol=1e-5)
        assert at_solved > at_start and abs(gc_at_solved - at_solved) > 0.01


def test_body_searches_keep_the_best_by_the_first_similarity(scene):
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    views = list(zip(images, [CArmGeometry.load(path) for _, path in scene["views"]]))
    one_level = replace(FAST, levels=FAST.levels[:1])

    def solved(searches):
        result = reg.register(scene["labels"], views, [1, 11], settings=replace(one_level, body_searches=searches))
        return result.poses[21], result.scores["body_21_1x"][1]

    (gc_pose, gc_value), (go_pose, _) = solved((("gc",),)), solved((("go",),))
    assert not np.allclose(gc_pose, go_pose)
    both_pose, both_value = solved((("gc", "go"),))
    # the same GC search ran, so the pick is at least as good by GC's objective, and is one of the two
    assert both_value >= gc_value - 1e-9
    assert np.allclose(both_pose, gc_pose) or np.allclose(both_pose, go_pose)


def test_small_fragments_are_searched_again_with_a_wider_step(scene, monkeypatch):
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    views = list(zip(images, [CArmGeometry.load(path) for _, path in scene["views"]]))
    settings = replace(FAST, body_searches=(("gc",),), small_fragment_sigma=(1.5, 3.0))
    runs, search = [], reg.solve_rigid

    def spied(views, bodies, initial, level, settings, sigma_mm, sigma_deg, *rest, **named):
        solved = search(views, bodies, initial, level, settings, sigma_mm, sigma_deg, *rest, **named)
        if bodies[0].label == 21 and level.sample_mm == settings.levels[-1].sample_mm:  # the last level
            runs.append(((sigma_mm, sigma_deg), level.max_generations, solved))
        return solved
    monkeypatch.setattr(reg, "solve_rigid", spied)
    reg.register(scene["labels"], views, [1, 11], settings=replace(settings, small_fragment_ml=0.0))
    assert [(sigma, generations) for sigma, generations, _ in runs] == [((1.0, 1.0), 25)]  # not small: one search
    runs.clear()
    result = reg.register(scene["labels"], views, [1, 11], settings=replace(settings, small_fragment_ml=1e6))
    # the two searches run concurrently, so they may finish in either order
    assert sorted((sigma, generations) for sigma, generations, _ in runs) == [((1.0, 1.0), 60), ((1.5, 3.0), 60)]
    best = max((solved for _, _, solved in runs), key=lambda solved: solved[1])
    np.testing.assert_allclose(result.poses[21], best[0][0])  # the better of the two by GC is kept


def test_concurrent_searches_give_the_results_of_one_after_the_other(scene, monkeypatch):
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    views = list(zip(images, [CArmGeometry.load(path) for _, path in scene["views"]]))
    settings = replace(FAST, levels=FAST.levels[:1], small_fragment_ml=1e6)  # a body searched twice
    monkeypatch.setattr(reg.numba.config, "NUMBA_NUM_THREADS", 2)
    together = reg.register(scene["labels"], views, [1, 11], settings=settings)
    monkeypatch.setattr(reg.numba.config, "NUMBA_NUM_THREADS", 1)
    alone = reg.register(scene["labels"], views, [1, 11], settings=settings)
    # Equal to rounding, not to the bit: on a znver5 machine (session 33) about one run in seven gave
    # poses 0.002 mm and 3e-5 (rotation entries) apart, the source not yet found (notes of that session)
    np.testing.assert_allclose(together.poses[21][:3, :3], alone.poses[21][:3, :3], atol=1e-3)
    np.testing.assert_allclose(together.poses[21][:3, 3], alone.poses[21][:3, 3], atol=0.05)
    for concurrent, sequential in zip(together.geometries, alone.geometries):
        np.testing.assert_allclose(concurrent.projection_matrix, sequential.projection_matrix, rtol=1e-4, atol=1e-6)
    assert together.scores.keys() == alone.scores.keys()
    for name in together.scores:
        np.testing.assert_allclose(together.scores[name], alone.scores[name], rtol=1e-3, atol=1e-6)


def test_penalties_grow_with_the_motion_beyond_the_bound(phantom):
    ct, labels = phantom
    body = reg.sample_body(labels, [1], 3.0, ct)
    shift = np.eye(4)
    shift[:3, 3] = [30.0, 0.0, 0.0]
    turn = rigid_matrix([0, 0, 0, np.radians(30.0), 0, 0], body.centroid)
    poses = np.stack([np.eye(4), shift, turn, compose(shift, turn)])[:, None]
    settings = reg.RegistrationSettings()
    # 30 mm against 25 mm: 0.2; 30 deg against 15 deg: 1.0; both add up
    np.testing.assert_allclose(reg.penalties(poses, [body], settings, (25.0, 15.0)), [0.0, 0.2, 1.0, 1.2], atol=1e-6)
    np.testing.assert_allclose(reg.penalties(poses, [body], settings), 0.0)


def test_known_pose_recovered(scene, registered):
    fragments = {f["label"]: f for f in registered["fragments"]}
    assert set(fragments) == {1, 11, 21}
    np.testing.assert_allclose(fragments[1]["matrix"], np.eye(4))
    estimate = np.array(fragments[21]["matrix"])
    error = reg.registration_error(estimate, scene["motion"], scene["centroid"],
                                   [t.view_direction for t in scene["truths"]])
    assert error["translation_mm"] <= 2.0, error
    assert error["rotation_deg"] <= 2.0, error
    assert fragments[21]["reliable"]


def test_projection_distance_error(scene, registered):
    true = scene["truths"][0]
    points = reg.sample_body(scene["labels"], [21], 8.0).points
    assert reg.projection_distance_error(points, scene["motion"], scene["motion"], true, true) == 0.0
    shifted = compose(rigid_matrix([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), scene["motion"])  # 2 mm superior: in-plane
    pde = reg.projection_distance_error(points, shifted, scene["motion"], true, true)
    assert 2.0 < pde < 2.0 * 1.1 / 0.5  # magnified by between 1 and source-detector / source-object
    solved = CArmGeometry.from_dict(registered["views"][0])
    estimate = np.array({f["label"]: f for f in registered["fragments"]}[21]["matrix"])
    assert reg.projection_distance_error(points, estimate, scene["motion"], solved, true) < 3.0


def test_register_files_writes_guidance_consistent_with_the_registration(scene, registered):
    folder = scene["folder"] / "reg"
    guidance = {g["label"]: g for g in registered["guidance"]}
    poses = {f["label"]: np.array(f["matrix"]) for f in registered["fragments"]}
    # the reference bones keep the identity, so G(n) = T(n) @ inverse(T_3D2D(n))
    np.testing.assert_allclose(guidance[21]["matrix"], compose(scene["plan"], invert(poses[21])), atol=1e-6)
    # with the true intraoperative pose, the guidance moves the fragment from there to the plan
    expected = compose(scene["plan"], invert(scene["motion"]))
    current = apply_transform(scene["motion"], scene["centroid"])[0]
    expected_shift = apply_transform(expected, current)[0] - current
    assert np.linalg.norm(np.array(guidance[21]["translation_mm"]) - expected_shift) < 2.5
    np.testing.assert_allclose(guidance[1]["translation_mm"], 0.0, atol=1e-6)
    assert registered["seconds"] > 0 and registered["guidance_seconds"] < 0.2
    for name in ("ap", "inlet"):
        png = sitk.ReadImage(str(folder / f"overlay_{name}.png"))
        assert png.GetSize() == (160, 160) and png.GetNumberOfComponentsPerPixel() == 3
    with pytest.raises(InputError, match="already exists"):
        reg.register_files(scene["folder"] / "labels.nii.gz", scene["views"], folder, settings=FAST)


def test_single_view_registration(scene):
    labels = scene["labels"]
    (image_path, _), true = scene["views"][0], scene["truths"][0]
    image = sitk.GetArrayFromImage(sitk.ReadImage(image_path))
    settings = replace(FAST, geometry_sigma_mm=1.0, geometry_sigma_deg=0.3)  # the true geometry is given
    result = reg.register(labels, [(image, true)], [1, 11], None, settings)
    error = reg.registration_error(result.poses[21], scene["motion"], scene["centroid"], [true.view_direction])
    assert error["views"][0]["in_plane_mm"] < 2.0, error  # one view sees depth and tilt poorly


def test_known_geometry_is_kept_and_checked(scene):
    """A calibrated C-arm: the given geometries stay as they are, the fragment is solved at them, and a
    geometry that does not show the reference bones where they are is flagged, not trusted."""
    labels, truths = scene["labels"], scene["truths"]
    images = [sitk.GetArrayFromImage(sitk.ReadImage(path)) for path, _ in scene["views"]]
    settings = replace(FAST, known_geometry=True)
    result = reg.register(labels, list(zip(images, truths)), [1, 11], None, settings)
    assert result.geometries == truths
    error = reg.registration_error(result.poses[21], scene["motion"], scene["centroid"], [t.view_direction for t in truths])
    assert error["translation_mm"] <= 1.5 and error["rotation_deg"] <= 1.5, error
    assert result.reliable[1] and result.reliable[11]
    isocenter = reg.sample_body(labels, [1, 11, 21], 4.0).centroid
    wrong = [t.moved(rigid_matrix([25.0, 0.0, 15.0, 0.0, 0.0, 0.1], isocenter)) for t in truths]
    result = reg.register(labels, list(zip(images, wrong)), [1, 11], None, settings)
    assert result.geometries == wrong
    assert not result.reliable[1] and any("geometry unreliable" in w for w in result.warnings)


def test_bad_input(scene, tmp_path):
    folder = scene["folder"]
    labels, views = folder / "labels.nii.gz", scene["views"]
    with pytest.raises(InputError, match="expected a 2D image"):
        reg.register_files(labels, [(labels, views[0][1])], tmp_path / "a", settings=FAST)
    broken = tmp_path / "broken.json"
    record = json.loads(open(views[0][1]).read())
    del record["source"]
    broken.write_text(json.dumps(record))
    with pytest.raises(InputError, match="missing field 'source'"):
        reg.register_files(labels, [(views[0][0], broken)], tmp_path / "b", settings=FAST)
    with pytest.raises(InputError, match="expected a 3D image"):
        reg.register_files(views[0][0], views, tmp_path / "c", settings=FAST)
    with pytest.raises(InputError, match="does not exist|not found|no such"):
        reg.register_files(tmp_path / "absent.nii.gz", views, tmp_path / "d", settings=FAST)
    assert not any(tmp_path.glob("[abcd]"))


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


def test_a_fragment_the_images_do_not_show_is_flagged_unreliable(scene):
    """Fluoroscopy of the still bones only: the search finds nothing to explain for the fragment, so its
    own GO ends below the threshold and the registration says so rather than reporting a pose."""
    labels, truths = scene["labels"], scene["truths"]
    still = sitk.Cast((labels > 0) & (labels != 21), sitk.sitkFloat32) * reg.BONE_ATTENUATION
    rng = np.random.default_rng(1)
    images = [simulate_fluoroscopy(line_integrals(still, true, 2.0) + 1.0, 1e5, rng) for true in truths]
    result = reg.register(labels, list(zip(images, truths)), [1, 11], None, replace(FAST, known_geometry=True))
    assert result.reliable[1] and result.reliable[11]
    start, final = result.scores["fragment_21"]
    assert final < FAST.reliable_go and not result.reliable[21], (start, final)
    assert any(w.startswith("fragment 21: registration unreliable") for w in result.warnings)


def test_reliability_needs_a_good_final_score_above_the_start_and_inside_the_bound():
    settings = reg.RegistrationSettings()
    bodies = {label: reg.Body(label, np.zeros((1, 3), np.float32), np.ones(1, np.float32), np.zeros(3))
              for label in (21, 22, 23, 24, 25)}
    far = np.eye(4)
    far[:3, 3] = [0.95 * settings.max_translation_mm, 0.0, 0.0]
    result = reg.RegistrationResult([], {21: np.eye(4), 22: np.eye(4), 23: np.eye(4), 24: np.eye(4), 25: far},
                                    dict.fromkeys(bodies, True),
                                    scores={"fragment_21": (0.25, 0.15), "fragment_22": (0.35, 0.30),
                                            "fragment_23": (0.10, 0.40), "fragment_25": (0.10, 0.40)})
    reg._judge_fragments(result, bodies, settings)
    # 21 ends too low, 22 ends lower than it started, 24 was in no view, 25 sits at the motion bound
    assert result.reliable == {21: False, 22: False, 23: True, 24: False, 25: False}
