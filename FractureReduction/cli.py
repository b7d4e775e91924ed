"""The ``fracture-reduction`` command: a thin layer that parses arguments and calls Logic.

Every subcommand is a function ``run_<name>(args) -> int``; bad input raises
:class:`~fracture_reduction.logic.errors.InputError`, printed as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

from fracture_reduction import __version__
from fracture_reduction.logic.errors import InputError

PROG = "fracture-reduction"


def _add_common_output(parser, what="output"):
    parser.add_argument("--out", required=True, help=f"{what} path")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _setup_segment(parser):
    parser.add_argument("ct", help="CT image (NIfTI, NRRD, MetaImage or a DICOM folder)")
    parser.add_argument("seeds", help="seed points: .mrk.json (labels = fragment labels) or CSV label,x,y,z")
    parser.add_argument("--method", choices=["cmf", "region-grow"], default="cmf")
    parser.add_argument("--rim", type=float, default=0.0, metavar="MM",
                        help="CMF: each fragment also takes the bone-like partial-volume rim within MM, as clinical "
                             "annotations count it (default 0: voxels at least half bone)")
    parser.add_argument("--reclaim", type=float, default=None, metavar="MM",
                        help="CMF: each fragment takes back the bone it reaches within MM, the thin plates and tips "
                             "the regulariser shaves off; bone that another bone's fragment reaches too stays "
                             "background, unless the max-flow gave it to one of them (default 120; 0: off)")
    _add_common_output(parser, "label map")


def _setup_atlas(parser):
    sub = parser.add_subparsers(dest="atlas_command", required=True, metavar="{generate,import,index,build}")
    generate = sub.add_parser("generate", help="generate the built-in synthetic atlas")
    generate.add_argument("--subjects", type=int, default=40)
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--spacing", type=float, default=1.0, help="voxel size, mm (default 1.0)")
    generate.add_argument("--no-ct", action="store_true", help="label maps only")
    _add_common_output(generate, "atlas folder")
    imported = sub.add_parser("import", help="an atlas from TotalSegmentator outputs (hip_left, hip_right, sacrum)")
    imported.add_argument("subjects", nargs="+", help="one TotalSegmentator output folder per subject")
    imported.add_argument("--names", nargs="*", help="subject names (default: the folder names)")
    _add_common_output(imported, "atlas folder")
    index = sub.add_parser("index", help="make a folder of CTPelvic1K label maps an atlas (writes atlas.json)")
    index.add_argument("folder")
    index.add_argument("--pattern", default="*_labels.nii.gz", help="label map file pattern")
    index.add_argument("--overwrite", action="store_true", help="replace an existing atlas.json")
    build = sub.add_parser("build", help="build the adaptive template (SSM + SPM) from an atlas")
    build.add_argument("atlas_dir", help="atlas folder (labels per subject, see README), or 'builtin'")
    build.add_argument("--exclude", type=int, nargs="*", default=[], metavar="K",
                       help="atlas positions to leave out (leave-one-out)")
    build.add_argument("--spacing", type=float, default=2.0, help="working voxel size, mm (default 2.0)")
    build.add_argument("--workers", type=int, help="registration processes (default: one per core, at most 4)")
    _add_common_output(build, "template folder")


def _setup_simulate(parser):
    parser.add_argument("--atlas", required=True, help="atlas folder, or 'builtin'")
    parser.add_argument("--subject", type=int, required=True)
    parser.add_argument("--category", required=True, help="unilateral-2, unilateral-3 or bilateral-2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", default="ap,inlet", help="comma-separated view names (default ap,inlet)")
    parser.add_argument("--detector", type=int, default=1024, help="detector pixels per side (default 1024)")
    parser.add_argument("--pixel-size", type=float, default=0.30, help="detector pixel size, mm (default 0.30)")
    _add_common_output(parser, "case folder")


def run_simulate(args) -> int:
    from fracture_reduction.logic.simulation.atlas import builtin_atlas
    from fracture_reduction.logic.simulation.case import ViewSettings, simulate_case
    atlas = builtin_atlas() if args.atlas == "builtin" else args.atlas
    views = ViewSettings(names=tuple(v.strip() for v in args.views.split(",") if v.strip()),
                         shape=(args.detector, args.detector), pixel_size_mm=args.pixel_size)
    folder = simulate_case(atlas, args.subject, args.category, args.seed, args.out, args.overwrite, views)
    print(f"case written to {folder}")
    return 0


def _setup_plan(parser):
    parser.add_argument("labels", help="fragment label map (PENGWIN convention)")
    parser.add_argument("--template", help="template folder (atlas build); not needed by --method mirror")
    parser.add_argument("--method", choices=["adaptive", "mirror"], default="adaptive")
    parser.add_argument("--dislocated", nargs="+", metavar="BONE",
                        help="dislocated bones (left_innominate, right_innominate); default: detected")
    _add_common_output(parser, "plan folder")


def _setup_register(parser):
    parser.add_argument("labels")
    parser.add_argument("--views", nargs="+", required=True, metavar="IMG GEOM",
                        help="one or two pairs: fluoroscopy image and its geometry JSON")
    parser.add_argument("--plan", help="plan folder: adds the guidance (the motion still to apply per fragment)")
    parser.add_argument("--ct", help="the preoperative CT: DRRs weighted by bone density instead of binary")
    parser.add_argument("--known-geometry", action="store_true",
                        help="the geometry files are exact (calibrated or tracked C-arm): solve the fragments only")
    parser.add_argument("--image-blur", type=float, metavar="MM",
                        help="the fluoroscopy's own blur (Gaussian sigma, mm at the patient: focal spot, detector) "
                             "that DRRs lack (default: RegistrationSettings.image_blur_mm)")
    _add_common_output(parser, "registration folder")


def _setup_render(parser):
    parser.add_argument("directory", help="a case or output folder")
    _add_common_output(parser, "image folder")


def _setup_view(parser):
    parser.add_argument("directory")


def _setup_demo(parser):
    parser.add_argument("--out", default="fracture-reduction-demo")
    parser.add_argument("--category", default="unilateral-2",
                        choices=["unilateral-2", "unilateral-3", "bilateral-2"])
    parser.add_argument("--subject", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="a small 2 mm atlas and coarse views (seconds, not minutes)")
    parser.add_argument("--overwrite", action="store_true")


def _setup_study(parser):
    parser.add_argument("--atlas", default="builtin")
    parser.add_argument("--categories", default="unilateral-2,unilateral-3,bilateral-2")
    parser.add_argument("--methods", default="adaptive,mirror")
    parser.add_argument("--segmentation", default="cmf", help="comma-separated: cmf, region-grow, truth")
    parser.add_argument("--subjects", type=int, nargs="*", metavar="K", help="atlas positions to hold out (default all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scheduler", help="address of a running Dask scheduler (default: a local cluster)")
    parser.add_argument("--workers", type=int, help="local cluster workers (default: one per core)")
    parser.add_argument("--finished-only", action="store_true",
                        help="compute nothing: summarise the cases already finished in --out")
    parser.add_argument("--out", required=True, help="study folder (an existing one is resumed)")


def run_atlas(args) -> int:
    if args.atlas_command == "generate":
        from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_atlas
        folder = generate_atlas(args.out, args.subjects, args.seed, AtlasParameters(spacing_mm=args.spacing),
                                overwrite=args.overwrite, with_ct=not args.no_ct)
        print(f"atlas of {args.subjects} subjects written to {folder}")
        return 0
    if args.atlas_command == "import":
        from fracture_reduction.logic.atlas_import import import_totalsegmentator
        print(f"atlas written to {import_totalsegmentator(args.subjects, args.out, args.names, args.overwrite)}")
        return 0
    if args.atlas_command == "index":
        from fracture_reduction.logic.atlas_import import index_label_maps
        print(f"atlas index written to {index_label_maps(args.folder, args.pattern, args.overwrite)}")
        return 0
    from fracture_reduction.logic.simulation.atlas import builtin_atlas
    from fracture_reduction.logic.template import build_template
    atlas = builtin_atlas() if args.atlas_dir == "builtin" else args.atlas_dir
    folder = build_template(atlas, args.out, exclude=args.exclude, spacing_mm=args.spacing, overwrite=args.overwrite,
                            workers=args.workers)
    print(f"template written to {folder}")
    return 0


def run_segment(args) -> int:
    from fracture_reduction.logic.segmentation import segment_files
    options = {"rim_mm": args.rim} if args.rim else {}
    if args.reclaim is not None:
        options["reclaim_mm"] = args.reclaim
    result = segment_files(args.ct, args.seeds, args.out, args.method, args.overwrite, **options)
    print(f"{len(result['labels'])} fragments ({', '.join(map(str, result['labels']))}) written to {result['out']} "
          f"in {sum(result['seconds'].values()):.1f} s")
    return 0


def run_plan(args) -> int:
    from fracture_reduction.logic.planning import plan_files
    folder = plan_files(args.labels, args.template, args.out, method=args.method, overwrite=args.overwrite,
                        dislocated=args.dislocated)
    print(f"plan written to {folder}")
    return 0


def run_register(args) -> int:
    from fracture_reduction.logic.registration import RegistrationSettings, register_files
    if len(args.views) not in (2, 4):
        raise InputError(f"--views {' '.join(args.views)}: give one or two pairs IMAGE GEOMETRY.json")
    views = list(zip(args.views[0::2], args.views[1::2]))
    overrides = {}
    if args.image_blur is not None:
        if not math.isfinite(args.image_blur) or args.image_blur < 0:
            raise InputError(f"--image-blur {args.image_blur}: must be a finite number of mm >= 0")
        overrides["image_blur_mm"] = args.image_blur
    settings = RegistrationSettings(known_geometry=args.known_geometry, **overrides)
    folder = register_files(args.labels, views, args.out, plan_dir=args.plan, ct_path=args.ct, overwrite=args.overwrite,
                            settings=settings)
    print(f"registration written to {folder}")
    return 0


def run_render(args) -> int:
    from fracture_reduction.widgets.render import render_directory
    for path in render_directory(args.directory, args.out, overwrite=args.overwrite):
        print(path)
    return 0


def run_view(args) -> int:
    from fracture_reduction.widgets.render import open_viewer
    open_viewer(args.directory)
    return 0


def run_study(args) -> int:
    from fracture_reduction.logic.study import run_study as study
    folder = study(args.out, atlas=args.atlas, categories=args.categories, methods=args.methods,
                   segmentations=args.segmentation, subjects=args.subjects, seed=args.seed, scheduler=args.scheduler,
                   workers=args.workers, finished_only=args.finished_only)
    print((folder / "summary.md").read_text())
    return 0


def run_demo(args) -> int:
    """The whole workflow on built-in data, held out from the template: simulate, segment (CMF from the
    simulated seeds), plan (adaptive), register two views of an intermediate reduction, guide, report."""
    from pathlib import Path
    from fracture_reduction.logic.simulation.atlas import builtin_atlas
    from fracture_reduction.logic.simulation.case import ViewSettings, simulate_case
    from fracture_reduction.logic.template import builtin_template
    from fracture_reduction.logic.timing import StageTimer
    from fracture_reduction.logic.workflow import run_case
    from fracture_reduction.widgets.render import render_directory
    out = Path(args.out)
    if (out / "report.json").exists() and not args.overwrite:
        raise InputError(f"{out}: holds a finished demo (use --overwrite to run it again)")
    step = 0

    def echo(message):
        nonlocal step
        if message.endswith("..."):
            step += 1
            message = f"[{step}/7] {message}"
        print(message, flush=True)

    timer = StageTimer(echo)
    # --quick: the case on a 2 mm grid and coarse views; the template is the same held-out one.
    spacing, views = (2.0, ViewSettings(shape=(256, 256), pixel_size_mm=1.2)) if args.quick else (1.0, ViewSettings())
    print(f"{PROG} {__version__} demo: {args.category}, subject {args.subject}, seed {args.seed}")
    with timer.stage("built-in atlas (generated once, then cached)"):
        # subjects are drawn independently, so the atlas up to the case's subject holds the same one
        atlas = builtin_atlas(args.subject + 1, 0, spacing)
    with timer.stage(f"template without subject {args.subject} (shipped, or built once and cached)"):
        template = builtin_template(exclude=[args.subject])
    with timer.stage("simulate a fractured case and its fluoroscopy"):
        case = simulate_case(atlas, args.subject, args.category, args.seed, out / "case", overwrite=True, views=views)
    report = run_case(case, out, template, "cmf", ("adaptive",), overwrite=True, echo=echo)
    with timer.stage("renderings and the HTML report"):
        render_directory(out, out, overwrite=True)
    print_summary(report)
    print(f"report: {out / 'report.html'} (figures in {out / 'report.json'})")
    return 0


def print_summary(report: dict) -> None:
    """The demo's table: per fragment its segmentation, plan and registration error, and the guidance."""
    rows = {f["label"]: {"dice": f["dice"], "hd": f["hausdorff_mm"]} for f in report["segmentation"]["fragments"]}
    for f in report["planning"]["fragments"]:
        rows.setdefault(f["label"], {}).update(bone=f["bone"], dislocated=f["dislocated"],
                                               plan=f"{f['error_translation_mm']:.1f} / {f['error_rotation_deg']:.1f}")
    for f in report.get("registration", {}).get("fragments", []):
        rows.setdefault(f["label"], {})["reg"] = f"{f['error_translation_mm']:.1f} / {f['error_rotation_deg']:.2f}"
    for f in report.get("guidance", {}).get("fragments", []):
        rows.setdefault(f["label"], {})["guide"] = " ".join(f"{x:+.1f}" for x in f["translation_mm"]) + " mm, " + \
            " ".join(f"{x:+.1f}" for x in f["rotation_deg"]) + " deg"
    print(f"{'fragment':>8}  {'bone':<16} {'moved':<5} {'Dice':>5} {'HD mm':>6}  {'plan err mm/deg':>15}  "
          f"{'3D-2D err mm/deg':>16}  still to do (LR AP SI)")
    for label, r in sorted(rows.items()):
        print(f"{label:>8}  {r.get('bone', ''):<16} {'yes' if r.get('dislocated') else 'no':<5} "
              f"{r.get('dice', float('nan')):>5.3f} {r.get('hd', float('nan')):>6.1f}  {r.get('plan', '-'):>15}  "
              f"{r.get('reg', '-'):>16}  {r.get('guide', '-')}")
    print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in report["seconds"].items()))


# name -> (help, function adding its arguments, runner)
SUBCOMMANDS = {
    "segment": ("segment bone fragments from seed points", _setup_segment, run_segment),
    "atlas": ("generate the built-in atlas, or build an adaptive template", _setup_atlas, run_atlas),
    "simulate": ("simulate a fractured case with fluoroscopy views", _setup_simulate, run_simulate),
    "plan": ("plan the reduction of a segmented fracture", _setup_plan, run_plan),
    "register": ("register fragments to fluoroscopy and compute guidance", _setup_register, run_register),
    "render": ("render plan and guidance images", _setup_render, run_render),
    "view": ("open an interactive 3D view", _setup_view, run_view),
    "demo": ("run the whole workflow on built-in data", _setup_demo, run_demo),
    "study": ("run the leave-one-out simulation study", _setup_study, run_study),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=(
        "Pelvic fracture segmentation, reduction planning and fluoroscopy guidance (LPS millimetres)."))
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="show progress and timing per stage")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, setup, _) in SUBCOMMANDS.items():
        setup(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(message)s", datefmt="%H:%M:%S", stream=sys.stderr)
    try:
        return SUBCOMMANDS[args.command][2](args)
    except InputError as error:
        print(f"{PROG} {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
