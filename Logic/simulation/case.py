"""A simulated case on disk: fractured preoperative CT, fragments, seeds, and fluoroscopy views of an
intermediate reduction, with every ground truth in ``case.json``.

Layout of a CASE folder::

    ct.nii.gz                    preoperative CT (HU)
    labels.nii.gz                ground-truth fragments, PENGWIN labels, on the CT's grid
    seeds.mrk.json               simulated user clicks (3D Slicer markups, LPS)
    intraoperative_labels.nii.gz fragments at their intraoperative poses
    views/NAME.mha, NAME.png     fluoroscopy image (-log of detected / unattenuated counts; PNG bone dark)
    views/NAME_geometry.json     nominal C-arm geometry, what the system knows before registration
    views/NAME_geometry_true.json the geometry the image was made with
    case.json                    subject, category, seed, fragments (label, bone, dislocated,
                                 centroid_mm, volume_ml, dislocation, intraoperative), views
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import rigid_matrix
from fracture_reduction.logic.projection import (fluoroscopy_image, hu_to_attenuation, line_integrals,
                                                 nominal_view, simulate_fluoroscopy, write_view_png)
from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_subject, load_atlas, prepare_reference
from fracture_reduction.logic.simulation.fracture import CATEGORIES, check_category, simulate_fracture

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewSettings:
    """Fluoroscopy of the intraoperative scene: mobile C-arm, flat detector, dose, placement error."""
    names: tuple = ("ap", "inlet")
    source_axis_mm: float = 600.0
    source_detector_mm: float = 1100.0
    shape: tuple = (1024, 1024)
    pixel_size_mm: float = 0.30
    photons_per_pixel: float = 1e5
    placement_translation_sd_mm: float = 10.0  # where the C-arm really is, relative to its nominal pose
    placement_rotation_sd_deg: float = 2.0


def subject_images(atlas: dict, subject: int) -> tuple[sitk.Image, sitk.Image]:
    """Label map and CT of atlas subject ``subject``; an atlas written without CTs regenerates the
    subject (deterministic for the atlas seed)."""
    subjects = atlas["subjects"]
    if not 0 <= subject < len(subjects):
        raise InputError(f"--subject {subject}: out of range (the atlas has subjects 0-{len(subjects) - 1})")
    record = subjects[subject]
    if "ct" in record:
        return io.read_image(record["labels"]), io.read_image(record["ct"])
    params = AtlasParameters(**{k: tuple(v) if isinstance(v, list) else v
                                for k, v in atlas["parameters"].items()})
    generated = generate_subject(prepare_reference(), subject, atlas["seed"], params)
    return generated["labels"], generated["ct"]


def extend_body(ct: sitk.Image, length_mm: float = 150.0) -> sitk.Image:
    """``ct`` continued above and below (along its third index axis) by repeating its end slices, so
    that tilted views see a patient who goes on past the scan, not the edge of the scanned slab."""
    slices = int(np.ceil(length_mm / ct.GetSpacing()[2]))
    array = np.pad(sitk.GetArrayFromImage(ct), ((slices, slices), (0, 0), (0, 0)), mode="edge")
    extended = sitk.GetImageFromArray(array)
    extended.SetSpacing(ct.GetSpacing())
    extended.SetDirection(ct.GetDirection())
    extended.SetOrigin(ct.TransformContinuousIndexToPhysicalPoint((0.0, 0.0, -float(slices))))
    return extended


def simulate_views(ct: sitk.Image, isocenter, settings: ViewSettings, rng) -> list[dict]:
    """Fluoroscopy of ``ct`` for each named view: the image array, its nominal and true geometry."""
    attenuation = hu_to_attenuation(extend_body(ct))
    views = []
    for name in settings.names:
        nominal = nominal_view(name, isocenter, settings.source_axis_mm, settings.source_detector_mm,
                               settings.shape, settings.pixel_size_mm)
        placement = rigid_matrix(np.concatenate([
            rng.normal(0, settings.placement_translation_sd_mm, 3),
            np.radians(rng.normal(0, settings.placement_rotation_sd_deg, 3))]), isocenter)
        true = nominal.moved(placement)
        image = simulate_fluoroscopy(line_integrals(attenuation, true), settings.photons_per_pixel, rng)
        views.append({"name": name, "image": image, "nominal": nominal, "true": true})
    return views


def simulate_case(atlas_folder, subject: int, category: str, seed: int, out, overwrite: bool = False,
                  views: ViewSettings = ViewSettings()) -> Path:
    """Simulate one fractured case of an atlas subject and write the CASE folder (see module doc)."""
    check_category(category)
    atlas = load_atlas(atlas_folder)
    labels, ct = subject_images(atlas, subject)
    rng = np.random.default_rng([seed, subject, list(CATEGORIES).index(category)])
    case = simulate_fracture(labels, ct, category, rng)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(case["intraoperative_labels"])
    isocenter = np.mean([stats.GetCentroid(v) for v in stats.GetLabels()], axis=0)
    simulated = simulate_views(case["intraoperative_ct"], isocenter, views, rng)
    with io.atomic_directory(out, overwrite) as folder:
        io.write_image(folder / "ct.nii.gz", case["ct"])
        io.write_image(folder / "labels.nii.gz", case["labels"])
        io.write_image(folder / "intraoperative_labels.nii.gz", case["intraoperative_labels"])
        io.write_seeds(folder / "seeds.mrk.json", case["seeds"])
        (folder / "views").mkdir()
        view_records = []
        for view in simulated:
            stem = folder / "views" / view["name"]
            io.write_image(f"{stem}.mha", fluoroscopy_image(view["image"], view["true"]))
            write_view_png(f"{stem}.png", view["image"])
            view["nominal"].save(f"{stem}_geometry.json")
            view["true"].save(f"{stem}_geometry_true.json")
            view_records.append({"name": view["name"], "image": f"views/{view['name']}.mha",
                                 "png": f"views/{view['name']}.png",
                                 "geometry": f"views/{view['name']}_geometry.json",
                                 "true_geometry": f"views/{view['name']}_geometry_true.json"})
        io.write_json(folder / "case.json", {
            "format": "fracture-reduction case", "subject": subject, "category": category, "seed": seed,
            "atlas": str(Path(atlas_folder).resolve()), "fragments": case["fragments"],
            "seeds": {str(k): v for k, v in case["seeds"].items()}, "views": view_records})
    return Path(out)
