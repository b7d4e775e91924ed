import json

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import geometry as g
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii", ".nrrd", ".seg.nrrd", ".mha", ".mhd"])
def test_image_round_trip_keeps_grid(tmp_path, oblique_image, suffix):
    path = io.write_image(tmp_path / f"ct{suffix}", oblique_image)
    image = io.read_image(path)
    assert image.GetSize() == oblique_image.GetSize()
    np.testing.assert_allclose(image.GetSpacing(), oblique_image.GetSpacing(), atol=1e-5)
    np.testing.assert_allclose(image.GetOrigin(), oblique_image.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(image.GetDirection(), oblique_image.GetDirection(), atol=1e-5)
    np.testing.assert_allclose(sitk.GetArrayFromImage(image), sitk.GetArrayFromImage(oblique_image), atol=1e-4)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_dicom_series_folder_is_read(tmp_path):
    array = (np.arange(6 * 8 * 10).reshape(6, 8, 10) % 200).astype(np.int16)
    volume = sitk.GetImageFromArray(array)
    volume.SetSpacing((0.7, 0.7, 1.5))
    volume.SetOrigin((-10.0, 20.0, 30.0))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(volume.GetDepth()):
        slice_image = volume[:, :, k]
        position = volume.TransformIndexToPhysicalPoint((0, 0, k))
        for tag, value in [("0020|0032", "\\".join(f"{v:f}" for v in position)),
                           ("0020|0037", "1\\0\\0\\0\\1\\0"), ("0020|0013", str(k + 1)),
                           ("0028|0030", "0.7\\0.7"), ("0018|0050", "1.5"), ("0008|0060", "CT"),
                           ("0020|000e", "1.2.826.0.1.3680043.2.1125.1.1"), ("0020|000d", "1.2.826.0.1.3680043.2.1125.1")]:
            slice_image.SetMetaData(tag, value)
        writer.SetFileName(str(tmp_path / f"slice{k:03d}.dcm"))
        writer.Execute(slice_image)
    image = io.read_image(tmp_path)
    assert image.GetSize() == (10, 8, 6)
    np.testing.assert_allclose(image.GetSpacing(), (0.7, 0.7, 1.5), atol=1e-4)
    np.testing.assert_allclose(image.GetOrigin(), (-10.0, 20.0, 30.0), atol=1e-4)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), array)


def test_existing_output_needs_overwrite(tmp_path, oblique_image):
    path = io.write_image(tmp_path / "ct.nii.gz", oblique_image)
    with pytest.raises(InputError, match="already exists"):
        io.write_image(path, oblique_image)
    io.write_image(path, oblique_image, overwrite=True)


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with io.atomic_path(tmp_path / "out.json") as temporary:
            temporary.write_text("half")
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with io.atomic_directory(tmp_path / "plan") as folder:
            (folder / "plan.json").write_text("{}")
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_replaces_with_overwrite(tmp_path):
    with io.atomic_directory(tmp_path / "plan") as folder:
        (folder / "a.txt").write_text("1")
    with io.atomic_directory(tmp_path / "plan", overwrite=True) as folder:
        (folder / "b.txt").write_text("2")
    assert sorted(p.name for p in (tmp_path / "plan").iterdir()) == ["b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["plan"]


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_markups_round_trip_in_either_coordinate_system(tmp_path, system):
    seeds = {1: np.array([[1.0, 2.0, 3.0]]), 21: np.array([[-4.0, 5.5, 6.0], [7.0, -8.0, 9.0]])}
    path = io.write_seeds(tmp_path / "seeds.mrk.json", seeds, coordinate_system=system)
    document = json.loads(path.read_text())
    stored = document["markups"][0]["controlPoints"][0]["position"]
    assert stored == ([-1.0, -2.0, 3.0] if system == "RAS" else [1.0, 2.0, 3.0])
    loaded = io.read_seeds(path)
    assert sorted(loaded) == [1, 21]
    for label in seeds:
        np.testing.assert_allclose(loaded[label], seeds[label])


def test_slicer_ras_markups_are_converted_to_lps(tmp_path):
    path = tmp_path / "s.mrk.json"
    path.write_text(json.dumps({"markups": [{"type": "Fiducial", "coordinateSystem": "RAS",
                                             "controlPoints": [{"label": "11", "position": [10, 20, 30]}]}]}))
    np.testing.assert_allclose(io.read_seeds(path)[11], [[-10, -20, 30]])


def test_csv_seeds(tmp_path):
    path = tmp_path / "seeds.csv"
    path.write_text("label,x,y,z\n1,1,2,3\n11,4,5,6\n1,7,8,9\n")
    seeds = io.read_seeds(path)
    np.testing.assert_allclose(seeds[1], [[1, 2, 3], [7, 8, 9]])
    io.write_seeds(tmp_path / "out.csv", seeds)
    np.testing.assert_allclose(io.read_seeds(tmp_path / "out.csv")[11], [[4, 5, 6]])


@pytest.mark.parametrize("suffix", [".tfm", ".h5"])
def test_transform_file_round_trip_against_simpleitk_reader(tmp_path, suffix):
    center = np.array([30.0, -10.0, 5.0])
    motion = g.rigid_matrix([4.0, -2.0, 7.0, 0.1, -0.2, 0.15], center)
    path = io.write_transform(tmp_path / f"plan{suffix}", motion)
    itk_transform = sitk.ReadTransform(str(path))
    points = np.random.default_rng(2).normal(0, 60, (8, 3))
    moved = g.apply_transform(motion, points)
    # Slicer's (ITK resampling) direction: the file maps the planned position back to the preoperative one.
    np.testing.assert_allclose([itk_transform.TransformPoint(tuple(p)) for p in moved], points, atol=1e-6)
    np.testing.assert_allclose(io.read_transform(path), motion, atol=1e-9)


def test_label_map_on_other_grid_is_rejected(oblique_image):
    other = sitk.Image(oblique_image.GetSize(), sitk.sitkUInt8)
    other.CopyInformation(oblique_image)
    io.check_same_grid(other, oblique_image, "labels.nii.gz", "ct.nii.gz")
    other.SetSpacing((1.0, 1.0, 1.0))
    with pytest.raises(InputError, match=r"labels.nii.gz: grid differs from ct.nii.gz"):
        io.check_same_grid(other, oblique_image, "labels.nii.gz", "ct.nii.gz")


def test_seed_outside_image_is_named(oblique_image):
    inside = np.array(oblique_image.TransformIndexToPhysicalPoint((3, 3, 3)))
    io.check_points_in_image({1: inside[None]}, oblique_image)
    with pytest.raises(InputError, match=r"seed of label 11 at LPS .* outside the image"):
        io.check_points_in_image({1: inside[None], 11: (inside + 500)[None]}, oblique_image)


@pytest.mark.parametrize("content, reason", [
    (None, "no such file"),
    (b"not an image at all", "cannot read image"),
])
def test_bad_image_files(tmp_path, content, reason):
    path = tmp_path / "ct.nii.gz"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError, match=reason) as caught:
        io.read_image(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_2d_image_rejected_where_3d_needed(tmp_path):
    path = io.write_image(tmp_path / "flat.mha", sitk.Image(10, 10, sitk.sitkFloat32))
    with pytest.raises(InputError, match="expected a 3D image, got 2D"):
        io.read_image(path)
    assert io.read_image(path, dimension=2).GetDimension() == 2


@pytest.mark.parametrize("text, reason", [
    ('{"markups": []}', "no 'markups'"),
    ('{"markups": [{"coordinateSystem": "XYZ", "controlPoints": []}]}', "unknown coordinateSystem"),
    ('{"markups": [{"controlPoints": [{"label": "femur", "position": [1, 2, 3]}]}]}', "not a fragment number"),
    ('{"markups": [{"controlPoints": [{"label": "1", "position": [1, 2]}]}]}', "three finite numbers"),
    ('{"markups": [{"controlPoints": []}]}', "no seed points"),
    ("{not json", "not valid JSON"),
])
def test_bad_seed_files(tmp_path, text, reason):
    path = tmp_path / "seeds.mrk.json"
    path.write_text(text)
    with pytest.raises(InputError, match=reason):
        io.read_seeds(path)
