"""A user's own atlas: convert TotalSegmentator masks, or index existing label maps, into the atlas
folder format that :func:`fracture_reduction.logic.template.build_template` reads.

Atlas folder::

    ATLAS/atlas.json      {"format": "fracture-reduction atlas",
                           "subjects": [{"name": "case01", "labels": "case01_labels.nii.gz"}, ...]}
    ATLAS/case01_labels.nii.gz, ...   3D label maps: 1 sacrum, 2 right innominate, 3 left innominate
                                      (CTPelvic1K convention; 4 lumbar spine and other values ignored)

Members may lie on different grids (spacing, origin, direction): the template resamples each bone.
Optional per subject: ``"ct"`` (a CT on the label map's grid; the template does not need it).

TotalSegmentator (``TotalSegmentator -i ct.nii.gz -o SEG``) writes one binary mask per structure,
``SEG/hip_left.nii.gz``, ``SEG/hip_right.nii.gz``, ``SEG/sacrum.nii.gz`` (left / right are the patient's,
as in LPS). :func:`import_totalsegmentator` combines them per subject.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, LEFT_INNOMINATE, RIGHT_INNOMINATE, SACRUM

log = logging.getLogger(__name__)

# TotalSegmentator structure name -> atlas label (CTPelvic1K convention).
TOTALSEGMENTATOR_MASKS = {"sacrum": SACRUM, "hip_right": RIGHT_INNOMINATE, "hip_left": LEFT_INNOMINATE}
ATLAS_FORMAT = "fracture-reduction atlas"


def mask_files(folder) -> dict[int, Path]:
    """{label: mask path} of one TotalSegmentator output folder (the masks directly in it, or in
    its ``segmentations/`` subfolder). Raises InputError naming the missing structure."""
    folder = Path(folder)
    for candidate in (folder, folder / "segmentations"):
        found = {label: candidate / f"{name}.nii.gz" for name, label in TOTALSEGMENTATOR_MASKS.items()}
        if all(path.exists() for path in found.values()):
            return found
    missing = [f"{name}.nii.gz" for name in TOTALSEGMENTATOR_MASKS
               if not any((place / f"{name}.nii.gz").exists() for place in (folder, folder / "segmentations"))]
    raise InputError(f"{folder}: no TotalSegmentator mask {', '.join(missing)} (looked in it and in segmentations/)")


def combine_masks(masks: dict[int, sitk.Image], names: dict[int, str] | None = None) -> sitk.Image:
    """One label map from binary masks {label: image} (nonzero = inside), on the first mask's grid
    (the others resampled by nearest neighbour if their grid differs). A voxel claimed by two masks
    keeps the lower label; an empty mask raises InputError."""
    names = names or {label: BONE_NAMES.get(label, str(label)) for label in masks}
    labels = sorted(masks)
    grid = masks[labels[0]]
    combined = np.zeros(grid.GetSize()[::-1], np.uint8)
    for label in labels:
        mask = masks[label]
        if not io.same_grid(mask, grid):
            mask = sitk.Resample(mask, grid, sitk.Transform(), sitk.sitkNearestNeighbor, 0, mask.GetPixelID())
        inside = sitk.GetArrayFromImage(mask) != 0
        if not inside.any():
            raise InputError(f"{names[label]}: mask is empty")
        clash = inside & (combined != 0)
        if clash.any():
            log.warning("%s: %d voxels already belong to another bone; kept there", names[label], int(clash.sum()))
        combined[inside & (combined == 0)] = label
    image = sitk.GetImageFromArray(combined)
    image.CopyInformation(grid)
    return image


def import_totalsegmentator(subjects, out, names=None, overwrite: bool = False) -> Path:
    """Write an atlas folder ``out`` from TotalSegmentator output folders, one per subject.

    ``subjects``: folders holding ``hip_left``, ``hip_right`` and ``sacrum`` ``.nii.gz`` masks (or a
    ``segmentations/`` subfolder with them); a ``ct.nii.gz`` beside the masks is copied along.
    ``names``: subject names (default: the folder names). Returns ``out``."""
    subjects = [Path(s) for s in subjects]
    if not subjects:
        raise InputError("no subject folders given")
    names = list(names) if names is not None else [s.name for s in subjects]
    if len(names) != len(subjects) or len(set(names)) != len(names):
        raise InputError(f"subject names must be unique, one per folder (got {len(names)} for {len(subjects)})")
    with io.atomic_directory(out, overwrite) as folder:
        entries = []
        for subject, name in zip(subjects, names):
            files = mask_files(subject)
            masks = {label: io.read_image(path) for label, path in files.items()}
            labels = combine_masks(masks, {label: str(path) for label, path in files.items()})
            entry = {"name": name, "labels": f"{name}_labels.nii.gz", "source": str(subject.resolve())}
            sitk.WriteImage(labels, str(folder / entry["labels"]), True)
            ct = files[SACRUM].parent / "ct.nii.gz"
            if ct.exists():
                shutil.copyfile(ct, folder / f"{name}_ct.nii.gz")
                entry["ct"] = f"{name}_ct.nii.gz"
            entries.append(entry)
            log.info("atlas import: %s", name)
        io.write_json(folder / "atlas.json", {"format": ATLAS_FORMAT, "source": "TotalSegmentator",
                                              "labels": {str(k): v for k, v in BONE_NAMES.items()},
                                              "subjects": entries})
    return Path(out)


def index_label_maps(folder, pattern: str = "*_labels.nii.gz", overwrite: bool = False) -> Path:
    """Write ``folder/atlas.json`` listing the label maps matching ``pattern`` in ``folder`` (already in
    the CTPelvic1K convention), so the folder can be used as an atlas. Returns the atlas.json path."""
    folder = Path(folder)
    files = sorted(folder.glob(pattern))
    if not files:
        raise InputError(f"{folder}: no file matches {pattern}")
    suffix = pattern.lstrip("*")
    subjects = [{"name": f.name[:-len(suffix)] if suffix and f.name.endswith(suffix) else f.name.split(".")[0],
                 "labels": f.name} for f in files]
    return io.write_json(folder / "atlas.json", {"format": ATLAS_FORMAT, "subjects": subjects}, overwrite)
