"""C-arm model, nominal views, DRR line integrals and fluoroscopy image formation."""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import index_to_physical_matrix, invert, voxel_centers
from fracture_reduction.logic.projection import (
    CONVENTION, CArmGeometry, bin_pixels, fluoroscopy_image, hu_to_attenuation, line_integrals,
    nominal_view, simulate_fluoroscopy, write_view_png)

SIZE = (120, 100, 90)                      # (i, j, k) voxels
SPACING = (1.0, 1.2, 0.9)                  # anisotropic, mm
DIRECTION = Rotation.from_rotvec(np.radians(20) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14)).as_matrix()
ORIGIN = (-47.0, 31.0, -12.5)
BEAD_OFFSET = np.array([18.0, -12.0, 15.0])  # bead centre relative to the volume centre, mm
BEAD_RADIUS = 1.5


def _volume(values) -> sitk.Image:
    """A (k, j, i) array on the test grid: non-identity direction, anisotropic spacing, offset origin."""
    image = sitk.GetImageFromArray(np.asarray(values, dtype=np.float32))
    image.SetSpacing(SPACING)
    image.SetOrigin(ORIGIN)
    image.SetDirection(DIRECTION.ravel().tolist())
    return image


def _center(image: sitk.Image) -> np.ndarray:
    return index_to_physical_matrix(image)[:3] @ np.append((np.array(image.GetSize()) - 1) / 2.0, 1.0)


@pytest.fixture(scope="module")
def bead():
    """Zero attenuation except a dense anti-aliased sphere (0.5 /mm) at a known LPS point."""
    empty = _volume(np.zeros(SIZE[::-1]))
    point = _center(empty) + BEAD_OFFSET
    distance = np.linalg.norm(voxel_centers(empty) - point, axis=1).reshape(SIZE[::-1])
    # Partial-volume ramp one voxel wide, so the voxelised bead is centred on the point.
    values = 0.5 * np.clip(BEAD_RADIUS + 0.5 - distance, 0.0, 1.0)
    return _volume(values), point


def _centroid(drr: np.ndarray) -> np.ndarray:
    rows, cols = np.indices(drr.shape)
    return np.array([(drr * cols).sum(), (drr * rows).sum()]) / drr.sum()


def _coarse(name, center, **kwargs):
    return nominal_view(name, center, shape=(200, 200), pixel_size_mm=1.2, **kwargs)


# --- (a) bead check --------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["ap", "inlet"])
def test_bead_projects_where_the_geometry_says(bead, name, tmp_path):
    volume, point = bead
    geometry = _coarse(name, _center(volume))
    drr = line_integrals(volume, geometry)
    assert drr.shape == (200, 200) and drr.dtype == np.float32
    assert np.linalg.norm(_centroid(drr) - geometry.project(point)[0]) < 0.5

    path = geometry.save(tmp_path / "geometry.json")
    loaded = CArmGeometry.load(path)
    assert loaded == geometry
    drr_loaded = line_integrals(volume, loaded)
    assert np.linalg.norm(_centroid(drr_loaded) - loaded.project(point)[0]) < 0.5


def test_bead_with_perturbed_geometry(bead):
    """A tilted detector (normal no longer along the central ray) and shifted source still agree."""
    volume, point = bead
    geometry = _coarse("outlet", _center(volume)).perturbed([5, -3, 8, -4, 2, 6, 0.05, -0.04, 0.08])
    drr = line_integrals(volume, geometry)
    assert np.linalg.norm(_centroid(drr) - geometry.project(point)[0]) < 0.5


def test_bead_line_integral_is_its_mass_per_area(bead):
    """Summed over the detector, the DRR of a small bead is its mass times the pixel density."""
    volume, point = bead
    geometry = _coarse("ap", _center(volume))
    drr = line_integrals(volume, geometry)
    voxel_volume = np.prod(SPACING)
    mass = sitk.GetArrayViewFromImage(volume).sum() * voxel_volume
    magnification = geometry.source_to_detector_mm / ((point - geometry.source) @ geometry.detector_normal)
    expected = mass * magnification ** 2 / geometry.pixel_size ** 2
    assert drr.sum() == pytest.approx(expected, rel=0.02)


# --- (b) matrix, project and pixel positions ---------------------------------------------------------

def test_projection_matrix_project_and_pixel_positions_agree():
    geometry = nominal_view("iliac-oblique-left", [12.0, -30.0, 55.0], shape=(60, 80), pixel_size_mm=2.0)
    geometry = geometry.perturbed([3, -2, 1, 4, 5, -6, 0.02, 0.03, -0.05])
    points = np.random.default_rng(0).uniform(-80, 80, (50, 3)) + [12.0, -30.0, 55.0]
    homogeneous = np.c_[points, np.ones(len(points))] @ geometry.projection_matrix.T
    assert np.allclose(homogeneous[:, :2] / homogeneous[:, 2:], geometry.project(points), atol=1e-9)

    positions = geometry.pixel_positions()
    assert positions.shape == (60, 80, 3)
    rows, cols = np.indices((60, 80))
    expected = np.stack([cols, rows], axis=-1).reshape(-1, 2)
    assert np.allclose(geometry.project(positions.reshape(-1, 3)), expected, atol=1e-8)
    # Any point on the ray from the source to a pixel projects onto that pixel, with w = depth fraction.
    on_ray = geometry.source + 0.4 * (positions[17, 23] - geometry.source)
    assert np.allclose(geometry.project(on_ray)[0], [23, 17], atol=1e-9)
    assert geometry.projection_matrix[2] @ np.append(on_ray, 1) == pytest.approx(0.4)
    assert np.isnan(geometry.project(geometry.source - geometry.view_direction)).all()


def test_pixel_layout_follows_the_convention():
    geometry = nominal_view("ap", [0.0, 0.0, 0.0], shape=(3, 5), pixel_size_mm=2.0)
    positions = geometry.pixel_positions()
    assert np.allclose(positions[1, 2], geometry.detector_center)
    assert np.allclose(positions[0, 3] - positions[0, 2], 2.0 * geometry.detector_u)
    assert np.allclose(positions[2, 0] - positions[1, 0], 2.0 * geometry.detector_v)
    assert "detector_u" in CONVENTION and "[c*w, r*w, w]" in CONVENTION


# --- (c) uniform box --------------------------------------------------------------------------------

def _chord(volume: sitk.Image, start, ends) -> np.ndarray:
    """Lengths of the segments start -> ends (N, 3) inside the volume's box (voxel faces), by slabs
    in index space."""
    to_index = invert(index_to_physical_matrix(volume))[:3]
    ends = np.atleast_2d(ends)
    a = to_index @ np.append(start, 1)
    b = np.c_[ends, np.ones(len(ends))] @ to_index.T
    low, high = -0.5 - a, np.array(volume.GetSize()) - 0.5 - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = low / (b - a), high / (b - a)
    enter = np.clip(np.minimum(t0, t1).max(axis=1), 0, 1)
    leave = np.clip(np.maximum(t0, t1).min(axis=1), 0, 1)
    return np.maximum(leave - enter, 0.0) * np.linalg.norm(ends - start, axis=1)


@pytest.mark.parametrize("name", ["ap", "obturator-oblique-right"])
def test_uniform_box_integrates_to_mu_times_path_length(name):
    mu = 0.03
    volume = _volume(np.full(SIZE[::-1], mu))
    geometry = nominal_view(name, _center(volume) + [3.0, -2.0, 4.0], shape=(101, 101), pixel_size_mm=3.0)
    drr = line_integrals(volume, geometry)
    lengths = _chord(volume, geometry.source, geometry.pixel_positions().reshape(-1, 3)).reshape(drr.shape)
    assert lengths[50, 50] > 50.0                                   # the central ray
    # Midpoint rule over a box: off by at most one sample step (<= 0.9 mm * 1.03 here) per ray.
    assert np.abs(drr - mu * lengths).max() <= mu * 1.0
    long = lengths > 60.0
    assert long.mean() > 0.25 and (lengths == 0).any()
    assert np.allclose(drr[long], mu * lengths[long], rtol=0.02)
    assert np.all(drr[lengths == 0] == 0)                           # rays that miss the box
    assert drr[50, 50] == pytest.approx(mu * lengths[50, 50], rel=0.005)


def test_volume_behind_the_source_or_empty_gives_zero():
    volume = _volume(np.ones(SIZE[::-1]))
    geometry = nominal_view("ap", _center(volume) - [0.0, 900.0, 0.0], shape=(20, 20), pixel_size_mm=5.0)
    assert not line_integrals(volume, geometry).any()
    assert not line_integrals(volume * 0, nominal_view("ap", _center(volume), shape=(20, 20))).any()


def test_zero_padding_does_not_change_the_drr(bead):
    """The same object on a smaller grid (one voxel of zeros kept around it) gives the same DRR."""
    volume, point = bead
    support = np.argwhere(sitk.GetArrayViewFromImage(volume) > 0)
    start = (support.min(axis=0)[::-1] - 3).tolist()
    size = (support.max(axis=0)[::-1] - support.min(axis=0)[::-1] + 7).tolist()
    small = sitk.RegionOfInterest(volume, size, start)
    geometry = _coarse("inlet", _center(volume))
    assert np.allclose(line_integrals(small, geometry), line_integrals(volume, geometry), atol=1e-5)


# --- (d) nominal views -------------------------------------------------------------------------------

ISO = np.array([10.0, -40.0, 120.0])


def test_ap_view_orientation():
    geometry = nominal_view("ap", ISO)
    assert np.allclose(geometry.view_direction, [0, -1, 0])            # posterior source -> anterior
    assert geometry.source[1] > ISO[1] > geometry.detector_center[1]
    assert np.linalg.norm(geometry.source - ISO) == pytest.approx(600.0)
    assert geometry.source_to_detector_mm == pytest.approx(1100.0)
    center, left, superior = geometry.project([ISO, ISO + [10, 0, 0], ISO + [0, 0, 10]])
    assert np.allclose(center, [511.5, 511.5])
    assert left[0] > center[0] and left[1] == pytest.approx(center[1])   # patient left -> larger column
    assert superior[1] < center[1]                                       # superior -> smaller row


def test_inlet_and_outlet_tilts():
    inlet, outlet = nominal_view("inlet", ISO), nominal_view("outlet", ISO)
    # Under-table source: the inlet source swings inferior, so its beam runs cranially; outlet the reverse.
    assert inlet.view_direction[2] > 0 and inlet.source[2] < ISO[2]
    assert outlet.view_direction[2] < 0 and outlet.source[2] > ISO[2]
    assert inlet.view_direction[1] < 0 and outlet.view_direction[1] < 0
    assert np.degrees(np.arccos(-inlet.view_direction[1])) == pytest.approx(30.0)
    assert np.degrees(np.arccos(-outlet.view_direction[1])) == pytest.approx(35.0)
    assert np.degrees(np.arccos(-nominal_view("inlet", ISO, tilt_deg=40).view_direction[1])) == pytest.approx(40)
    for geometry in (inlet, outlet):
        center, left = geometry.project([ISO, ISO + [10, 0, 0]])
        assert np.allclose(center, [511.5, 511.5]) and left[0] > center[0]


def test_inlet_opens_the_ring_and_outlet_superimposes_it():
    """Anatomy: the supine pelvic brim runs from the sacral promontory anterior-inferiorly to the
    symphysis, ~30 deg off the long axis; the inlet view looks perpendicular to it (largest vertical
    separation), the outlet view nearly along it (anterior ring over the sacrum)."""
    promontory = ISO + [0.0, 40.0, 45.0]
    symphysis = promontory + 100.0 * np.array([0.0, -np.sin(np.radians(30)), -np.cos(np.radians(30))])

    def separation(name):
        top, bottom = nominal_view(name, ISO).project([promontory, symphysis])
        return bottom[1] - top[1]          # rows increase inferiorly: symphysis below promontory

    assert separation("inlet") > separation("ap") > separation("outlet") > 0


def test_oblique_views():
    obturator_left = nominal_view("obturator-oblique-left", ISO)
    assert obturator_left.detector_center[0] > ISO[0] > obturator_left.source[0]   # detector to the left
    assert np.allclose(obturator_left.view_direction, [np.sqrt(0.5), -np.sqrt(0.5), 0])
    assert nominal_view("iliac-oblique-right", ISO) == obturator_left
    assert nominal_view("lao45", ISO) == obturator_left
    obturator_right = nominal_view("obturator-oblique-right", ISO, tilt_deg=40)
    assert obturator_right.detector_center[0] < ISO[0] < obturator_right.source[0]
    assert nominal_view("iliac-oblique-left", ISO, tilt_deg=40) == obturator_right
    assert nominal_view("RAO40", ISO) == obturator_right
    for geometry in (obturator_left, obturator_right):
        center, left, superior = geometry.project([ISO, ISO + [10, 0, 0], ISO + [0, 0, 10]])
        assert left[0] > center[0] and superior[1] < center[1]


def test_nominal_view_rejects_bad_input():
    with pytest.raises(InputError, match="unknown view"):
        nominal_view("lateral-ish", ISO)
    with pytest.raises(InputError, match="tilt"):
        nominal_view("ap", ISO, tilt_deg=10)
    with pytest.raises(InputError, match="angle"):
        nominal_view("inlet", ISO, tilt_deg=95)
    with pytest.raises(InputError, match="source_detector_mm"):
        nominal_view("ap", ISO, source_axis_mm=800, source_detector_mm=700)


# --- (e) JSON ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("field", ["source", "detector_center", "detector_u", "detector_v",
                                   "pixel_size_mm", "shape"])
def test_from_dict_names_a_missing_field(field):
    data = nominal_view("ap", ISO).to_dict()
    del data[field]
    with pytest.raises(InputError, match=f"missing field '{field}'"):
        CArmGeometry.from_dict(data)


@pytest.mark.parametrize("field, value", [("shape", [0, 5]), ("shape", [4.5, 5]), ("pixel_size_mm", -1),
                                          ("detector_u", [1, 1, 0]), ("source", [1, 2]),
                                          ("detector_center", [0, "a", 0])])
def test_from_dict_names_an_invalid_field(field, value):
    data = nominal_view("ap", ISO).to_dict()
    data[field] = value
    with pytest.raises(InputError, match=field):
        CArmGeometry.from_dict(data)


def test_from_dict_checks_the_projection_matrix(tmp_path):
    geometry = nominal_view("inlet", ISO)
    data = geometry.to_dict()
    assert set(data) == {"convention", "projection_matrix", "source", "detector_center", "detector_u",
                         "detector_v", "pixel_size_mm", "shape"}
    data["projection_matrix"] = (3.0 * np.array(data["projection_matrix"])).tolist()   # scale is free
    assert CArmGeometry.from_dict(data) == geometry
    del data["projection_matrix"]
    assert CArmGeometry.from_dict(data) == geometry
    data = geometry.to_dict()
    data["source"][2] += 5.0
    with pytest.raises(InputError, match="projection_matrix"):
        CArmGeometry.from_dict(data)

    path = geometry.save(tmp_path / "view.json")
    with pytest.raises(InputError, match="exists"):
        geometry.save(path)
    geometry.perturbed(np.r_[1.0, np.zeros(8)]).save(path, overwrite=True)
    assert CArmGeometry.load(path) != geometry
    broken = tmp_path / "broken.json"
    broken.write_text('{"source": [0, 0, 0]}')
    with pytest.raises(InputError, match="broken.json.*detector_center"):
        CArmGeometry.load(broken)


# --- (f) downsampling -------------------------------------------------------------------------------

def test_downsampled_halves_pixel_coordinates():
    geometry = nominal_view("outlet", ISO, shape=(200, 300), pixel_size_mm=0.6)
    coarse = geometry.downsampled(2)
    assert coarse.shape == (100, 150) and coarse.pixel_size == pytest.approx(1.2)
    points = np.random.default_rng(1).uniform(-60, 60, (20, 3)) + ISO
    # Coarse pixel k covers fine pixels 2k and 2k+1, whose mean coordinate is 2k + 0.5.
    assert np.allclose(coarse.project(points), (geometry.project(points) - 0.5) / 2.0, atol=1e-9)
    rows, cols = np.indices(geometry.shape)
    coarse_rows, coarse_cols = np.indices(coarse.shape)
    assert np.allclose(bin_pixels(cols, 2), 2 * coarse_cols + 0.5)
    assert np.allclose(bin_pixels(rows, 2), 2 * coarse_rows + 0.5)
    assert geometry.downsampled(1) == geometry
    with pytest.raises(InputError, match="divisible"):
        geometry.downsampled(3)
    with pytest.raises(InputError, match="positive integer"):
        geometry.downsampled(1.5)


# --- (g) perturbation -------------------------------------------------------------------------------

def test_perturbation():
    geometry = nominal_view("ap", ISO)
    assert geometry.perturbed(np.zeros(9)) == geometry
    shifted = geometry.perturbed([2.0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert np.allclose(shifted.source, geometry.source + [2, 0, 0])
    assert not np.allclose(shifted.projection_matrix, geometry.projection_matrix)
    moved = geometry.perturbed([0, 0, 0, 1.0, -2.0, 3.0, 0, 0, 0])
    assert np.allclose(moved.detector_center, geometry.detector_center + [1, -2, 3])
    # Rotating the detector about its own centre and the central ray keeps the isocenter at the centre.
    turned = geometry.perturbed(np.r_[np.zeros(6), 0.1 * geometry.view_direction])
    assert np.allclose(turned.detector_center, geometry.detector_center)
    assert np.allclose(turned.project(ISO), geometry.project(ISO), atol=1e-9)
    assert turned.detector_u @ turned.detector_v == pytest.approx(0.0, abs=1e-12)
    assert np.degrees(np.arccos(turned.detector_u @ geometry.detector_u)) == pytest.approx(np.degrees(0.1))
    with pytest.raises(InputError, match="9"):
        geometry.perturbed(np.zeros(6))


def test_geometry_validation_and_immutability():
    geometry = nominal_view("ap", ISO)
    with pytest.raises(AttributeError):
        geometry.pixel_size = 1.0
    with pytest.raises(ValueError):
        geometry.source[0] = 1.0
    with pytest.raises(InputError, match="orthogonal"):
        CArmGeometry([0, 600, 0], [0, -500, 0], [1, 0, 0], [np.sqrt(0.5), 0, np.sqrt(0.5)], 1.0, (4, 4))
    with pytest.raises(InputError, match="detector plane"):
        CArmGeometry([0, -500, 0], [0, -500, 0], [1, 0, 0], [0, 0, -1], 1.0, (4, 4))


# --- attenuation and image formation ---------------------------------------------------------------

def test_hu_to_attenuation():
    assert np.allclose(hu_to_attenuation([-2000, -1000, 0, 1000]), [0, 0, 0.02, 0.04])
    assert np.allclose(hu_to_attenuation([0.0], mu_water=0.025), [0.025])
    image = sitk.Image(4, 3, 2, sitk.sitkInt16)
    image.SetSpacing((0.5, 0.7, 2.0))
    image.SetDirection(DIRECTION.ravel().tolist())
    mu = hu_to_attenuation(image + 1000)
    assert mu.GetPixelID() == sitk.sitkFloat32
    assert mu.GetSpacing() == image.GetSpacing() and np.allclose(mu.GetDirection(), image.GetDirection())
    assert np.allclose(sitk.GetArrayViewFromImage(mu), 0.04)


def test_simulate_fluoroscopy():
    integrals = np.tile(np.linspace(0.0, 4.0, 50, dtype=np.float32), (40, 1))
    image = simulate_fluoroscopy(integrals, photons_per_pixel=1e6, rng=3)
    assert image.dtype == np.float32 and image.shape == integrals.shape
    assert np.allclose(image, integrals, atol=0.1)              # -log(I/I0) ~ L at high dose
    assert np.array_equal(image, simulate_fluoroscopy(integrals, photons_per_pixel=1e6, rng=3))
    low_dose = simulate_fluoroscopy(integrals, photons_per_pixel=1e3, rng=3)
    assert np.std(low_dose - integrals) > np.std(image - integrals)
    saturated = simulate_fluoroscopy(np.full((4, 4), 50.0), photons_per_pixel=1e4, rng=0)
    assert np.allclose(saturated, np.log(1e4))                  # clipped at one count
    with pytest.raises(InputError, match="photons_per_pixel"):
        simulate_fluoroscopy(integrals, photons_per_pixel=0)


def test_fluoroscopy_image_and_png(tmp_path):
    geometry = nominal_view("ap", ISO, shape=(30, 40), pixel_size_mm=0.8)
    array = np.zeros((30, 40), dtype=np.float32)
    array[10:20, 5:15] = 3.0                                    # "bone": high line integral
    image = fluoroscopy_image(array, geometry)
    assert image.GetSize() == (40, 30) and image.GetSpacing() == (0.8, 0.8)
    assert image.GetOrigin() == (0.0, 0.0) and image.GetDirection() == (1.0, 0.0, 0.0, 1.0)
    assert image[7, 12] == pytest.approx(3.0)                   # index (col, row)
    with pytest.raises(InputError, match="shape"):
        fluoroscopy_image(array.T, geometry)

    path = write_view_png(tmp_path / "ap.png", array)
    png = sitk.ReadImage(str(path))
    assert png.GetPixelID() == sitk.sitkUInt8 and png.GetSize() == (40, 30)
    gray = sitk.GetArrayFromImage(png)
    assert gray[15, 10] < gray[2, 30]                           # bone dark
    assert not list(tmp_path.glob(".*tmp*"))
    with pytest.raises(InputError, match="exists"):
        write_view_png(path, array)
    write_view_png(path, image, overwrite=True)
    with pytest.raises(InputError, match="png"):
        write_view_png(tmp_path / "ap.jpg", array)
