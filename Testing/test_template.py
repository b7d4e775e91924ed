"""The adaptive template (issue 5): build, persistence, psi, the pose model's posterior, Eq. (8b), bad input.

A 6-subject 2 mm atlas and a 4 mm template with short registrations keep this file near a minute; the
accuracy figures on the 40-subject atlas are in benchmarks/bench_template.py.
"""

import json
import shutil

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import atlas_import, io
from fracture_reduction.logic import template as tm
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, invert, rigid_matrix, transform_error, voxel_centers
from fracture_reduction.logic.simulation import atlas as atlas_module
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM
from fracture_reduction.logic.metrics import dice

FAST = tm.RegistrationSettings(similarity_iterations=60, bspline_iterations=60, bspline_resolutions=2, samples=2048)
SPACING = 4.0


@pytest.fixture(scope="module")
def atlas_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("atlas") / "atlas"
    atlas_module.generate_atlas(folder, subjects=6, seed=1, with_ct=False, workers=1,
                                params=atlas_module.AtlasParameters(spacing_mm=2.0, margin_mm=20.0))
    return folder


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("registrations")


@pytest.fixture(scope="module")
def built(atlas_dir, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("templates") / "template"
    tm.build_template(atlas_dir, out, spacing_mm=SPACING, cache_dir=cache, settings=FAST, workers=1)
    return out


@pytest.fixture(scope="module")
def template(built):
    return tm.load_template(built)


def _copy_atlas(atlas_dir, folder):
    shutil.copytree(atlas_dir, folder)
    return folder


# --- build and persistence ------------------------------------------------------------------------------

def test_template_folder_is_versioned_and_loads_without_the_atlas(built, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(built, moved)
    meta = json.loads((moved / "template.json").read_text())
    assert meta["format"] == tm.FORMAT and meta["version"] == tm.FORMAT_VERSION
    names = {p.name for p in moved.iterdir()}
    for bone in BONE_NAMES.values():
        assert {f"{bone}_reference.nii.gz", f"{bone}_shape.npz"} <= names
    assert "pose_model.npz" in names and set(meta["files"]) == names - {"template.json"}
    assert [m["name"] for m in meta["provenance"]["members"]] == [f"subject_{k:03d}" for k in range(6)]
    assert all(len(m["sha256"]) == 64 for m in meta["provenance"]["members"])
    template = tm.load_template(moved)
    assert template.bones == (SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE)
    for model in template.shapes.values():
        m = model.modes.shape[1]
        assert 1 <= m <= 5 and model.variance_explained >= 0.95
        assert model.modes.shape[0] == model.mean.shape[0] == 3 * model.grid.nodes
        np.testing.assert_allclose(model.modes.T @ model.modes, np.eye(m), atol=1e-8)
        assert np.all(np.diff(model.eigenvalues) <= 0)
    assert template.pose.member_vectors.shape == (6, 21)


def test_leave_one_out_reuses_cached_registrations(atlas_dir, cache, built, tmp_path):
    out = tm.build_template(atlas_dir, tmp_path / "loo", exclude=[3], spacing_mm=SPACING, cache_dir=cache,
                            settings=FAST, workers=1)
    meta = json.loads((out / "template.json").read_text())
    assert meta["provenance"]["registrations_computed"] == 0
    assert meta["provenance"]["registrations_cached"] == 4
    assert meta["provenance"]["excluded"] == [3]
    assert "subject_003" not in [m["name"] for m in meta["provenance"]["members"]]
    assert meta["seconds"]["total"] < 10


def test_members_on_other_grids_are_resampled_not_rejected(atlas_dir, cache, template, tmp_path):
    from scipy.spatial.transform import Rotation
    folder = _copy_atlas(atlas_dir, tmp_path / "atlas")
    path = folder / "subject_004_labels.nii.gz"
    labels = io.read_image(path)
    grid = sitk.Image([int(n * 0.9) for n in labels.GetSize()], sitk.sitkUInt8)
    grid.SetSpacing((2.2, 1.9, 2.1))
    grid.SetDirection(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix().ravel().tolist())
    center = np.array(labels.TransformContinuousIndexToPhysicalPoint([(n - 1) / 2 for n in labels.GetSize()]))
    half = np.array(grid.GetDirection()).reshape(3, 3) @ (np.array(grid.GetSize()) * np.array(grid.GetSpacing()) / 2)
    grid.SetOrigin((center - half).tolist())
    sitk.WriteImage(sitk.Resample(labels, grid, sitk.Transform(), sitk.sitkNearestNeighbor, 0), str(path))
    out = tm.build_template(folder, tmp_path / "template", spacing_mm=SPACING, cache_dir=cache, settings=FAST,
                            workers=1)
    meta = json.loads((out / "template.json").read_text())
    assert meta["provenance"]["registrations_computed"] == 1  # only the changed member
    other = tm.load_template(out)
    # the resampled member's poses are the original member's, up to resampling of its label map
    difference = other.pose.member_vectors[4] - template.pose.member_vectors[4]
    assert np.abs(difference.reshape(3, 7)[:, :3]).max() < 1.5
    assert np.degrees(np.abs(difference.reshape(3, 7)[:, 3:6]).max()) < 1.5


def test_bad_atlases_stop_with_clear_messages(atlas_dir, cache, tmp_path):
    with pytest.raises(InputError, match="at least 5"):
        tm.build_template(atlas_dir, tmp_path / "few", exclude=[0, 1], cache_dir=cache, settings=FAST)
    with pytest.raises(InputError, match="--exclude 9"):
        tm.build_template(atlas_dir, tmp_path / "bad", exclude=[9], cache_dir=cache, settings=FAST)
    folder = _copy_atlas(atlas_dir, tmp_path / "atlas")
    path = folder / "subject_002_labels.nii.gz"
    labels = io.read_image(path)
    sitk.WriteImage(sitk.ChangeLabel(labels, {LEFT_INNOMINATE: 0}), str(path))
    with pytest.raises(InputError, match=r"subject_002.*left innominate|subject_002.*left_innominate"):
        tm.build_template(folder, tmp_path / "missing", spacing_mm=SPACING, cache_dir=cache, settings=FAST)
    with pytest.raises(InputError, match="no atlas.json"):
        tm.build_template(tmp_path, tmp_path / "none", cache_dir=cache, settings=FAST)


def test_damaged_or_other_version_templates_are_refused(built, tmp_path):
    with pytest.raises(InputError, match="already exists"):
        tm.build_template(built.parent, built)  # refuses before reading anything
    version = tmp_path / "version"
    shutil.copytree(built, version)
    meta = json.loads((version / "template.json").read_text())
    meta["version"] = 99
    (version / "template.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="version 99"):
        tm.load_template(version)
    damaged = tmp_path / "damaged"
    shutil.copytree(built, damaged)
    data = (damaged / "pose_model.npz").read_bytes()
    (damaged / "pose_model.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="damaged"):
        tm.load_template(damaged)
    with pytest.raises(InputError, match="no template.json"):
        tm.load_template(tmp_path)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "template.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        tm.load_template(tmp_path / "junk")


# --- psi (Eqs. 3-4) ------------------------------------------------------------------------------------

def test_bspline_matches_simpleitk(template):
    model = template.shapes[RIGHT_INNOMINATE]
    rng = np.random.default_rng(0)
    coefficients = model.mean + model.modes @ rng.normal(0, np.sqrt(model.eigenvalues))
    transform = sitk.BSplineTransform(3, 3)
    g = model.grid
    transform.SetFixedParameters([*g.size, *g.origin, *g.spacing, *g.direction])
    transform.SetParameters(coefficients.tolist())
    lower = np.array(g.origin) + 2 * np.array(g.spacing)
    upper = np.array(g.origin) + (np.array(g.size) - 3) * np.array(g.spacing)
    x = rng.uniform(lower, upper, (200, 3))
    expected = np.array([transform.TransformPoint(p.tolist()) for p in x]) - x
    np.testing.assert_allclose(tm.bspline_matrix(g, x) @ tm.coefficient_columns(coefficients, g.nodes), expected,
                               atol=1e-9)
    field = tm.bspline_field(g, coefficients, model.reference_origin, model.reference_spacing, model.reference.shape)
    nodes = voxel_centers(tm.psi_reference_image(template, RIGHT_INNOMINATE))[::37]
    np.testing.assert_allclose(field.reshape(-1, 3)[::37],
                               tm.bspline_matrix(g, nodes) @ tm.coefficient_columns(coefficients, g.nodes), atol=1e-9)
    with pytest.raises(ValueError, match="not all finite"):
        tm.bspline_matrix(g, np.vstack([x[:3], [np.nan, 0.0, 0.0]]))


def test_psi_points_agree_with_the_image_and_have_exact_jacobians(template):
    model = template.shapes[LEFT_INNOMINATE]
    grid = tm.reference_grid(template, LEFT_INNOMINATE, 3.0)
    v = 0.5 * model.bounds / 3 * np.cos(np.arange(len(model.bounds)))
    image = tm.psi_image(template, LEFT_INNOMINATE, v, grid)
    distance = sitk.GetArrayFromImage(image)
    inside = distance < 0
    assert 0.5 < inside.sum() * 27.0 / ((sitk.GetArrayFromImage(tm.psi_reference_image(template, LEFT_INNOMINATE))
                                         < 0).sum() * SPACING ** 3) < 1.5
    points = voxel_centers(grid)[np.abs(distance.ravel()) < 5][::7]
    sampler = tm.prepare_points(template, LEFT_INNOMINATE, points)
    values, jacobian = tm.psi_points(sampler, v, jacobian=True)
    # psi_at / psi_image tabulate the displacement on the reference grid: ~0.01 mm from the exact sum
    np.testing.assert_allclose(values, tm.psi_at(template, LEFT_INNOMINATE, v, points), atol=0.05)
    np.testing.assert_allclose(values, distance.ravel()[np.abs(distance.ravel()) < 5][::7], atol=0.05)
    step = 1e-4
    for k in range(min(3, len(v))):
        dv = np.zeros_like(v)
        dv[k] = step
        numeric = (tm.psi_points(sampler, v + dv) - tm.psi_points(sampler, v - dv)) / (2 * step)
        smooth = np.abs(numeric - jacobian[:, k]) < 1e-3  # trilinear: kinks where a point crosses a voxel face
        assert smooth.mean() > 0.97
    mask, mask_jacobian = tm.psi_points(sampler, v, jacobian=True, kind="mask")
    assert np.all((mask > 0) & (mask < 1)) and np.allclose(mask < 0.5, values > 0)
    # the point version moves with a pose: psi in a subject's space at T p equals psi at p
    pose = rigid_matrix([5.0, -3.0, 2.0, 0.05, 0.0, -0.03], model.centroid)
    moved = tm.prepare_points(template, LEFT_INNOMINATE, apply_transform(pose, points), pose)
    np.testing.assert_allclose(tm.psi_points(moved, v), values, atol=1e-6)


def test_fitting_the_ssm_to_a_member_beats_the_mean_shape(template, atlas_dir):
    labels = io.read_image(atlas_dir / "subject_003_labels.nii.gz")
    bone = RIGHT_INNOMINATE
    fit = tm.fit_to_labels(template, bone, labels, FAST)
    truth = sitk.GetArrayFromImage(labels).ravel() == bone
    points = voxel_centers(labels)
    fitted = tm.psi_at(template, bone, fit["v"], points, fit["pose"]) < 0
    mean = tm.psi_at(template, bone, None, points, fit["mean_shape_pose"]) < 0
    assert dice(fitted, truth) > dice(mean, truth)
    assert dice(fitted, truth) > 0.85
    assert np.all(np.abs(fit["v"]) <= template.shapes[bone].bounds + 1e-9)


# --- the template image (Eq. 8b) -----------------------------------------------------------------------

def test_template_image_is_the_sum_of_posed_bones(template):
    grid = tm.template_grid(template, spacing=5.0)
    image = sitk.GetArrayFromImage(tm.template_image(template, grid))
    labels = sitk.GetArrayFromImage(tm.label_map(template, grid))
    assert set(np.unique(labels)) == {0, SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE}
    assert abs(image.sum() - (labels > 0).sum()) < 0.1 * (labels > 0).sum()
    shift = np.array([10.0, 0.0, 0.0])
    poses = {SACRUM: rigid_matrix([*shift, 0, 0, 0])}
    moved = sitk.GetArrayFromImage(tm.label_map(template, grid, poses=poses))
    centroid = voxel_centers(grid, labels == SACRUM).mean(0)
    moved_centroid = voxel_centers(grid, moved == SACRUM).mean(0)
    np.testing.assert_allclose(moved_centroid - centroid, shift, atol=1.5)
    points = voxel_centers(grid)[::50]
    np.testing.assert_allclose(tm.template_points(template, points, poses=poses),
                               sitk.GetArrayFromImage(tm.template_image(template, grid, poses=poses)).ravel()[::50])


# --- the pose model (Eqs. 5-7) -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def drawn_poses():
    """40 subjects' per-bone poses drawn by the atlas generator (no images), and points on each bone."""
    reference = atlas_module.prepare_reference()
    labels = sitk.GetArrayFromImage(reference.labels)
    rng = np.random.default_rng(0)
    points = []
    for bone in tm.BONES:
        inside = voxel_centers(reference.labels, labels == bone)
        points.append(inside[rng.choice(len(inside), tm.POSE_POINTS, replace=False)])
    draws = [atlas_module.draw_poses(reference, atlas_module.AtlasParameters(), rng) for _ in range(40)]
    return np.array([[d[b] for b in tm.BONES] for d in draws]), points


def _pose_error(estimate, truth, centroid):
    point = apply_transform(truth, centroid)[0]
    error = transform_error(estimate @ invert(truth), point)
    return error["translation_mm"], error["rotation_deg"]


def test_hidden_innominate_pose_is_inferred_better_than_the_mean(drawn_poses):
    similarities, points = drawn_poses
    errors, baseline = [], []
    for held_out in range(0, 40, 2):
        keep = [a for a in range(40) if a != held_out]
        pose, mean_poses = tm.build_pose_model(similarities[keep], points)
        truth = {b: similarities[held_out, k] @ invert(mean_poses[k]) for k, b in enumerate(tm.BONES)}
        for hidden in (RIGHT_INNOMINATE, LEFT_INNOMINATE):
            observed = {b: truth[b] for b in tm.BONES if b != hidden}
            centroid = pose.centroids[pose.bones.index(hidden)]
            estimate = tm.infer_poses(pose, observed)
            errors.append(_pose_error(estimate.matrices[hidden], truth[hidden], centroid))
            baseline.append(_pose_error(tm.mean_configuration(pose, observed)[hidden], truth[hidden], centroid))
            assert np.all(np.abs(estimate.v) <= 3 * np.sqrt(estimate.eigenvalues) + 1e-9)
    errors, baseline = np.mean(errors, 0), np.mean(baseline, 0)
    assert errors[0] < 0.7 * baseline[0], (errors, baseline)
    assert errors[1] < baseline[1] + 0.3, (errors, baseline)
    assert errors[0] < 3.0 and errors[1] < 2.5, errors


def test_inference_follows_a_rigid_motion_of_the_subject(drawn_poses):
    similarities, points = drawn_poses
    pose, mean_poses = tm.build_pose_model(similarities[1:], points)
    observed = {SACRUM: similarities[0, 0] @ invert(mean_poses[0]),
                RIGHT_INNOMINATE: similarities[0, 1] @ invert(mean_poses[1])}
    motion = rigid_matrix([40.0, -25.0, 300.0, 0.3, -0.2, 0.5], [0, 0, 0])  # a scanner far away
    here = tm.infer_poses(pose, observed)
    there = tm.infer_poses(pose, {b: motion @ m for b, m in observed.items()})
    np.testing.assert_allclose(there.matrices[LEFT_INNOMINATE], motion @ here.matrices[LEFT_INNOMINATE], atol=1e-5)
    assert there.matrices[SACRUM] is not None and np.allclose(there.matrices[SACRUM], motion @ observed[SACRUM])


def test_posterior_limits(drawn_poses):
    similarities, points = drawn_poses
    pose, mean_poses = tm.build_pose_model(similarities, points, variance=1.0, noise_mm=1e-4)
    member = {b: similarities[5, k] @ invert(mean_poses[k]) for k, b in enumerate(tm.BONES)}
    estimate = tm.infer_poses(pose, member)  # everything observed, no noise: the model reproduces its member
    for k, bone in enumerate(tm.BONES):
        t, r = _pose_error(estimate.model_matrices[bone], member[bone], pose.centroids[k])
        assert t < 0.05 and r < 0.05
    prior = tm.infer_poses(pose, {})
    for bone, matrix in tm.mean_configuration(pose).items():
        np.testing.assert_allclose(prior.matrices[bone], matrix, atol=1e-9)
    # Eq. (6) and its inverse
    v = np.sqrt(pose.eigenvalues) * np.linspace(-1, 1, len(pose.eigenvalues))
    matrices = tm.spm_matrices(pose, v)
    vectors = tm.pose_vector(pose, matrices)
    np.testing.assert_allclose(np.concatenate([vectors[b] for b in pose.bones]), pose.mean + pose.modes @ v, atol=1e-9)
    with pytest.raises(InputError, match="not in the template"):
        tm.infer_poses(pose, {7: np.eye(4)})


def test_template_pose_model_reports_sd_per_bone(template, built):
    meta = json.loads((built / "template.json").read_text())
    sd = meta["pose_model"]["sd"]
    assert set(sd) == set(BONE_NAMES.values())
    assert all(0 < value < 20 for bone in sd.values() for value in bone["translation_mm"])
    assert template.pose.sigma2 > 0


# --- atlas import --------------------------------------------------------------------------------------

def test_totalsegmentator_masks_become_an_atlas(atlas_dir, tmp_path):
    subjects = []
    for k in (0, 1):
        labels = io.read_image(atlas_dir / f"subject_{k:03d}_labels.nii.gz")
        folder = tmp_path / f"case{k}" / ("segmentations" if k else "")
        folder.mkdir(parents=True, exist_ok=True)
        for name, label in atlas_import.TOTALSEGMENTATOR_MASKS.items():
            sitk.WriteImage(sitk.Cast(labels == label, sitk.sitkUInt8), str(folder / f"{name}.nii.gz"))
        sitk.WriteImage(sitk.Cast(labels == 0, sitk.sitkUInt8), str(folder / "vertebrae_L5.nii.gz"))
        subjects.append(tmp_path / f"case{k}")
    out = atlas_import.import_totalsegmentator(subjects, tmp_path / "atlas")
    atlas = atlas_module.load_atlas(out)
    assert [s["name"] for s in atlas["subjects"]] == ["case0", "case1"]
    for k, subject in enumerate(atlas["subjects"]):
        original = sitk.GetArrayFromImage(io.read_image(atlas_dir / f"subject_{k:03d}_labels.nii.gz"))
        np.testing.assert_array_equal(sitk.GetArrayFromImage(io.read_image(subject["labels"])), original)
    (subjects[0] / "hip_left.nii.gz").unlink()
    with pytest.raises(InputError, match="hip_left"):
        atlas_import.import_totalsegmentator(subjects, tmp_path / "atlas2")


def test_a_folder_of_label_maps_is_indexed_as_an_atlas(atlas_dir, tmp_path):
    folder = tmp_path / "own"
    folder.mkdir()
    for k in range(3):
        shutil.copy(atlas_dir / f"subject_{k:03d}_labels.nii.gz", folder / f"case{k}_labels.nii.gz")
    atlas_import.index_label_maps(folder)
    atlas = atlas_module.load_atlas(folder)
    assert [s["name"] for s in atlas["subjects"]] == ["case0", "case1", "case2"]
