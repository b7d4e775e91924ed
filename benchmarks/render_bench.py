"""Renderings of the bench, to look at: an atlas subject, a fractured case, and its simulated views.

    python benchmarks/render_bench.py [--out benchmarks/results/bench]

Uses the built-in atlas (generated into the cache on first use). Writes subject_ap.png,
subject_lateral.png, case_ap.png (fragments in colour at their preoperative poses, healthy poses in
green), case_inlet.png, and the case's simulated fluoroscopy views view_ap.png, view_inlet.png.
"""

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from fracture_reduction.logic import io
from fracture_reduction.logic.geometry import invert
from fracture_reduction.logic.simulation.atlas import builtin_atlas, load_atlas
from fracture_reduction.logic.simulation.case import ViewSettings, simulate_case
from fracture_reduction.widgets.scene import BONE_COLOR, FRAGMENT_COLORS, PLAN_COLOR, label_surfaces, moved, render


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench"))
    parser.add_argument("--subject", type=int, default=0)
    parser.add_argument("--category", default="unilateral-3")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atlas_folder = builtin_atlas()
    atlas = load_atlas(atlas_folder)
    subject = io.read_image(atlas["subjects"][args.subject]["labels"])
    bones = label_surfaces(subject)
    colors = {1: "#d9c9a3", 2: "#e6194b", 3: "#4363d8"}
    for camera in ("ap", "lateral"):
        render([(bones[v], colors[v], 1.0) for v in bones], out / f"subject_{camera}.png", camera,
               title=f"atlas subject {args.subject}: sacrum, right (red), left (blue) innominate")
    with tempfile.TemporaryDirectory() as scratch:
        case_dir = simulate_case(atlas_folder, args.subject, args.category, 0, Path(scratch) / "case",
                                 views=ViewSettings(shape=(512, 512), pixel_size_mm=0.6))
        record = json.loads((case_dir / "case.json").read_text())
        fragments = label_surfaces(io.read_image(case_dir / "labels.nii.gz"))
        meshes = []
        for number, fragment in enumerate(f for f in record["fragments"] if f["dislocated"]):
            surface = fragments[fragment["label"]]
            meshes += [(surface, FRAGMENT_COLORS[number], 1.0),
                       (moved(surface, invert(np.array(fragment["dislocation"]))), PLAN_COLOR, 0.45)]
        meshes += [(fragments[f["label"]], BONE_COLOR, 1.0) for f in record["fragments"] if not f["dislocated"]]
        for camera in ("ap", "inlet"):
            render(meshes, out / f"case_{camera}.png", camera,
                   title=f"{args.category}: fragments (colours), healthy poses (green)")
        for view in record["views"]:
            shutil.copy(case_dir / view["png"], out / f"view_{view['name']}.png")
    print(f"renderings written to {out}")


if __name__ == "__main__":
    main()
