#!/usr/bin/env python3
"""Refit the bone intensity model of the CMF segmentation (D1) from the CTs of an atlas folder.

Usage::

    python Resources/tools/fit_bone_intensity.py ATLAS_DIR --out Resources/bone_intensity_model.json \\
        [--subjects N] [--band-mm 4] [--halo-mm 1.5]

``ATLAS_DIR`` is a folder written by ``fracture_reduction.logic.simulation.atlas.generate_atlas`` (or
``fracture-reduction atlas generate``); subjects written without CTs are regenerated (about 10 s each).
Fitted, by EM over integer-HU histograms pooled over the subjects:

- a two-component Gaussian mixture of bone HU (trabecular, cortical) over every bone voxel;
- a two-component mixture of the soft tissue (fat, muscle) between ``--halo-mm`` and ``--band-mm``
  outside the bone surface (the partial-volume halo next to the cortex is left to the segmentation's
  partial-volume rule);
- the bone prior: the bone fraction of the band of ``--band-mm`` on both sides of the surface.

The shipped model was fitted on an atlas disjoint from the benchmark's subjects::

    python -c "from fracture_reduction.logic.simulation.atlas import generate_atlas; \\
               generate_atlas('/tmp/fit_atlas', 6, 1000, with_ct=True)"
    python Resources/tools/fit_bone_intensity.py /tmp/fit_atlas --out Resources/bone_intensity_model.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import SimpleITK as sitk


def fit_atlas(folder, subjects: int | None = None, band_mm: float = 4.0, halo_mm: float = 1.5):
    from fracture_reduction.logic.segmentation import fit_intensity_model, intensity_samples
    from fracture_reduction.logic.simulation.atlas import load_atlas
    from fracture_reduction.logic.simulation.case import subject_images
    atlas = load_atlas(folder)
    count = len(atlas["subjects"]) if subjects is None else min(subjects, len(atlas["subjects"]))
    bone, tissue, band_bone, band_total = [], [], 0.0, 0.0
    for k in range(count):
        labels, ct = subject_images(atlas, k)
        b, t, prior = intensity_samples(sitk.GetArrayFromImage(labels), sitk.GetArrayFromImage(ct),
                                        labels.GetSpacing(), band_mm, halo_mm)
        bone.append(b)
        tissue.append(t)
        band_bone += prior
        band_total += 1.0
        print(f"subject {k}: {len(b)} bone, {len(t)} tissue voxels, band prior {prior:.3f}", file=sys.stderr)
    # the prior is the mean over subjects of each band's bone fraction
    source = {"atlas": str(Path(folder).resolve()), "seed": atlas.get("seed"), "subjects": count,
              "band_mm": band_mm, "halo_mm": halo_mm,
              "spacing_mm": atlas.get("parameters", {}).get("spacing_mm"),
              "bone_voxels": int(sum(len(b) for b in bone)), "tissue_voxels": int(sum(len(t) for t in tissue)),
              "command": "python Resources/tools/fit_bone_intensity.py ATLAS_DIR --out "
                         "Resources/bone_intensity_model.json"}
    return fit_intensity_model(np.concatenate(bone), np.concatenate(tissue), band_bone / band_total, band_mm,
                               source)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("atlas", help="atlas folder (atlas.json, subject label maps, optional CTs)")
    parser.add_argument("--out", required=True, help="model file to write (.json)")
    parser.add_argument("--subjects", type=int, help="use the first N subjects (default all)")
    parser.add_argument("--band-mm", type=float, default=4.0, help="band around the bone, mm (default 4)")
    parser.add_argument("--halo-mm", type=float, default=1.5, help="partial-volume halo left out, mm (default 1.5)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing model file")
    args = parser.parse_args(argv)
    from fracture_reduction.logic import io
    from fracture_reduction.logic.errors import InputError
    try:
        model = fit_atlas(args.atlas, args.subjects, args.band_mm, args.halo_mm)
        io.write_json(args.out, model.to_json(), overwrite=args.overwrite)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for name, mixture in (("bone", model.bone), ("tissue", model.tissue)):
        print(name, ", ".join(f"w {w:.3f} mean {m:.0f} sd {s:.0f} HU" for w, m, s in mixture))
    print(f"bone prior in the band: {model.bone_prior:.3f}; written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
