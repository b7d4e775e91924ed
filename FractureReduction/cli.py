"""The ``fracture-reduction`` command: a thin layer that parses arguments and calls Logic.

Every subcommand is a function ``run_<name>(args) -> int``; bad input raises
:class:`~fracture_reduction.logic.errors.InputError`, printed as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys

from fracture_reduction import __version__
from fracture_reduction.logic.errors import InputError

PROG = "fracture-reduction"


class StageNotBuilt(Exception):
    """A subcommand whose stage is not in this version yet."""


def _not_built(stage: str, issue: int):
    def run(args) -> int:
        raise StageNotBuilt(f"the {stage} stage is not built in this version yet (tracked in issue {issue})")
    return run


# Subcommands: name -> (help, function adding arguments, runner). Stages land here one by one.
def _add_common_output(parser, what="output"):
    parser.add_argument("--out", required=True, help=f"{what} path")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _setup_segment(parser):
    parser.add_argument("ct", help="CT image (NIfTI, NRRD, MetaImage or a DICOM folder)")
    parser.add_argument("seeds", help="seed points: .mrk.json (labels = fragment labels) or CSV label,x,y,z")
    parser.add_argument("--method", choices=["cmf", "region-grow"], default="cmf")
    _add_common_output(parser, "label map")


def _setup_atlas(parser):
    sub = parser.add_subparsers(dest="atlas_command", required=True, metavar="{generate,build}")
    generate = sub.add_parser("generate", help="generate the built-in synthetic atlas")
    generate.add_argument("--subjects", type=int, default=40)
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--spacing", type=float, default=1.0, help="voxel size, mm (default 1.0)")
    generate.add_argument("--no-ct", action="store_true", help="label maps only")
    _add_common_output(generate, "atlas folder")
    build = sub.add_parser("build", help="build the adaptive template (SSM + SPM) from an atlas")
    build.add_argument("atlas_dir")
    build.add_argument("--exclude", type=int, nargs="*", default=[])
    _add_common_output(build, "template")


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
    parser.add_argument("--template", required=True)
    parser.add_argument("--method", choices=["adaptive", "mirror"], default="adaptive")
    _add_common_output(parser, "plan folder")


def _setup_register(parser):
    parser.add_argument("labels")
    parser.add_argument("--views", nargs="+", required=True, metavar="IMG GEOM",
                        help="one or two pairs: fluoroscopy image and its geometry JSON")
    parser.add_argument("--plan")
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
    parser.add_argument("--segmentation", default="cmf")
    parser.add_argument("--subjects", type=int, nargs="*")
    parser.add_argument("--scheduler")
    parser.add_argument("--out", required=True)


def run_atlas(args) -> int:
    if args.atlas_command == "generate":
        from fracture_reduction.logic.simulation.atlas import AtlasParameters, generate_atlas
        folder = generate_atlas(args.out, args.subjects, args.seed, AtlasParameters(spacing_mm=args.spacing),
                                overwrite=args.overwrite, with_ct=not args.no_ct)
        print(f"atlas of {args.subjects} subjects written to {folder}")
        return 0
    raise StageNotBuilt("the adaptive template (atlas build) is not built in this version yet (issue 5)")


def run_demo(args) -> int:
    """The workflow on built-in data: runs every stage built so far and names the ones still missing."""
    import json
    from pathlib import Path
    from fracture_reduction.logic.simulation.atlas import builtin_atlas
    from fracture_reduction.logic.simulation.case import ViewSettings, simulate_case
    from fracture_reduction.logic.timing import StageTimer
    out = Path(args.out)
    timer = StageTimer()
    subjects, spacing, views = (6, 2.0, ViewSettings(shape=(256, 256), pixel_size_mm=1.2)) if args.quick \
        else (40, 1.0, ViewSettings())
    with timer.stage("atlas (built once, then cached)"):
        atlas = builtin_atlas(subjects, 0, spacing)
    with timer.stage("simulate a fractured case"):
        case = simulate_case(atlas, args.subject, args.category, args.seed, out / "case", args.overwrite, views)
    record = json.loads((case / "case.json").read_text())
    print(f"{PROG} {__version__} demo: {args.category}, subject {args.subject}, seed {args.seed}")
    print(f"{'fragment':>9} {'bone':<17} {'dislocated':<10} {'volume mL':>9}")
    for fragment in record["fragments"]:
        print(f"{fragment['label']:>9} {fragment['bone']:<17} {str(fragment['dislocated']):<10} "
              f"{fragment['volume_ml']:>9.1f}")
    for stage, seconds in timer.seconds.items():
        print(f"{stage}: {seconds:.1f} s")
    missing = [name for name, (_, _, runner) in SUBCOMMANDS.items()
               if name not in ("demo", "study") and getattr(runner, "__name__", "") == "run"]
    print(f"case written to {case}; stages not built yet: {', '.join(missing)}")
    return 0


SUBCOMMANDS = {
    "segment": ("segment bone fragments from seed points", _setup_segment, _not_built("segmentation", 4)),
    "atlas": ("generate the built-in atlas, or build an adaptive template", _setup_atlas, run_atlas),
    "simulate": ("simulate a fractured case with fluoroscopy views", _setup_simulate, run_simulate),
    "plan": ("plan the reduction of a segmented fracture", _setup_plan, _not_built("planning", 6)),
    "register": ("register fragments to fluoroscopy and compute guidance", _setup_register,
                 _not_built("3D-2D registration", 7)),
    "render": ("render plan and guidance images", _setup_render, _not_built("rendering", 8)),
    "view": ("open an interactive 3D view", _setup_view, _not_built("interactive view", 8)),
    "demo": ("run the whole workflow on built-in data", _setup_demo, run_demo),
    "study": ("run the leave-one-out simulation study", _setup_study, _not_built("study", 9)),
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
    except (InputError, StageNotBuilt) as error:
        print(f"{PROG} {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
