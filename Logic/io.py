"""Reading and writing images, seed points, transforms and JSON: atomically, with one-line errors.

- Images: NIfTI (.nii, .nii.gz), NRRD (.nrrd, .seg.nrrd), MetaImage (.mha, .mhd), DICOM series
  directories. SimpleITK keeps spacing, origin and direction (LPS).
- Seeds: 3D Slicer markups JSON (.mrk.json; RAS or LPS as its ``coordinateSystem`` says; each
  control point's ``label`` is the fragment label) or CSV ``label,x,y,z`` in LPS mm.
- Transforms: ITK transform files (.tfm, .txt, .h5) in the resampling ("from parent") direction
  that 3D Slicer expects, so that loading a plan in Slicer moves the fragment to its planned pose:
  the file holds ``inverse(M)`` for a motion matrix ``M``.
- Every writer writes a temporary file beside the target and renames it into place, so a failed
  run never leaves a half-written output; an existing output is replaced only with ``overwrite``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from .errors import InputError
from .geometry import affine_transform, invert, physical_to_continuous_index

IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".seg.nrrd", ".mha", ".mhd")
TRANSFORM_SUFFIXES = (".tfm", ".txt", ".h5", ".hdf5")
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0])


def _suffix(path: Path, allowed) -> str:
    name = path.name.lower()
    for suffix in sorted(allowed, key=len, reverse=True):
        if name.endswith(suffix):
            return suffix
    raise InputError(f"{path}: unsupported file type (expected one of {', '.join(allowed)})")


def _require_file(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_file() and not os.access(path, os.R_OK):
        raise InputError(f"{path}: not readable")
    return path


# --- atomic outputs -----------------------------------------------------------------------------

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output(path, overwrite: bool = False) -> Path:
    """Raise InputError if ``path`` exists and ``overwrite`` is false; make its parent folder."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path}: already exists (use --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def atomic_path(path, overwrite: bool = False):
    """Yield a temporary path beside ``path`` (same suffix); rename it onto ``path`` on success."""
    path = check_output(path, overwrite)
    suffix = "".join(path.suffixes[-2:]) if path.name.endswith((".nii.gz", ".seg.nrrd", ".mrk.json")) \
        else path.suffix
    handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes files private; outputs are ordinary files
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


@contextlib.contextmanager
def atomic_directory(path, overwrite: bool = False):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` in one rename."""
    path = check_output(path, overwrite)
    temporary = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield temporary
        os.chmod(temporary, 0o777 & ~_umask())
        if path.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, trash / path.name)
            os.replace(temporary, path)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(temporary, path)
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)


def write_text(path, text: str, overwrite: bool = False) -> Path:
    with atomic_path(path, overwrite) as temporary:
        temporary.write_text(text)
    return Path(path)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_json(path, data, overwrite: bool = False) -> Path:
    return write_text(path, json.dumps(data, indent=2, default=_jsonable) + "\n", overwrite)


def read_json(path) -> dict:
    path = _require_file(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: not valid JSON ({error})") from None


# --- images -------------------------------------------------------------------------------------

def read_image(path, dimension: int | None = 3) -> sitk.Image:
    """Read an image file or a DICOM series folder; check its dimension (None: any)."""
    path = _require_file(path)
    try:
        if path.is_dir():
            reader = sitk.ImageSeriesReader()
            series = reader.GetGDCMSeriesIDs(str(path))
            if not series:
                raise InputError(f"{path}: folder holds no DICOM series")
            reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(path), series[0]))
            image = reader.Execute()
        else:
            _suffix(path, IMAGE_SUFFIXES)
            image = sitk.ReadImage(str(path))
    except RuntimeError as error:
        reason = str(error).strip().splitlines()[-1] if str(error).strip() else "unreadable"
        raise InputError(f"{path}: cannot read image ({reason})") from None
    if dimension is not None and image.GetDimension() != dimension:
        raise InputError(f"{path}: expected a {dimension}D image, got {image.GetDimension()}D")
    if dimension == 3 and min(image.GetSize()) < 2:
        raise InputError(f"{path}: expected a 3D volume, got size {image.GetSize()}")
    return image


def write_image(path, image: sitk.Image, overwrite: bool = False, compress: bool = True) -> Path:
    path = Path(path)
    if _suffix(path, IMAGE_SUFFIXES) == ".mhd":
        # A header plus a data file that it names: write both under their final names in a
        # temporary folder, then move the data file first and the header last.
        check_output(path, overwrite)
        folder = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            sitk.WriteImage(image, str(folder / path.name), compress)
            for written in sorted(folder.iterdir(), key=lambda p: p.name == path.name):
                os.replace(written, path.parent / written.name)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return path
    with atomic_path(path, overwrite) as temporary:
        sitk.WriteImage(image, str(temporary), compress)
    return path


def same_grid(a: sitk.Image, b: sitk.Image, tolerance: float = 1e-4) -> bool:
    return (a.GetSize() == b.GetSize()
            and np.allclose(a.GetSpacing(), b.GetSpacing(), atol=tolerance)
            and np.allclose(a.GetOrigin(), b.GetOrigin(), atol=tolerance)
            and np.allclose(a.GetDirection(), b.GetDirection(), atol=tolerance))


def check_same_grid(image: sitk.Image, reference: sitk.Image, name: str, reference_name: str) -> None:
    """Raise InputError if ``image`` is not on ``reference``'s voxel grid."""
    if not same_grid(image, reference):
        raise InputError(
            f"{name}: grid differs from {reference_name} (size {image.GetSize()} vs {reference.GetSize()}, "
            f"spacing {np.round(image.GetSpacing(), 4).tolist()} vs {np.round(reference.GetSpacing(), 4).tolist()}, "
            f"origin {np.round(image.GetOrigin(), 3).tolist()} vs {np.round(reference.GetOrigin(), 3).tolist()})")


# --- seed points --------------------------------------------------------------------------------

def _parse_label(value, where: str) -> int:
    try:
        label = int(str(value).strip())
    except ValueError:
        raise InputError(f"{where}: label {value!r} is not a fragment number") from None
    if label <= 0:
        raise InputError(f"{where}: label {label} must be a positive fragment number")
    return label


def read_seeds(path) -> dict[int, np.ndarray]:
    """Seed points per fragment label, LPS mm: ``{label: (k, 3) array}``."""
    path = _require_file(path)
    name = path.name.lower()
    seeds: dict[int, list] = {}
    if name.endswith(".json"):
        document = read_json(path)
        markups = document.get("markups") if isinstance(document, dict) else None
        if not markups:
            raise InputError(f"{path}: no 'markups' list (expected a 3D Slicer .mrk.json)")
        for markup in markups:
            system = markup.get("coordinateSystem", "LPS").upper()
            if system not in ("LPS", "RAS"):
                raise InputError(f"{path}: unknown coordinateSystem {system!r} (expected LPS or RAS)")
            for index, point in enumerate(markup.get("controlPoints", [])):
                where = f"{path}: control point {index + 1}"
                position = np.asarray(point.get("position", []), dtype=float)
                if position.shape != (3,) or not np.all(np.isfinite(position)):
                    raise InputError(f"{where}: position must be three finite numbers")
                if system == "RAS":
                    position = LPS_FROM_RAS @ position
                seeds.setdefault(_parse_label(point.get("label", ""), where), []).append(position)
    elif name.endswith(".csv"):
        with open(path, newline="") as handle:
            rows = [row for row in csv.reader(handle) if row and not row[0].strip().startswith("#")]
        if rows and rows[0][0].strip().lower() == "label":
            rows = rows[1:]
        for number, row in enumerate(rows, start=1):
            where = f"{path}: row {number}"
            if len(row) != 4:
                raise InputError(f"{where}: expected label,x,y,z")
            try:
                position = np.array([float(value) for value in row[1:]])
            except ValueError:
                raise InputError(f"{where}: coordinates must be numbers") from None
            seeds.setdefault(_parse_label(row[0], where), []).append(position)
    else:
        raise InputError(f"{path}: unsupported seed file (expected .mrk.json or .csv)")
    if not seeds:
        raise InputError(f"{path}: holds no seed points")
    return {label: np.array(points) for label, points in sorted(seeds.items())}


def write_seeds(path, seeds: dict[int, np.ndarray], overwrite: bool = False,
                coordinate_system: str = "LPS") -> Path:
    """Write seeds as a 3D Slicer markups point list (.mrk.json) or CSV (LPS)."""
    path = Path(path)
    if path.name.lower().endswith(".csv"):
        lines = ["label,x,y,z"] + [f"{label},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}"
                                   for label, points in sorted(seeds.items()) for p in np.atleast_2d(points)]
        return write_text(path, "\n".join(lines) + "\n", overwrite)
    flip = LPS_FROM_RAS if coordinate_system.upper() == "RAS" else np.eye(3)
    points = [{"id": str(index + 1), "label": str(label),
               "position": np.round(flip @ np.asarray(point, dtype=float), 4).tolist(),
               "positionStatus": "defined"}
              for index, (label, point) in enumerate(
                  (label, point) for label, group in sorted(seeds.items()) for point in np.atleast_2d(group))]
    document = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
                   "Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [{"type": "Fiducial", "coordinateSystem": coordinate_system.upper(),
                     "coordinateUnits": "mm", "controlPoints": points}]}
    return write_json(path, document, overwrite)


def check_points_in_image(points: dict[int, np.ndarray], image: sitk.Image, name: str = "seed") -> None:
    """Raise InputError naming the first point (label, LPS position) that lies outside ``image``."""
    upper = np.array(image.GetSize(), dtype=float) - 0.5
    for label, group in points.items():
        index = physical_to_continuous_index(image, group)
        outside = np.any((index < -0.5) | (index > upper), axis=1)
        if outside.any():
            point = np.round(np.atleast_2d(group)[np.argmax(outside)], 2).tolist()
            raise InputError(f"{name} of label {label} at LPS {point} mm lies outside the image")


# --- transforms ---------------------------------------------------------------------------------

def write_transform(path, matrix, overwrite: bool = False) -> Path:
    """Write the motion ``matrix`` (4x4, LPS) as an ITK transform file in Slicer's direction.

    The file's transform is ``inverse(matrix)``: ``sitk.ReadTransform(path).TransformPoint(matrix @ p)
    == p``, the resampling convention under which 3D Slicer shows ``matrix`` as the motion."""
    path = Path(path)
    _suffix(path, TRANSFORM_SUFFIXES)
    with atomic_path(path, overwrite) as temporary:  # keeps the suffix, which picks the format
        sitk.WriteTransform(affine_transform(invert(matrix)), str(temporary))
    return path


def read_transform(path) -> np.ndarray:
    """Read an ITK transform file written by :func:`write_transform` (or Slicer) -> motion matrix."""
    path = _require_file(path)
    _suffix(path, TRANSFORM_SUFFIXES)
    try:
        transform = sitk.ReadTransform(str(path))
    except RuntimeError:
        raise InputError(f"{path}: cannot read ITK transform") from None
    if transform.GetDimension() != 3:
        raise InputError(f"{path}: expected a 3D transform")
    # The affine part of any linear ITK transform: images of the origin and the unit vectors.
    origin = np.array(transform.TransformPoint((0.0, 0.0, 0.0)))
    columns = [np.array(transform.TransformPoint(tuple(axis))) - origin for axis in np.eye(3)]
    resampling = np.eye(4)
    resampling[:3, :3] = np.column_stack(columns)
    resampling[:3, 3] = origin
    probe = np.array([17.0, -23.0, 31.0])
    if not np.allclose(transform.TransformPoint(tuple(probe)), resampling[:3, :3] @ probe + origin, atol=1e-6):
        raise InputError(f"{path}: transform is not linear (a deformable transform cannot be a pose)")
    return invert(resampling)


def read_matrix(value, name: str = "matrix") -> np.ndarray:
    """A 4x4 matrix from a nested list (JSON) or a transform file path."""
    if isinstance(value, (str, Path)):
        return read_transform(value)
    array = np.asarray(value, dtype=float)
    if array.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 matrix, got shape {array.shape}")
    return array
