"""Reduction planning building blocks: the point-sampled Eq. (8) cost, fragment registration, mirror plane."""

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import planning
from fracture_reduction.logic.geometry import apply_transform, compose, invert, mirror_matrix, transform_error
from fracture_reduction.logic.simulation import fracture
from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_subject, prepare_reference


@pytest.fixture(scope="module")
def dislocated_case():
    subject = generate_subject(prepare_reference(), 2, 3, AtlasParameters(spacing_mm=2.0, margin_mm=20.0),
                               with_ct=False)
    labels = subject["labels"]
    atlas = sitk.GetArrayFromImage(labels)
    fragments = fracture.draw_fracture(atlas, labels, "unilateral-2", np.random.default_rng(5))
    preop = np.zeros(atlas.shape, np.uint8)
    for f in fragments:
        preop[f["moved"]] = f["label"]
    image = sitk.GetImageFromArray(preop)
    image.CopyInformation(labels)
    return labels, image, fragments


def test_registration_to_the_healthy_bone_recovers_the_dislocation(dislocated_case):
    healthy, preop, truth = dislocated_case
    moving = [f for f in truth if f["dislocated"]]
    bone = moving[0]["bone"]
    target = planning.soft_occupancy(healthy == bone, 1.0, 3.0)
    fragments = [f for f in planning.fragments_of(preop, 3.0) if f.label in {m["label"] for m in moving}]
    poses, _ = planning.register_in_order_of_size(target, fragments, np.tile(np.eye(4), (len(fragments), 1, 1)),
                                                  planning.OptimiserSettings(population=30, max_generations=120))
    for fragment, pose in zip(fragments, poses):
        record = next(m for m in moving if m["label"] == fragment.label)
        healthy_centroid = record["centroid"]
        error = transform_error(compose(pose, record["dislocation"]), healthy_centroid)
        assert error["translation_mm"] < 2.0 and error["rotation_deg"] < 2.0, (fragment.label, error)


def test_cost_falls_as_a_fragment_returns_home(dislocated_case):
    healthy, preop, truth = dislocated_case
    record = next(f for f in truth if f["dislocated"])
    target = planning.soft_occupancy(healthy == record["bone"], 1.0, 3.0)
    fragment = next(f for f in planning.fragments_of(preop, 3.0) if f.label == record["label"])
    from fracture_reduction.logic.geometry import rigid_params, rigid_matrix
    home = rigid_params(invert(record["dislocation"]), fragment.centroid)
    poses = np.stack([rigid_matrix(t * home, fragment.centroid)[None] for t in (0.0, 0.5, 1.0)])
    costs = planning.plan_cost(target, [fragment], poses)
    assert costs[0] > costs[1] > costs[2]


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
