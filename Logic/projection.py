"""Mobile C-arm model: projection geometry, nominal pelvic views, DRRs and simulated fluoroscopy.

Shared by the fluoroscopy simulator and the 3D-2D registration. Conventions (see ``CONVENTION``):

- Points are LPS millimetres: +x patient left, +y posterior, +z superior.
- A detector pixel is addressed as (col c, row r), 0-based, pixel centres at integers; an image array
  is indexed ``array[r, c]`` and has ``shape = (rows, cols)``.
- Pixel (c, r) has its centre at ``detector_center + (c - (cols-1)/2) * pixel_size * u
  + (r - (rows-1)/2) * pixel_size * v``; rays run from the source to each pixel centre.
- The 3x4 projection matrix P maps homogeneous LPS points to homogeneous pixel coordinates:
  ``[c*w, r*w, w] = P @ [x, y, z, 1]``, with w > 0 in front of the source and w = 1 on the detector.
- Line integrals are of attenuation per mm; ``simulate_fluoroscopy`` returns ``-log(I / I0)``
  (bone bright); ``write_view_png`` inverts it to the fluoroscopy look (bone dark).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numba
import numpy as np
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from .errors import InputError
from .geometry import apply_transform, index_to_physical_matrix
from .io import atomic_path, read_json, write_json

CONVENTION = (
    "LPS millimetres (+x patient left, +y posterior, +z superior). Detector pixels are 0-based "
    "(col c, row r) with pixel centres at integers; shape = [rows, cols]; an image array is indexed "
    "[row, col]. Pixel (c, r) centre = detector_center + (c - (cols-1)/2) * pixel_size_mm * detector_u "
    "+ (r - (rows-1)/2) * pixel_size_mm * detector_v. projection_matrix P (3x4) maps homogeneous LPS "
    "[x, y, z, 1] to [c*w, r*w, w]; w > 0 in front of the source and w = 1 on the detector plane. "
    "Rays run from source to each pixel centre; view direction = source -> detector_center.")

_FIELDS = ("source", "detector_center", "detector_u", "detector_v", "pixel_size_mm", "shape")
_UNIT_TOLERANCE = 1e-4   # JSON written by other tools may round the direction vectors


# --- validation helpers -------------------------------------------------------------------------

def _vector3(value, name: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"C-arm geometry: {name} must be three numbers, got {value!r}") from None
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise InputError(f"C-arm geometry: {name} must be three finite numbers, got {value!r}")
    return array


def _unit3(value, name: str) -> np.ndarray:
    array = _vector3(value, name)
    norm = np.linalg.norm(array)
    if abs(norm - 1.0) > _UNIT_TOLERANCE:
        raise InputError(f"C-arm geometry: {name} must be a unit vector (length {norm:.6g})")
    # Renormalise only when needed so that a round trip reproduces the vector bit for bit.
    return array / norm if abs(norm - 1.0) > 4 * np.finfo(float).eps else array


def _positive(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"C-arm geometry: {name} must be a positive number, got {value!r}") from None
    if not (math.isfinite(number) and number > 0):
        raise InputError(f"C-arm geometry: {name} must be a positive number, got {value!r}")
    return number


def _shape(value, name: str = "shape") -> tuple[int, int]:
    try:
        items = list(value)
    except TypeError:
        items = []
    if len(items) != 2 or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0
                                  for x in items):
        raise InputError(f"C-arm geometry: {name} must be two positive integers [rows, cols], got {value!r}")
    return int(items[0]), int(items[1])


def _read_only(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


# --- the C-arm ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class CArmGeometry:
    """A cone-beam projection: point source and flat detector, all in LPS mm.

    ``source``, ``detector_center`` (3,) mm; ``detector_u``, ``detector_v`` unit (3,) vectors, the
    directions of increasing column and row index (orthogonal); ``pixel_size`` mm (square pixels);
    ``shape`` (rows, cols). Arrays are stored read-only; equality compares values exactly."""

    source: np.ndarray
    detector_center: np.ndarray
    detector_u: np.ndarray
    detector_v: np.ndarray
    pixel_size: float
    shape: tuple[int, int]

    def __post_init__(self):
        source = _vector3(self.source, "source")
        center = _vector3(self.detector_center, "detector_center")
        u = _unit3(self.detector_u, "detector_u")
        v = _unit3(self.detector_v, "detector_v")
        if abs(float(u @ v)) > _UNIT_TOLERANCE:
            raise InputError(f"C-arm geometry: detector_u and detector_v must be orthogonal (u.v = {u @ v:.3g})")
        normal = np.cross(u, v)
        if abs(float((center - source) @ normal)) < 1e-6:
            raise InputError("C-arm geometry: source lies in the detector plane")
        for name, value in (("source", source), ("detector_center", center), ("detector_u", u),
                            ("detector_v", v)):
            object.__setattr__(self, name, _read_only(value))
        object.__setattr__(self, "pixel_size", _positive(self.pixel_size, "pixel_size"))
        object.__setattr__(self, "shape", _shape(self.shape))

    def __eq__(self, other):
        if not isinstance(other, CArmGeometry):
            return NotImplemented
        return (self.shape == other.shape and self.pixel_size == other.pixel_size
                and all(np.array_equal(getattr(self, name), getattr(other, name))
                        for name in ("source", "detector_center", "detector_u", "detector_v")))

    __hash__ = None  # value equality over arrays: not hashable

    # -- derived quantities --

    @property
    def detector_normal(self) -> np.ndarray:
        """Unit normal of the detector plane pointing away from the source (+-(u x v))."""
        normal = np.cross(self.detector_u, self.detector_v)
        normal /= np.linalg.norm(normal)
        return normal if (self.detector_center - self.source) @ normal > 0 else -normal

    @property
    def source_to_detector_mm(self) -> float:
        """Perpendicular distance from the source to the detector plane (mm)."""
        return float((self.detector_center - self.source) @ self.detector_normal)

    @property
    def view_direction(self) -> np.ndarray:
        """Unit vector from the source to the detector centre (the central ray)."""
        direction = self.detector_center - self.source
        return direction / np.linalg.norm(direction)

    @property
    def projection_matrix(self) -> np.ndarray:
        """3x4 matrix P: ``[c*w, r*w, w] = P @ [x, y, z, 1]`` for an LPS point; w = 1 on the detector."""
        s, p = self.source, self.pixel_size
        normal = self.detector_normal
        rows, cols = self.shape
        # Dual basis of (u, v, n): its first two rows read in-plane coordinates off (point - centre),
        # exact even if u, v are orthogonal only to within tolerance.
        dual = np.linalg.inv(np.column_stack([self.detector_u, self.detector_v, normal]))
        w_row = np.append(normal, -normal @ s) / self.source_to_detector_mm
        matrix = np.empty((3, 4))
        for k, (half, axis) in enumerate((((cols - 1) / 2.0, dual[0]), ((rows - 1) / 2.0, dual[1]))):
            offset = half + axis @ (s - self.detector_center) / p
            matrix[k] = offset * w_row + np.append(axis, -axis @ s) / p
        matrix[2] = w_row
        return matrix

    def project(self, points) -> np.ndarray:
        """LPS points (N, 3) or (3,) -> (N, 2) pixel coordinates (col, row). Points at or behind the
        source plane (w <= 0) give NaN."""
        points = np.asarray(points, dtype=float)
        points = points[None, :] if points.ndim == 1 else points
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"points: expected an N x 3 array, got shape {points.shape}")
        matrix = self.projection_matrix
        homogeneous = points @ matrix[:, :3].T + matrix[:, 3]
        w = homogeneous[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = homogeneous[:, :2] / w
        pixels[w[:, 0] <= 0] = np.nan
        return pixels

    def pixel_positions(self) -> np.ndarray:
        """LPS centres of all detector pixels, (rows, cols, 3); element [r, c] is pixel (c, r)."""
        rows, cols = self.shape
        c = (np.arange(cols) - (cols - 1) / 2.0) * self.pixel_size
        r = (np.arange(rows) - (rows - 1) / 2.0) * self.pixel_size
        return (self.detector_center + r[:, None, None] * self.detector_v
                + c[None, :, None] * self.detector_u)

    # -- derived geometries --

    def downsampled(self, factor: int) -> "CArmGeometry":
        """The same physical detector with ``factor`` x ``factor`` pixels binned into one.

        Both dimensions must be divisible by ``factor``. A fine pixel coordinate x maps to the coarse
        coordinate (x - (factor-1)/2) / factor; :func:`bin_pixels` bins an image the same way."""
        if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
            raise InputError(f"downsampling factor must be a positive integer, got {factor!r}")
        rows, cols = self.shape
        if rows % factor or cols % factor:
            raise InputError(f"detector shape {self.shape} is not divisible by downsampling factor {factor}")
        return dataclasses.replace(self, pixel_size=self.pixel_size * factor,
                                   shape=(rows // factor, cols // factor))

    def perturbed(self, params) -> "CArmGeometry":
        """The 9-DoF geometry perturbation of Han et al.: ``params = [ds (3), dc (3), rd (3)]``.

        ``ds``: source offset (mm), ``dc``: detector-centre offset (mm), both along LPS axes; ``rd``:
        a rotation vector (rad, LPS axes) turning the detector about its centre, applied to u and v.
        ``perturbed(zeros(9))`` equals the original geometry."""
        params = np.asarray(params, dtype=float).reshape(-1)
        if params.shape != (9,) or not np.all(np.isfinite(params)):
            raise InputError(f"geometry perturbation: expected 9 finite values, got shape {params.shape}")
        rotation = Rotation.from_rotvec(params[6:9]).as_matrix()
        return dataclasses.replace(
            self, source=self.source + params[0:3], detector_center=self.detector_center + params[3:6],
            detector_u=rotation @ self.detector_u, detector_v=rotation @ self.detector_v)

    def moved(self, matrix) -> "CArmGeometry":
        """The whole C-arm moved rigidly by a 4x4 LPS ``matrix`` (e.g. its placement error)."""
        matrix = np.asarray(matrix, dtype=float)
        rotation = matrix[:3, :3]
        return dataclasses.replace(
            self, source=rotation @ self.source + matrix[:3, 3],
            detector_center=rotation @ self.detector_center + matrix[:3, 3],
            detector_u=rotation @ self.detector_u, detector_v=rotation @ self.detector_v)

    # -- persistence --

    def to_dict(self) -> dict:
        """JSON-ready description: ``projection_matrix`` plus the fields it is made of."""
        return {"convention": CONVENTION,
                "projection_matrix": self.projection_matrix.tolist(),
                "source": self.source.tolist(),
                "detector_center": self.detector_center.tolist(),
                "detector_u": self.detector_u.tolist(),
                "detector_v": self.detector_v.tolist(),
                "pixel_size_mm": self.pixel_size,
                "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, data) -> "CArmGeometry":
        """Inverse of :meth:`to_dict`. Raises InputError naming a missing or invalid field; an optional
        ``projection_matrix`` must agree (up to scale) with the other fields."""
        if not isinstance(data, dict):
            raise InputError(f"C-arm geometry: expected a JSON object, got {type(data).__name__}")
        for name in _FIELDS:
            if name not in data:
                raise InputError(f"C-arm geometry: missing field '{name}'")
        geometry = cls(source=_vector3(data["source"], "source"),
                       detector_center=_vector3(data["detector_center"], "detector_center"),
                       detector_u=_unit3(data["detector_u"], "detector_u"),
                       detector_v=_unit3(data["detector_v"], "detector_v"),
                       pixel_size=_positive(data["pixel_size_mm"], "pixel_size_mm"),
                       shape=_shape(data["shape"]))
        if "projection_matrix" in data:
            try:
                stored = np.array(data["projection_matrix"], dtype=float)
            except (TypeError, ValueError):
                stored = np.zeros(0)
            if stored.shape != (3, 4) or not np.all(np.isfinite(stored)):
                raise InputError("C-arm geometry: projection_matrix must be 3 x 4 finite numbers")
            expected = geometry.projection_matrix
            # Compare up to scale (a projection matrix is homogeneous) with w > 0 on the detector side.
            stored_unit = stored / np.linalg.norm(stored) * np.sign(stored[2] @ np.append(geometry.detector_center, 1))
            if np.abs(stored_unit - expected / np.linalg.norm(expected)).max() > 1e-6:
                raise InputError("C-arm geometry: projection_matrix disagrees with source/detector fields")
        return geometry

    def save(self, path, overwrite: bool = False) -> Path:
        """Write :meth:`to_dict` as JSON, atomically."""
        return write_json(path, self.to_dict(), overwrite)

    @classmethod
    def load(cls, path) -> "CArmGeometry":
        """Read a geometry written by :meth:`save`."""
        try:
            return cls.from_dict(read_json(path))
        except InputError as error:
            message = str(error)
            raise InputError(message if message.startswith(str(path)) else f"{path}: {message}") from None


def bin_pixels(array, factor: int) -> np.ndarray:
    """Mean over ``factor`` x ``factor`` pixel blocks of a (rows, cols) array: the image that
    ``geometry.downsampled(factor)`` would see. Dimensions must be divisible by ``factor``."""
    array = np.asarray(array)
    if array.ndim != 2 or isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise InputError(f"bin_pixels: expected a 2D array and a positive integer factor, got "
                         f"shape {array.shape} and {factor!r}")
    rows, cols = array.shape
    if rows % factor or cols % factor:
        raise InputError(f"bin_pixels: shape {array.shape} is not divisible by {factor}")
    return array.reshape(rows // factor, factor, cols // factor, factor).mean(axis=(1, 3))


# --- nominal views ------------------------------------------------------------------------------

# name -> (rotation axis, sign of the rotation about it, default angle in degrees)
_VIEWS = {
    "ap": (None, 0.0, 0.0),
    "inlet": ((1.0, 0.0, 0.0), -1.0, 30.0),
    "outlet": ((1.0, 0.0, 0.0), +1.0, 35.0),
    "obturator-oblique-left": ((0.0, 0.0, 1.0), +1.0, 45.0),
    "obturator-oblique-right": ((0.0, 0.0, 1.0), -1.0, 45.0),
    "iliac-oblique-left": ((0.0, 0.0, 1.0), -1.0, 45.0),
    "iliac-oblique-right": ((0.0, 0.0, 1.0), +1.0, 45.0),
}
VIEW_NAMES = tuple(_VIEWS) + ("lao<deg>", "rao<deg>")


def _view_rotation(name: str, tilt_deg) -> np.ndarray:
    key = str(name).strip().lower().replace("_", "-")
    oblique = re.fullmatch(r"(lao|rao)(\d+(?:\.\d+)?)", key)
    if oblique:
        if tilt_deg is not None:
            raise InputError(f"view {name!r}: the angle is in the name; do not also give tilt_deg")
        axis, sign, angle = (0.0, 0.0, 1.0), (1.0 if oblique.group(1) == "lao" else -1.0), float(oblique.group(2))
    elif key in _VIEWS:
        axis, sign, angle = _VIEWS[key]
        if tilt_deg is not None:
            if axis is None:
                raise InputError("view 'ap': takes no tilt_deg")
            angle = float(tilt_deg)
    else:
        raise InputError(f"unknown view {name!r} (expected one of {', '.join(VIEW_NAMES)})")
    if not (math.isfinite(angle) and 0.0 <= angle < 90.0):
        raise InputError(f"view {name!r}: angle must be in [0, 90) degrees, got {angle}")
    if axis is None:
        return np.eye(3)
    return Rotation.from_rotvec(sign * np.radians(angle) * np.asarray(axis)).as_matrix()


def nominal_view(name: str, isocenter, source_axis_mm: float = 600.0, source_detector_mm: float = 1100.0,
                 shape=(1024, 1024), pixel_size_mm: float = 0.30, tilt_deg=None) -> CArmGeometry:
    """A standard pelvic C-arm view of a supine patient, centred on ``isocenter`` (LPS mm).

    The central ray passes through the isocenter, the source ``source_axis_mm`` before it and the
    detector (perpendicular to the central ray) ``source_detector_mm`` from the source. Every view is
    the AP pose turned rigidly about the isocenter by a rotation R (right-hand rule about +LPS axes):

    - ``"ap"``: R = I. Source posterior (below the table, +y), detector anterior; the beam (source ->
      detector) points anterior (-y). Columns increase toward patient left (+x) and rows toward
      inferior (-z): a radiograph seen from the front, patient's right on the viewer's left,
      superior at the top.
    - ``"inlet"``: R = rotation by -tilt about +x (default 30 deg; used range 25-40). The source
      swings INFERIOR (caudal) and the detector superior, so the beam from the under-table source
      travels anterior and cranial (+z component), along the line of the radiographic
      "AP 25-40 deg caudal" inlet projection (perpendicular to the pelvic brim, from
      anterior-superior to posterior-inferior). Rows increase toward inferior-anterior.
    - ``"outlet"``: R = rotation by +tilt about +x (default 35 deg; used range 30-40). The source swings
      SUPERIOR and the detector inferior: the beam travels anterior and caudal (-z component),
      along the radiographic "AP 35 deg cephalad" outlet line. Rows increase toward inferior-posterior.
    - ``"obturator-oblique-left"`` / ``"iliac-oblique-right"``: R = rotation by +tilt (default 45 deg)
      about +z: the detector swings toward patient left (anterior-left), the source to posterior-right.
    - ``"obturator-oblique-right"`` / ``"iliac-oblique-left"``: R = rotation by -tilt about +z: the
      detector swings toward patient right (anterior-right), the source to posterior-left.
    - ``"lao<deg>"`` / ``"rao<deg>"`` (e.g. ``"lao30"``): detector at the patient's left / right
      anterior oblique, the same rotations about +z as the two oblique pairs above.

    ``tilt_deg`` overrides the default angle (in [0, 90)). Returns a :class:`CArmGeometry`."""
    rotation = _view_rotation(name, tilt_deg)
    isocenter = _vector3(isocenter, "isocenter")
    source_axis = _positive(source_axis_mm, "source_axis_mm")
    source_detector = _positive(source_detector_mm, "source_detector_mm")
    if source_detector <= source_axis:
        raise InputError(f"source_detector_mm ({source_detector}) must exceed source_axis_mm ({source_axis})")
    posterior, left, inferior = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    return CArmGeometry(source=isocenter + source_axis * (rotation @ posterior),
                        detector_center=isocenter - (source_detector - source_axis) * (rotation @ posterior),
                        detector_u=rotation @ left, detector_v=rotation @ inferior,
                        pixel_size=_positive(pixel_size_mm, "pixel_size_mm"), shape=_shape(shape))


# --- digitally reconstructed radiographs --------------------------------------------------------

def hu_to_attenuation(hu, mu_water: float = 0.02):
    """Linear attenuation (per mm) from CT numbers: ``mu_water * (1 + HU / 1000)``, clipped at 0.

    Air (-1000 HU) and below give 0. ``hu`` is an array (-> float32 array) or a sitk.Image (-> a
    float32 sitk.Image on the same grid)."""
    mu_water = _positive(mu_water, "mu_water")
    if isinstance(hu, sitk.Image):
        mu = sitk.GetImageFromArray(hu_to_attenuation(sitk.GetArrayViewFromImage(hu), mu_water))
        mu.CopyInformation(hu)
        return mu
    mu = np.array(hu, dtype=np.float32)  # a copy, then worked on in place: a CT is ~100 MB of float32
    mu /= np.float32(1000.0)
    mu += np.float32(1.0)
    mu *= np.float32(mu_water)
    return np.maximum(mu, np.float32(0.0), out=mu)


def _support(array: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The index box (start, stop) (i, j, k) of the non-zero voxels of ``array`` (k, j, i) plus one
    voxel of margin, clipped to the array (None if all zero). With the margin the trilinear
    interpolant is unchanged everywhere, so a DRR is too; a masked fragment or a body inside air then
    costs only its own extent."""
    nonzero = array != 0
    if not nonzero.any():
        return None
    low, high = [], []
    for axes in ((0, 1), (0, 2), (1, 2)):            # -> i, j, k (array axes are k, j, i)
        present = np.flatnonzero(nonzero.any(axis=axes))
        low.append(present[0])
        high.append(present[-1])
    return np.maximum(np.array(low) - 1, 0), np.minimum(np.array(high) + 2, array.shape[::-1])


def line_integrals(volume: sitk.Image, geometry: CArmGeometry, step_mm: float | None = None) -> np.ndarray:
    """DRR: line integrals (rows, cols) float32 of ``volume`` (attenuation per mm, any spacing,
    origin and direction) along each ray from the source to a pixel centre.

    The volume is sampled by trilinear interpolation on planes parallel to the detector, ``step_mm``
    apart along its normal (default: the smallest voxel spacing), spanning only the depth range of
    the bounding box of its non-zero voxels (clipped to the source-detector segment). Midpoint rule:
    the sum of the samples times each ray's step length (``step * |pixel - source| /
    source_to_detector``). Outside the box the volume is 0; within half a voxel of the outermost
    voxel centres it is extended by its edge values (ITK's linear interpolator), so a uniform volume
    integrates to mu times the chord of its box. A compiled loop, each detector row on one core, each
    ray over only the planes where it is inside the box."""
    if not isinstance(volume, sitk.Image) or volume.GetDimension() != 3 or volume.GetNumberOfComponentsPerPixel() != 1:
        raise InputError("line_integrals: volume must be a scalar 3D SimpleITK image (attenuation per mm)")
    if not isinstance(geometry, CArmGeometry):
        raise InputError("line_integrals: geometry must be a CArmGeometry")
    step = min(volume.GetSpacing()) if step_mm is None else _positive(step_mm, "step_mm")
    rows, cols = geometry.shape
    focal = geometry.source_to_detector_mm
    total = np.zeros((rows, cols), dtype=np.float64)
    array = sitk.GetArrayViewFromImage(volume)
    box = _support(array)
    if box is None:
        return total.astype(np.float32)
    start, stop = box
    bits = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    to_physical = index_to_physical_matrix(volume)
    corners = apply_transform(to_physical, start - 0.5 + bits * (stop - start))  # the box's voxel faces
    depth = (corners - geometry.source) @ geometry.detector_normal
    near, far = max(depth.min(), 1e-3), min(depth.max(), focal)
    if far <= near:
        return total.astype(np.float32)
    count = max(int(math.ceil((far - near) / step)), 1)
    step = (far - near) / count                      # planes tile [near, far] exactly
    # rays in continuous index coordinates (i, j, k): at depth d the ray to a pixel is at
    # source + (d / focal) (pixel - source), its source point plus d times a direction
    to_index = np.linalg.inv(to_physical)
    source = apply_transform(to_index, geometry.source[None])[0]
    pixels = geometry.pixel_positions()
    directions = (apply_transform(to_index, pixels.reshape(-1, 3)) - source) / focal
    if array.dtype != np.float32:
        array = array.astype(np.float32)
    _march(array, start.astype(np.int64), stop.astype(np.int64), source, directions.reshape(rows, cols, 3),
           near, step, count, total)
    ray_length = np.linalg.norm(pixels - geometry.source, axis=-1)
    return (total * (step / focal) * ray_length).astype(np.float32)


@numba.njit(cache=True, parallel=True, nogil=True)
def _march(array, start, stop, source, directions, near, step, count, total):
    """total[r, c] += the trilinear samples (float32, as ITK's) of ``array`` (k, j, i) within the
    index box [start, stop) (i, j, k) at the points source + d directions[r, c] (index coordinates),
    d = near + (n + 0.5) step, n < count, taken where the point is within the box's voxels' extent.
    Row by row, plane by plane: neighbouring rays read neighbouring voxels."""
    rows, cols = directions.shape[0], directions.shape[1]
    for r in numba.prange(rows):
        first = np.empty(cols, np.int64)
        last = np.empty(cols, np.int64)
        sums = np.zeros(cols)
        for c in range(cols):  # the planes where the ray is inside the box along every axis (slabs)
            first[c], last[c] = 0, count - 1
            for a in range(3):
                o, e = source[a] + near * directions[r, c, a], directions[r, c, a] * step
                low, high = start[a] - 0.5 - o, stop[a] - 0.5 - o  # inside: low <= (n + 0.5) e < high
                if e > 0.0:
                    first[c] = max(first[c], int(math.ceil(low / e - 0.5)))
                    last[c] = min(last[c], int(math.ceil(high / e - 0.5)) - 1)
                elif e < 0.0:
                    first[c] = max(first[c], int(math.floor(high / e - 0.5)) + 1)
                    last[c] = min(last[c], int(math.floor(low / e - 0.5)))
                elif not low <= 0.0 < high:
                    first[c], last[c] = 1, 0
            first[c], last[c] = max(first[c] - 1, 0), min(last[c] + 1, count - 1)  # guards against rounding
        for n in range(first.min(), last.max() + 1):
            d = near + (n + 0.5) * step
            for c in range(cols):
                if first[c] <= n <= last[c]:
                    x = source[0] + d * directions[r, c, 0]
                    y = source[1] + d * directions[r, c, 1]
                    z = source[2] + d * directions[r, c, 2]
                    if (start[0] - 0.5 <= x < stop[0] - 0.5 and start[1] - 0.5 <= y < stop[1] - 0.5
                            and start[2] - 0.5 <= z < stop[2] - 0.5):
                        sums[c] += np.float32(_trilinear(array, start, stop, x, y, z))
        for c in range(cols):
            total[r, c] += sums[c]


@numba.njit(cache=True, inline="always")
def _trilinear(array, start, stop, x, y, z):
    """Trilinear interpolation of ``array`` (k, j, i) at index (i, j, k), each coordinate clamped to
    the outermost voxel centres of the box [start, stop) (ITK's linear interpolator within half a
    voxel of the edge)."""
    x = min(max(x, start[0]), stop[0] - 1.0)
    y = min(max(y, start[1]), stop[1] - 1.0)
    z = min(max(z, start[2]), stop[2] - 1.0)
    i, j, k = int(x), int(y), int(z)
    fx, fy, fz = x - i, y - j, z - k
    i1, j1, k1 = min(i + 1, stop[0] - 1), min(j + 1, stop[1] - 1), min(k + 1, stop[2] - 1)
    c00 = array[k, j, i] * (1 - fx) + array[k, j, i1] * fx
    c01 = array[k, j1, i] * (1 - fx) + array[k, j1, i1] * fx
    c10 = array[k1, j, i] * (1 - fx) + array[k1, j, i1] * fx
    c11 = array[k1, j1, i] * (1 - fx) + array[k1, j1, i1] * fx
    return (c00 * (1 - fy) + c01 * fy) * (1 - fz) + (c10 * (1 - fy) + c11 * fy) * fz


# --- fluoroscopy image formation ----------------------------------------------------------------

def simulate_fluoroscopy(line_integrals, photons_per_pixel: float = 1e5, rng=None) -> np.ndarray:
    """Noisy log-attenuation image from line integrals L: ``-log(I / I0)`` with
    ``I ~ Poisson(I0 * exp(-L))`` (clipped at 1 count), I0 = ``photons_per_pixel`` (the dose).

    ``rng``: a numpy Generator or seed (None: fresh entropy). Returns float32, bone bright."""
    integrals = np.asarray(line_integrals, dtype=np.float64)
    if not np.all(np.isfinite(integrals)):
        raise InputError("simulate_fluoroscopy: line integrals must be finite")
    photons = _positive(photons_per_pixel, "photons_per_pixel")
    counts = np.random.default_rng(rng).poisson(photons * np.exp(-integrals))
    return (np.log(photons) - np.log(np.maximum(counts, 1))).astype(np.float32)


def fluoroscopy_image(array, geometry: CArmGeometry) -> sitk.Image:
    """A (rows, cols) array as a 2D float32 sitk.Image in detector pixel units: spacing = pixel size
    (mm), origin 0, identity direction; its index axes are (col, row)."""
    array = np.asarray(array)
    if array.shape != geometry.shape:
        raise InputError(f"fluoroscopy image: shape {array.shape} differs from the detector {geometry.shape}")
    image = sitk.GetImageFromArray(array.astype(np.float32))
    image.SetSpacing((geometry.pixel_size, geometry.pixel_size))
    return image


def write_view_png(path, array, overwrite: bool = False, percentiles=(0.5, 99.5)) -> Path:
    """Write a log-attenuation image (array or 2D sitk.Image; bone bright) as an 8-bit PNG that looks
    like fluoroscopy: windowed between the given percentiles of its finite values, then inverted so
    bone is dark. Atomic; an existing file is replaced only with ``overwrite``."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"{path}: expected a .png file name")
    values = sitk.GetArrayFromImage(array) if isinstance(array, sitk.Image) else np.asarray(array, dtype=float)
    if values.ndim != 2:
        raise InputError(f"{path}: expected a 2D image, got shape {values.shape}")
    finite = values[np.isfinite(values)]
    low, high = np.percentile(finite, percentiles) if finite.size else (0.0, 1.0)
    scaled = np.clip((values - low) / (high - low if high > low else 1.0), 0.0, 1.0)
    gray = np.round(255.0 * (1.0 - np.nan_to_num(scaled, nan=0.0))).astype(np.uint8)
    with atomic_path(path, overwrite) as temporary:
        sitk.WriteImage(sitk.GetImageFromArray(gray), str(temporary))
    return path
