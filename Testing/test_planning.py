"""Reduction planning (issue 6): the point-sampled Eq. (8) cost, fragment registration, the adaptive plan
recovering a known dislocation, the mirror baseline, the plan folder, bad input.

One held-out subject: subject 0 of the built-in atlas (the shipped template leaves it out) drawn at
2 mm, its left innominate cut into two fragments that are moved by known rigid motions. Short CMA-ES
settings keep the file within about a minute; the full figures are in benchmarks/bench_planning.py.
"""

import json
from dataclasses import replace

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import io, planning
from fracture_reduction.logic import template as tm
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, compose, invert, resample_image, rigid_matrix, rigid_params, \
    transform_error, voxel_centers
from fracture_reduction.logic.simulation.anatomy import LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM
from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_subject, prepare_reference
from fracture_reduction.logic.metrics import dice

FAST = planning.PlanSettings(optimiser=planning.OptimiserSettings(population=24, max_generations=80),
                             pose_optimiser=planning.OptimiserSettings(population=16, sigma_mm=6.0, sigma_deg=4.0,
                                                                       max_generations=60),
                             rounds=1, max_rounds=1)
# [t (mm), rotation vector (rad)] about each fragment's centroid: small for the fragment moved away from
# its bone, as large as the simulator's typical ones (12 mm, 10 deg) for the dislocated bone
SMALL = {12: [-3.0, 4.0, -4.0, -0.05, 0.04, 0.07]}
LARGE = {11: [9.0, -5.0, 6.0, 0.12, -0.10, 0.08], 12: [5.0, 7.0, -7.0, -0.10, 0.08, 0.12]}


@pytest.fixture(scope="module")
def healthy():
    return generate_subject(prepare_reference(), 0, 0, AtlasParameters(spacing_mm=2.0, margin_mm=20.0),
                            with_ct=False)["labels"]


def fractured(healthy, dislocations):
    """(healthy atlas labels, preoperative PENGWIN labels, {label: (dislocation, healthy centroid)}) with
    the left innominate cut transversely, iliac wing (11) above, acetabulum and pubis (12) below, and
    the fragments in ``dislocations`` ({label: rigid 6-vector}) moved."""
    atlas = sitk.GetArrayFromImage(healthy)
    left = atlas == LEFT_INNOMINATE
    cut = np.median(voxel_centers(healthy, left)[:, 2])
    height = (np.arange(atlas.shape[0]) * healthy.GetSpacing()[2] + healthy.GetOrigin()[2])[:, None, None]
    pieces = {11: left & (height >= cut), 12: left & (height < cut)}
    preop = np.where(atlas == SACRUM, 1, 0).astype(np.uint8)
    preop[atlas == RIGHT_INNOMINATE] = 21
    truth = {}
    for label, mask in pieces.items():
        centroid = voxel_centers(healthy, mask).mean(0)
        motion = rigid_matrix(dislocations[label], centroid) if label in dislocations else np.eye(4)
        image = sitk.GetImageFromArray(mask.astype(np.uint8))
        image.CopyInformation(healthy)
        moved = sitk.GetArrayFromImage(resample_image(image, motion, interpolator=sitk.sitkNearestNeighbor)) > 0
        preop[moved & (preop == 0)] = label
        truth[label] = (motion, centroid)
    image = sitk.GetImageFromArray(preop)
    image.CopyInformation(healthy)
    return healthy, image, truth


@pytest.fixture(scope="module")
def case(healthy):
    """Both fragments moved: the left innominate is dislocated."""
    return fractured(healthy, LARGE)


@pytest.fixture(scope="module")
def template():
    return tm.load_template(tm.shipped_template())


@pytest.fixture(scope="module")
def adaptive(case, template):
    return planning.plan(case[1], template, "adaptive", dislocated=["left_innominate"], settings=FAST)


def errors(matrices, truth):
    return {label: transform_error(compose(matrices[label], motion), centroid)
            for label, (motion, centroid) in truth.items()}


# --- the adaptive plan ------------------------------------------------------------------------------

def test_adaptive_plan_recovers_a_fragment_dislocated_from_its_bone(healthy, template):
    """The acetabular fragment moved, the iliac wing still at the sacroiliac joint: the bone is detected
    as not dislocated, the template is fitted to the wing, the other fragment registered to the rest."""
    _, preop, truth = fractured(healthy, SMALL)
    result = planning.plan(preop, template, "adaptive", settings=FAST)
    assert result.dislocated == ()
    error = errors(result.matrices, truth)[12]
    assert error["translation_mm"] <= 3.0 and error["rotation_deg"] <= 3.0, error
    for label in (1, 11, 21):
        np.testing.assert_allclose(result.matrices[label], np.eye(4))
    assert result.seconds < 60 and not result.warnings


def test_adaptive_plan_of_a_dislocated_innominate(adaptive, case, template):
    """Both fragments moved: the bone's target pose comes from the pose model (Eq. 7) and its joints,
    which for this subject errs by ~2.5 mm and ~4.5 deg at the bone (benchmarks/results/planning.md has
    the spread; the innominate's own turn about its sacroiliac-symphysis axis is independent of the
    other bones): the fragments must come back within 6 mm and 6 deg, and most of the way."""
    for label, error in errors(adaptive.matrices, case[2]).items():
        start = transform_error(case[2][label][0], case[2][label][1])
        assert error["translation_mm"] <= 6.0 and error["rotation_deg"] <= 6.0, (label, error)
        assert error["translation_mm"] < 0.5 * start["translation_mm"], (label, error, start)
        assert error["rotation_deg"] < 0.6 * start["rotation_deg"], (label, error, start)
    for label in (1, 21):  # the bones that stay
        np.testing.assert_allclose(adaptive.matrices[label], np.eye(4))
    assert adaptive.dislocated == (LEFT_INNOMINATE,) and len(adaptive.cost) >= 1
    assert adaptive.seconds < 60 and not adaptive.warnings
    # stage 2 within 3 sqrt(lambda) (a round that made the cost worse is undone)
    for bone, v in adaptive.shapes.items():
        assert np.all(np.abs(v) <= template.shapes[bone].bounds + 1e-9)
    assert SACRUM in adaptive.shapes and RIGHT_INNOMINATE in adaptive.shapes


def test_cost_falls_as_a_fragment_returns_home(case):
    healthy, preop, truth = case
    target = planning.soft_occupancy(healthy == LEFT_INNOMINATE, 1.0, 3.0)
    fragment = next(f for f in planning.fragments_of(preop, 3.0) if f.label == 11)
    home = rigid_params(invert(truth[11][0]), fragment.centroid)
    poses = np.stack([rigid_matrix(t * home, fragment.centroid)[None] for t in (0.0, 0.5, 1.0)])
    costs = planning.plan_cost(target, [fragment], poses)
    assert costs[0] > costs[1] > costs[2]


def test_registration_to_the_healthy_bone_recovers_the_dislocation(case):
    healthy, preop, truth = case
    target = planning.soft_occupancy(healthy == LEFT_INNOMINATE, 1.0, 3.0)
    fragments = [f for f in planning.fragments_of(preop, 3.0) if f.label in truth]
    poses, _ = planning.register_in_order_of_size(target, fragments, np.tile(np.eye(4), (len(fragments), 1, 1)),
                                                  FAST.optimiser)
    for label, error in errors({f.label: p for f, p in zip(fragments, poses)}, truth).items():
        assert error["translation_mm"] < 2.0 and error["rotation_deg"] < 2.0, (label, error)



def test_two_dislocated_innominates_are_refined_together_at_the_symphysis(template):
    """Both innominates dislocated (bilateral): each one's estimate is off by a known motion that the
    sacroiliac facet barely sees but that opens the symphysis (a turn about the facet). Refined jointly,
    each innominate's symphysis also has to meet the other's: the symphysis comes back to the template's
    gap and both poses come closer to the truth than when each is refined against the sacrum alone."""
    truth = tm.mean_configuration(template)
    sacrum = planning.posed(planning.template_distance(template, SACRUM), truth[SACRUM])
    innominates = (RIGHT_INNOMINATE, LEFT_INNOMINATE)
    joints = {b: planning.joint_points(template, b, [SACRUM, o]) for b, o in zip(innominates, innominates[::-1])}
    off = {}
    for b, angle in zip(innominates, (0.05, -0.05)):  # ~3 deg about the anterior-posterior axis
        facet = apply_transform(truth[b], joints[b].points[joints[b].faces == SACRUM]).mean(0)
        off[b] = rigid_matrix([0, 0, 0, 0, angle, 0], facet) @ truth[b]
    partners = {b: planning.template_distance(template, b) for b in innominates}
    settings = planning.OptimiserSettings(population=16, sigma_mm=2.0, sigma_deg=2.0, max_generations=80)
    together = planning.refine_at_joints(off, joints, sacrum, partners, 2.0, 2.0, 1.0, settings)
    alone = {b: planning.refine_at_joints({b: off[b]}, {b: planning.joint_points(template, b, [SACRUM])},
                                          sacrum, {}, 2.0, 2.0, 1.0, settings)[b] for b in innominates}

    def symphysis_rms(poses):
        b, o = innominates
        facing = joints[b].faces == o
        points = apply_transform(poses[b], joints[b].points[facing])
        distance = partners[o].sample(points, invert(poses[o])[None])[0]
        return float(np.sqrt(np.mean((distance - joints[b].gaps[facing]) ** 2)))

    def error(poses, b):  # at the bone's centroid
        distance = tm.psi_reference_image(template, b)
        inside = voxel_centers(distance, sitk.GetArrayFromImage(distance) < 0)
        centre = apply_transform(truth[b] @ template.shapes[b].mean_pose, inside).mean(0)
        return transform_error(compose(poses[b], invert(truth[b])), centre)

    assert symphysis_rms(together) < 0.5 * symphysis_rms(off) and symphysis_rms(together) < 1.0
    for b in innominates:
        assert error(together, b)["translation_mm"] < 0.5 * error(off, b)["translation_mm"], b
        assert error(together, b)["translation_mm"] < error(alone, b)["translation_mm"], b

# --- the mirror baseline and the plan folder ----------------------------------------------------------

def test_mirror_plan_folder(case, tmp_path):
    healthy, preop, truth = case
    io.write_image(tmp_path / "labels.nii.gz", preop)
    out = planning.plan_files(tmp_path / "labels.nii.gz", None, tmp_path / "plan", method="mirror", settings=FAST)
    record = json.loads((out / "plan.json").read_text())
    assert record["method"] == "mirror" and record["seconds"] > 0
    assert [f["label"] for f in record["fragments"]] == [1, 11, 12, 21]
    for entry in record["fragments"]:
        matrix = np.array(entry["matrix"])
        np.testing.assert_allclose(io.read_transform(out / entry["transform"]), matrix, atol=1e-6)
        assert len(entry["translation_mm"]) == 3 and len(entry["rotation_deg"]) == 3
    matrices = {f["label"]: np.array(f["matrix"]) for f in record["fragments"]}
    # the baseline assumes symmetry, so it is only asked to undo most of the dislocation
    for label, error in errors(matrices, truth).items():
        start = transform_error(truth[label][0], truth[label][1])
        assert error["translation_mm"] < 0.6 * start["translation_mm"], (label, error, start)
    planned = sitk.GetArrayFromImage(io.read_image(out / "planned_labels.nii.gz"))
    left = sitk.GetArrayFromImage(healthy) == LEFT_INNOMINATE
    before = sitk.GetArrayFromImage(preop)
    assert dice(np.isin(planned, [11, 12]), left) > dice(np.isin(before, [11, 12]), left) + 0.1
    assert set(np.unique(planned)) == {0, 1, 11, 12, 21}


def test_plan_folder_is_replaced_atomically_only_with_overwrite(case, adaptive, tmp_path, monkeypatch):
    io.write_image(tmp_path / "labels.nii.gz", case[1])
    out = tmp_path / "plan"
    out.mkdir()
    (out / "old.txt").write_text("old plan")
    with pytest.raises(InputError, match="already exists"):
        planning.plan_files(tmp_path / "labels.nii.gz", tm.shipped_template(), out)

    def failing(*args, **kwargs):
        raise RuntimeError("planner crashed")
    monkeypatch.setattr(planning, "plan", failing)
    with pytest.raises(RuntimeError):
        planning.plan_files(tmp_path / "labels.nii.gz", tm.shipped_template(), out, overwrite=True)
    assert (out / "old.txt").read_text() == "old plan"
    monkeypatch.setattr(planning, "plan", lambda *args, **kwargs: replace(adaptive))
    planning.plan_files(tmp_path / "labels.nii.gz", tm.shipped_template(), out, overwrite=True,
                        dislocated=["left_innominate"])
    assert sorted(p.name for p in out.iterdir()) == ["fragment_01.tfm", "fragment_11.tfm", "fragment_12.tfm",
                                                      "fragment_21.tfm", "plan.json", "planned_labels.nii.gz"]
    record = json.loads((out / "plan.json").read_text())
    assert record["method"] == "adaptive" and record["dislocated"] == ["left_innominate"]
    np.testing.assert_allclose(np.array(record["fragments"][1]["matrix"]), adaptive.matrices[11], atol=1e-8)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


# --- bad input -------------------------------------------------------------------------------------

def test_bad_input_stops_with_one_line_before_any_output(case, tmp_path):
    ct = sitk.GetImageFromArray(np.random.default_rng(0).normal(0, 300, (20, 20, 20)).astype(np.float32))
    io.write_image(tmp_path / "ct.nii.gz", ct)
    with pytest.raises(InputError, match="not a label map"):
        planning.plan_files(tmp_path / "ct.nii.gz", tm.shipped_template(), tmp_path / "a")
    labels = sitk.GetImageFromArray(np.full((10, 10, 10), 41, np.uint8))
    io.write_image(tmp_path / "labels.nii.gz", labels)
    with pytest.raises(InputError, match="outside the PENGWIN ranges"):
        planning.plan_files(tmp_path / "labels.nii.gz", tm.shipped_template(), tmp_path / "b")
    io.write_image(tmp_path / "case.nii.gz", case[1])
    with pytest.raises(InputError, match="template folder does not exist"):
        planning.plan_files(tmp_path / "case.nii.gz", tmp_path / "no-template", tmp_path / "c")
    with pytest.raises(InputError, match="method"):
        planning.plan_files(tmp_path / "case.nii.gz", tm.shipped_template(), tmp_path / "d", method="guess")
    with pytest.raises(InputError, match="dislocated bone"):
        planning.plan(case[1], tm.shipped_template(), dislocated=["femur"])
    with pytest.raises(InputError, match="needs a template"):
        planning.plan(case[1], None, "adaptive")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.nii.gz", "ct.nii.gz", "labels.nii.gz"]


def test_nothing_to_reduce_is_a_warning_with_an_identity_plan(healthy, template):
    labels = sitk.GetArrayFromImage(healthy)
    pengwin = np.select([labels == SACRUM, labels == LEFT_INNOMINATE, labels == RIGHT_INNOMINATE], [1, 11, 21], 0)
    image = sitk.GetImageFromArray(pengwin.astype(np.uint8))
    image.CopyInformation(healthy)
    result = planning.plan(image, template, "adaptive", dislocated=[], settings=FAST)
    assert any("nothing to reduce" in w for w in result.warnings)
    assert all(np.allclose(m, np.eye(4)) for m in result.matrices.values())
    # a one-voxel "fragment" (a segmentation that kept only its seed) is named and left in place
    speck = pengwin.copy()
    speck[tuple(np.argwhere(labels == LEFT_INNOMINATE)[0])] = 12
    image = sitk.GetImageFromArray(speck.astype(np.uint8))
    image.CopyInformation(healthy)
    result = planning.plan(image, template, "adaptive", dislocated=[], settings=FAST)
    assert any("fragments [12]: smaller than 1 mL" in w for w in result.warnings), result.warnings
    np.testing.assert_allclose(result.matrices[12], np.eye(4))


def test_sacral_midline_plane_of_a_symmetric_object():
    array = np.zeros((40, 50, 60), np.uint8)
    array[10:30, 15:35, 10:50] = 1  # a "sacrum" symmetric about x = 29.5 voxels
    array[12:20, 15:25, 12:22] = 0  # a notch, mirrored below, so the plane is not arbitrary
    array[12:20, 15:25, 38:48] = 0
    image = sitk.GetImageFromArray(array)
    image.SetSpacing((1.5, 1.5, 1.5))
    image.SetOrigin((-40.0, 10.0, 5.0))
    normal, point = planning.sacral_midline_plane(image, sample_mm=1.5)
    assert abs(normal[0]) > 0.999
    assert point[0] == pytest.approx(-40.0 + 29.5 * 1.5, abs=0.5)
