"""The shipped reference pelvis is oriented by anatomy (LPS) and labelled as CTPelvic1K.

The label map is read with SimpleITK only (no vtk); the .vtp check skips without vtk.
LPS: +x patient left, +y posterior, +z superior. Labels: 1 sacrum, 2 right, 3 left innominate.
"""

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage
from scipy.spatial import cKDTree

RESOURCES = Path(__file__).resolve().parents[1] / "Resources"
LABELS_PATH = RESOURCES / "pelvis_reference_labels.nii.gz"
VTP_PATH = RESOURCES / "pelvis_reference.vtp"
NOTICE_PATH = RESOURCES / "pelvis_reference_NOTICE.txt"

SACRUM, RIGHT, LEFT = 1, 2, 3


@pytest.fixture(scope="module")
def labels():
    image = sitk.ReadImage(str(LABELS_PATH))
    array = sitk.GetArrayFromImage(image)  # (z, y, x)
    return {"image": image, "array": array,
            "origin": np.array(image.GetOrigin()), "spacing": np.array(image.GetSpacing())}


def lps(labels, mask):
    """LPS mm (N, 3) of the voxel centres where ``mask`` (z, y, x) is true (identity direction)."""
    zyx = np.argwhere(mask)
    return labels["origin"] + zyx[:, ::-1] * labels["spacing"]


def centroid(labels, label):
    return lps(labels, labels["array"] == label).mean(axis=0)


def volume_ml(labels, label):
    return float((labels["array"] == label).sum() * np.prod(labels["spacing"]) / 1000.0)


def fibonacci_sphere(n):
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * k
    return np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])


def acetabulum_centre(labels, label, grid_mm=5.0):
    """Centre of the innominate's acetabular cup: the exterior point 18-32 mm from the bone that
    sees bone (within 36 mm) over the widest solid angle (a hemispherical cup, ~0.5-0.6)."""
    mask = labels["array"] == label
    shell = mask & ~ndimage.binary_erosion(mask)
    surface = lps(labels, shell)
    surface = surface[np.unique(np.floor(surface / 3.0), axis=0, return_index=True)[1]]  # ~3 mm sampling
    tree = cKDTree(surface)
    lo, hi = surface.min(0) - 32.0, surface.max(0) + 32.0
    grid = np.stack(np.meshgrid(*[np.arange(lo[i], hi[i], grid_mm) for i in range(3)], indexing="ij"),
                    axis=-1).reshape(-1, 3)
    depth, _ = tree.query(grid)
    candidates = grid[(depth >= 18.0) & (depth <= 32.0)]
    bins = fibonacci_sphere(200).astype(np.float32)
    # every (candidate, surface point) pair within 36 mm, in chunks: the direction bins that each
    # candidate sees, counted without a Python loop over candidates
    score = np.full(len(candidates), -1.0)
    for start in range(0, len(candidates), 2000):
        chunk = candidates[start:start + 2000]
        near = tree.query_ball_point(chunk, 36.0)
        counts = np.array([len(n) for n in near])
        owner = np.repeat(np.arange(len(chunk)), counts)
        d = (surface[np.concatenate(near).astype(int)] - chunk[owner]).astype(np.float32)
        seen = np.unique(owner * len(bins) + np.argmax(d @ bins.T, axis=1))
        chunk_score = np.bincount(seen // len(bins), minlength=len(chunk)) / len(bins)
        score[start:start + len(chunk)] = np.where(counts >= 20, chunk_score, -1.0)
    best = int(np.argmax(score))
    return candidates[best], score[best]


@pytest.fixture(scope="module")
def acetabula(labels):
    return {label: acetabulum_centre(labels, label) for label in (RIGHT, LEFT)}


def test_label_map_geometry(labels):
    image = labels["image"]
    assert image.GetPixelID() == sitk.sitkUInt8
    assert np.allclose(image.GetSpacing(), (1.0, 1.0, 1.0))
    assert np.allclose(image.GetDirection(), np.eye(3).ravel())
    assert set(np.unique(labels["array"]).tolist()) == {0, SACRUM, RIGHT, LEFT}
    # centred: the bounding box of the bones is centred on the origin, 5 mm margin all round
    bones = lps(labels, labels["array"] > 0)
    assert np.all(np.abs(bones.min(0) + bones.max(0)) / 2 <= 1.0)
    size = np.array(image.GetSize())
    top = labels["origin"] + (size - 1) * labels["spacing"]
    assert np.all(bones.min(0) - labels["origin"] >= 4.0) and np.all(top - bones.max(0) >= 4.0)


def test_left_innominate_at_positive_x(labels):
    assert centroid(labels, LEFT)[0] > 40.0
    assert centroid(labels, RIGHT)[0] < -40.0
    sacrum_x = centroid(labels, SACRUM)[0]
    assert centroid(labels, RIGHT)[0] < sacrum_x < centroid(labels, LEFT)[0]


def symphysis_region(labels):
    """The most anterior innominate voxels near the midline (the pubic symphysis)."""
    midline = 0.5 * (centroid(labels, RIGHT)[0] + centroid(labels, LEFT)[0])
    points = lps(labels, (labels["array"] == RIGHT) | (labels["array"] == LEFT))
    near = points[np.abs(points[:, 0] - midline) <= 15.0]
    assert len(near) > 500, "no innominate bone near the midline: no pubic symphysis"
    return near[near[:, 1] <= near[:, 1].min() + 10.0]


def test_sacrum_posterior_to_pubic_symphysis(labels):
    symphysis = symphysis_region(labels)
    assert centroid(labels, SACRUM)[1] > symphysis[:, 1].mean() + 40.0
    # the symphysis is the front of the pelvic ring: only the anterior iliac spines are comparable
    pelvis = lps(labels, labels["array"] > 0)
    assert symphysis[:, 1].mean() < np.quantile(pelvis[:, 1], 0.05)


def test_iliac_crests_superior_to_centroid_and_acetabula(labels, acetabula):
    for label in (RIGHT, LEFT):
        points = lps(labels, labels["array"] == label)
        crest = points[points[:, 2] >= points[:, 2].max() - 5.0].mean(axis=0)  # superior-most voxels
        centre, coverage = acetabula[label]
        assert coverage > 0.45, "no hemispherical acetabular cup found"
        assert crest[2] > points.mean(axis=0)[2] + 40.0
        assert crest[2] > centre[2] + 80.0
        # and the ischial end is the near end: the acetabulum sits in the lower half of the bone
        assert centre[2] < 0.5 * (points[:, 2].min() + points[:, 2].max())


def test_acetabula_open_laterally(labels, acetabula):
    """Chirality: each cup lies lateral to its innominate's centroid (left cup at +x)."""
    assert acetabula[LEFT][0][0] > centroid(labels, LEFT)[0] > 0.0
    assert acetabula[RIGHT][0][0] < centroid(labels, RIGHT)[0] < 0.0


def test_volumes(labels):
    right, left, sacrum = volume_ml(labels, RIGHT), volume_ml(labels, LEFT), volume_ml(labels, SACRUM)
    assert abs(right - left) <= 0.2 * max(right, left)
    assert 150.0 <= right <= 350.0 and 150.0 <= left <= 350.0
    # closed sacral envelope (the sacral canal is inside the closed surface)
    assert 80.0 <= sacrum <= 250.0


@pytest.mark.parametrize("label", [SACRUM, RIGHT, LEFT])
def test_each_bone_is_one_solid_component(labels, label):
    mask = labels["array"] == label
    _, count = ndimage.label(mask)  # face connectivity
    assert count == 1
    filled = ndimage.binary_fill_holes(mask)
    assert int(filled.sum() - mask.sum()) == 0, "hollow voxelisation"
    # solid, not a shell: most voxels are interior
    assert ndimage.binary_erosion(mask).sum() > 0.3 * mask.sum()


def test_notice_names_source_and_licence():
    text = NOTICE_PATH.read_text(encoding="utf-8")
    assert "gias3.examples 3.0.0" in text and "2007_5028" in text
    assert "Mozilla Public License Version 2.0" in text and "Exhibit B" in text


def test_vtp_has_bone_array(labels):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(VTP_PATH))
    reader.Update()
    poly = reader.GetOutput()
    assert poly.GetNumberOfCells() > 0
    point_bone = poly.GetPointData().GetArray("bone")
    cell_bone = poly.GetCellData().GetArray("bone")
    assert point_bone is not None and cell_bone is not None
    assert set(np.unique(vtk_to_numpy(point_bone)).tolist()) == {SACRUM, RIGHT, LEFT}
    assert set(np.unique(vtk_to_numpy(cell_bone)).tolist()) == {SACRUM, RIGHT, LEFT}
    # same frame as the label map: each bone's mesh centroid near its voxel centroid
    points = vtk_to_numpy(poly.GetPoints().GetData())
    bone = vtk_to_numpy(point_bone)
    for label in (SACRUM, RIGHT, LEFT):
        assert np.linalg.norm(points[bone == label].mean(0) - centroid(labels, label)) < 10.0
