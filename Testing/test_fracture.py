"""The fracture simulator and simulated cases (source study section 4.1) against their own ground truth."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.cli import main
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, invert, rigid_params, physical_to_continuous_index
from fracture_reduction.logic.projection import CArmGeometry
from fracture_reduction.logic.simulation import fracture
from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_atlas, generate_subject, prepare_reference
from fracture_reduction.logic.simulation.case import ViewSettings, simulate_case
from fracture_reduction.logic.simulation.ct import inpaint

COARSE = AtlasParameters(spacing_mm=2.0, margin_mm=20.0)
SMALL_VIEWS = ViewSettings(shape=(64, 64), pixel_size_mm=4.8)


@pytest.fixture(scope="module")
def subject():
    return generate_subject(prepare_reference(), 0, 5, COARSE)


@pytest.fixture(scope="module", params=list(fracture.CATEGORIES))
def simulated(request, subject):
    category = request.param
    return category, fracture.simulate_fracture(subject["labels"], subject["ct"], category, np.random.default_rng(11))


def test_dissection_conserves_bone_volume_and_makes_connected_pieces(subject):
    atlas = sitk.GetArrayFromImage(subject["labels"])
    bone = atlas == 3
    pieces = fracture.dissect(bone, subject["labels"], 3, np.random.default_rng(2))
    assert len(pieces) == 3
    total = sum(np.count_nonzero(p) for p in pieces)
    assert total == np.count_nonzero(bone)  # a partition: nothing lost, nothing doubled
    assert not np.any(np.sum(pieces, axis=0) > 1)
    for piece in pieces:
        assert np.count_nonzero(piece) >= fracture.MIN_FRAGMENT_FRACTION * total
        assert fracture._single_piece(piece) is not None


def test_fragment_counts_labels_and_grids(simulated):
    category, case = simulated
    bones, pieces = fracture.CATEGORIES[category]
    dislocated = [f for f in case["fragments"] if f["dislocated"]]
    assert len(dislocated) == bones * pieces  # 2, 3 or 4 evaluated fragments
    labels = sitk.GetArrayFromImage(case["labels"])
    assert sorted(np.unique(labels)[1:]) == sorted(f["label"] for f in case["fragments"])
    for f in case["fragments"]:
        expected_range = {"sacrum": (1, 10), "left_innominate": (11, 20), "right_innominate": (21, 30)}[f["bone"]]
        assert expected_range[0] <= f["label"] <= expected_range[1]
    assert io.same_grid(case["ct"], case["labels"])
    assert io.same_grid(case["ct"], case["intraoperative_labels"])


def test_dislocations_within_range_and_reductions_smaller(simulated):
    _, case = simulated
    for f in case["fragments"]:
        dislocation, intraoperative = np.array(f["dislocation"]), np.array(f["intraoperative"])
        if not f["dislocated"]:
            np.testing.assert_array_equal(dislocation, np.eye(4))
            np.testing.assert_array_equal(intraoperative, np.eye(4))
            continue
        healthy_centroid = apply_transform(invert(dislocation), f["centroid_mm"])[0]
        params = rigid_params(dislocation, healthy_centroid)
        assert np.linalg.norm(params[:3]) < fracture.MAX_TRANSLATION_MM + 1e-6
        assert np.degrees(np.linalg.norm(params[3:])) < fracture.MAX_ROTATION_DEG + 1e-6
        undo = rigid_params(invert(dislocation), f["centroid_mm"])
        reduction = rigid_params(intraoperative, f["centroid_mm"])
        assert np.linalg.norm(reduction[:3]) < np.linalg.norm(undo[:3])
        assert np.linalg.norm(reduction[3:]) < np.linalg.norm(undo[3:])


def test_moved_fragments_keep_their_volume(simulated, subject):
    _, case = simulated
    atlas = sitk.GetArrayFromImage(subject["labels"])
    voxel_ml = np.prod(subject["labels"].GetSpacing()) / 1e3
    for bone, name in ((1, "sacrum"), (2, "right_innominate"), (3, "left_innominate")):
        healthy = np.count_nonzero(atlas == bone) * voxel_ml
        after = sum(f["volume_ml"] for f in case["fragments"] if f["bone"] == name)
        assert after == pytest.approx(healthy, rel=0.01)


def test_no_collisions_between_fragments(subject):
    atlas = sitk.GetArrayFromImage(subject["labels"])
    fragments = fracture.draw_fracture(atlas, subject["labels"], "unilateral-3", np.random.default_rng(4))
    for key in ("moved", "intra_mask"):
        for i, a in enumerate(fragments):
            for b in fragments[i + 1:]:
                shared = np.count_nonzero(a[key] & b[key])
                assert shared <= 0.01 * min(np.count_nonzero(a[key]), np.count_nonzero(b[key])), (key, a["label"], b["label"])


def test_simulation_is_deterministic_for_a_seed(subject):
    atlas = sitk.GetArrayFromImage(subject["labels"])
    first = fracture.draw_fracture(atlas, subject["labels"], "unilateral-2", np.random.default_rng(9))
    second = fracture.draw_fracture(atlas, subject["labels"], "unilateral-2", np.random.default_rng(9))
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a["dislocation"], b["dislocation"])
        np.testing.assert_array_equal(a["moved"], b["moved"])


def test_seeds_lie_deep_inside_their_fragment(simulated):
    _, case = simulated
    labels = sitk.GetArrayFromImage(case["labels"])
    spacing = case["labels"].GetSpacing()
    for f in case["fragments"]:
        points = case["seeds"][f["label"]]
        # clicks spread over the fragment (1 small, up to 3 large) plus those along its contacts
        assert 1 <= len(points) <= (3 if f["dislocated"] else 1) + 2
        depth = ndimage.distance_transform_edt(labels == f["label"], sampling=spacing[::-1])
        for point in points:
            index = np.round(physical_to_continuous_index(case["labels"], point)[0]).astype(int)[::-1]
            assert labels[tuple(index)] == f["label"]
            assert depth[tuple(index)] >= min(fracture.SEED_DEPTH_MM, depth.max()) - 1e-6


def _touching_boxes(length_mm: int):
    """Image and two boxes side by side (1 mm voxels), touching over a 20 x ``length_mm`` face at x = 29.5 mm."""
    image = sitk.Image([60, length_mm + 10, 30], sitk.sitkUInt8)
    left = np.zeros((30, length_mm + 10, 60), bool)
    left[5:25, 5:length_mm + 5, 5:30] = True
    right = np.zeros_like(left)
    right[5:25, 5:length_mm + 5, 30:55] = True
    return image, left, right


def test_touching_fragments_get_a_seed_at_their_contact():
    image, left, right = _touching_boxes(20)
    contact_x = 29.5
    # a random click far from the contact (the first of the rng seeds 0-19 that gives one)
    seed = next(k for k in range(20) if contact_x - fracture.place_seeds(
        left, image, 1, np.random.default_rng(k))[0][0] > fracture.CONTACT_SEED_MM)
    alone = fracture.place_seeds(left, image, 1, np.random.default_rng(seed))
    seeds = fracture.place_seeds(left, image, 1, np.random.default_rng(seed), others=right)
    np.testing.assert_array_equal(seeds[0], alone[0])  # the user's own click is unchanged
    assert len(seeds) == 2
    assert contact_x - fracture.SEED_DEPTH_MM <= seeds[1][0] < contact_x  # near the contact, in the left box
    # boxes 3 mm apart show a gap: no extra seed
    apart = np.zeros_like(left)
    apart[5:25, 5:25, 33:55] = True
    assert len(fracture.place_seeds(left, image, 1, np.random.default_rng(seed), others=apart)) == 1


def test_a_long_contact_gets_clicks_along_it():
    image, left, right = _touching_boxes(60)  # one click cannot serve a 20 x 60 mm face
    seeds = fracture.place_seeds(left, image, 1, np.random.default_rng(0), others=right)
    extra = seeds[1:]
    assert 2 <= len(extra) <= 4
    assert np.all((extra[:, 0] < 29.5) & (extra[:, 0] >= 29.5 - fracture.SEED_DEPTH_MM))  # just inside left
    face = np.argwhere(left & ndimage.binary_dilation(right))[:, ::-1]  # (x, y, z) of the contact voxels
    served = np.linalg.norm(face[:, None, :] - seeds[None], axis=2).min(axis=1)
    assert np.mean(served > fracture.CONTACT_SEED_MM) <= fracture.CONTACT_UNSERVED


def test_gaps_left_behind_are_tissue_not_bone(simulated, subject):
    _, case = simulated
    healthy = sitk.GetArrayFromImage(subject["labels"])
    labels = sitk.GetArrayFromImage(case["labels"])
    ct = sitk.GetArrayFromImage(case["ct"]).astype(float)
    # the voxels next to a fragment hold its partial-volume rim, moved with it: a draw that moves the
    # fragments a few mm leaves little else of the vacated place
    beside = ndimage.binary_dilation(labels > 0)
    vacated = (healthy > 0) & (labels == 0) & ~beside
    assert np.count_nonzero(vacated) > 500
    assert np.median(ct[vacated]) < 150  # inpainted soft tissue, not the bone that moved away


def test_a_gap_beside_a_still_bone_is_filled_with_tissue_not_its_blur():
    # tissue at 40 HU, a bone block at 800 HU, a vacated slab between them at x 20-29
    tissue = np.full((20, 20, 60), 40.0, np.float32)
    bone = np.zeros(tissue.shape, bool)
    bone[:, :, 30:40] = True
    values = np.where(bone, 800.0, tissue)
    hole = np.zeros(tissue.shape, bool)
    hole[:, :, 20:30] = True
    blurred = inpaint(values, hole, (1.0, 1.0, 1.0))
    filled = inpaint(values, hole, (1.0, 1.0, 1.0), sources=~bone)
    assert blurred[hole].min() > 200  # interpolating from the bone smears it into the gap
    np.testing.assert_allclose(filled[hole], 40.0, atol=1.0)
    np.testing.assert_array_equal(filled[~hole], values[~hole])
    # in a scene, a bone that stays one voxel from the vacated place keeps every voxel
    image = sitk.Image([60, 20, 20], sitk.sitkInt16)
    vacated = np.zeros(tissue.shape, bool)
    vacated[:, :, 20:29] = True
    scene = fracture.compose_scene(values, image, vacated, bone | vacated, [], "dislocation")
    np.testing.assert_array_equal(scene[bone], 800)
    assert np.all(np.abs(scene[vacated] - 40) <= 1)


def test_a_moved_fragment_carries_its_partial_volume_rim():
    # tissue at 40 HU; a fragment block at 800 HU whose face-neighbours are half bone (420 HU), and a
    # still bone block one voxel away across a cleft at x = 20
    values = np.full((30, 30, 60), 40.0, np.float32)
    fragment = np.zeros(values.shape, bool)
    fragment[10:20, 5:15, 10:20] = True
    rim = ndimage.binary_dilation(fragment) & ~fragment
    still = np.zeros(values.shape, bool)
    still[10:20, 5:15, 21:30] = True
    values[rim], values[fragment], values[still] = 420.0, 800.0, 800.0
    cleft = rim & ndimage.binary_dilation(still)
    image = sitk.Image([60, 30, 30], sitk.sitkInt16)
    shift = np.eye(4)
    shift[1, 3] = 12.0  # whole voxels along y: resampling moves values exactly
    scene = fracture.compose_scene(values, image, fragment, fragment | still,
                                   [{"mask": fragment, "dislocation": shift}], "dislocation")
    moved = lambda mask: np.roll(mask, 12, axis=1)
    np.testing.assert_array_equal(scene[moved(fragment)], 800)
    np.testing.assert_array_equal(scene[moved(rim & ~cleft)], 420)  # its rim went with it ...
    np.testing.assert_array_equal(scene[moved(cleft)], 40)  # ... but not the cleft, which is the still bone's too
    np.testing.assert_array_equal(scene[still], 800)
    assert np.all(np.abs(scene[fragment] - 40) <= 1)  # the place it left is tissue


@pytest.fixture(scope="module")
def small_atlas(tmp_path_factory):
    return generate_atlas(tmp_path_factory.mktemp("atlas") / "atlas", subjects=1, seed=2, params=COARSE, workers=1)


def test_simulate_case_writes_a_complete_case(small_atlas, tmp_path):
    folder = simulate_case(small_atlas, 0, "unilateral-2", 3, tmp_path / "case", views=SMALL_VIEWS)
    record = json.loads((folder / "case.json").read_text())
    assert {"subject", "category", "seed", "fragments", "views"} <= set(record)
    for key in ("label", "bone", "dislocated", "centroid_mm", "dislocation", "intraoperative"):
        assert key in record["fragments"][0]
    assert io.same_grid(io.read_image(folder / "ct.nii.gz"), io.read_image(folder / "labels.nii.gz"))
    assert set(io.read_seeds(folder / "seeds.mrk.json")) == {f["label"] for f in record["fragments"]}
    assert [v["name"] for v in record["views"]] == ["ap", "inlet"]
    for view in record["views"]:
        image = io.read_image(folder / view["image"], dimension=2)
        geometry = CArmGeometry.load(folder / view["geometry"])
        assert image.GetSize() == geometry.shape[::-1]
        assert CArmGeometry.load(folder / view["true_geometry"]) != geometry


def test_bad_simulation_arguments(small_atlas, tmp_path):
    with pytest.raises(InputError, match="unknown"):
        simulate_case(small_atlas, 0, "comminuted-7", 0, tmp_path / "a")
    with pytest.raises(InputError, match="out of range"):
        simulate_case(small_atlas, 5, "unilateral-2", 0, tmp_path / "b")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no atlas.json"):
        simulate_case(tmp_path / "empty", 0, "unilateral-2", 0, tmp_path / "c")
    assert main(["simulate", "--atlas", str(tmp_path / "empty"), "--subject", "0", "--category", "unilateral-2",
                 "--out", str(tmp_path / "d")]) == 2
    assert not (tmp_path / "d").exists()
