"""Geometry core: 4x4 transforms in LPS millimetres, the Sim(3) Lie group, errors, image resampling.

Conventions (README, "Geometric conventions"):
- Points are LPS millimetres (ITK / DICOM): +x patient left, +y posterior, +z superior.
- A transform is a 4x4 homogeneous matrix acting on column vectors, ``p' = M @ [x, y, z, 1]``;
  ``compose(A, B)`` is ``A @ B``: first B, then A.
- A similarity pose is the 7-vector ``b = [tx, ty, tz, rx, ry, rz, log s]`` of the Lie algebra
  sim(3); ``M = expm(hat(b))`` (source study Eq. 6). ``r`` is a rotation vector (axis * angle, rad)
  and ``t`` the algebra's translation part, so ``exp`` and ``log`` are exact inverses.
- Rigid 6-vectors ``[tx, ty, tz, rx, ry, rz]`` used by the optimisers are simpler: rotation by
  ``r`` about a given centre, then translation by ``t`` (:func:`rigid_matrix`).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from .errors import InputError

# Gauss-Legendre nodes on [0, 1] for V = integral_0^1 s^tau R(tau w) dtau (the Sim(3) left Jacobian
# factor). The integrand is entire and |w| <= pi, so 16 nodes are exact to machine precision and
# need none of the small-angle special cases of the closed form.
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(16)
_GL_NODES = 0.5 * (_GL_NODES + 1.0)
_GL_WEIGHTS = 0.5 * _GL_WEIGHTS


def as_points(points) -> np.ndarray:
    """An (N, 3) float array from a point or a list of points."""
    array = np.asarray(points, dtype=float)
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points: expected an N x 3 array, got shape {array.shape}")
    return array


def apply_transform(matrix, points) -> np.ndarray:
    """Map (N, 3) points by a 4x4 matrix (or (K, 4, 4) matrices -> (K, N, 3)), vectorised."""
    matrix = np.asarray(matrix, dtype=float)
    points = as_points(points)
    return points @ np.swapaxes(matrix[..., :3, :3], -1, -2) + matrix[..., None, :3, 3]


def compose(*matrices) -> np.ndarray:
    """Product ``M1 @ M2 @ ...``: the rightmost transform acts first."""
    result = np.eye(4)
    for matrix in matrices:
        result = result @ np.asarray(matrix, dtype=float)
    return result


def invert(matrix) -> np.ndarray:
    """Inverse of a 4x4 affine (or a stack of them)."""
    matrix = np.asarray(matrix, dtype=float)
    linear_inv = np.linalg.inv(matrix[..., :3, :3])
    result = np.zeros(matrix.shape)
    result[..., :3, :3] = linear_inv
    result[..., :3, 3] = -np.einsum("...ij,...j->...i", linear_inv, matrix[..., :3, 3])
    result[..., 3, 3] = 1.0
    return result


def translation_matrix(offset) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, 3] = offset
    return matrix


def rigid_matrix(params, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 matrix(es) of rigid 6-vectors ``[t, r]``: rotate by rotation vector r (rad) about
    ``center``, then translate by t (mm). ``params`` of shape (6,) or (K, 6) -> (4, 4) or (K, 4, 4)."""
    params = np.asarray(params, dtype=float)
    single = params.ndim == 1
    params = np.atleast_2d(params)
    center = np.asarray(center, dtype=float)
    rotations = Rotation.from_rotvec(params[:, 3:6]).as_matrix()
    matrices = np.tile(np.eye(4), (len(params), 1, 1))
    matrices[:, :3, :3] = rotations
    matrices[:, :3, 3] = center - rotations @ center + params[:, :3]
    return matrices[0] if single else matrices


def rigid_params(matrix, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Inverse of :func:`rigid_matrix` for one rigid 4x4 matrix."""
    matrix = np.asarray(matrix, dtype=float)
    center = np.asarray(center, dtype=float)
    rotation = matrix[:3, :3]
    translation = matrix[:3, 3] - center + rotation @ center
    return np.concatenate([translation, Rotation.from_matrix(rotation).as_rotvec()])


def _sim3_v(rotvec: np.ndarray, log_scale: np.ndarray) -> np.ndarray:
    """V(w, sigma) = integral_0^1 e^(sigma tau) R(tau w) dtau, for stacks (K, 3), (K,) -> (K, 3, 3)."""
    tau = _GL_NODES[None, :, None]
    rotations = Rotation.from_rotvec((tau * rotvec[:, None, :]).reshape(-1, 3)).as_matrix()
    rotations = rotations.reshape(len(rotvec), len(_GL_NODES), 3, 3)
    weights = _GL_WEIGHTS[None, :] * np.exp(log_scale[:, None] * _GL_NODES[None, :])
    return np.einsum("kn,knij->kij", weights, rotations)


def sim3_exp(b) -> np.ndarray:
    """Exponential map of sim(3): 7-vector(s) ``[t, r, log s]`` -> 4x4 similarity matrix(es).

    Equals ``scipy.linalg.expm`` of the 4x4 algebra matrix [[s_hat, t], [0, 0]] with
    s_hat = log s * I + [r]_x. Accepts (7,) or (K, 7)."""
    b = np.asarray(b, dtype=float)
    single = b.ndim == 1
    b = np.atleast_2d(b)
    if b.shape[1] != 7:
        raise InputError(f"similarity pose: expected 7 values [t, r, log s], got {b.shape[1]}")
    rotvec, log_scale = b[:, 3:6], b[:, 6]
    matrices = np.tile(np.eye(4), (len(b), 1, 1))
    matrices[:, :3, :3] = np.exp(log_scale)[:, None, None] * Rotation.from_rotvec(rotvec).as_matrix()
    matrices[:, :3, 3] = np.einsum("kij,kj->ki", _sim3_v(rotvec, log_scale), b[:, :3])
    return matrices[0] if single else matrices


def sim3_log(matrix) -> np.ndarray:
    """Logarithm of similarity matrix(es) -> 7-vector(s) ``[t, r, log s]``; rotation angle in [0, pi].

    Inverse of :func:`sim3_exp`, robust near 180 deg (scipy's rotation-vector extraction)."""
    matrix = np.asarray(matrix, dtype=float)
    single = matrix.ndim == 2
    matrix = matrix.reshape(-1, 4, 4)
    linear = matrix[:, :3, :3]
    scale = np.cbrt(np.linalg.det(linear))
    if np.any(scale <= 0):
        raise InputError("similarity matrix: determinant must be positive (no reflection)")
    rotvec = Rotation.from_matrix(linear / scale[:, None, None]).as_rotvec()
    log_scale = np.log(scale)
    algebra_t = np.linalg.solve(_sim3_v(rotvec, log_scale), matrix[:, :3, 3][..., None])[..., 0]
    b = np.concatenate([algebra_t, rotvec, log_scale[:, None]], axis=1)
    return b[0] if single else b


def similarity_matrix(scale: float, rotation, translation, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Scale by ``scale`` and rotate by ``rotation`` (a rotation vector) about ``center``, then translate."""
    center = np.asarray(center, dtype=float)
    linear = scale * Rotation.from_rotvec(rotation).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = linear
    matrix[:3, 3] = center - linear @ center + np.asarray(translation, dtype=float)
    return matrix


def mirror_matrix(normal, point) -> np.ndarray:
    """Reflection about the plane through ``point`` with normal ``normal`` (det = -1)."""
    normal = np.asarray(normal, dtype=float)
    normal = normal / np.linalg.norm(normal)
    matrix = np.eye(4)
    matrix[:3, :3] -= 2.0 * np.outer(normal, normal)
    matrix[:3, 3] = 2.0 * np.dot(normal, point) * normal
    return matrix


def check_rigid(matrix, name: str = "matrix", tolerance: float = 1e-4) -> np.ndarray:
    """Return ``matrix`` as a float (4, 4) array, or raise InputError if it is not a proper rigid transform."""
    array = np.asarray(matrix, dtype=float)
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise InputError(f"{name}: expected a finite 4x4 matrix, got shape {array.shape}")
    if not np.allclose(array[3], [0, 0, 0, 1], atol=tolerance):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1], got {array[3].tolist()}")
    rotation = array[:3, :3]
    orthogonality = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if orthogonality > tolerance or np.linalg.det(rotation) < 0:
        raise InputError(
            f"{name}: not rigid (|R^T R - I| = {orthogonality:.2g}, det = {np.linalg.det(rotation):.4g})")
    return array


def rotation_angle_deg(matrix) -> float:
    """Rotation angle (deg) of the linear part of a rigid or similarity 4x4 matrix."""
    linear = np.asarray(matrix, dtype=float)[:3, :3]
    linear = linear / np.cbrt(np.linalg.det(linear))
    return float(np.degrees(Rotation.from_matrix(linear).magnitude()))


def transform_error(residual, point, view_direction=None) -> dict:
    """Error of an estimate given its residual transform (identity when the estimate is perfect).

    Returns ``translation_mm``: displacement of ``point`` (the fragment centroid) by the residual;
    ``rotation_deg``: the residual's rotation angle. With a ``view_direction`` (source -> detector),
    also ``in_plane_mm`` / ``out_of_plane_mm`` (displacement parallel to the detector plane / along
    the view) and ``in_plane_deg`` / ``out_of_plane_deg`` (rotation about the view axis / about axes in
    the detector plane, from the rotation vector's components)."""
    residual = np.asarray(residual, dtype=float)
    point = np.asarray(point, dtype=float)
    displacement = apply_transform(residual, point)[0] - point
    linear = residual[:3, :3] / np.cbrt(np.linalg.det(residual[:3, :3]))
    rotvec = Rotation.from_matrix(linear).as_rotvec()
    error = {"translation_mm": float(np.linalg.norm(displacement)),
             "rotation_deg": float(np.degrees(np.linalg.norm(rotvec)))}
    if view_direction is not None:
        axis = np.asarray(view_direction, dtype=float)
        axis = axis / np.linalg.norm(axis)
        along = float(np.dot(displacement, axis))
        error["out_of_plane_mm"] = abs(along)
        error["in_plane_mm"] = float(np.linalg.norm(displacement - along * axis))
        about_view = float(np.dot(rotvec, axis))
        error["in_plane_deg"] = abs(np.degrees(about_view))
        error["out_of_plane_deg"] = float(np.degrees(np.linalg.norm(rotvec - about_view * axis)))
    return error


ANATOMICAL_AXES = ("left-right", "anterior-posterior", "superior-inferior")


def anatomical_terms(matrix, center) -> dict:
    """A rigid motion in the surgeon's terms, for a fragment whose centroid is ``center``.

    ``translation_mm``: displacement of the centroid along LPS x (toward patient left), y (toward
    posterior), z (toward superior); ``rotation_deg``: the rotation vector's components about those
    axes (right-hand rule), in degrees."""
    matrix = np.asarray(matrix, dtype=float)
    center = np.asarray(center, dtype=float)
    displacement = apply_transform(matrix, center)[0] - center
    rotvec = Rotation.from_matrix(matrix[:3, :3]).as_rotvec()
    return {"translation_mm": displacement.round(3).tolist(),
            "rotation_deg": np.degrees(rotvec).round(3).tolist()}


# --- images in physical space -------------------------------------------------------------------

def index_to_physical_matrix(image: sitk.Image) -> np.ndarray:
    """4x4 matrix mapping continuous (i, j, k) voxel indices to LPS mm (spacing, origin, direction)."""
    direction = np.array(image.GetDirection(), dtype=float).reshape(3, 3)
    matrix = np.eye(4)
    matrix[:3, :3] = direction * np.array(image.GetSpacing(), dtype=float)[None, :]
    matrix[:3, 3] = image.GetOrigin()
    return matrix


def voxel_centers(image: sitk.Image, mask: np.ndarray | None = None) -> np.ndarray:
    """LPS coordinates (N, 3) of voxel centres, all voxels or where ``mask`` (z, y, x array) is true."""
    if mask is None:
        mask = np.ones(image.GetSize()[::-1], dtype=bool)
    kji = np.argwhere(mask)
    return apply_transform(index_to_physical_matrix(image), kji[:, ::-1].astype(float))


def bounding_box(mask: np.ndarray, pad=0) -> tuple | None:
    """Slices (z, y, x) of the smallest box holding ``mask``'s true voxels, grown by ``pad`` voxels (an
    int or one per axis) and clipped to the array; None for an empty mask."""
    present = [np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != axis)))
               for axis in range(mask.ndim)]
    if len(present[0]) == 0:
        return None
    pad = np.broadcast_to(np.asarray(pad, int), (mask.ndim,))
    return tuple(slice(int(max(p[0] - d, 0)), int(min(p[-1] + d + 1, n)))
                 for p, d, n in zip(present, pad, mask.shape))


def partial_volume_rim(mask: np.ndarray, others: np.ndarray) -> np.ndarray:
    """The partial-volume rim of a body ``mask`` (z, y, x): the voxels outside it and outside ``others``
    (every other body) that share a face with it and with no voxel of ``others``. A label map holds the
    voxels at least half bone, so the rest of the bone lies in these voxels; a voxel in a cleft between
    two bodies holds both sides' partial volumes and is neither's rim."""
    return face_dilation(mask) & ~mask & ~others & ~face_dilation(others)


def _neighbour_slices(ndim: int, axis: int) -> tuple[tuple, tuple]:
    ahead, behind = [slice(None)] * ndim, [slice(None)] * ndim
    ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
    return tuple(ahead), tuple(behind)


def face_dilation(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by its face neighbours (``ndimage.binary_dilation``'s default, by slicing, several
    times faster)."""
    grown = mask.copy()
    for axis in range(mask.ndim):
        ahead, behind = _neighbour_slices(mask.ndim, axis)
        grown[ahead] |= mask[behind]
        grown[behind] |= mask[ahead]
    return grown


def face_erosion(mask: np.ndarray) -> np.ndarray:
    """The voxels of ``mask`` whose face neighbours are all in it, outside the array counting as not
    (``ndimage.binary_erosion``'s default, by slicing)."""
    shrunk = mask.copy()
    for axis in range(mask.ndim):
        ahead, behind = _neighbour_slices(mask.ndim, axis)
        shrunk[ahead] &= mask[behind]
        shrunk[behind] &= mask[ahead]
        shrunk[(slice(None),) * axis + (0,)] = False
        shrunk[(slice(None),) * axis + (-1,)] = False
    return shrunk


def face_closing(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """:func:`face_dilation` then :func:`face_erosion`, each ``iterations`` times
    (``ndimage.binary_closing``'s default, by slicing)."""
    for _ in range(iterations):
        mask = face_dilation(mask)
    for _ in range(iterations):
        mask = face_erosion(mask)
    return mask


def box_image(array: np.ndarray, reference: sitk.Image, box: tuple | None = None) -> sitk.Image:
    """``array`` (z, y, x) as an image on the part ``box`` of ``reference``'s grid (the whole grid when
    None): spacing and direction of ``reference``, origin at the box's first voxel."""
    image = sitk.GetImageFromArray(array)
    image.SetSpacing(reference.GetSpacing())
    image.SetDirection(reference.GetDirection())
    start = [0, 0, 0] if box is None else [int(s.start) for s in box[::-1]]
    image.SetOrigin(reference.TransformIndexToPhysicalPoint(start))
    return image


def moved_box(reference: sitk.Image, box: tuple, matrix, pad: int = 1) -> tuple | None:
    """The box of ``reference``'s grid (slices z, y, x, clipped) that holds the content of ``box`` moved
    by ``matrix`` (LPS), grown by ``pad`` voxels; None when it leaves the grid entirely."""
    corners = np.array([[s.start if bit else s.stop - 1 for s, bit in zip(box[::-1], bits)]
                        for bits in np.ndindex(2, 2, 2)], dtype=float)
    moved = physical_to_continuous_index(reference, apply_transform(
        matrix, apply_transform(index_to_physical_matrix(reference), corners)))
    lower = np.floor(moved.min(0)).astype(int) - pad
    upper = np.ceil(moved.max(0)).astype(int) + pad + 1
    size = np.array(reference.GetSize())
    lower, upper = np.maximum(lower, 0), np.minimum(upper, size)
    if np.any(upper <= lower):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(lower[::-1], upper[::-1]))


def physical_to_continuous_index(image: sitk.Image, points) -> np.ndarray:
    """(N, 3) continuous (i, j, k) indices of LPS points, vectorised."""
    return apply_transform(invert(index_to_physical_matrix(image)), points)


def affine_transform(matrix) -> sitk.AffineTransform:
    """A SimpleITK affine transform of a 4x4 matrix (its TransformPoint applies the matrix)."""
    matrix = np.asarray(matrix, dtype=float)
    transform = sitk.AffineTransform(3)
    transform.SetMatrix(matrix[:3, :3].ravel().tolist())
    transform.SetTranslation(matrix[:3, 3].tolist())
    return transform


def resample_image(image: sitk.Image, matrix=None, reference: sitk.Image | None = None,
                   interpolator=sitk.sitkLinear, default_value: float = 0.0) -> sitk.Image:
    """Move the content of ``image`` by ``matrix`` and sample it on ``reference``'s grid.

    The output at point p is ``image`` at ``matrix^-1 p`` (the matrix moves the object; ITK's
    resampling transform is its inverse). Label maps want ``sitk.sitkNearestNeighbor``."""
    transform = affine_transform(invert(matrix if matrix is not None else np.eye(4)))
    return sitk.Resample(image, reference if reference is not None else image, transform,
                         interpolator, default_value, image.GetPixelID())
