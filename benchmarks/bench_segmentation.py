"""Fragment segmentation accuracy and time (issue 4): CMF against the region-grow baseline.

    python benchmarks/bench_segmentation.py [--cases 30] [--workers 2] [--methods cmf,region-grow]
                                            [--real] [--out benchmarks/results/segmentation.md]

Simulated cases: subject k of the built-in 1 mm atlas (40 subjects, seed 0), fractured by
``simulate_fracture`` in category ``CATEGORIES[k % 3]`` (so every category gets a third of the cases),
with the simulator's seed clicks (``fracture.place_seeds``: 1 seed in small fragments, 2-3 in large ones,
plus one near each patch where the fragment touches another without a visible gap, unless a seed is
already within 10 mm of it). Cases are generated once into the cache
(``$FRACTURE_REDUCTION_CACHE/segmentation-bench-v2``; v1 held the seeds before the contact seeds).

Real cases: the two PENGWIN fracture CTs of ``../shared/data/pelvic-fracture-ct`` (README there): the
three masked bone CTs are summed and a soft-tissue background is added outside the bones (a smooth field
in 0-60 HU plus noise of SD 10 HU), cropped to the pelvis + 30 mm; fragments get PENGWIN labels
(LI -> 11.., RI -> 21.., SA -> 1..) and each gets its seeds by the simulator's protocol,
``fracture.place_seeds(mask, image, count, rng, others=<the other fragments>)``: 1 seed, or 2-3 for a
fragment of a fractured bone holding 30% of it or more, at least 4 mm deep and spread apart, plus the
contact seeds where it touches another fragment.

Cases are segmented one at a time (SimpleITK's filters use every core, numpy one); the table reports
Dice, Hausdorff distance and HD95 per fragment (mean +- SD over fragments), the success rate (cases with
every fragment Dice > 0.70), and seconds per case (wall clock and this process's CPU time).
"""

from __future__ import annotations

import argparse
import ast
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io, metrics
from fracture_reduction.logic.simulation.atlas import builtin_atlas, cache_dir, load_atlas
from fracture_reduction.logic.simulation.fracture import CATEGORIES, place_seeds

BENCH_SEED = 4
REPO = Path(__file__).resolve().parents[1]
REAL_CT_DIR = REPO.parent / "shared" / "data" / "pelvic-fracture-ct"


def case_folder() -> Path:
    return cache_dir() / "segmentation-bench-v2"


def _make_case(k: int) -> str:
    """Simulate case k (subject k, category k % 3) into the cache; returns its folder."""
    from fracture_reduction.logic.simulation.case import subject_images
    from fracture_reduction.logic.simulation.fracture import simulate_fracture
    category = list(CATEGORIES)[k % 3]
    out = case_folder() / f"case_{k:03d}_{category}"
    if (out / "seeds.mrk.json").exists():
        return str(out)
    atlas = load_atlas(builtin_atlas())
    labels, ct = subject_images(atlas, k)
    case = simulate_fracture(labels, ct, category, np.random.default_rng([BENCH_SEED, k]))
    with io.atomic_directory(out, overwrite=True) as folder:
        io.write_image(folder / "ct.nii.gz", case["ct"])
        io.write_image(folder / "labels.nii.gz", case["labels"])
        io.write_seeds(folder / "seeds.mrk.json", case["seeds"])
        io.write_json(folder / "case.json", {"subject": k, "category": category, "seed": BENCH_SEED,
                                             "fragments": case["fragments"]})
    return str(out)


def simulated_cases(count: int, workers: int = 1) -> list[Path]:
    """Folders of the first ``count`` simulated cases, generated where missing."""
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return [Path(p) for p in pool.map(_make_case, range(count))]
    return [Path(_make_case(k)) for k in range(count)]


def real_cases() -> list[dict]:
    """The real fracture CTs as composed volumes: ``{"name", "ct", "labels", "seeds", "fractured"}``."""
    from scipy import ndimage
    cases = []
    folders = sorted(p for p in REAL_CT_DIR.iterdir() if p.is_dir()) if REAL_CT_DIR.exists() else []
    for folder in folders:
        name = folder.name
        reference = sitk.ReadImage(str(folder / f"{name}_LI.nii.gz"))
        spacing = np.array(reference.GetSpacing())
        masks = {bone: sitk.GetArrayFromImage(sitk.ReadImage(str(folder / f"{name}_{bone}_mask.nii.gz")))
                 for bone in ("SA", "LI", "RI")}
        # crop to the pelvis + 30 mm (the full field of view is up to 72 M voxels)
        union = (masks["SA"] > 0) | (masks["LI"] > 0) | (masks["RI"] > 0)
        pad = np.ceil(30.0 / spacing[::-1]).astype(int)
        box = tuple(slice(max(s.start - p, 0), s.stop + p)
                    for s, p in zip(ndimage.find_objects(union.astype(np.uint8))[0], pad))
        labels = np.zeros(union[box].shape, np.uint8)
        ct = np.zeros(labels.shape, np.float32)
        fractured, bones = set(), {}
        for bone, base in (("SA", 1), ("LI", 11), ("RI", 21)):
            mask = masks[bone][box]
            values = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / f"{name}_{bone}.nii.gz")))[box]
            fragments = [v for v in np.unique(mask) if v]
            for rank, value in enumerate(fragments):  # label values are not always consecutive
                labels[mask == value] = base + rank
                bones[base + rank] = base
                if len(fragments) > 1:
                    fractured.add(base + rank)
            ct = np.where(mask > 0, values.astype(np.float32), ct)
        # soft tissue: a smooth field within 0-60 HU (drawn on a 4x coarser grid) plus noise of SD 10 HU
        rng = np.random.default_rng([BENCH_SEED, int(name)])
        coarse = ndimage.gaussian_filter(rng.standard_normal([n // 4 + 2 for n in ct.shape]), 10.0 / 4 / spacing.mean())
        field = ndimage.zoom(coarse / coarse.std(), 4, order=1)[:ct.shape[0], :ct.shape[1], :ct.shape[2]]
        tissue = 30.0 + 30.0 * np.tanh(field)
        ct = np.where(labels > 0, ct, tissue + rng.normal(0, 10.0, ct.shape)).astype(np.float32)
        image = sitk.GetImageFromArray(ct)
        image.SetSpacing(reference.GetSpacing())
        image.SetDirection(reference.GetDirection())
        image.SetOrigin(reference.TransformIndexToPhysicalPoint([int(s.start) for s in box[::-1]]))
        truth = sitk.GetImageFromArray(labels)
        truth.CopyInformation(image)
        seeds = {}
        for label, base in bones.items():
            mask = labels == label
            bone_voxels = sum(np.count_nonzero(labels == other) for other, b in bones.items() if b == base)
            large = label in fractured and np.count_nonzero(mask) >= 0.3 * bone_voxels
            count = int(rng.integers(2, 4)) if large else 1
            seeds[label] = place_seeds(mask, image, count, rng, others=(labels > 0) & ~mask)
        cases.append({"name": f"real {name}", "ct": image, "labels": truth, "seeds": seeds,
                      "fractured": sorted(fractured)})
    return cases


# The real CTs were masked by the data set's authors: outside the bone there is no partial-volume halo,
# which the CMF's partial-volume rule expects of a CT; this variant turns it off (and closes pits).
MASKED_CT_OPTIONS = {"partial_volume_occupancy": None, "closing_mm": 5.0}


def run_case(ct: sitk.Image, truth: sitk.Image, seeds: dict, method: str, save=None, **options) -> dict:
    """Segment one case; per-fragment metrics and seconds (wall and CPU of this process); with ``save``
    (a path), the label map is written there."""
    from fracture_reduction.logic.errors import InputError
    from fracture_reduction.logic.segmentation import segment
    wall, cpu = time.perf_counter(), time.process_time()
    error = None
    try:
        result = segment(ct, seeds, method, **options)
        labels, stages = result.labels, result.seconds
    except InputError as failure:  # e.g. a label that comes out empty: the case fails, every fragment scores 0
        error, stages = str(failure), {}
        labels = sitk.Image(truth.GetSize(), sitk.sitkUInt8)
        labels.CopyInformation(truth)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    if save is not None and error is None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        io.write_image(save, labels, overwrite=True)
    scores = metrics.evaluate(truth, labels)
    return {"method": method, "wall_s": wall, "cpu_s": cpu, "stages": stages, "error": error,
            "fragments": scores["fragments"], "success": scores["success"] and error is None}


def _mean_sd(values) -> str:
    values = np.asarray(list(values), float)
    return f"{values.mean():.3f} +- {values.std():.3f}" if len(values) else "-"


def table(records: list[dict], methods: list[str]) -> str:
    """The Markdown summary table of ``records`` (one per case and method)."""
    def pick(method, real):
        return [r for r in records if r["method"] == method and r["real"] == real]
    rows = ["| | study CMF | study region-grow | goal (CMF) | " + " | ".join(methods) + " |",
            "|---|---|---|---|" + "---|" * len(methods)]

    def row(name, study_cmf, study_rg, goal, cell):
        rows.append(f"| {name} | {study_cmf} | {study_rg} | {goal} | " +
                    " | ".join(cell(m) for m in methods) + " |")

    def fragments(method, real, key):
        return [f[key] for r in pick(method, real) for f in r["fragments"].values()]
    cases = {m: len(pick(m, False)) for m in methods}
    row(f"Dice, simulated ({cases[methods[0]]} cases), mean +- SD over fragments", "0.92 +- 0.06", "0.90 +- 0.07",
        ">= 0.95", lambda m: _mean_sd(fragments(m, False, "dice")))
    row("Hausdorff, simulated (mm)", "2.7 +- 1.7", "4.1 +- 2.0", "<= 2.0",
        lambda m: _mean_sd(fragments(m, False, "hausdorff_mm")).replace("+-", "+-"))
    row("HD95, simulated (mm)", "", "", "", lambda m: _mean_sd(fragments(m, False, "hd95_mm")))
    row("success rate (every fragment Dice > 0.70)", "96%", "91%", ">= 99%",
        lambda m: f"{100 * np.mean([r['success'] for r in pick(m, False)]):.0f}%" if pick(m, False) else "-")
    row("Dice per fragment, real fracture CTs (mean; min)", "0.87-0.95 (clinical)", "", ">= 0.93",
        lambda m: (f"{np.mean(fragments(m, True, 'dice')):.3f}; {np.min(fragments(m, True, 'dice')):.3f}"
                   if pick(m, True) else "-"))
    masked = [f["dice"] for r in records if r["method"] == "cmf, masked-CT options" for f in r["fragments"].values()]
    if masked:
        rows.append(f"| ... real CTs, CMF with {MASKED_CT_OPTIONS} | | | >= 0.93 | "
                    f"{np.mean(masked):.3f}; {np.min(masked):.3f} |" + " |" * (len(methods) - 1))
    row("time per case, simulated: wall (CPU) s", "1.4 min", "", "<= 20 s",
        lambda m: f"{np.mean([r['wall_s'] for r in pick(m, False)]):.1f} ({np.mean([r['cpu_s'] for r in pick(m, False)]):.1f})"
        if pick(m, False) else "-")
    row("... CPU s per case, simulated: median; max", "", "", "",
        lambda m: f"{np.median([r['cpu_s'] for r in pick(m, False)]):.1f}; {np.max([r['cpu_s'] for r in pick(m, False)]):.1f}"
        if pick(m, False) else "-")
    for category in CATEGORIES:
        def in_category(m, c=category):
            return [r for r in pick(m, False) if r["name"].endswith(c)]
        row(f"... {category}: success; Dice mean; Hausdorff median (mm)", "", "", "",
            lambda m, c=in_category: (f"{100 * np.mean([r['success'] for r in c(m)]):.0f}%; "
                                      f"{np.mean([f['dice'] for r in c(m) for f in r['fragments'].values()]):.3f}; "
                                      f"{np.median([f['hausdorff_mm'] for r in c(m) for f in r['fragments'].values()]):.1f}")
            if c(m) else "-")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=30)
    parser.add_argument("--workers", type=int, default=1, help="processes generating missing cases")
    parser.add_argument("--methods", default="cmf,region-grow")
    parser.add_argument("--no-real", action="store_true", help="skip the real fracture CTs")
    parser.add_argument("--only", default="", help="comma-separated simulated case numbers (of the first --cases)")
    parser.add_argument("--real-only", action="store_true", help="skip the simulated cases")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="a CMF option (Python literal), for experiments; repeatable")
    parser.add_argument("--save", default="", help="folder to write each label map into (diagnosis)")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "segmentation.md"))
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    folders = [] if args.real_only else simulated_cases(args.cases, args.workers)
    if args.only:
        chosen = {int(k) for k in args.only.split(",")}
        folders = [f for k, f in enumerate(folders) if k in chosen]
    cmf_options = {}
    for item in args.option:
        name, _, value = item.partition("=")
        cmf_options[name.strip()] = ast.literal_eval(value.strip())
    records = []
    load_before = os.getloadavg()
    started, cpu_started = time.perf_counter(), time.process_time()
    for folder in folders:
        ct = io.read_image(folder / "ct.nii.gz")
        truth = io.read_image(folder / "labels.nii.gz")
        seeds = io.read_seeds(folder / "seeds.mrk.json")
        for method in methods:
            save = Path(args.save) / f"{folder.name}_{method}.nii.gz" if args.save else None
            record = run_case(ct, truth, seeds, method, save, **(cmf_options if method == "cmf" else {}))
            record.update(name=folder.name, real=False)
            records.append(record)
            print(f"{folder.name} {method}: wall {record['wall_s']:.1f} s cpu {record['cpu_s']:.1f} s, Dice " +
                  ", ".join(f"{k} {f['dice']:.3f}" for k, f in record["fragments"].items()), flush=True)
    if not args.no_real:
        for case in real_cases():
            variants = [(m, m, cmf_options if m == "cmf" else {}) for m in methods]
            if "cmf" in methods:
                variants.append(("cmf, masked-CT options", "cmf", dict(cmf_options, **MASKED_CT_OPTIONS)))
            for name, method, options in variants:
                save = (Path(args.save) / f"{case['name'].replace(' ', '_')}_{name.split(',')[0]}"
                        f"{'_masked' if ',' in name else ''}.nii.gz") if args.save else None
                record = run_case(case["ct"], case["labels"], case["seeds"], method, save, **options)
                record.update(name=case["name"], real=True, fractured=case["fractured"], method=name)
                records.append(record)
                print(f"{case['name']} {method}: wall {record['wall_s']:.1f} s, Dice " +
                      ", ".join(f"{k} {f['dice']:.3f}" for k, f in record["fragments"].items()), flush=True)
    load_after = os.getloadavg()
    lines = ["# Fragment segmentation benchmark (issue 4)", "",
             f"Machine: {os.cpu_count()} cores; load average {load_before[0]:.1f} before, {load_after[0]:.1f} "
             f"after (shared with other jobs, so wall-clock times are pessimistic; CPU seconds are this "
             f"process's). Command: `python3 benchmarks/bench_segmentation.py "
             f"{' '.join(argv if argv is not None else sys.argv[1:])}`; "
             f"total {time.perf_counter() - started:.0f} s wall, {time.process_time() - cpu_started:.0f} s CPU.", "",
             table(records, methods), "", "## Per case", "",
             "| case | method | wall s | CPU s | success | Dice per fragment | HD95 per fragment (mm) |",
             "|---|---|---|---|---|---|---|"]
    for r in records:
        lines.append(f"| {r['name']} | {r['method']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{'yes' if r['success'] else 'no'} | " +
                     ", ".join(f"{k}: {f['dice']:.3f}" for k, f in r["fragments"].items()) + " | " +
                     ", ".join(f"{k}: {f['hd95_mm']:.1f}" for k, f in r["fragments"].items()) +
                     (f" (error: {r['error']})" if r.get("error") else "") + " |")
    text = "\n".join(lines) + "\n"
    io.write_text(args.out, text, overwrite=True)
    io.write_json(Path(args.out).with_suffix(".json"), records, overwrite=True)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
