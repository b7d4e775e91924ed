"""The source study's simulated experiments: leave-one-out over an atlas, every fracture category, every
planning method and segmentation, scaled out with Dask.

Layout of a STUDY folder::

    templates/exclude-K/            leave-one-out templates (user atlases; the built-in ones are cached)
    cases/K_CATEGORY/case/          the simulated case (``simulate_case``)
    cases/K_CATEGORY/SEGMENTATION/  its run (``workflow.run_case``), finished when report.json exists
    cases/K_CATEGORY/SEGMENTATION.error.txt   the error of a failed run (the study goes on)
    results.csv                     one row per fragment, method and segmentation
    summary.md, *.png               Table-2-style summary and box plots

A finished run is never recomputed, so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import csv
import io as textio
import logging
import os
import time
import traceback
from pathlib import Path

import numpy as np

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.metrics import SUCCESS_DICE, success
from fracture_reduction.logic.simulation.fracture import CATEGORIES
from fracture_reduction.logic.workflow import SEGMENTATIONS, run_case

log = logging.getLogger(__name__)

METHODS = ("adaptive", "mirror")
SUCCESS_MM, SUCCESS_DEG = 5.0, 5.0
COLUMNS = ("subject", "category", "method", "segmentation", "fragment", "bone", "dislocated", "dice", "hausdorff_mm",
           "plan_error_mm", "plan_error_deg", "registration_error_mm", "registration_error_deg",
           "registration_in_plane_mm", "registration_out_of_plane_mm", "seconds_segmentation", "seconds_planning",
           "seconds_registration", "error")


def check_choices(values, allowed, what: str) -> tuple:
    """``values`` (a comma-separated string or a sequence) as a tuple, each one of ``allowed``."""
    values = tuple(v.strip() for v in values.split(",") if v.strip()) if isinstance(values, str) else tuple(values)
    unknown = [v for v in values if v not in allowed]
    if unknown or not values:
        raise InputError(f"{what} {','.join(unknown) or '(none)'}: expected some of {', '.join(allowed)}")
    return values


def study_template(atlas, subject: int, out: Path) -> Path:
    """The template of ``atlas`` without ``subject`` (the built-in atlas's come from the cache)."""
    from fracture_reduction.logic.template import build_template, builtin_template
    if atlas == "builtin":
        return builtin_template(exclude=[subject])
    folder = out / "templates" / f"exclude-{subject}"
    if not (folder / "template.json").exists():
        build_template(atlas, folder, exclude=[subject], overwrite=True)
    return folder


def study_case(atlas_folder, subject: int, category: str, seed: int, template, segmentations, methods,
               case_root) -> list[dict]:
    """Simulate one case (once) and run it for each segmentation; return its CSV rows. A failure is
    written beside the case and returned as a row with its error, never raised."""
    from fracture_reduction.logic.simulation.case import simulate_case
    case_root = Path(case_root)
    case_root.mkdir(parents=True, exist_ok=True)
    rows = []
    for index, segmentation in enumerate(segmentations):
        run_dir = case_root / segmentation
        try:
            if (run_dir / "report.json").exists():  # finished: the case itself is not needed again
                report = io.read_json(run_dir / "report.json")
            else:
                if not (case_root / "case" / "case.json").exists():
                    simulate_case(atlas_folder, subject, category, seed, case_root / "case", overwrite=True)
                # Registration does not depend on the plan's method, nor much on the segmentation: once per case.
                report = run_case(case_root / "case", run_dir, template, segmentation, methods, register=index == 0,
                                  overwrite=True)
            (case_root / f"{segmentation}.error.txt").unlink(missing_ok=True)
            rows += report_rows(report)
        except Exception as error:  # one bad case must not stop a 120-case study
            text = "".join(traceback.format_exception(error))
            io.write_text(case_root / f"{segmentation}.error.txt", text, overwrite=True)
            rows.append({"subject": subject, "category": category, "segmentation": segmentation,
                         "error": f"{type(error).__name__}: {error}".replace("\n", " ")})
    return rows


def report_rows(report: dict) -> list[dict]:
    """CSV rows of one run's report: one per fragment and planning method."""
    case, seg = report["case"], report["segmentation"]
    scores = {f["label"]: f for f in seg["fragments"]}
    registration = {f["label"]: f for f in report.get("registration", {}).get("fragments", [])}
    rows = []
    for method, plan in report["plans"].items():
        for fragment in plan["fragments"]:
            label = fragment["label"]
            reg = registration.get(label, {})
            rows.append({"subject": case["subject"], "category": case["category"], "method": method,
                         "segmentation": seg["method"], "fragment": label, "bone": fragment["bone"],
                         "dislocated": fragment["dislocated"], "dice": scores.get(label, {}).get("dice"),
                         "hausdorff_mm": scores.get(label, {}).get("hausdorff_mm"),
                         "plan_error_mm": fragment["error_translation_mm"],
                         "plan_error_deg": fragment["error_rotation_deg"],
                         "registration_error_mm": reg.get("error_translation_mm"),
                         "registration_error_deg": reg.get("error_rotation_deg"),
                         "registration_in_plane_mm": reg.get("error_in_plane_mm"),
                         "registration_out_of_plane_mm": reg.get("error_out_of_plane_mm"),
                         "seconds_segmentation": seg["seconds"], "seconds_planning": plan["seconds"],
                         "seconds_registration": report.get("registration", {}).get("seconds"), "error": ""})
    return rows


def _client(scheduler, workers: int | None):
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler), None
    # One single-threaded worker per core; 4 GB each is the budget per worker. ITK's filters and
    # the numba kernels would otherwise start a thread per core in every worker (Dask already limits
    # OpenMP and BLAS the same way).
    n_workers = workers or os.cpu_count() or 1
    threads = str(max(1, (os.cpu_count() or 1) // n_workers))
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, memory_limit="4GiB", processes=True,
                           dashboard_address=None, silence_logs=logging.WARNING,
                           env={"ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS": threads, "NUMBA_NUM_THREADS": threads})
    return Client(cluster), cluster


def run_study(out, atlas="builtin", categories=tuple(CATEGORIES), methods=METHODS, segmentations=("cmf",),
              subjects=None, seed: int = 0, scheduler: str | None = None, workers: int | None = None,
              finished_only: bool = False) -> Path:
    """Run (or resume) the leave-one-out study into the folder ``out``; return it.

    ``atlas``: an atlas folder or ``"builtin"``; ``subjects``: atlas positions to hold out (default all);
    ``scheduler``: a running Dask scheduler's address (default: a local cluster, one worker per core);
    ``finished_only``: compute nothing, summarise the cases whose reports exist (a study still running
    elsewhere, or one stopped part-way)."""
    from dask.distributed import as_completed
    from fracture_reduction.logic.simulation.atlas import builtin_atlas, load_atlas
    categories = check_choices(categories, tuple(CATEGORIES), "category")
    methods = check_choices(methods, METHODS, "method")
    segmentations = check_choices(segmentations, SEGMENTATIONS, "segmentation")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atlas_folder = builtin_atlas() if atlas == "builtin" else Path(atlas)
    count = len(load_atlas(atlas_folder)["subjects"])
    subjects = list(range(count)) if subjects is None else [int(s) for s in subjects]
    bad = [s for s in subjects if not 0 <= s < count]
    if bad:
        raise InputError(f"--subjects {bad}: out of range (the atlas has subjects 0-{count - 1})")
    started = time.perf_counter()
    cases = [(s, c, out / "cases" / f"{s:03d}_{c}") for s in subjects for c in categories]
    rows = []
    if finished_only:
        summarised = 0
        for _, _, case_root in cases:
            reports = [path for path in (case_root / g / "report.json" for g in segmentations) if path.exists()]
            summarised += bool(reports)
            for path in reports:
                rows += report_rows(io.read_json(path))
    else:
        # Templates first, one after another: they share the pairwise-registration cache.
        templates = {s: study_template(atlas, s, out) for s in subjects}
        client, cluster = _client(scheduler, workers)
        try:
            futures = [client.submit(study_case, str(atlas_folder), s, c, seed, str(templates[s]), segmentations,
                                     methods, str(case_root), key=f"case-{s}-{c}", pure=False)
                       for s, c, case_root in cases]
            for done, future in enumerate(as_completed(futures), 1):
                case_rows = future.result()
                rows += case_rows
                failed = any(r.get("error") for r in case_rows)
                log.info("study: %d/%d cases done%s", done, len(futures), " (failed)" if failed else "")
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        summarised = len(cases)
    rows.sort(key=lambda r: (r["subject"], r["category"], r.get("method") or "", r["segmentation"],
                             r.get("fragment") or 0))
    write_results(out / "results.csv", rows)
    io.write_text(out / "summary.md", summary_markdown(rows, time.perf_counter() - started, summarised, len(cases)),
                  overwrite=True)
    try:
        from fracture_reduction.widgets.study_plots import box_plots
        box_plots(rows, out)
    except ImportError as error:  # matplotlib is optional for the library
        log.warning("no box plots: %s", error)
    return out


def write_results(path, rows) -> None:
    buffer = textio.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    io.write_text(path, buffer.getvalue(), overwrite=True)


def _mean_sd(values) -> str:
    values = np.asarray([v for v in values if v is not None and v != ""], float)
    return "-" if not len(values) else f"{values.mean():.2f} +- {values.std():.2f}"


def summary_markdown(rows, seconds: float, cases: int, selected: int | None = None) -> str:
    """Table-2-style summary of ``cases`` cases (of ``selected``, when only the finished ones are summarised):
    plan error per category and method (dislocated fragments), the fraction within 5 mm and 5 deg,
    registration error, segmentation accuracy and success rate."""
    good = [r for r in rows if not r.get("error")]
    failed = sorted({(r["subject"], r["category"], r["segmentation"]) for r in rows if r.get("error")})
    of = f" (the finished ones of {selected} selected)" if selected is not None and selected != cases else ""
    lines = [f"# Leave-one-out study: {cases} cases{of}; this run took {seconds / 60:.1f} min on {os.cpu_count()} cores "
             "(finished cases are read, not recomputed)", "",
             "## Planning error, dislocated fragments (mean +- SD)", "",
             "| category | segmentation | method | fragments | mm | deg | within 5 mm and 5 deg |", "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["category"], r["segmentation"], r["method"]) for r in good})
    case_dice = {}  # (subject, category, segmentation) -> {fragment: Dice}, once per fragment, not per method
    for r in good:
        case_dice.setdefault((r["subject"], r["category"], r["segmentation"]), {})[r["fragment"]] = r["dice"]
    segmented = {case: success(dice) for case, dice in case_dice.items()}
    for category, segmentation, method in keys:
        sel = [r for r in good if (r["category"], r["segmentation"], r["method"]) == (category, segmentation, method)
               and r["dislocated"]]
        within = np.mean([r["plan_error_mm"] < SUCCESS_MM and r["plan_error_deg"] < SUCCESS_DEG for r in sel]) if sel else 0
        lines.append(f"| {category} | {segmentation} | {method} | {len(sel)} | {_mean_sd(r['plan_error_mm'] for r in sel)} "
                     f"| {_mean_sd(r['plan_error_deg'] for r in sel)} | {100 * within:.0f}% |")
    # How much of the plan error the segmentation brings: the same table split by the case's outcome
    lines += ["", "### ... split by the case's segmentation (success: every fragment Dice > "
              f"{SUCCESS_DICE:.2f})", "",
              "| category | segmentation | method | successful cases: fragments, mm, deg | failed cases: fragments, mm, deg |",
              "|---|---|---|---|---|"]
    for category, segmentation, method in keys:
        cells = []
        for outcome in (True, False):
            sel = [r for r in good if (r["category"], r["segmentation"], r["method"]) == (category, segmentation, method)
                   and r["dislocated"] and segmented[(r["subject"], r["category"], r["segmentation"])] == outcome]
            cells.append(f"{len(sel)}, {_mean_sd(r['plan_error_mm'] for r in sel)}, {_mean_sd(r['plan_error_deg'] for r in sel)}")
        lines.append(f"| {category} | {segmentation} | {method} | {cells[0]} | {cells[1]} |")
    lines += ["", "## 3D-2D registration error, dislocated fragments (mean +- SD)", "",
              "| category | fragments | mm | deg | in-plane mm (first view) | out-of-plane mm | success (< 5 mm, < 5 deg) |",
              "|---|---|---|---|---|---|---|"]
    registered = {}
    for r in good:  # the bones that stay are the registration's reference: their error is 0 by construction
        if r["dislocated"] and r.get("registration_error_mm") not in (None, ""):
            registered[(r["subject"], r["category"], r["fragment"])] = r  # once per fragment, not per method
    for category in sorted({k[1] for k in registered}):
        sel = [r for k, r in registered.items() if k[1] == category]
        ok = np.mean([r["registration_error_mm"] < SUCCESS_MM and r["registration_error_deg"] < SUCCESS_DEG for r in sel])
        lines.append(f"| {category} | {len(sel)} | {_mean_sd(r['registration_error_mm'] for r in sel)} | "
                     f"{_mean_sd(r['registration_error_deg'] for r in sel)} | "
                     f"{_mean_sd(r['registration_in_plane_mm'] for r in sel)} | "
                     f"{_mean_sd(r['registration_out_of_plane_mm'] for r in sel)} | {100 * ok:.0f}% |")
    lines += ["", "## Segmentation", "", f"| segmentation | fragments | Dice | Hausdorff mm | success (all Dice > {SUCCESS_DICE:.2f}) |",
              "|---|---|---|---|---|"]
    for segmentation in sorted({r["segmentation"] for r in good}):
        per_fragment = {(r["subject"], r["category"], r["fragment"]): r for r in good if r["segmentation"] == segmentation}
        outcomes = [ok for case, ok in segmented.items() if case[2] == segmentation]
        lines.append(f"| {segmentation} | {len(per_fragment)} | {_mean_sd(r['dice'] for r in per_fragment.values())} | "
                     f"{_mean_sd(r['hausdorff_mm'] for r in per_fragment.values())} | "
                     f"{100 * np.mean(outcomes):.0f}% of {len(outcomes)} cases |")
    lines += ["", "## Seconds per case (mean +- SD)", "", "| stage | seconds |", "|---|---|"]
    for stage in ("seconds_segmentation", "seconds_planning", "seconds_registration"):
        lines.append(f"| {stage.split('_')[1]} | {_mean_sd(r[stage] for r in good)} |")
    if failed:
        lines += ["", f"## Failed runs ({len(failed)}): see cases/*/SEGMENTATION.error.txt", ""]
        lines += [f"- subject {s}, {c}, {g}" for s, c, g in failed]
    return "\n".join(lines) + "\n"
