"""Fragment segmentation: CMF and the region-grow baseline on a small synthetic fracture, bad input,
the connected-to-seed rule, the intensity model, the file interface, and one real fracture CT."""

import dataclasses
import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage
from scipy.spatial.transform import Rotation

from conftest import REAL_CT_DIR, require_shared
from fracture_reduction.logic import io, metrics
from fracture_reduction.logic import segmentation as seg
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import box_image

SPACING = (0.9, 1.0, 1.2)  # (x, y, z) mm: anisotropic on purpose


def _phantom(spacing=SPACING, direction=None, seed=0):
    """A fractured 'innominate' (a thick-walled slab cut in two by a 1.5 mm gap, the pieces touching
    over a small patch) beside a 'sacrum' (an ellipsoid 3 mm away): cortex 1200-1400 HU over trabecular
    bone 250-400 HU, muscle 40 HU, partial volume, 0.6 mm blur and 15 HU noise. Returns (ct, truth, seeds)
    with seeds in LPS mm: two for the large fragment, one each for the others."""
    rng = np.random.default_rng(seed)
    shape = (40, 56, 76)  # z, y, x voxels
    spacing_zyx = np.array(spacing)[::-1]
    zyx = np.stack(np.meshgrid(*[(np.arange(n) - n / 2) * h for n, h in zip(shape, spacing_zyx)],
                               indexing="ij"), -1)
    z, y, x = zyx[..., 0], zyx[..., 1], zyx[..., 2]
    # signed distances (mm, negative inside, approximate): a rounded slab and an ellipsoid, curved so
    # that the voxel centres sample every depth below the surface as in real anatomy
    slab_axes = np.array([20.0, 9.0, 12.0])
    slab = (np.power(np.abs((x + 8) / slab_axes[0]) ** 4 + np.abs((y - 4) / slab_axes[1]) ** 4 +
                     np.abs(z / slab_axes[2]) ** 4, 0.25) - 1.0) * slab_axes.min()
    sacrum_axes = np.array([9.0, 8.0, 10.0])
    radius = np.sqrt(((x - 24) / sacrum_axes[0]) ** 2 + ((y - 4) / sacrum_axes[1]) ** 2 +
                     (z / sacrum_axes[2]) ** 2)
    sacrum = (radius - 1.0) * sacrum_axes.min()
    # the fracture: a slanted plane through the slab, a 1.5 mm gap except a contact patch
    plane = (x + 10) * np.cos(0.3) + z * np.sin(0.3)
    gap = (np.abs(plane) < 0.75) & ~((y > 8) & (z > 6))
    truth = np.zeros(shape, np.uint8)
    truth[(slab < 0) & (plane < 0) & ~gap] = 11
    truth[(slab < 0) & (plane >= 0) & ~gap] = 12
    truth[sacrum < 0] = 1
    ct = np.full(shape, 40.0, np.float32)
    for distance, cortical in ((slab, 1300.0), (sacrum, 1250.0)):
        depth = -distance
        trabecular = 320 + 60 * ndimage.gaussian_filter(rng.standard_normal(shape), 0.8) / 0.2
        bone = np.where(depth < 1.8, cortical, np.clip(trabecular, 250, 400))
        occupancy = np.clip(0.5 + depth / spacing_zyx.min(), 0, 1)
        ct = ct + occupancy * (bone - ct)
    ct[gap] = 40.0  # the gap is soft tissue; the cut faces show bare trabecular bone
    ct = ndimage.gaussian_filter(ct, 0.6 / spacing_zyx) + rng.normal(0, 15, shape)
    image = sitk.GetImageFromArray(np.round(ct).astype(np.int16))
    image.SetSpacing(spacing)
    image.SetOrigin((-35.0, 120.0, 410.0))
    if direction is not None:
        image.SetDirection(direction)
    labels = sitk.GetImageFromArray(truth)
    labels.CopyInformation(image)

    def point(label, pick):
        depth = ndimage.distance_transform_edt(truth == label, sampling=spacing_zyx)
        kji = np.argwhere(depth >= 3.0)
        chosen = kji[pick(kji)]
        return np.array(image.TransformContinuousIndexToPhysicalPoint(chosen[::-1].astype(float).tolist()))

    seeds = {11: np.array([point(11, lambda k: np.argmin(k[:, 2])), point(11, lambda k: len(k) // 2)]),
             12: np.array([point(12, lambda k: np.argmax(k[:, 2]))]),
             1: np.array([point(1, lambda k: len(k) // 2)])}
    return image, labels, seeds


@pytest.fixture(scope="module")
def phantom():
    return _phantom()


@pytest.mark.parametrize("method, minimum", [("cmf", 0.92), ("region-grow", 0.75)])
def test_methods_separate_touching_fragments(phantom, method, minimum):
    ct, truth, seeds = phantom
    result = seg.segment(ct, seeds, method)
    assert result.labels.GetPixelID() == sitk.sitkUInt8
    assert io.same_grid(result.labels, ct)
    scores = metrics.evaluate(truth, result.labels)
    dices = {label: f["dice"] for label, f in scores["fragments"].items()}
    assert set(dices) == {1, 11, 12}
    assert min(dices.values()) >= minimum, dices
    assert set(result.seconds) >= {"input", "output"} and all(v >= 0 for v in result.seconds.values())


def test_cmf_honours_oblique_direction():
    direction = Rotation.from_rotvec([0.1, -0.3, 0.25]).as_matrix().ravel().tolist()
    ct, truth, seeds = _phantom(direction=direction)
    result = seg.segment(ct, seeds)
    scores = metrics.evaluate(truth, result.labels)
    assert scores["min_dice"] >= 0.92


def test_every_label_is_connected_to_its_seeds(phantom):
    ct, _, seeds = phantom
    labels = sitk.GetArrayFromImage(seg.segment(ct, seeds).labels)
    for label, points in seeds.items():
        pieces, count = ndimage.label(labels == label, ndimage.generate_binary_structure(3, 1))
        seeded = {pieces[tuple(v)] for v in seg.seed_voxels(ct, {label: points})[label]}
        assert count >= 1 and set(range(1, count + 1)) <= seeded


def test_keep_seeded_components_gives_orphans_to_the_fragment_they_touch():
    labels = np.zeros((5, 5, 12), np.uint8)
    labels[1:4, 1:4, 0:3] = 11      # seeded piece of 11
    labels[1:4, 1:4, 5:7] = 11      # orphan piece of 11 touching 12
    labels[1:4, 1:4, 7:10] = 12     # seeded 12
    labels[1:4, 1:4, 11] = 12       # orphan of 12 touching nothing
    seeds = {11: np.array([[2, 2, 1]]), 12: np.array([[2, 2, 8]])}
    detached = np.zeros(labels.shape, np.uint8)
    out = seg.keep_seeded_components(labels.copy(), seeds, detached)
    assert np.all(out[1:4, 1:4, 5:7] == 12)
    assert np.all(out[1:4, 1:4, 11] == 0)
    assert np.all(out[1:4, 1:4, 0:3] == 11)
    # only the orphan that went to background is recorded, with the label it had
    assert np.all(detached[1:4, 1:4, 11] == 12) and np.count_nonzero(detached) == 9


def test_keep_seeded_components_gives_no_orphan_to_a_label_where_it_is_barred():
    labels = np.zeros((5, 5, 12), np.uint8)
    labels[1:4, 1:4, 0:3] = 21      # seeded piece of 21 (right innominate)
    labels[1:4, 1:4, 5:7] = 21      # orphan of 21 pressed on 11 (the left innominate) only
    labels[1:4, 1:4, 7:10] = 11     # seeded 11
    seeds = {21: np.array([[2, 2, 1]]), 11: np.array([[2, 2, 8]])}
    assert np.all(seg.keep_seeded_components(labels.copy(), seeds)[1:4, 1:4, 5:7] == 11)
    right_of_midline = np.zeros(labels.shape, bool)
    right_of_midline[..., :7] = True  # 11 may not take bone there
    detached = np.zeros(labels.shape, np.uint8)
    out = seg.keep_seeded_components(labels.copy(), seeds, detached, barred={11: right_of_midline})
    assert np.all(out[1:4, 1:4, 5:7] == 0) and np.all(detached[1:4, 1:4, 5:7] == 21)
    assert np.count_nonzero(out == 11) == 27 and np.count_nonzero(out == 21) == 27


def test_overruled_clicks_names_the_click_whose_bone_another_label_took():
    labels = np.zeros((9, 9, 20), np.uint8)
    labels[..., :10] = 11
    labels[..., 10:] = 12
    labels[4, 4, 5] = 12                 # a click of 12 kept only its own voxel inside 11's bone
    seeds = {11: np.array([[4, 4, 2], [4, 4, 9]]),  # deep inside, and one voxel from the contact
             12: np.array([[4, 4, 5], [4, 4, 15]])}
    found = seg.overruled_clicks(labels, seeds, (1.0, 1.0, 1.0), radius_mm=2.0)
    assert len(found) == 1
    assert found[0]["label"] == 12 and found[0]["voxel"] == [4, 4, 5] and found[0]["taker"] == 11
    assert found[0]["share"] == pytest.approx(1 / 33)  # one of the ball's 33 voxels (radius 2 voxels)
    assert seg.overruled_clicks(labels, seeds, (1.0, 1.0, 1.0), radius_mm=2.0, share=1 / 34) == []


def test_segment_reports_an_overruled_click_at_its_point(phantom, monkeypatch):
    ct, _, seeds = phantom
    label = min(seeds)
    point = np.asarray(seeds[label], float).reshape(-1, 3)[0]
    centre = ct.TransformIndexToPhysicalPoint(ct.TransformPhysicalPointToIndex(point.tolist()))

    def first_click_overruled(labels, seeds_kji, spacing):
        return [{"label": label, "voxel": seeds_kji[label][0].tolist(), "share": 0.04, "taker": 99}]

    monkeypatch.setattr(seg, "overruled_clicks", first_click_overruled)
    warnings = seg.segment(ct, {label: point[None], **{k: v for k, v in seeds.items() if k != label}},
                           "cmf").info["warnings"]
    where = ", ".join(f"{v:.1f}" for v in centre)
    assert warnings == [f"label {label}: the click at LPS [{where}] mm kept 4% of the bone within 2 mm, label 99 "
                        f"took the rest; if that is wrong, add clicks on both sides of the contact, farther "
                        f"from it"]


def test_grow_rim_takes_a_free_surface_rim_but_not_a_gap_between_bones():
    labels = np.zeros((7, 7, 20), np.uint8)
    labels[2:5, 2:5, 2:8] = 1
    labels[2:5, 2:5, 10:16] = 11         # another bone; two voxels of gap between 1 and 11 (x = 8, 9)
    bone_like = np.zeros(labels.shape, bool)
    bone_like[1:6, 1:6, 1:17] = True     # a one-voxel rim all round both, and the gap
    bone_like[3, 3, 19] = True           # bone-like, but reached only through tissue
    out = seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 2.0)
    assert np.all(out[1, 2:5, 2:8] == 1) and np.all(out[2:5, 2:5, 1] == 1)   # the rim joins its label
    assert np.all(out[2:5, 2:5, 16] == 11)
    assert np.all(out[2:5, 2:5, 8:10] == 0)                                  # both bones reach the gap: it stays open
    assert out[3, 3, 19] == 0
    assert np.all(out[labels > 0] == labels[labels > 0])                      # labels only grow
    bone_like[3, 3, 16:19] = True        # a bone-like line leading away from 11: taken up to the reach only
    out = seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 2.0)
    assert out[3, 3, 17] == 11 and out[3, 3, 18] == 0 and out[3, 3, 19] == 0


def test_grow_rim_gives_bone_that_two_bones_reach_to_the_bone_it_was_detached_from():
    labels = np.zeros((7, 7, 20), np.uint8)
    labels[2:5, 2:5, 2:8] = 1
    labels[2:5, 2:5, 12:18] = 21
    bone_like = np.zeros(labels.shape, bool)
    bone_like[2:5, 2:5, 2:18] = True     # four voxels of missed bone between the two bones (x = 8-11)
    prefer = np.zeros(labels.shape, np.uint8)
    prefer[2:5, 2:5, 8:10] = 3           # the max-flow gave x = 8, 9 to the right innominate (decade 3)
    out = seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 10.0, prefer)
    assert np.all(out[2:5, 2:5, 8:10] == 21)   # nearer the sacrum, but detached from 21's bone
    assert np.all(out[2:5, 2:5, 10:12] == 0)   # both reach it and nothing names one: it stays open
    prefer[2, 2, 10] = 2                       # a bone that does not reach the voxel is no reason
    assert seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 10.0, prefer)[2, 2, 10] == 0


def test_grow_rim_gives_bone_to_the_one_bone_not_barred_there():
    """Bone that both innominates reach goes to the one not barred there (case_001's right pubic body,
    10-56 mm right of the plane, stayed background as the left innominate reached it across the
    symphysis too); bone that only the barred one reaches is still its own (a hemipelvis pushed inwards
    past the plane keeps its bone)."""
    labels = np.zeros((7, 7, 20), np.uint8)
    labels[2:5, 2:5, 2:8] = 11
    labels[2:5, 2:5, 12:18] = 21
    bone_like = np.zeros(labels.shape, bool)
    bone_like[2:5, 2:5, 1:18] = True     # four voxels of missed bone between the two (x = 8-11), one beside 11
    barred = {11: np.zeros(labels.shape, bool)}
    barred[11][:, :, 9:] = True          # far right of the plane, x >= 9
    barred[11][:, :, :2] = True          # and where only 11 reaches
    out = seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 10.0, barred=barred)
    assert np.all(out[2:5, 2:5, 9:12] == 21)
    assert np.all(out[2:5, 2:5, 8] == 0)   # both may go there and both reach it: it stays open
    assert np.all(out[2:5, 2:5, 1] == 11)  # no other bone reaches it
    assert np.all(seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 10.0)[2:5, 2:5, 8:12] == 0)


def test_grow_rim_splits_bone_between_fragments_of_one_bone_by_first_arrival():
    labels = np.zeros((7, 7, 24), np.uint8)
    labels[2:5, 2:5, 2:8] = 11
    labels[2:5, 2:5, 13:19] = 12         # the same bone; five voxels of missed bone between (x = 8-12)
    bone_like = np.zeros(labels.shape, bool)
    bone_like[2:5, 2:5, 2:19] = True
    bone_like[3, 3, 19:22] = True        # a spine off 12
    out = seg.grow_rim(labels.copy(), bone_like, (1.0, 1.0, 1.0), 10.0)
    assert np.all(out[2:5, 2:5, 8:10] == 11) and np.all(out[2:5, 2:5, 11:13] == 12)  # each takes its nearer half
    assert np.all(out[2:5, 2:5, 10] == 0)                                    # equidistant: a tie stays background
    assert np.all(out[3, 3, 19:22] == 12)   # 11 reaches the spine too, but later than 12
    # on a grid of 0.5 mm a reach of 1 mm is two steps: the spine's tip (three steps) stays background
    out = seg.grow_rim(labels.copy(), bone_like, (0.5, 0.5, 0.5), 1.0)
    assert np.all(out[3, 3, 19:21] == 12) and out[3, 3, 21] == 0 and out[3, 3, 10] == 0


def test_reclaim_gives_back_a_thin_plate_the_regulariser_shaved_off(phantom):
    ct, truth, seeds = phantom
    array, labels = sitk.GetArrayFromImage(ct).astype(np.float32), sitk.GetArrayFromImage(truth).copy()
    # a plate of bone 2 voxels (2.4 mm) thick standing 20 mm out of fragment 11's free face
    face = np.flatnonzero(labels[20, :, 15] == 11).min()
    plate = np.zeros(labels.shape, bool)
    plate[19:21, face - 20:face, 13:17] = True
    array[plate], labels[plate] = 700.0, 11
    ct_plate, truth_plate = sitk.GetImageFromArray(array), sitk.GetImageFromArray(labels)
    ct_plate.CopyInformation(ct)
    truth_plate.CopyInformation(truth)
    scores = {}
    for reclaim in (0.0, 6.0, None):  # None: the default reach (120 mm)
        result = seg.segment(ct_plate, seeds, "cmf", **({} if reclaim is None else {"reclaim_mm": reclaim}))
        kept = np.mean(sitk.GetArrayFromImage(result.labels)[plate] == 11)
        scores[reclaim] = kept, metrics.evaluate(truth_plate, result.labels)["fragments"]
    assert scores[0.0][0] < 0.2 and 0.2 < scores[6.0][0] < 0.6 and scores[None][0] > 0.95
    assert scores[None][1][11]["hausdorff_mm"] < scores[6.0][1][11]["hausdorff_mm"] - 5.0
    for label in (1, 11, 12):  # the other surfaces barely move
        assert scores[None][1][label]["dice"] > scores[0.0][1][label]["dice"] - 0.01


# --- bad input ----------------------------------------------------------------------------------

def test_seed_outside_the_image_is_named(phantom):
    ct, _, seeds = phantom
    bad = {**seeds, 12: np.array([[500.0, 0.0, 0.0]])}
    with pytest.raises(InputError, match=r"label 12 at LPS \[500.0, 0.0, 0.0\] mm lies outside the image"):
        seg.segment(ct, bad)


def test_seed_in_air_is_named():
    ct, _, seeds = _phantom()
    array = sitk.GetArrayFromImage(ct)
    array[:, :, :3] = -1000  # air along one side
    air = sitk.GetImageFromArray(array)
    air.CopyInformation(ct)
    point = np.array(air.TransformIndexToPhysicalPoint((1, 20, 20)))
    with pytest.raises(InputError, match=r"seed 2 of label 11 at LPS .* is in air \(-1000 HU < -500 HU\)"):
        seg.segment(air, {**seeds, 11: np.array([seeds[11][0], point])})


def test_one_voxel_seeded_with_two_labels(phantom):
    ct, _, seeds = phantom
    near = seeds[11][0] + 0.1  # the same voxel
    with pytest.raises(InputError, match="one voxel, two labels"):
        seg.segment(ct, {**seeds, 12: near[None]})


def test_label_without_seeds(phantom):
    ct, _, seeds = phantom
    with pytest.raises(InputError, match="label 12 has no seed points"):
        seg.segment(ct, {**seeds, 12: np.zeros((0, 3))})


@pytest.mark.parametrize("method", ["cmf", "region-grow"])
def test_label_that_comes_out_empty_is_named_and_nothing_is_written(phantom, tmp_path, method):
    ct, _, seeds = phantom
    # a click in soft tissue, far from any bone: no fragment can grow from it
    tissue = np.array(ct.TransformIndexToPhysicalPoint((70, 50, 36)))
    bad = {**seeds, 13: tissue[None]}
    with pytest.raises(InputError, match="label 13 came out empty"):
        seg.segment(ct, bad, method)
    ct_path, seeds_path, out = tmp_path / "ct.nii.gz", tmp_path / "seeds.mrk.json", tmp_path / "out.nii.gz"
    io.write_image(ct_path, ct)
    io.write_seeds(seeds_path, bad)
    with pytest.raises(InputError, match="label 13 came out empty"):
        seg.segment_files(ct_path, seeds_path, out, method=method)
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_label_that_keeps_little_more_than_its_seeds_is_reported(phantom, caplog):
    ct, _, seeds = phantom
    array = sitk.GetArrayFromImage(ct)
    array[30:32, 44:46, 66:68] = 1300  # a bright speck in the muscle, far from both bones
    speck = sitk.GetImageFromArray(array)
    speck.CopyInformation(ct)
    clicked = {**seeds, 13: np.array(speck.TransformIndexToPhysicalPoint((66, 44, 30)), float)[None]}
    result = seg.segment(speck, clicked, "cmf")
    assert 0 < result.info["voxels"][13] * np.prod(ct.GetSpacing()) / 1e3 < seg.SPECK_ML
    assert len(result.info["warnings"]) == 1 and result.info["warnings"][0].startswith("label 13: only")
    assert "label 13: only" in caplog.text
    assert seg.segment(ct, seeds, "cmf").info["warnings"] == []


def test_unknown_method_and_option(phantom):
    ct, _, seeds = phantom
    with pytest.raises(InputError, match="method 'watershed'"):
        seg.segment(ct, seeds, "watershed")
    with pytest.raises(InputError, match="segmentation options"):
        seg.segment(ct, seeds, "cmf", no_such_option=1)


# --- the file interface -------------------------------------------------------------------------

def test_segment_files_writes_labels_and_a_summary(phantom, tmp_path):
    ct, truth, seeds = phantom
    io.write_image(tmp_path / "ct.nii.gz", ct)
    io.write_seeds(tmp_path / "seeds.csv", seeds)
    out = tmp_path / "labels.nii.gz"
    summary = seg.segment_files(tmp_path / "ct.nii.gz", tmp_path / "seeds.csv", out)
    assert summary["labels"] == [1, 11, 12]
    assert set(summary["voxels"]) == {1, 11, 12} and all(v > 0 for v in summary["voxels"].values())
    assert "max-flow" in " ".join(summary["seconds"])
    json.dumps(summary)  # the CLI may print it
    written = io.read_image(out)
    assert io.same_grid(written, ct)
    assert metrics.evaluate(truth, written)["min_dice"] >= 0.92
    with pytest.raises(InputError, match="already exists"):
        seg.segment_files(tmp_path / "ct.nii.gz", tmp_path / "seeds.csv", out)
    seg.segment_files(tmp_path / "ct.nii.gz", tmp_path / "seeds.csv", out, method="region-grow", overwrite=True)


# --- the intensity model ------------------------------------------------------------------------

def test_shipped_intensity_model_is_a_bone_posterior():
    model = seg.load_intensity_model()
    (w_t, m_t, _), (w_c, m_c, _) = model.bone
    assert 150 < m_t < 500 < m_c < 1600 and abs(w_t + w_c - 1) < 1e-6
    table = seg.bone_probability_table(model)
    assert np.all(np.diff(table) >= 0)  # non-decreasing in HU
    p = seg.bone_probability(np.array([-1000.0, 0.0, 40.0, 350.0, 1300.0, 3000.0]), model)
    assert p[0] == 0 and p[1] < 0.01 and p[2] < 0.05 and p[3] > 0.5 and p[4] > 0.95 and p[5] == pytest.approx(1.0)


def test_fit_gaussian_mixture_recovers_two_components():
    rng = np.random.default_rng(3)
    values = np.concatenate([rng.normal(300, 60, 40000), rng.normal(1100, 150, 20000)])
    (w1, m1, s1), (w2, m2, s2) = seg.fit_gaussian_mixture(values, [250, 900], [100, 100])
    assert w1 == pytest.approx(2 / 3, abs=0.01) and w2 == pytest.approx(1 / 3, abs=0.01)
    assert m1 == pytest.approx(300, abs=3) and m2 == pytest.approx(1100, abs=5)
    assert s1 == pytest.approx(60, abs=3) and s2 == pytest.approx(150, abs=5)


def test_intensity_samples_of_a_subject(phantom):
    ct, truth, _ = phantom
    labels = np.where(sitk.GetArrayFromImage(truth) > 0, 2, 0)
    bone, tissue, prior = seg.intensity_samples(labels, sitk.GetArrayFromImage(ct), ct.GetSpacing(), 3.0)
    assert len(bone) == np.count_nonzero(labels) and 0.2 < prior < 0.8
    assert np.median(bone) > 300 and np.median(tissue) < 200


# --- a real fracture CT -------------------------------------------------------------------------

def test_real_fractured_innominate():
    """Case 001 of ../shared: the left innominate's two fragments where they meet (a box 25 mm around
    the fracture), on a soft-tissue background (0-60 HU and noise); one seed deep in each. The full
    cases are measured by benchmarks/bench_segmentation.py."""
    folder = require_shared(REAL_CT_DIR / "001")
    ct = sitk.ReadImage(str(folder / "001_LI.nii.gz"), sitk.sitkFloat32)
    mask = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "001_LI_mask.nii.gz")))
    spacing_zyx = np.array(ct.GetSpacing())[::-1]
    # the fracture: voxels of one fragment next to the other
    small = ndimage.find_objects((mask == 3).astype(np.uint8))[0]
    near = ndimage.binary_dilation(mask[small] == 3, iterations=2) & (mask[small] == 1)
    centre = np.argwhere(near).mean(0) + [s.start for s in small]
    reach = np.ceil(25.0 / spacing_zyx).astype(int)
    box = tuple(slice(max(int(c) - r, 0), int(c) + r) for c, r in zip(centre, reach))
    array = sitk.GetArrayFromImage(ct)[box]
    truth = mask[box]
    rng = np.random.default_rng(0)
    background = 30 + 30 * np.tanh(ndimage.gaussian_filter(rng.standard_normal(truth.shape), 8) * 20)
    array = np.where(truth > 0, array, background + rng.normal(0, 10, truth.shape)).astype(np.float32)
    image = sitk.GetImageFromArray(array)
    image.SetSpacing(ct.GetSpacing())
    image.SetDirection(ct.GetDirection())
    image.SetOrigin(ct.TransformIndexToPhysicalPoint([int(s.start) for s in box[::-1]]))
    seeds = {}
    for value, label in ((1, 11), (3, 12)):  # the box's faces count as outside (a click is in view)
        depth = ndimage.distance_transform_edt(np.pad(truth == value, 1), sampling=spacing_zyx)[1:-1, 1:-1, 1:-1]
        deepest = np.unravel_index(np.argmax(depth), depth.shape)
        seeds[label] = np.array([image.TransformIndexToPhysicalPoint([int(i) for i in deepest[::-1]])])
    labels = sitk.GetArrayFromImage(seg.segment(image, seeds).labels)
    for value, label in ((1, 11), (3, 12)):
        assert metrics.dice(truth == value, labels == label) >= 0.85, label


# --- the geodesic term --------------------------------------------------------------------------

def _ridge_block():
    """Two blocks of trabecular bone (320 HU) pressed together over a dense ridge (900 HU, 3 voxels
    thick) in muscle (40 HU), 1 mm voxels; returns (ct [z, y, x], seeds in the left block, on the ridge)."""
    ct = np.full((20, 20, 40), 40.0, np.float32)
    ct[4:16, 4:16, 4:36] = 320.0
    ct[4:16, 4:16, 19:22] = 900.0
    ct = ndimage.gaussian_filter(ct, 0.6)
    return ct, {1: np.array([[10, 10, 8]])}, {1: np.array([[10, 10, 20]])}


def test_geodesic_pays_for_climbing_a_contact_ridge_unless_the_seed_is_on_it():
    ct, left, on_ridge = _ridge_block()
    model = seg.load_intensity_model()
    probability = seg.bone_probability(ct, model)
    far = (10, 10, 32)  # in the right block

    def arrival(seeds, window_sd):
        params = seg.CMFParameters(distance_window_sd=window_sd)
        return seg.seed_distances(ct, (1.0, 1.0, 1.0), seeds, probability, model, params)[0][far]

    plain, contact = arrival(left, 0.0), arrival(left, 2.0)
    assert plain < 40 and contact > 3 * plain  # the ridge is invisible to the plain window only
    assert arrival(on_ridge, 2.0) == pytest.approx(arrival(on_ridge, 0.0))  # a seed on the ridge: fallback


def test_a_gap_thinner_than_a_coarse_voxel_stays_a_barrier_with_fine_barriers():
    """A 1 mm gap of tissue between two trabecular blocks nearly vanishes in the 2 mm block mean; with
    ``fine`` each coarse voxel takes its dearest fine voxel's cost, so crossing the gap stays dear."""
    ct = np.full((20, 20, 40), 40.0, np.float32)
    ct[4:16, 4:16, 4:36] = 320.0
    ct[:, :, 19] = 40.0  # the gap, one voxel
    ct = ndimage.gaussian_filter(ct, 0.6)
    model = seg.load_intensity_model()
    params = seg.CMFParameters()
    factors = (2, 2, 2)
    coarse = seg._block_mean(ct, factors)
    probability = seg.bone_probability(coarse, model)
    seeds = {1: np.array([[5, 5, 4]])}
    near, far = (5, 5, 8), (5, 5, 12)  # coarse voxels 8 mm before and after the gap

    def jump(fine):
        arrival = seg.seed_distances(coarse, (2.0, 2.0, 2.0), seeds, probability, model, params, fine=fine)[0]
        return arrival[far] - arrival[near]

    assert jump((ct, (1.0, 1.0, 1.0), factors)) > 2.5 * jump(None)


def _pressed_cortices(valley_hu: float = 650.0, length: int = 44):
    """Two trabecular blocks (320 HU) with cortices (1300 HU, 2 voxels) pressed together: the merged ridge
    holds one voxel of ``valley_hu`` where the two cortices meet, at x = ``length`` / 2; muscle (40 HU)
    around, 1 mm voxels, ``length`` along x."""
    contact = length // 2
    ct = np.full((20, 20, length), 40.0, np.float32)
    ct[2:18, 2:18, 2:length - 2] = 1300.0
    ct[4:16, 4:16, 4:contact - 2] = 320.0
    ct[4:16, 4:16, contact + 3:length - 4] = 320.0
    ct[2:18, 2:18, contact] = valley_hu
    return ct


def test_valley_depth_is_high_where_two_cortices_meet_and_nil_in_bone_and_along_an_edge():
    ct = _pressed_cortices()
    depth = seg.valley_depth(ct, (1.0, 1.0, 1.0), 40.0, 1400.0)
    assert depth[10, 10, 22] == pytest.approx(1300.0 - 650.0)
    assert depth[10, 10, 10] == 0 and depth[10, 10, 32] == 0  # trabecular interiors
    assert depth[10, 10, 3] == 0 and depth[10, 10, 4] == 0  # the cortex / trabecular step
    assert depth[10, 10, 1] == 0  # the bone surface


def test_valley_depth_with_solid_bone_keeps_the_contact_and_drops_a_thin_plates_marrow():
    ct = _pressed_cortices()
    plate = np.full((20, 20, 20), 40.0, np.float32)  # 4 voxels thick across y: cortex, 2 of marrow, cortex
    plate[2:18, 8:12, 2:18] = 1300.0
    plate[2:18, 9:11, 2:18] = 500.0
    plate = ndimage.gaussian_filter(plate, 0.6)  # the scanner's blur: the cortex spreads a halo
    contact = seg.valley_depth(ct, (1.0, 1.0, 1.0), 40.0, 1400.0, solid_mm=3.0)
    assert contact[10, 10, 22] == pytest.approx(1300.0 - 650.0)
    marrow = (10, 9, 10)
    assert seg.valley_depth(plate, (1.0, 1.0, 1.0), 40.0, 1400.0)[marrow] > 300.0  # the box top-hat: a valley
    assert seg.valley_depth(plate, (1.0, 1.0, 1.0), 40.0, 1400.0, solid_mm=3.0)[marrow] == 0


def test_the_bones_geodesic_pays_for_the_valley_between_pressed_cortices():
    """Under the wide window the merged ridge is one clipped plateau, so the valley where two cortices
    meet is invisible; with ``valley_hu`` crossing it is dear, and a ridge with no valley stays cheap."""
    model = seg.load_intensity_model()
    far = (10, 10, 32)  # in the right block

    def arrival(ct, valley_hu):
        probability = seg.bone_probability(ct, model)
        params = seg.CMFParameters()
        return seg.seed_distances(ct, (1.0, 1.0, 1.0), {1: np.array([[10, 10, 8]])}, probability, model,
                                  params, release_mm=3.0, valley_hu=valley_hu)[0][far]

    valley, ridge = _pressed_cortices(), _pressed_cortices(1300.0)
    assert arrival(valley, 300.0) > arrival(valley, 0.0) + 20.0
    assert arrival(ridge, 300.0) == pytest.approx(arrival(ridge, 0.0))
    assert arrival(valley, 0.0) == pytest.approx(arrival(ridge, 0.0), rel=0.05)


def test_a_valley_stays_dear_where_the_gradient_term_is_at_its_cap():
    """Where the contact between pressed cortices meets the bone's surface, the edge to soft tissue
    alone takes the gradient term to ``max_edge``; the valley's excess comes on top of it (capped on its
    own at ``valley_cap``) instead of vanishing under one shared cap, so a front running along the
    surface still pays for crossing the contact. Elsewhere along that surface nothing is added."""
    model = seg.load_intensity_model()
    params = seg.CMFParameters()
    high = model.trabecular[1] + params.distance_window_sd * model.trabecular[2]
    valley = (model.cortical[1] + 2.0 * model.cortical[2], params.bone_valley_hu, 0.0)
    exponent = seg._cost_exponent(_pressed_cortices(), (1.0, 1.0, 1.0), model.soft_tissue[1], high, params, valley)
    excess = (1300.0 - 650.0 - params.bone_valley_hu) / params.valley_scale_hu
    contact, surface = (10, 2, 22), (10, 2, 10)
    assert exponent[contact] == pytest.approx(params.max_edge + min(excess, params.valley_cap), abs=0.05)
    assert exponent[surface] == pytest.approx(params.max_edge)


def _pressed_fragments(valley_hu: float):
    """A bar broken across x = 44 mm into fragments 11 and 12 whose cortices (1300 HU, 2 voxels) press
    together there, a one-voxel sheet of ``valley_hu`` between them, beside an unbroken bar (the sacrum,
    1); 1 mm voxels, 15 HU noise. Clicks: 11 at 4 mm from the contact, 12 at 36 mm, 1 in its middle.
    Returns (ct, truth, seeds_kji)."""
    ct = np.concatenate([_pressed_cortices(valley_hu, 88), np.full((20, 16, 88), 40.0, np.float32)], axis=1)
    truth = np.zeros(ct.shape, np.uint8)
    truth[2:18, 2:18, 2:44], truth[2:18, 2:18, 44:86] = 11, 12
    ct[4:16, 22:34, 4:84] = 1300.0
    ct[6:14, 24:32, 6:82] = 320.0
    truth[4:16, 22:34, 4:84] = 1
    ct += np.random.default_rng(0).normal(0, 15, ct.shape).astype(np.float32)
    seeds = {11: np.array([[10, 10, 40]]), 12: np.array([[10, 10, 80]]), 1: np.array([[10, 28, 40]])}
    return ct, truth, seeds


def test_the_fragments_stage_cuts_where_two_cortices_press_together():
    """Under the fragments stage's flat window the dense contact is invisible, so the geodesic alone would
    split the bar near the midpoint between the clicks (x ~ 61 mm); with ``fragment_valleys`` the valley
    between the pressed cortices, thinner than a coarse block, is a barrier and the cut is the contact.
    A contact without a valley (one solid ridge) gives no such cue."""
    model = seg.load_intensity_model()

    def fragments(valley_hu, **options):
        ct, truth, seeds = _pressed_fragments(valley_hu)
        labels, _ = seg.cmf_segment_array(ct, (1.0, 1.0, 1.0), seeds, model, seg.CMFParameters(**options))
        last_of_11 = int(np.flatnonzero(labels[10, 10] == 11).max())
        return min(metrics.dice(labels == label, truth == label) for label in (11, 12)), last_of_11

    dice, cut = fragments(650.0)
    assert dice > 0.95 and abs(cut - 43) <= 4
    assert abs(fragments(650.0, fragment_valleys=False)[1] - 43) > 10
    assert abs(fragments(1300.0)[1] - 43) > 10


def test_a_seed_on_dense_cortex_starts_its_front_from_the_bone_around_it():
    """Under the wide window a click on dense cortex would have to climb down into the trabecular bone;
    with ``release_mm`` its front starts from the bone under the window's top within that radius, so the
    far side of its own block is reached as cheaply as from a trabecular click, while the ridge beyond
    stays dear."""
    ct, _, _ = _ridge_block()
    ct[4:6, 4:16, 4:19] = 1300.0  # a cortical plate on the left block, where the click lands
    model = seg.load_intensity_model()
    probability = seg.bone_probability(ct, model)
    params = seg.CMFParameters(distance_window_sd=2.0)
    on_cortex, trabecular = {1: np.array([[4, 10, 10]])}, {1: np.array([[8, 10, 10]])}
    near, far = (10, 10, 16), (10, 10, 32)

    def arrival(seeds, release_mm=None):
        return seg.seed_distances(ct, (1.0, 1.0, 1.0), seeds, probability, model, params,
                                  release_mm=release_mm)[0]

    released, reference = arrival(on_cortex, 3.0), arrival(trabecular)  # the reference: one voxel's front
    assert released[near] < 1.5 * reference[near]
    assert released[far] > 3.0 * released[near]  # the dense ridge is still a barrier
    assert arrival(on_cortex)[far] < 0.5 * released[far]  # without release the window falls back to flat


def test_a_click_on_the_wall_of_a_marrow_pocket_starts_its_front_from_the_bone_around_it():
    """A click on the steep edge of bone (here the wall of a fatty-marrow pocket, 276 HU) sits where the
    geodesic's local cost is dear in every direction, so its front could hardly leave it; with
    ``release_mm`` (the bones stage) every click starts from the bone within that radius, and reaches
    the rest of its bone as cheaply as a click 2 mm deeper would."""
    ct = np.full((24, 24, 40), 40.0, np.float32)
    ct[4:20, 4:20, 4:36] = 320.0
    ct[8:16, 8:16, 6:14] = 60.0  # the pocket
    ct = ndimage.gaussian_filter(ct, 0.6)
    model = seg.load_intensity_model()
    probability = seg.bone_probability(ct, model)
    target = (12, 12, 24)  # 10 mm into the bone beyond the pocket

    def arrival(x, release_mm=None):
        return seg.seed_distances(ct, (1.0, 1.0, 1.0), {1: np.array([[12, 12, x]])}, probability, model,
                                  seg.CMFParameters(), release_mm=release_mm)[0][target]

    wall, deeper = 14, 16
    assert arrival(wall) > 2.0 * arrival(deeper)  # without release the wall click is held back
    assert arrival(wall, 3.0) < arrival(deeper)
    assert arrival(wall, 3.0) < 0.5 * arrival(wall)


def test_region_grow_cuts_from_a_seed_in_bone_when_the_first_click_is_not():
    """A fragment's first click in fatty marrow or soft tissue (real CT 001's sacrum: -107 HU) must not
    leave the baseline's min-cut between two touching bones without a seed for that fragment."""
    ct, _, _ = _ridge_block()
    truth = np.zeros(ct.shape, np.uint8)
    truth[4:16, 4:16, 4:20], truth[4:16, 4:16, 20:36] = 1, 21
    image, labels = sitk.GetImageFromArray(ct), sitk.GetImageFromArray(truth)
    clicks = {1: np.array([[2.0, 2.0, 2.0], [10.0, 10.0, 10.0]]), 21: np.array([[30.0, 10.0, 10.0]])}  # x, y, z
    result = seg.segment(image, clicks, "region-grow")
    assert metrics.evaluate(labels, result.labels)["min_dice"] >= 0.8


def test_region_grow_cuts_from_every_click_unless_told_one_seed():
    """Two fragments of one bar of bone pressed together without an image cue at x = 24 mm: from one
    seed each (the study's protocol) the cut falls midway between the first clicks, x = 16; given every
    click (``one_seed=False``) it falls between the two clicks beside the contact."""
    ct = np.full((20, 20, 48), 40.0, np.float32)
    ct[4:16, 4:16, 4:44] = 320.0
    ct = ndimage.gaussian_filter(ct, 0.6)
    truth = np.zeros(ct.shape, np.uint8)
    truth[4:16, 4:16, 4:24], truth[4:16, 4:16, 24:44] = 1, 2
    image, labels = sitk.GetImageFromArray(ct), sitk.GetImageFromArray(truth)
    clicks = {1: np.array([[6.0, 10.0, 10.0], [22.0, 10.0, 10.0]]), 2: np.array([[26.0, 10.0, 10.0]])}  # x, y, z
    first_only = metrics.evaluate(labels, seg.segment(image, clicks, "region-grow").labels)
    every = metrics.evaluate(labels, seg.segment(image, clicks, "region-grow", one_seed=False).labels)
    assert first_only["fragments"][1]["dice"] < 0.85
    assert every["min_dice"] >= 0.9  # the 2 mm grid of the cut


def test_bones_first_keeps_each_bones_fragments_inside_that_bone(phantom):
    """The two stages compose: the fragments of the broken innominate (11, 12) fill the region the
    bones stage gives the innominate, and the unbroken sacrum keeps its region unchanged."""
    ct, truth, seeds = phantom
    array = sitk.GetArrayFromImage(ct).astype(np.float32)
    voxels = seg.seed_voxels(ct, seeds, array)
    model = seg.adapt_to_seeds(seg.load_intensity_model(), array, voxels, ct.GetSpacing())
    params = seg.CMFParameters()
    labels, info = seg.cmf_segment_array(array, ct.GetSpacing(), voxels, model, params)
    bones, _ = seg.cmf_solve(array, ct.GetSpacing(), {1: voxels[1], 2: np.concatenate([voxels[11], voxels[12]])},
                             model, params, release_mm=params.bone_seed_release_mm,
                             competition=params.bone_competition)
    assert np.array_equal(labels == 1, bones == 1)
    innominate = np.isin(labels, [11, 12])
    assert not np.any(innominate & (bones != 2))
    assert innominate.sum() >= 0.95 * np.sum(bones == 2)  # only the fracture gap may turn background
    assert {"bones_iterations", "bone_2_iterations"} <= set(info)
    assert metrics.evaluate(truth, box_image(labels, ct))["min_dice"] >= 0.9


def test_midline_costs_find_the_mirror_plane_despite_a_swap_and_ramp_past_the_margin():
    """Two mirror blocks about the plane x = 90 mm (anisotropic voxels), the left label also holding a
    chunk of the right block 11-27 mm past the plane (a swap across the symphysis): the trimmed bisector
    still finds the plane, so each label pays nothing on its side and within the margin, half the
    weight half-way up the ramp, and the whole weight beyond it."""
    spacing = (0.9, 1.0, 1.2)  # (x, y, z) mm
    labels = np.zeros((20, 30, 200), np.uint8)
    labels[:, :, 112:189] = 2  # x = 100.8-169.2 mm
    labels[:, :, 12:89] = 3    # its mirror image about i = 100 (x = 90 mm)
    labels[5:15, 10:20, 70:89] = 2  # the swapped chunk
    costs = seg.midline_costs(labels, spacing, [2], [3], margin_mm=10.0, ramp_mm=10.0, weight=1.0)
    x_mm = np.arange(200) * 0.9

    def cost(label, x):
        return costs[label][10, 15, int(np.argmin(np.abs(x_mm - x)))]

    assert cost(2, 150) == 0 and cost(3, 30) == 0  # each on its own side
    assert cost(2, 82) == 0 and cost(3, 98) == 0  # within the margin past the plane
    assert cost(2, 90 - 15.3) == pytest.approx(0.53, abs=0.03)
    assert cost(3, 90 + 15.3) == pytest.approx(0.53, abs=0.03)
    assert cost(2, 50) == 1.0 and cost(3, 130) == 1.0
    plain = (np.argwhere(labels == 2)[:, 2].mean() + np.argwhere(labels == 3)[:, 2].mean()) / 2 * 0.9
    assert abs(plain - 90) > 1.0  # the swap biases the plain bisector: the trimming matters here
    assert seg.midline_costs(np.where(labels == 3, 0, labels), spacing, [2], [3], 10.0, 10.0, 1.0) == {}


def _innominates_bar():
    """One long bone (cortex 1300 HU, trabecular 320, muscle 40 around, 1 mm voxels) standing for the two
    innominates meeting at the mid-sagittal plane x = 75.5 mm with no barrier between them - a symphysis
    pressed shut - the left one broken by a 3 mm gap at x = 125-127. Returns (ct, seeds): the right
    innominate (21) clicked 65 mm from the plane, the left (11) 4.5 mm from it, as in the benchmark's
    symphysis swaps."""
    rng = np.random.default_rng(0)
    ct = np.full((24, 24, 152), 40.0, np.float32)
    ct[3:21, 3:21, 1:151] = 1300.0
    ct[5:19, 5:19, 3:149] = 320.0
    ct[:, :, 125:128] = 40.0
    ct = ndimage.gaussian_filter(ct, 0.6) + rng.normal(0, 15, ct.shape).astype(np.float32)
    seeds = {11: np.array([[12, 12, 80]]), 12: np.array([[12, 12, 140]]), 21: np.array([[12, 12, 10]])}
    return ct, seeds


@pytest.mark.parametrize("broken", [True, False], ids=["bones stage", "one solve"])
def test_the_midline_prior_stops_an_innominate_taking_the_other_past_the_plane(broken):
    """The left innominate's click lies near the plane, so its front reaches 30 mm into the right one
    before the right's front does; with the prior (by default a 5 mm margin and a 10 mm ramp) the left
    label stops within 16 mm of the plane and keeps its own side, on both paths (bones first, and all
    labels at once)."""
    ct, seeds = _innominates_bar()
    if not broken:
        seeds.pop(12)
    model = seg.load_intensity_model()

    def reach(params):
        labels, _ = seg.cmf_segment_array(ct, (1.0, 1.0, 1.0), seeds, model, params)
        return np.argwhere(labels == 11)[:, 2].min(), np.argwhere(labels == 21)[:, 2].max()

    left_off, right_off = reach(seg.CMFParameters(bone_midline_mm=0.0))
    assert left_off <= 50 and right_off <= 50  # the swap: 25+ mm of the right innominate labelled left
    left_on, right_on = reach(seg.CMFParameters())
    assert 60 <= left_on <= 75 and 60 <= right_on < 76


def test_band_graph_links_face_neighbours_of_each_domain_and_pulls_towards_known_labels():
    """The stacked graph against a count over every voxel's six faces: edges, the divergence's signs,
    each voxel's label-nodes, and the boundary pull (1 - 2 u) / h of the known labels outside."""
    rng = np.random.default_rng(3)
    shape, spacing = (4, 5, 6), (0.8, 1.0, 1.5)  # (x, y, z) mm
    h = np.array(spacing)[::-1]
    band_flat = np.sort(rng.choice(np.prod(shape), 70, replace=False))
    domains = [rng.random(len(band_flat)) < p for p in (0.8, 0.5, 0.3)]
    known = rng.integers(0, 3, shape).astype(np.uint8)
    graph = seg.band_graph(band_flat, domains, shape, spacing, known)

    node_of = {(i, int(band_flat[v])): j for j, (i, v) in enumerate(zip(graph.label_index, graph.node))}
    assert len(node_of) == sum(int(d.sum()) for d in domains)
    expected_edges, expected_pull = set(), np.zeros(len(graph.node))
    in_band = set(band_flat.tolist())
    for (i, flat), j in node_of.items():
        kji = np.array(np.unravel_index(flat, shape))
        for axis in range(3):
            for sign in (1, -1):
                other = kji.copy()
                other[axis] += sign
                if not 0 <= other[axis] < shape[axis]:
                    continue  # the image border is free
                neighbour = int(np.ravel_multi_index(tuple(other), shape))
                if (i, neighbour) in node_of:
                    if sign > 0:
                        expected_edges.add((j, node_of[i, neighbour], 1 / h[axis]))
                else:
                    u = 0.0 if neighbour in in_band else float(known.flat[neighbour] == i)
                    expected_pull[j] += (1 - 2 * u) / h[axis]
    edges = {(int(a), int(b), float(w)) for a, b, w in zip(graph.tail, graph.head, graph.weight)}
    assert len(edges) == len(graph.tail) and len(edges) == len(expected_edges)
    assert {(a, b) for a, b, _ in edges} == {(a, b) for a, b, _ in expected_edges}
    assert np.allclose(sorted(w for *_, w in edges), sorted(w for *_, w in expected_edges))
    assert np.allclose(graph.boundary, expected_pull, atol=1e-6)
    assert np.all(np.diff(graph.tail) >= 0)  # ordered by tail

    # div q through the node rows equals -grad^T q through the edge list
    q = rng.normal(size=len(graph.tail)).astype(np.float32)
    rows = [np.sum(graph.node_edge_sign[s:e] * q[graph.node_edges[s:e]])
            for s, e in zip(graph.node_edge_start[:-1], graph.node_edge_start[1:])]
    divergence = np.zeros(len(graph.node))
    np.add.at(divergence, graph.tail, graph.weight * q)
    np.add.at(divergence, graph.head, -graph.weight * q)
    assert np.allclose(rows, divergence, atol=1e-5)
    for v in range(len(band_flat)):
        mine = graph.voxel_nodes[graph.voxel_start[v]:graph.voxel_start[v + 1]]
        assert sorted(mine.tolist()) == sorted(np.flatnonzero(graph.node == v).tolist())


@pytest.mark.parametrize("radius", [(1, 1, 1), (2, 0, 3), (0, 4, 1)])
def test_box_extreme_is_scipys_maximum_and_minimum_filter(radius):
    """The compiled box filter against scipy's, on an array thinner than the box along one axis."""
    values = np.random.default_rng(5).normal(size=(9, 3, 11)).astype(np.float32)
    size = [2 * r + 1 for r in radius]
    assert np.array_equal(seg.box_extreme(values, radius, maximum=True), ndimage.maximum_filter(values, size))
    assert np.array_equal(seg.box_extreme(values, radius, maximum=False), ndimage.minimum_filter(values, size))


def test_gradient_magnitude_is_a_ramps_slope_in_hu_per_mm_on_an_anisotropic_grid():
    spacing = (0.8, 1.1, 1.6)  # (x, y, z) mm
    z, y, x = np.meshgrid(*[np.arange(n) * h for n, h in zip((24, 30, 36), spacing[::-1])], indexing="ij")
    ramp = (3.0 * x - 4.0 * y + 12.0 * z).astype(np.float32)  # HU, slope 13 HU/mm
    inner = seg.gradient_magnitude(ramp, spacing, sigma_mm=1.0)[8:-8, 8:-8, 8:-8]
    assert np.allclose(inner, 13.0, rtol=1e-4)


def test_enclosed_in_slices_takes_marrow_behind_a_gap_but_not_a_channel():
    shell = np.zeros((20, 20, 20), bool)
    shell[2:18, 2:18, 2:18] = True
    shell[4:16, 4:16, 4:16] = False        # a 12^3 cavity inside a cortex 2 voxels thick
    assert np.array_equal(seg.enclosed_in_slices(shell), ~shell & ndimage.binary_fill_holes(shell))
    shell[9:11, 9:11, 16:18] = False       # a 2 x 2 gap in one wall opens it: no longer a hole in 3D
    assert not (ndimage.binary_fill_holes(shell) & ~shell).any()
    taken = seg.enclosed_in_slices(shell)
    in_line = np.zeros_like(shell)
    in_line[9:11, 9:11, 4:16] = True       # the column of marrow that sees out through the gap
    cavity = np.zeros_like(shell)
    cavity[4:16, 4:16, 4:16] = True
    assert np.array_equal(taken, cavity & ~in_line)

    tube = np.zeros((20, 20, 40), bool)    # a channel (the sacral canal): enclosed only across its axis
    tube[5:15, 5:15] = True
    tube[8:12, 8:12] = False
    assert not seg.enclosed_in_slices(tube).any()
    assert seg.enclosed_in_slices(tube, orientations=1).sum() == 4 * 4 * 40


def test_fill_cavities_gives_each_label_its_own_cavity_and_leaves_other_labels():
    labels = np.zeros((20, 20, 40), np.uint8)
    labels[2:18, 2:18, 2:18] = 11
    labels[4:16, 4:16, 4:16] = 0
    labels[9:11, 9:11, 16:18] = 0           # the gap
    labels[2:18, 2:18, 22:38] = 12
    labels[4:16, 4:16, 24:36] = 0
    labels[6:8, 6:8, 26:28] = 11            # a speck of another label inside 12's cavity stays as it is
    filled = seg.fill_cavities(labels.copy(), [11, 12])
    assert np.count_nonzero((filled == 11) & (labels == 0)) == 12 ** 3 - 2 * 2 * 12
    assert np.count_nonzero((filled == 12) & (labels == 0)) == 12 ** 3 - 2 * 2 * 2
    assert np.array_equal(filled[labels != 0], labels[labels != 0])


def _fronts_over_two_bones(bone_hu: float, second: slice):
    """The first front's arrival (seeded at x = 8 in the bone at x 2-14, another bone at ``second``; 1 mm
    voxels, the rest soft tissue at its mean) under the atlas model and under a fatty one: real CT 001's
    clicks in fatty marrow widened the trabecular component to 264 +- 142 HU (session 28)."""
    default = seg.load_intensity_model()
    (w_trabecular, _, _), cortical = default.bone
    fatty = dataclasses.replace(default, bone=((w_trabecular, 264.0, 142.0), cortical))
    assert seg.bone_probability(np.array([default.soft_tissue[1]], np.float32), fatty)[0] > 0.1
    ct = np.full((12, 12, 40), default.soft_tissue[1], np.float32)
    ct[2:10, 2:10, 2:15] = bone_hu
    ct[2:10, 2:10, second] = bone_hu
    for model in (default, fatty):
        probability = seg.data_probability(ct, model, seg.CMFParameters())
        arrival = seg.seed_distances(ct, (1.0, 1.0, 1.0), {1: np.array([[6, 6, 8]])}, probability, model,
                                     seg.CMFParameters())[0]
        assert np.isfinite(arrival[6, 6, 2:15]).all()
        yield arrival


def test_fronts_stay_out_of_soft_tissue_when_a_wide_trabecular_model_calls_it_bone_like():
    # with the fatty model soft tissue has P(bone) = 0.175, and the sacrum's front ran through it into the
    # ilium (session 28)
    for arrival in _fronts_over_two_bones(400.0, slice(25, 38)):  # another bone 10 mm of soft tissue away
        assert not np.isfinite(arrival[:, :, 16:24]).any()   # no front through the soft tissue
        assert not np.isfinite(arrival[6, 6, 25:38]).any()


def test_fronts_do_not_bridge_a_joint_space_two_voxels_wide():
    # real CT 001 under other clicks: a closing of the fronts' domain filled its right sacroiliac joint
    # space (1-2 coarse voxels of tissue between fatty bone), and the sacrum's front crossed into the
    # ilium, whose one click lay 50 mm away (session 29)
    for arrival in _fronts_over_two_bones(250.0, slice(17, 38)):  # across a joint space of two voxels
        assert not np.isfinite(arrival[:, :, 15:17]).any()   # the joint space
        assert not np.isfinite(arrival[6, 6, 17:38]).any()
