"""Benchmark of the multi-body 3D-2D registration (issue 7, study sections 4.2 / 5.2).

Simulated unilateral 2-body and 3-body cases of the built-in atlas (subject k, category unilateral-2 for
even k and unilateral-3 for odd k, seed 0), AP + inlet views, registered from the preoperative poses and
the nominal C-arm geometry with the ground-truth fragment labels and the CT (``register_files``).
Per dislocated fragment: translation / rotation error against the true intraoperative pose, split in-plane
/ out-of-plane per view (geometry.transform_error along each view's true direction), success (< 5 mm and
< 5 deg), wall and CPU seconds per registration, the machine's load. Cases are cached in
``$FRACTURE_REDUCTION_CACHE/registration-bench-v4`` (a case takes minutes to simulate).

    nice -n 5 python benchmarks/bench_registration.py --cases 40 --minutes 60

writes ``benchmarks/results/registration.md`` and ``registration.json`` beside it. ``--minutes`` stops
starting new cases after that long (the table says how many ran).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from fracture_reduction.logic.projection import CArmGeometry
from fracture_reduction.logic.registration import RegistrationSettings, register_files, registration_error
from fracture_reduction.logic.simulation.atlas import builtin_atlas, cache_dir
from machine import describe
from fracture_reduction.logic.simulation.case import simulate_case

ROOT = Path(__file__).resolve().parent
CACHE = cache_dir() / "registration-bench-v4"  # v3: cut from atlas v1; v2: moved fragments pasted soft-edged, without their rim; v1: gaps inpainted from the bone beside them too


def case_folder(k: int, simulate: bool) -> Path | None:
    """The cached case of subject ``k`` (simulated now if ``simulate``; else None when absent)."""
    category = "unilateral-2" if k % 2 == 0 else "unilateral-3"
    folder = CACHE / f"case_{k:03d}_{category}"
    if not (folder / "case.json").exists():
        if not simulate:
            return None
        simulate_case(builtin_atlas(), k, category, 0, folder)
    return folder


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run_case(folder: Path, settings: RegistrationSettings, names=("ap", "inlet")) -> dict:
    """Register one case; errors of its dislocated fragments and the seconds it took."""
    case = json.loads((folder / "case.json").read_text())
    # a calibrated C-arm is given its true geometry; otherwise the registration starts from the nominal one
    given = "geometry_true" if settings.known_geometry else "geometry"
    views = [(folder / "views" / f"{n}.mha", folder / "views" / f"{n}_{given}.json") for n in names]
    truths = [CArmGeometry.load(folder / "views" / f"{n}_geometry_true.json") for n in names]
    with tempfile.TemporaryDirectory() as scratch:
        wall, cpu = time.perf_counter(), cpu_seconds()
        out = register_files(folder / "labels.nii.gz", views, Path(scratch) / "reg", ct_path=folder / "ct.nii.gz",
                             settings=settings)
        wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
        record = json.loads((out / "registration.json").read_text())
    solved = {f["label"]: f for f in record["fragments"]}
    rows = []
    for fragment in case["fragments"]:
        if not fragment["dislocated"]:
            continue
        estimate = np.array(solved[fragment["label"]]["matrix"])
        error = registration_error(estimate, np.array(fragment["intraoperative"]), fragment["centroid_mm"],
                                   [t.view_direction for t in truths])
        rows.append({"label": fragment["label"], "volume_ml": fragment["volume_ml"],
                     "reliable": solved[fragment["label"]]["reliable"],
                     "translation_mm": error["translation_mm"], "rotation_deg": error["rotation_deg"],
                     "views": {n: {k: e[k] for k in ("in_plane_mm", "out_of_plane_mm", "in_plane_deg", "out_of_plane_deg")}
                               for n, e in zip(names, error["views"])}})
    geometry_mm = []
    for view, true in zip(record["views"], truths):
        points = np.array([f["centroid_mm"] for f in case["fragments"]])
        solved_geometry = CArmGeometry.from_dict(view)
        geometry_mm.append(float(np.linalg.norm(solved_geometry.project(points) - true.project(points), axis=1).mean()
                                 * true.pixel_size))
    return {"case": folder.name, "category": case["category"], "seconds": wall, "cpu_seconds": cpu,
            "load": os.getloadavg()[0], "geometry_reprojection_mm": geometry_mm, "fragments": rows}


NOTES = """
## Session 19: the same registrations, 13% faster

Same kind of machine (AMD EPYC, Zen 3, 2 cores), its speed drifting by 10-15% within the day (session 18's
code took 11.05, 11.78 and 10.50 s per registration in this session's three A/B runs). Nothing here changes
a result: in every A/B all 40 cases gave bit-identical errors, so the accuracy above is session 18's.

- **Independent searches run at once** on as many threads as numba has cores (`parallel.concurrently`): each view's
  geometry search, a body's searches by each similarity (8x: GC and GO; 2x, a small fragment: the two
  searches), the views' preparation, tissue casts and overlays. The compiled loops release the GIL, so one
  search's kernels fill the cores while another's CMA-ES update runs in Python. pycma seeded numpy's global
  generator, so concurrent searches drew from one stream; each search now has its own
  `RandomState(seed + 1)`, the stream pycma's seeding gave (tests: concurrent and sequential searches and
  registrations are identical).
- **`line_integrals` as a compiled ray march** (both cores; row by row and plane by plane, so neighbouring
  rays read neighbouring voxels) instead of one SimpleITK resampling per plane: the same planes, support box
  and ITK trilinear rule, and bit-identical DRRs on the cases tried; the tissue cast 0.30 -> 0.15 s a view.
  `hu_to_attenuation` in place: 0.27 -> 0.05 s for a CT.
- **The similarity kernel** filters each row only from its first to its last mask pixel (plus the filter's
  radius across rows): 43-73% of the window's columns at the 2x level. Loops run over slices from 0, since
  numba did not vectorise loops from a computed start (5x slower in the first try).
- **The high-pass's 30-pixel Gaussian** (2x level) by overlap-add FFT of the same taps: 65 -> 25 ms a window.

Interleaved A/B, all 40 cases in batches of 5, each batch in fresh processes, alternating which goes first:

| A/B (session 18's end 7750ae7 against) | old wall s | new wall s | old / new CPU s |
|---|---|---|---|
| concurrent searches (563e44f) | 11.05 | 9.97 | 19.76 / 16.64 |
| + ray march, hu in place, kernel rows (b6d6bcb) | 11.78 | 10.06 | 20.97 / 16.64 |
| + FFT high-pass, overlays at once (98ab549) | 10.50 | **9.14** | 18.75 / 15.38 |

New / old per case: 0.87 (median, the last run); the slowest case took 11.5 s, the 90th percentile 10.3 s.
The table above is the bench re-run right after: 9.22 +- 1.05 s wall, and every error and geometry equal to
session 18's run. The calibrated C-arm's bench (`registration_known_geometry.md`) re-run as well: 0.29 mm /
0.23 deg (median 0.15 / 0.15; >= 50 mL 0.14 deg, < 50 mL 0.38), 100%, 6.52 +- 1.64 s wall (8.6 s in its last
run, session 17's, which shared the machine). Six of its 40 cases differ from that run in the third decimal;
session 18's code gives this session's values on them (checked on cases 6 and 10), so they changed before.

**Measured and not kept:** numba's threads set to 1 inside the concurrent searches (no oversubscription):
slower (11.9 against 11.2 s, 4 cases x 2); unsigned mask columns and a branch-free GO sum in the kernel: no
faster. The splat is not limited by reading its samples (a quarter of them tiled four times: 12.3 against 13.0
ms for 12 DRRs of 250 k samples), so it is the scattered writes: about 26 cycles a sample.

## Session 18: the C-arm's last level by gradient correlation, and searched to convergence

Same kind of machine (AMD EPYC, Zen 3, 2 cores), slower today: session 17's code took 10.28 s per
registration in this session's A/B against 9.49 s in session 17's. One change, to step 1; the table above
is the bench re-run.

**What limited the geometry.** A dev harness searched the geometry's last level (2x) from the *true*
C-arm (the views prepared at it, the soft tissue cast at it; cases 0-19, 40 views). Mean reprojection of
the dislocated fragments' centroids at the detector / rotation of the C-arm (its out-of-plane part):

| searched from the truth with | mm | deg (out of plane) |
|---|---|---|
| GO (step 1's similarity until now) | 0.155 | 0.075 (0.069) |
| GC | **0.037** | **0.020** (0.018) |

The same cases as the pipeline solved them, from the 4x result: 0.435 mm / 0.133 deg. So the search
ended far short of GO's optimum, and GC's lies four times closer to the truth. Traced on case_005 (its
inlet view started 66 mm off at the detector): the 8x searches of five seeds ended 5-10 mm off, below the
truth's GO; with 50 generations all ended 4.2 mm off (GO 0.4246 against 0.4089 at the truth: the 8x
objective is biased there); 4x with 50 generations from there reached 0.3-0.8 mm, where 20 had stayed 3 mm off.

Variants on cases 0-19 (dev runs through `register`; geometry at the 4x and 2x levels as above, then
the fragments' mean errors; session 17's default first):

| 4x geometry | 2x geometry | 4x mm / deg | 2x mm / deg | fragments mm / deg |
|---|---|---|---|---|
| GO, 2 starts x 20 generations | GO, 20 | 0.572 / 0.239 | 0.435 / 0.133 | 0.539 / 0.378 |
| GO, 2 x 20 | GO, 2 starts x 20 | 0.572 / 0.239 | 0.377 / 0.126 | 0.608 / 0.370 |
| GO, 2 x 20 | GO, 40 | 0.572 / 0.239 | 0.248 / 0.106 | 0.405 / 0.304 |
| GO, 1 x 20 | GO, 40 | 0.761 / 0.280 | 0.260 / 0.104 | 0.393 / 0.306 |
| GO, 1 x 40 | GO, 40 | 0.375 / 0.208 | 0.202 / 0.108 | 0.314 / 0.312 |
| GO, 1 x 40 | GO, 40, population 8 | 0.375 / 0.208 | 0.264 / 0.107 | 0.491 / 0.300 |
| GO, 1 x 40 | GC, 20 | 0.375 / 0.208 | 0.236 / 0.085 | 0.404 / 0.270 |
| GO, 1 x 40 | **GC, 40** | 0.375 / 0.208 | **0.119 / 0.063** | **0.273 / 0.276** |

On cases 20-39, 4x 1 x 40 with GO 40 at 2x gave 0.217 mm / 0.094 deg and fragments 0.383 / 0.283; with GC
40 at 2x 0.089 / 0.045 and 0.311 / 0.282 (session 17's default: 0.359 deg on these). All 40 cases:

| 4x geometry | 2x geometry | 2x mm / deg | fragments mm / deg | worst fragment deg |
|---|---|---|---|---|
| GO, 1 x 20 | GC, 40 | 0.157 / 0.062 | 0.333 / 0.317 | 2.17 |
| GO, 1 x 30 | GC, 30 (**default**) | 0.188 / 0.066 | 0.307 / 0.274 | 1.36 |
| GO, 1 x 40 | GC, 40 | | 0.292 / 0.279 (bench run: geometry 0.08 mm) | 1.39 |

Step 1 now searches per level by `geometry_searches` (`GeometrySearch`: similarity, generations,
starts): GO for 20 generations at 8x, GO for 30 at 4x (one search instead of two of 20), GC for 30 at 2x.
It records GO at the start and the solution whatever it searched with, for the reliability check (a test
checks that against GO computed from the solved geometry's projection). The table above: **0.31 mm /
0.27 deg** (median 0.24 / 0.20), 100%, all flagged reliable, fragments >= 50 mL 0.17 deg, < 50 mL 0.44 deg,
geometry 0.14 mm (0.31 before). case_005's fragments went from 3.1-3.8 mm to
0.24-0.29 mm (0.31-0.42 deg); case_008's 15 mL fragment from 3.25 deg to 0.92.
With the solved geometry the fragments now come within 0.04 deg of the calibrated C-arm's bench
(`registration_known_geometry.md`: 0.23 deg; step 1 does not run there, so it is unchanged).

**Time.** Interleaved A/B of session 17's end (38f2c2a) against this code, all 40 cases in batches of 5,
each batch in fresh processes, alternating which goes first: **10.28 -> 10.67 s wall** (18.35 -> 19.07 CPU
s), +3.8%: 4x gives up 10 generations per view and 2x gains 10 (a 2x generation of the reference bones
costs about 34 ms: 22 ms splatting 250 k samples twelve times, 12 ms the similarity kernel). The table's own
run averaged 11.7 s with load up to 2.2. On session 17's machine speed (its A/B: 9.49 s for the old code)
this would be about 9.85 s; on today's, neither version is within 10 s.

**Measured and not kept:** two 2x searches instead of one longer one (above); population 8 at 2x (its
translation 0.49 mm); 40 generations at both levels (0.28 deg, no better than the default, for about 1 s more by the cost per
generation); pycma's
options for less overhead per generation (about 1 ms per ask / tell whatever the logging options).

## Session 17: the soft tissue's DRR in the background

Same machine (AMD EPYC, Zen 3, 2 cores). One change, to accuracy; the table above is the bench re-run.

**What the background lacked.** The image is the DRR of the whole patient; the background a body was
seen against held only the other bodies. Fat against muscle makes edges that the 10 mm high-pass keeps,
and a small fragment's edges could line up with them. The background now also holds the soft tissue's
DRR (`tissue_background`): the CT less the bodies' densities (every body's samples take their contrast
above water from the CT, so water is left where a body is), with a moving fragment's old place filled
with the tissue around it (a 5 mm Gaussian-weighted mean: the image shows no hole there), ray cast once
per view on the 4x detector (2 mm planes) when the geometry is close, before step 1's last level, and
carried to the later geometries through the plane of the reference bones (`TissueDRR`; a test checks it
against a new cast for a C-arm moved by 1 mm / 0.3 deg). Its scale to the image is fitted with the other
bodies' DRR, or in step 1 with the reference bones' where they start: the tissue's DRR alone has the
bones' outlines as edges (water against tissue) of the opposite sign, and fitted on its own the scale
came out 0 (the first bench run with it in step 1, below, was in effect without it there). The scale is
a property of the view (the image's units), so step 1's last level fits it once per view and step 2
takes the scaled tissue DRR out of the image before the high-pass and the gradients: one filtering per
body and view instead of two (case_013: the 2x body level 4.1 -> 3.1 s).

Session 16's harness (searched from the truth with the geometry known; 22 fragments < 50 mL; mean mm /
mean deg / median deg):

| background | mm | deg | median deg |
|---|---|---|---|
| session 16: the other bodies | 0.28 | 0.52 | 0.36 |
| + the tissue's DRR (bodies at water), cast at full resolution | 0.26 | 0.41 | 0.36 |
| the same, subtracted from the image before the high-pass with scale 1 | 0.25 | 0.40 | 0.33 |
| cast at 2x, 2 mm planes / at 4x and interpolated | 0.25 / 0.26 | 0.42 / 0.40 | 0.33 / 0.32 |
| the old places filled, on the CT's grid, cast at 4x (**default**) / at 8x | **0.29** / 0.33 | **0.37** / 0.39 | **0.29** / 0.29 |
| the tissue on a 2 mm grid / the still bones' DRR high-passed as well | 0.31 / 0.33 | 0.41 / 0.42 | 0.31 / 0.33 |

The 20 fragments of 50 mL and more went 0.135 / 0.094 -> 0.15-0.17 / 0.11-0.12 in the harness: for
them the tissue is no help there, and the bench below shows them unchanged or better.

The 40 cases (nominal geometry; dev runs of this session):

| version | mm | deg | median deg | >= 50 mL deg | < 50 mL deg | success | geometry mm |
|---|---|---|---|---|---|---|---|
| session 16 | 0.54 | 0.41 | 0.24 | 0.22 | 0.71 | 99% | 0.31 |
| tissue in step 2, bodies' places at water | 0.57 | 0.36 | 0.22 | 0.23 | 0.58 | 100% | 0.31 |
| + old places filled (on every voxel) | 0.58 | 0.36 | 0.23 | 0.21 | 0.59 | 100% | 0.31 |
| the fill on every second voxel, interpolated | 0.54 | 0.38 | 0.24 | 0.23 | 0.63 | 100% | 0.31 |
| + step 1's last level, scale fitted on the tissue alone (mostly 0) | 0.54 | 0.36 | 0.25 | 0.22 | 0.58 | 100% | 0.30 |
| + the scale fitted with the reference bones' DRR | 0.56 | 0.35 | 0.21 | 0.21 | 0.59 | 100% | 0.31 |
| + that scale kept for step 2, the tissue taken out of the image before its filters (**default**) | 0.51 | 0.37 | 0.20 | 0.22 | 0.62 | 100% | 0.31 |

**Time.** The run above averaged 11.1 s wall (19.6 CPU s) per case, with the machine slow at the time
(load 1.7-2.1; a test run shared it for half a minute): runs of the same code drift by 20-30% on it
within minutes. Measured fairly, interleaved (session 16's end, 06be7bb, against this code, all 40 cases
in batches of 5, each batch in fresh processes, alternating which goes first): **8.71 -> 9.49 s wall**
(16.2 -> 17.1 CPU s), +9%, within the 10 s goal. Its cost: the tissue volume (0.3-0.6 s, part of it
the bodies' voxels found earlier than they would be anyway) and two casts of 0.2-0.35 s each.

Rows 3 and 4 differ only in how the fill is approximated, yet by 0.03 deg: that is the bench's spread for
changes of this size (a handful of small fragments whose searches take another path). The two worst
cases are now both the geometry's: case_005's inlet view ends 3.3 mm off (its fragments 3.1-3.8 mm, up to
1.1 deg), case_008's views 0.9 / 0.6 mm off (its 15 mL fragment 3.25 deg; 0.12 deg with the geometry known).

**Measured and not kept:** casting at 8x (harness 0.39 deg against 0.37); the tissue on a 2 mm grid (0.31
mm / 0.41 deg against 0.29 / 0.37); the still bones' DRR high-passed like the image (its scale closer to 1,
0.78-1.04 against 0.72-0.98, but 0.33 / 0.42); the two views cast in two threads (no gain measurable
against the drift); the tissue in the 4x geometry level as well, cast at 8x after the 8x level (stopped
after 23 cases: 1.47 mm / 0.87 deg, 95%, against 0.54 / 0.40, 100%: case_005's fragments 12 and 13 ended
20-33 mm off; case_008's 15 mL fragment 3.25 -> 2.35 deg; why case_005 broke is not known).

## Session 16: the DRRs given the image's own blur; small fragments searched again with a wider step

Same machine (AMD EPYC, Zen 3, 2 cores). Two changes, both to accuracy; the table above is the bench re-run.

**The similarity peaked off the truth.** A dev harness searched each fragment's last-level objective from
its *true* pose, with the geometry known (the views prepared as the registration prepares them, the other
bodies where it had put them). The 22 fragments under 50 mL of 16 cases came to rest 0.34 mm / 0.70 deg
from the truth, as far as the bench's own errors: the search was not what limited them, the objective was.
Along the line from the truth to the pose found, GC rose smoothly up to the pose found (a bias, not noise).
The same harness, by variant (22 fragments < 50 mL; mean mm / deg, median deg):

| variant (searched from the truth, geometry known) | mm | deg | median deg |
|---|---|---|---|
| session 15's objective | 0.34 | 0.70 | 0.73 |
| the still bodies' DRR not subtracted | 0.53 | 1.15 | 0.80 |
| high-pass 20 mm / none | 0.34 / 0.38 | 0.70 / 0.74 | 0.71 / 0.70 |
| mask: every pixel / the strongest 20% | 0.36 / 0.41 | 0.70 / 0.72 | 0.69 / 0.67 |
| mask margin 5 mm | 0.31 | 0.69 | 0.66 |
| cubic voxel blocks / no partial-volume rim | 0.37 / 0.33 | 0.67 / 0.73 | 0.61 / 0.61 |
| both images smoothed 0.7x / 1.5x / 2x | 0.90 / 0.38 / 0.37 | 3.16 / 0.57 / 0.73 | 2.69 / 0.35 / 0.54 |
| the DRR's gradients only, blurred by 0.2 / 0.3 / **0.4** / 0.5 / 0.7 / 1.0 mm more | 0.28 / 0.28 / **0.28** / 0.35 / 0.39 / 0.39 | 0.59 / 0.56 / **0.52** / 0.55 / 0.55 / 0.62 | 0.45 / 0.37 / **0.36** / 0.38 / 0.34 / 0.51 |
| with 0.4 mm: GO / GO+GC instead of GC | 0.48 / 0.31 | 0.86 / 0.66 | 0.58 / 0.35 |

The X-ray image is blurred by what a DRR of point samples leaves out: in these cases the two linear
interpolations that moved the fragments and cast the rays, on a real C-arm the focal spot and the detector.
The DRRs' gradients are now smoothed by `image_blur_mm` = 0.4 mm (at the bodies) on top of the sigma both
images share (`--image-blur` on the command line). Fragments of 50 mL and more, in the same harness (20
fragments): 0.18 / 0.14 -> 0.135 / 0.094 mm / deg. On the 40 cases (nominal geometry): 0.57 / 0.52 ->
0.56 / 0.44 mm / deg (median rotation 0.34 -> 0.25), fragments >= 50 mL 0.32 -> 0.22 deg, < 50 mL
0.84 -> 0.80, geometry 0.34 -> 0.31 mm, success 99%. With 0.6 mm: 0.63 / 0.44, not used.

**Small fragments: a second search with a wider step.** Traced level by level, the coarse levels can leave
a small fragment's rotation several degrees off (case_037 fragment 23, 15 mL: 4.2 deg after the 8x level,
4.6 after 4x), and the last level's 0.5 deg step did not climb out of it although the truth scored higher
(GC 0.772 against 0.764). At the last level a fragment under 50 mL is now searched once more with a step
of 1 mm / 2 deg (`small_fragment_sigma`), the better by GC kept. 40 cases: 0.56 / 0.44 -> 0.54 / 0.41 mm /
deg, < 50 mL 0.80 -> 0.71 deg (case_037 fragment 23: 4.9 -> 2.6 deg; case_011 fragment 13: 1.8 -> 0.8). A
step of 1 mm / 4 deg gave the same (0.54 / 0.40).

**Measured and not kept:**
- The coarser level's candidates (its start and each search's result, or its translation with the
  rotation it started with) judged by the finer level's objective before that level's search: case_008's
  15 mL fragment unchanged (the 4x objective too prefers the pose 9 deg off), case_020's as bad.
- The geometry step's second 4x search with a wider step (3 mm / 2 deg): geometry 0.309 -> 0.311 mm mean;
  case_005's inlet view 3.0 -> 1.7 mm, others worse.
- Small fragments' second, wider search at the 4x level as well (2 mm / 4 deg): 0.406 -> 0.400 deg, not
  worth another search.

**What is left.** Rotation 0.41 deg against the 0.3 goal. The six worst fragments (all under 50 mL:
5.05, 2.6, 2.3, 1.9, 1.2, 0.9 deg) carry a third of the summed rotation error:
- case_008 fragment 22 (15 mL, 5.05 deg, the one failure): a thin piece of the iliac crest at the body's
  outline. Its objective's own optimum is 1.6 deg from the truth even with the geometry known. It ends with
  a higher GO than it started with, so it is flagged reliable: the reliability check does not catch it.
- case_005: the inlet view's geometry ends 3.0 mm off. Its 4x search stays in a basin where the truth
  scores higher (GO 0.579 against 0.553), and all three fragments are 3 mm off.
- case_020 fragment 22, case_035 fragment 23 (2.3, 1.9 deg): their objectives' optima are 0.8 deg from the
  truth with the geometry known; the rest is the search.

**Time.** The table's run: 8.47 s wall per registration (15.7 CPU s). The machine's speed drifted during
the session (runs of nearly the same code averaged 6.9 to 9.2 s per case), so the cost of the two changes was
measured interleaved: the session's start (ec129a6) and its end run batch by batch (5 cases each, in fresh
processes, alternating which goes first; the 40 cases): **8.23 -> 8.78 s wall (15.1 -> 16.3 CPU s)**, +7%:
the DRR's wider Gaussian taps and the small fragments' second search. Still within the 10 s goal.

## Session 15: a third faster on this machine; longer blocks along the rays; more generations for small fragments

Same machine as session 14 (AMD EPYC, Zen 3, 2 cores). All 40 cases are now simulated on it (13-39 this
session), so the table above is the first 40-case run of this machine; session 13's (0.54 / 0.50, 7.62 s)
was of another machine and its own cases.

**Time** (profiled with pyinstrument and cProfile; kernel inputs captured from case 1 and timed alone):
- The similarity kernel gathered the Gaussian-derivative taps at each mask pixel (scalar loads). It now
  filters each DRR row by row in contiguous passes that vectorise: across rows the Gaussian and its
  derivative, then along the row the derivative of the first (gx) and the smoothing of the second (gy).
  Captured calls: 0.205 -> 0.10 s on 2 cores, results equal to 1e-7.
- DRRs are splatted into a scratch array kept with each view (fresh pages cost 20-30% of the splat).
- Python overhead, each with identical results: voxel blocks ranked without sorting (block_samples
  2-3x faster), obstacle grids and footprints closed by slicing instead of scipy's morphology (80 -> 16 ms
  per grid), overlays painted through a block view instead of np.kron masks (0.36 -> 0.24 s per view).
- Where every view's central ray runs within 35 deg of one voxel axis (AP and inlet: posterior-anterior),
  voxel blocks are at least two voxels long along it (`depth_block`): the finest level splats half the
  samples. Interleaved A/B on cases 1-8, idle machine: 10.29 -> 8.71 s. Errors on cases 0-16 (42
  fragments): 0.64 / 0.44 -> 0.57 / 0.44 mm / deg, geometry 0.39 -> 0.37 mm. Blocks twice as long at
  every level instead: 0.85 / 0.65 (fragments < 50 mL 1.23 deg), not used.
- The session's code from start to end, cases 0-8 (22 fragments) run back to back on the idle machine,
  before the small-fragment change below: 0.56 / 0.46 -> 0.58 / 0.45 mm / deg, **12.86 -> 8.72 s wall
  (23.5 -> 16.0 CPU s)**.

**Rotation.** A fragment under 50 mL is now searched for up to 60 generations at the last level
(`small_fragment_generations`; session 13 found its single search had not converged). 40 cases:

| last-level generations for fragments < 50 mL | mean mm / deg | < 50 mL deg | >= 50 mL deg | wall s |
|---|---|---|---|---|
| 20 (as the others) | 0.59 / 0.555 | 0.93 | 0.32 | 8.62 |
| 60 (now) | 0.57 / 0.519 | 0.84 | 0.32 | 8.59 |
| 100 | 0.57 / 0.518 | 0.84 | 0.32 | 9.55 |

So 60 generations converge them; the rest is the objective, not the search. What is left is rotation
out of the image plane of both views: AP and inlet both hold the patient's left-right axis in their
image planes, so a fragment's turn about that axis shows only as foreshortening and parallax (in the
per-view split, out-of-plane 0.4 deg against in-plane 0.15 deg).

**Measured and not kept.**
- The geometry's finest level with `sample_mm` 1.5: blocks are whole voxels and 1.5 rounds to 2, so
  this is 8x fewer samples, not 3.4x: geometry 0.415 -> 0.494 mm, fragments 0.61 -> 0.79 mm (cases 0-11).
- The fixed image's high-pass blur by ITK's recursive Gaussian (3x faster than scipy's at 30 px): cases
  0-11 went 0.615 / 0.458 -> 0.819 / 0.515. Its border handling differs from scipy's reflection, and
  single fragments moved by up to 2 mm: the searches are sensitive to small changes of the fixed image.

## Session 14: the same code on a slower machine

No registration change. This session's machine (AMD EPYC, 2.45 GHz, 2 cores) is slower than session
13's: the segmentation bench took 1.4x the CPU seconds for identical work. The bench cases had to be
simulated again (the cache does not travel; 13 of the 40 in the session's time). Cases 0-11, 30 dislocated
fragments, `--cases 12 --cached-only`, idle machine:

| | mean mm / deg | median mm / deg | >= 50 mL deg | < 50 mL deg | success | geometry mm | wall (CPU) s |
|---|---|---|---|---|---|---|---|
| session 13 (its machine, its cases) | 0.51 / 0.47 | | 0.31 | 0.76 | 100% | 0.38 | 7.95 (14.4) |
| session 14 (this machine, the cases re-simulated) | 0.63 / 0.45 | 0.48 / 0.27 | 0.27 | 0.76 | 100% | 0.41 | **13.9 (24.6)** |

- The time goal (<= 10 s) holds on session 13's machine, not on this one: 1.75x the wall time, 1.7x
  the CPU time.
- 4 of the 12 re-simulated cases (3, 5, 8, 10) give their fragments the errors of session 13 to the
  last digit; the other 8 differ. The segmentation bench's re-simulated cases differ in 2 of 30.
  So the simulation is not reproducible from machine to machine for some subjects. The cause was not
  found this session; the next step is to compare a subject's atlas CT and case CT across two machines.

## Session 13: the reliability check reuses the last level's views; why the small fragments turn

**Time.** The reliability check prepared every view again for each fragment (0.3-0.9 s per case). It now
scores each fragment's GO, at its start and its found pose, in the views its last-level search was made
in: same mask and the same background, except that the fragments solved after it at that level are at
their previous level's pose (within about 1 mm). `register_files` and `check_label_map` no longer take
`np.unique` of the label map three times (the `Sampler`'s label boxes give the labels present). Poses are
identical; the flags' GO moved by at most 0.008 (cases 8, 20, 35, 37). Interleaved A/B on 6 cases: 8.10
-> 7.19 s wall, 14.7 -> 13.1 CPU s. The 40-case run (table above): the same errors to the last digit,
7.62 s wall against 10.21 s in session 12. The rest of that difference is the machine: session 12's
run took 9.75 s on cases 0-11, which the A/B's 11% saving would bring to 8.7 s; this run took 7.95 s on them.

**Small fragments: convergence and bias.** With the geometry known, along the line from the pose found to
the truth GC still rises for three of four of the worst small fragments (case_019 fragment 13, 32 mL:
0.8926 at the found pose, 1.26 deg off, 0.8990 at the truth; case_020 fragment 22: 0.6212 / 0.6234;
case_016 fragment 22: 0.9550 / 0.9558), and in one it falls (case_025 fragment 13, 13 mL). A second
last-level search started from the found pose reaches 0.25-0.72 deg for case_019's fragment (GC
0.8975-0.8993), and from the truth 0.14-0.34 deg: the single search had not converged. For case_020's
fragment GC peaks about 1 deg from the truth (0.630 against 0.623 at it): a bias of the objective. On the
whole bench neither helps much (cases 0-11, 30 fragments, solved geometry, mean mm / deg):

| variant (dev monkeypatches) | mean | median | >= 50 mL deg | < 50 mL deg | geometry mm |
|---|---|---|---|---|---|
| default (table above) | 0.51 / 0.47 | 0.35 / 0.31 | 0.31 | 0.76 | 0.38 |
| each body's rotation step at 4x and 2x at least sigma_mm / its radius of gyration (at most 4x) | 0.52 / 0.43 | 0.41 / 0.28 | 0.27 | 0.71 | 0.38 |
| the same, on cases 12-39 (70 fragments; default 0.55 / 0.50) | 0.56 / 0.49 | 0.37 / 0.35 | 0.35 | 0.72 | 0.33 |
| the same, with a second 2x search from the first's result (the better kept) | 0.48 / 0.44 | 0.39 / 0.32 | 0.29 | 0.69 | 0.38 |
| the same, 40 generations at 2x for the bodies | 0.53 / 0.43 | 0.43 / 0.30 | 0.27 | 0.70 | 0.38 |
| the same, 40 generations at 2x for the geometry | 0.43 / 0.45 | 0.36 / 0.31 | 0.29 | 0.74 | 0.32 |
| the same, 40 generations at 2x for both (9.6 s) | 0.45 / 0.40 | 0.40 / 0.30 | 0.26 | 0.65 | 0.32 |
| 40 generations at 2x for both, default rotation step (10.3 s) | 0.48 / 0.43 | 0.41 / 0.30 | 0.28 | 0.70 | 0.32 |
| the CMA-ES mean instead of the best candidate, every search | 0.54 / 0.53 | 0.41 / 0.30 | 0.34 | 0.86 | 0.33 |
| the same, the geometry only | 0.53 / 0.47 | 0.39 / 0.36 | 0.34 | 0.71 | 0.33 |
| a quadratic fitted to 60 candidates around the best, its minimum taken if better (2 rounds) | 0.51 / 0.48 | 0.38 / 0.35 | 0.31 | 0.77 | 0.38 |
| the same, its minimum always taken | 0.88 / 0.68 | 0.70 / 0.48 | 0.49 | 1.01 | 0.49 |

The size-matched rotation step gains 0.02-0.04 deg, about the spread between halves of the bench; 40
generations at 2x for the geometry and the bodies gain 0.04-0.07 deg for 2 s. None was adopted: the
rotation goal (0.3 deg) needs the small fragments near 0.3 deg, and every variant leaves them at 0.65-0.75.
The known-geometry bench, re-run with the 20 generations at 2x of session 12 (`registration_known_geometry.md`):
0.36 / 0.43 deg (median 0.20 / 0.21), 99%, >= 50 mL 0.18 deg, < 50 mL 0.84 deg (successes 0.71), 5.39 s,
against 0.31 / 0.38 with 30 generations (0.58 deg for the small successes): with the geometry known, the
small fragments' searches are short of converging (case_002 fragment 12: 0.36 -> 2.06 deg), while with it
solved the geometry's error hides that (0.55 / 0.51 -> 0.54 / 0.50).

## Session 12: gradient correlation for the bodies, and less work per view

**Why GO failed on three small fragments.** In session 11 three fragments of 15-23 mL landed on look-alike
poses (case_020 fragment 22, case_035 fragment 23, case_037 fragment 23). At the last level (solved
geometry, the other bodies where the registration put them, mask around the found pose), GO and gradient
correlation (GC: the normalised cross-correlation of the two images' gradient components over the same
mask, Penney et al. 1998) at the true pose and at the pose GO found:

| fragment | GO truth / found | GC truth / found |
|---|---|---|
| case_020, 22 (23 mL; found 22 mm / 11 deg off) | 0.246 / 0.279 | 0.628 / 0.301 |
| case_035, 23 (20 mL; 3.4 mm / 6.3 deg off) | 0.185 / 0.226 | 0.598 / 0.527 |
| case_037, 23 (15 mL; 6.9 mm / 15 deg off) | 0.199 / 0.217 | 0.767 / 0.530 |

GO counts a pixel by its edge direction alone, so a small fragment whose edges lie along some other edge
scores as well as at its place. GC also asks that a strong edge of the image be met by a strong edge of
the fragment. The intensity NCC (the high-passed image, still bodies removed, against the fragment's DRR)
also preferred the truth in all three, less clearly (0.09 / 0.04, 0.05 / 0.02, 0.13 / 0.07).

**GC's capture range.** GC alone failed a case GO had solved, with the true geometry: case_005, fragments
12 and 13 (47 and 44 mL, 12 mm from their start). At the 8x level GC at the truth is 0.60 against 0.20 at
the pose found, so the objective was right and the search was lost: of four GC searches (seeds apart)
three ended 19-31 mm away and one at 0.8 mm, while both GO searches found it (0.4 and 1.1 mm). Hence the
default: each body is searched at the 8x level with GC and with GO, and the result with the higher GC
objective (penalties included) is kept; the 4x and 2x levels search with GC
(`body_searches = (("gc", "go"), ("gc",))`). Same 40 cases, 100 dislocated fragments, mean mm / deg (size
columns: successes only):

| bodies searched with | geometry | mean | median | success | successes only | >= 50 mL deg | < 50 mL deg | s per registration |
|---|---|---|---|---|---|---|---|---|
| GO (session 11) | solved | 0.79 / 0.83 | 0.37 / 0.37 | 97% | 0.47 / 0.53 | 0.35 | 0.84 | 10.38 (session 11) |
| GC | solved | 0.55 / 0.49 | 0.40 / 0.31 | 99% | 0.54 / 0.44 | 0.30 | 0.68 | 11.26 |
| mean of GO and GC | solved | 1.00 / 0.96 | 0.37 / 0.32 | 95% | 0.49 / 0.49 | 0.34 | 0.77 | 11.65 |
| GO at 8x, GC at 4x and 2x | solved | 0.74 / 0.59 | 0.39 / 0.32 | 97% | 0.49 / 0.44 | 0.31 | 0.68 | 10.64 |
| GC and GO at 8x (GC picks), GC after | solved | 0.55 / 0.51 | 0.39 / 0.32 | 99% | 0.54 / 0.46 | 0.31 | 0.71 | 11.82 |
| **the same, 20 generations at 2x (default; table above)** | solved | **0.54 / 0.50** | **0.40 / 0.33** | **100%** | 0.54 / 0.50 | 0.35 | 0.73 | **10.21** |
| GO (session 11) | known | 0.48 / 0.82 | 0.18 / 0.27 | 97% | 0.31 / 0.49 | 0.29 | 0.84 | 7.60 (session 11) |
| GC | known | 0.67 / 0.64 | 0.16 / 0.17 | 97% | 0.26 / 0.32 | 0.17 | 0.57 | 6.65 |
| GC and GO at 8x, GC after, 30 generations at 2x | known | 0.31 / 0.38 | 0.16 / 0.17 | 99% | 0.28 / 0.32 | 0.17 | 0.58 | 6.87 |

With 30 generations at 2x the failure left was case_037's fragment 23 (15 mL; 2.4 mm / 5.3 deg solved,
flagged unreliable); with 20 it lands inside 5 deg, which is chance at that margin. The known-geometry
bench (`registration_known_geometry.md`) ran with 30 generations at 2x, before that change.
With the geometry known, fragments of 50 mL and more now turn to 0.17 deg; with it solved, 0.31 deg, the
geometry's own error (0.3 mm reprojection) being the rest. Translation moved little: GC's median is 0.39
mm against GO's 0.37, its successes' mean 0.54 against 0.47. The mean of the two scores did worse than
either (case_005 failed again, and case_020). The reliability check still uses GO (final >= 0.2 and >=
start): it flags one success (case_035's fragment 23, GO 0.191) and the one failure.

**Time.** Each view is now binned once per level (`image_pyramid`), and the fixed image's high-pass and
gradients, the footprint's closing and distance transform, and the overlays' blur and Canny edges are
computed on a window around the bodies (`_in_window`) instead of the whole detector; the overlay PNGs are
written at zlib level 2 (0.04 s instead of 0.13 s each, 17% larger). Poses, scores and overlay pixels are
identical (checked on cases 1, 4, 8 and 20; `test_window_operations_equal_the_whole_images`). Interleaved
A/B on 6 cases: 10.90 -> 10.18 s wall, 19.4 -> 18.5 CPU s. GC is summed in the same compiled pass as GO,
which costs the kernel 7% (best of 30: 3.23 -> 3.45 ms for 25 DRRs of 220 x 260 px); every search runs
its full generations either way. Interleaved A/B of session 11's code against GC alone: 10.54 -> 10.86 s;
the second search at 8x adds 0.56 s (11.26 -> 11.82 s in the bench runs). The machine ran slower this
session than in session 11: the same cases took 10% more CPU in the first GC run than in session 11's GO
run, of which the kernel explains 2-3%. Where the time goes (case 1, 3 bodies, GC alone): of 10.6 s in
`register`, 4.5 s splatting and 3.4 s in the GO / GC kernel; 4.9 s of it is the geometry step.

**20 generations at the 2x level** (was 30; every search ran its full count, the fitness tolerance never
stopped one). Interleaved A/B on 6 cases: 9.74 -> 8.65 s wall, 17.8 -> 15.6 CPU s. The 40-case run: the
fragments as before within noise (0.54 / 0.50, 100% against 0.55 / 0.51, 99%); the geometry's reprojection
0.34 mm against 0.30. The run's first case compiled the kernels (13.6 s).

## Session 11: how the simulator moved a fragment, and the rim on every body

**Diagnosis.** Session 10 concluded that the small fragments' rotation error was an observability limit of
AP + inlet. An inverse-crime test says otherwise. Cases 0-5 (15 dislocated fragments) were registered with
the true geometry (as `known_geometry`) to images made from the registration's own model of the scene: each
label's CT contrast above soft tissue, moved by its true intraoperative pose, nothing else, projected with
the simulator's ray caster. Mean mm / deg:

| fluoroscopy images | mean mm / deg | case 0, fragment 22 (27 mL) | case 3, fragment 13 (43 mL) |
|---|---|---|---|
| the bench's cases (cache v2) | 0.22 / 0.39 | 0.71 deg | 1.01 deg |
| the registration's own model, noise-free | 0.14 / 0.17 | 0.16 deg | 0.17 deg |
| the same with photon noise (1e5 per pixel) | 0.15 / 0.16 | 0.13 deg | 0.16 deg |
| the same, with the moved fragments pasted as the simulator did | 0.25 / 0.36 | 0.74 deg | 0.67 deg |

With a model that matches the image, the same two views fix a 27 mL fragment's rotation to 0.16 deg, so the
views are not the limit. The v2 simulator pasted a moved fragment with its mask dilated by one voxel and
blurred (weight 0.8 in the rim, 0.2 a voxel further). That paste carried whatever the CT held around the
fragment. At a fracture surface, this is a layer of the neighbouring fragment's bone: the dissection leaves
the two face to face in the healthy CT. So the moved fragment wore a slab of its neighbour.

**Simulator fix** (`fracture.carried`; caches registration-bench-v3, segmentation-bench-v4). A moved
fragment carries its own voxels and its partial-volume rim: the unlabelled voxels that share a face with it
and touch no other bone. It carries nothing of its neighbours, and resampling gives it its new partial
volumes. Test: after a whole-voxel shift the fragment is 800 HU, its rim 420 HU, the cleft voxel next to the
still bone is left behind as tissue, and the place it left is tissue.

**Registration: the rim on every body.** The rim model the reference bones got in session 10 now applies to
the moved fragments too (`Sampler`'s default). On the v3 cases, 40 cases, 100 dislocated fragments:

| | mean mm / deg | median mm / deg | success | successes only: mean mm / deg | >= 50 mL deg | < 50 mL deg |
|---|---|---|---|---|---|---|
| known geometry, moved fragments without rim | 0.48 / 0.87 | 0.20 / 0.34 | 97% | 0.28 / 0.47 | 0.31 | 0.77 |
| known geometry, rim on every body | 0.48 / 0.85 | 0.17 / 0.25 | 96% | 0.26 / 0.47 | 0.27 | 0.82 |
| solved geometry, moved fragments without rim | 0.61 / 0.87 | 0.36 / 0.40 | 96% | 0.45 / 0.59 | 0.43 | 0.87 |
| solved geometry, rim on every body (new default; table above) | 0.79 / 0.83 | 0.37 / 0.37 | 97% | 0.47 / 0.53 | 0.35 | 0.84 |
| session 10's default on the v2 cases (for reference) | 0.68 / 0.65 | 0.36 / 0.35 | 99% | 0.55 / 0.55 | 0.35 | 0.88 |

The size columns count successes only. The two known-geometry rows ran side by side, so their times are not
comparable. The solved rows' times were 10.40 and 10.39 s.

Among the successes the v3 cases register better than the v2 ones (0.47 / 0.53 against 0.55 / 0.55). The
mean is carried by three small fragments (15-23 mL) that land on a look-alike pose, against one on
the v2 cases: case_020 fragment 22, case_035 fragment 23 and case_037 fragment 23. For case_020's fragment,
GO at the final level is 0.262 at the found pose against 0.246 at the truth. The found pose lies at the 15
deg motion bound and is flagged unreliable, so more search would not fix it; the objective prefers the
wrong pose. With 38 small fragments, one failure against three is within chance.

**Time.** The rim on every body made each registration about 0.7 s slower on this machine (10.39 s against
session 10's 9.70 s). The machine's speed drifts by several percent between runs, so the A/B was interleaved:
6 cases, 11.36 s against 10.46 s. `body_voxels` now computes densities only at the body and its rim, not
over the body's whole box (the box around a pelvis holds millions of voxels). It grows masks by slicing
instead of `binary_dilation`. The voxels and densities are identical (checked against the previous code on
four bodies, with and without rim and CT); the reference bones' voxels take 0.15 s instead of 0.42 s. The
bench re-run gave identical errors in 10.38 s; the saving is within the machine's drift. Where a
registration's time goes (cases 1, 4 and 10, `register_files`): 10-12 s in `register`, 0.5-0.6 s drawing
the overlays, 0.3 s writing their PNGs, 0.6-0.8 s reading and the rest.

## Session 10: the reference bones' partial-volume rim

The bias that session 9 found in the geometry step (GO preferring a wrong geometry) came from the DRR's
model of the reference bones. A label map of voxels at least half bone leaves out the partial-volume rim
that the X-ray sees, so the DRR's edges sat inside the image's. The reference bones (which have not moved
since the CT) are now sampled with that rim: `sample_body(..., rim=True)` takes the unlabelled voxels that
share a face with the body and touch no other label, weighted by their own attenuation above soft tissue
(none below). The moved fragments are sampled as before. Idle machine, 2 cores.

Geometry step alone, cases 0-19, two CMA-ES seeds each (80 view solves), reprojection of the fragment
centroids at the detector:

| reference bones | mean mm | median mm | 90th percentile mm |
|---|---|---|---|
| labels only (before) | 0.561 | 0.395 | 1.105 |
| with their rim | 0.328 | 0.236 | 0.556 |

The remaining large errors are search failures: the same view solved with the other seed errs 0.19-0.55
mm (case 2 AP 1.47, case 8 AP 2.08, case 15 inlet 1.59 mm), and GO at the end ranks the two seeds
correctly in all three. Two of them went astray at the 4x level, so step 1 now runs two searches per view
there and keeps the one of higher GO (`geometry_starts=(1, 2, 1)`): 0.281 mm mean, median 0.224, 90th
percentile 0.450 on the same 80 solves (case 2 AP 0.32, case 15 inlet 0.63, case 8 AP still 1.84 mm), for
about 0.6 s per registration.

Where the rim goes (cases 0-15, 40 dislocated fragments, mean mm / deg):

| rim on | known geometry | solved geometry (its reprojection mm) |
|---|---|---|
| no body (before) | 0.27 / 0.38 | 0.76 / 0.65 (0.54) |
| every body | 0.59 / 0.74 (case 5 fails) | 0.74 / 0.61 (0.36) |
| every body, cleft voxels next to another label left out | 0.42 / 0.44 | |
| the reference bones only (adopted) | as before | 0.65 / 0.57 (0.41) |

A moved fragment's rim in these simulated images is not its CT rim: the simulator pastes a fragment with a
soft-edged mask, and its fracture surfaces carry the neighbour's bone. Whether a real moved fragment
wants its rim is open; it is not sampled with one.

The 40 cases (table above, against the same cases before; the before row was re-timed this session on the
same machine, with identical errors):

| | mean mm / deg | median mm / deg | >= 50 mL deg | < 50 mL deg | success | geometry mm | wall s |
|---|---|---|---|---|---|---|---|
| labels only (session 8) | 0.89 / 0.72 | 0.65 / 0.48 | 0.41 | 1.24 | 98% | 0.53 | 9.33 |
| reference rim as samples of their own | 0.72 / 0.71 | 0.45 / 0.35 | 0.33 | 1.32 | 98% | 0.36 | 9.08 |
| the same, before the voxels were found once per body | 0.70 / 0.67 | 0.44 / 0.41 | 0.36 | 1.17 | 99% | 0.36 | 10.71 |
| reference rim merged into the neighbouring body voxel's sample (no new samples) | 0.75 / 0.73 | 0.53 / 0.49 | 0.41 | 1.26 | 99% | 0.47 | 10.43 |
| reference rim, and two geometry searches at the 4x level (new default; table above) | 0.68 / 0.65 | 0.36 / 0.35 | 0.35 | 1.13 | 99% | 0.30 | 9.70 |

The rim adds 14% samples to the reference bones at 1 mm (an interleaved A/B on 6 cases: +0.8 s wall, +1.2
CPU s). The `Sampler` now finds a body's voxels once and blocks them per spacing, which pays for it. The
second and third rows differ only in how the rim's voxels fall into the 2 and 3 mm blocks: that spread
(0.67-0.71 deg mean) is the run-to-run noise of the small fragments.

Measured and not adopted, on the small-fragment rotation (known geometry, case 0, fragment 22 of 27 mL,
0.70 deg): a fifth level at full resolution 0.71 deg; the case re-simulated without photon noise 0.66 deg;
GO smoothing of 1.0 (not 0.5) projected sample spacings 0.53 deg, but on cases 0-5 with the geometry
solved 0.65 / 0.58 -> 1.76 / 1.59 (geometry 0.40 -> 0.74 mm); 0.3 spacings 2.6 deg. At the truth GO is
lower than at the solution, so more search would not help: the small fragments' rotation about the
left-right axis (in both detector planes) is what the two views see least.

## Session 9: where the error comes from, and a calibrated C-arm

The geometry step is half of the error. The first 20 cases (50 dislocated fragments) registered twice,
once as above and once with each view's true geometry put in place of step 1 (a dev monkeypatch; idle
machine): 0.72 -> 0.26 mm and 0.65 -> 0.42 deg mean (median 0.54 -> 0.21 mm, 0.50 -> 0.30 deg);
fragments >= 50 mL 0.40 -> 0.21 deg, smaller ones 1.06 -> 0.77 deg. The rotation error's RMS about the
LPS axes (left-right, anterior-posterior, superior-inferior), solved geometry: 0.48 / 0.52 / 0.63 deg;
true geometry: 0.44 / 0.18 / 0.32 deg. What is left with the true geometry is mostly a turn about the
left-right axis, which lies in both detector planes (AP and inlet differ by a tilt about it), so both
views see it out of plane.

The geometry step's own error (first 30 cases, 60 views): 0.50 mm mean reprojection, 0.17 deg in plane,
0.20 deg out of plane, source 3.1 mm from the truth. It is the objective, not the search: at the 2x level
GO at the solved geometry beats GO at the true one in 19 of the 20 views of cases 0-9 (e.g. case 1 AP
0.4269 against 0.4190). Variants of the geometry step on cases 0-11 (24 views; mean reprojection mm):
default 0.60; fixed image not high-passed 0.43 (on cases 0-29 0.43 against the default's 0.50, but with
another CMA-ES seed 0.98 against 0.51: a few views fail); high-pass 20 / 40 mm 0.57 / 0.41; mask percentile
0 / 25 / 75: 0.60 / 0.54 / 0.62; the moved fragments' true footprints also left out of the mask 0.57.
None is a clear gain, so step 1 is unchanged. Nor did a polish of each view's geometry by gradient
correlation (GC, which weighs edge strength, so edge positions, where GO weighs only orientation; CMA-ES
from the GO solution, population 12, 30 generations, 0.5 mm / 0.5 deg) on cases 0-2: 0.36 -> 0.35 mm mean
reprojection over the 6 views, three better and three worse. GC at the true geometry beats GC at the GO
solution in 7 of 12 views (cases 0-5), NCC of the high-passed image in 3 of 12. The search does add
some noise: two CMA-ES seeds give geometries whose errors correlate 0.7-0.8 across the 60 views of cases
0-29 in the detector plane but only 0.2-0.4 in depth; a 4x larger final geometry search (population 24,
60 generations) takes the mean reprojection from 0.50 to 0.45 mm (source 3.1 -> 2.9 mm), for about 4x
the final level's geometry time, which the 10 s budget does not have.

A calibrated or tracked C-arm (new: `RegistrationSettings.known_geometry`, `register --known-geometry`)
skips step 1 and only scores the reference bones at the given geometry for the reliability flag. The 40
cases with their true geometry: `results/registration_known_geometry.md` (load 1.4-3.2, other jobs
beside it, so its times are upper bounds):

| geometry | mean mm / deg | median mm / deg | >= 50 mL mm / deg | < 50 mL mm / deg | success |
|---|---|---|---|---|---|
| solved from the nominal one (table above) | 0.89 / 0.72 | 0.65 / 0.48 | 0.63 / 0.41 | 1.32 / 1.24 | 98% |
| known (calibrated C-arm) | 0.39 / 0.56 | 0.22 / 0.29 | 0.22 / 0.22 | 0.66 / 1.12 | 99% |

With the geometry known, fragments of 50 mL and more meet the 0.3 deg goal; the small ones (one failure
among them: case_037's 15 mL fragment 23, flagged unreliable) do not.
## Session 8: the cases re-simulated (cache v2), no registration change

The simulator now inpaints a vacated place from soft tissue only, and no longer erases the edge of a still
bone beside it in the intraoperative scene (up to 2 voxels had been filled with tissue there). The CTs and
fluoroscopy images changed, and with them the inlet view's placement error: the Poisson noise of the AP
image draws from the same random stream, so the two runs are different samples, not the same cases again.
Table above, 40 cases, idle machine: 0.89 / 0.72 (median 0.65 / 0.48), 98% success, geometry 0.53 mm,
8.51 s. Session 7 on v1: 0.69 / 0.77 (median 0.49 / 0.41), 99%, geometry 0.39 mm, 8.15 s. An intermediate
run on v2 cases without the still-bone fix gave 1.00 / 0.84 (median 0.65 / 0.48), 97% success,
geometry 0.55 mm.

## Session 7: two cheap knobs for rotation, measured and not adopted

First 20 cases (50 dislocated fragments), idle machine, 2 cores:

| final level (2x) | mean mm / deg | median mm / deg | >= 50 mL deg | < 50 mL deg | wall s |
|---|---|---|---|---|---|
| population 12, 30 generations (default) | 0.61 / 0.63 | 0.49 / 0.44 | 0.36 | 1.07 | 8.3 |
| population 24, 40 generations | 0.60 / 0.60 | 0.50 / 0.39 | 0.37 | 0.98 | 13.6 |
| + a 1x level (0.75 mm samples, sigma 0.25), cases 002 and 010 only | | | | | 19 |

Samples of 0.75 mm instead of 1 mm at 2x change nothing on these 1 mm CTs (a block cannot be smaller than a
voxel). The geometry step's own error, measured as the rotation between the solved and the true C-arm
frame (cases 000, 002, 008, 010): 0.08-0.51 deg per view, almost all of it out of plane (in plane
<= 0.19 deg), so each fragment inherits up to ~0.5 deg about an axis in the detector plane; a 1x level did
not reduce it (case 002 AP 0.08 -> 0.23 deg, case 010 AP 0.51 -> 0.57 deg). The out-of-plane rotation of a
single view's geometry is a large part of the fragments' rotation error (large fragments: 0.36 deg); a view pair solved for one C-arm motion
(if the C-arm's motion between the shots is known from its encoders) or a third view would constrain it.

## Session 6: a faster splatting kernel

Profile of two warm registrations (cases 001 and 002, cProfile, idle machine): splatting 8.4 s and the GO
kernel 4.2 s of 22.3 s. The splatting loop looked up each sample's body matrix and projected and spread
one sample at a time (70 M samples/s on one core). It now reads x, y, z as separate arrays, takes each
body's matrix once, and projects a block of 1024 samples (a loop that vectorises) before spreading them:
129 M samples/s on one core, 259 M on two, on a 300 k-sample test cloud. The samples are packed once per
CMA-ES search, and each view's GO mask pixels once per view.

| version (register_files, warm process, idle) | case 001 wall s | case 002 wall s | 40 cases wall s |
|---|---|---|---|
| session 5 | 11.6 | 10.7 | 11.46 +- 1.36 |
| splatting kernel by blocks, samples packed once | 9.9 | 8.3 | |
| + GO mask pixels taken once per view | 9.3 | 7.8 | 8.32 +- 0.81 (the table above) |

Accuracy is that of session 5 within the CMA-ES noise that a different float summation order brings:
0.83 / 0.82 (median 0.47 / 0.44) against 0.85 / 0.78 (0.50 / 0.43), geometry 0.39 against 0.41 mm,
success 97 against 98%. Three fragments failed here and two before; of the seven fragments that failed
or erred over 2 deg in either run, three got better and four worse. The new failure (case_034 fragment 22,
51 ml: 7.56 mm / 13.7 deg, flagged reliable) is a false optimum of GO, not of the search: its GO at
the found pose beats the true pose at every level with the solved geometry (2x: 0.2508 vs 0.2085) and
at 4x and 2x with the true geometry too (0.247 vs 0.243); seed 1 ends near it (10.4 mm / 15.0 deg).

At that pose 5% of fragment 22's samples lie inside fragment 21 (0.7% at the truth), and 3% more than
a 2 mm voxel deep (0.3% at the truth). Fragments do not pass through each other, so a body solved on
its own now pays 5 x the share of its samples deep inside the others beyond 0.5% (`Obstacles`: the
others' 2 mm samples on a 2 mm grid, closed, then eroded by a voxel so that contact surfaces and label
borders do not count; 2000 of the body's samples per candidate, a compiled loop). A first version
without the erosion and with a 2% tolerance broke true poses instead: at the truth, case_005's
fragment 12 has 4-6% of its samples within a voxel of its neighbours, and it ended 5 mm / 6.7 deg
off. The table above is the final version:

| version (40 cases, idle) | mean mm / deg | median mm / deg | >= 50 ml mm / deg | success | wall s |
|---|---|---|---|---|---|
| faster kernel, no overlap term | 0.83 / 0.82 | 0.47 / 0.44 | 0.67 / 0.64 | 97% | 8.32 +- 0.81 |
| + overlap term (numpy lookups, every level's samples as obstacles) | 0.70 / 0.75 | 0.48 / 0.40 | 0.55 / 0.41 | 99% | 10.23 +- 1.55 |
| + the lookups compiled, obstacles from 2 mm samples | 0.69 / 0.77 | 0.49 / 0.41 | 0.56 / 0.43 | 99% | 8.15 +- 0.67 |

case_034 fragment 22 goes from 7.56 mm / 13.7 deg to 1.26 / 1.28. The one failure left is case_037's
15 ml fragment 23 (10.1 mm / 11.6 deg), flagged unreliable. Rotation is still 0.77 deg against the
goal of 0.3: fragments of 50 ml and more reach 0.43 deg, smaller ones 1.33 deg, and in both views the
rotation error lies mostly out of the image plane (0.69 deg against 0.23-0.29 in plane): AP and inlet
differ by a tilt about the left-right axis, so a turn about that axis is out of plane in both.
## Session 5: both cores, and what did not pay

The cases are rebuilt from the leave-one-out study's case folders (same simulator, subject, category
and seed), so they differ from session 3's: seed placement changed in between, and with it the random
stream that draws the views. Same case, idle machine, register_files wall / CPU s:

| version (case_001_unilateral-3 unless noted) | wall s | CPU s |
|---|---|---|
| session 4 code (one thread; case 001_unilateral-2 of the study, under load 3) | 26.1 | 17.4 |
| the same, alone (NUMBA_NUM_THREADS=1, case 001_unilateral-2) | 17.2 | 18.8 |
| splatting and GO kernels parallel over the candidates (numba prange; case 001_unilateral-2) | 12.4 | 21.5 |
| + each label's box found once (ndimage.find_objects), overlays reuse the registration's samples | 10.5 | 18.6 |

40-case runs, idle machine:

| version | mean mm / deg | median mm / deg | geometry mm | wall s |
|---|---|---|---|---|
| parallel kernels | 0.86 / 0.96 | 0.68 / 0.51 | 0.51 | 10.02 +- 0.87 |
| + reference bones sampled at 1.5 mm in the geometry step (rejected) | 0.95 / 0.98 | 0.67 / 0.58 | 0.61 | 10.25 +- 1.17 |
| parallel kernels, generations 20 / 20 / 30 at 8x / 4x / 2x (were 30 / 30 / 15): the defaults | 0.85 / 0.78 | 0.50 / 0.43 | 0.41 | 11.46 +- 1.36 |

Why more generations at 2x: with the true geometry, GO at the true pose beats the found pose for most of
the worst fragments (case_034 fragment 22: 0.2688 vs 0.2640, case_008 fragment 22: 0.2662 vs 0.2540);
with the solved geometry it is the other way round (0.2212 vs 0.2711, 0.2465 vs 0.2608). The fragments
absorb the geometry's error. On the first 10 cases, 30 generations at 2x (instead of 15) took the geometry
from 0.50 to 0.44 mm and the median fragment error from 0.68 / 0.50 to 0.45 / 0.38. Cutting the coarse
levels to 20 generations then gave 0.39 mm and 0.42 / 0.41 in the same time (10.6 s). Smaller coarse
populations as well (8x: 30, 4x: 16) made it worse (0.49 mm, 0.54 / 0.42) and no faster (10.9 s).

A full-resolution (1x) polish of every fragment after the 2x level (1 mm samples, population 12,
15 generations, 0.25 mm / 0.25 deg) was tried on the first 10 cases: fragments of under 50 ml went from
1.08 to 1.07 deg (median 0.72 -> 0.65), all from 0.56 to 0.57 deg, for 6 s more per registration. Not kept.

The 1.5 mm reference samples made the 2x geometry step 1.8 s faster on one case (2.7 -> 0.9 s), but did not change
the 40-case mean time, and the geometry got worse. Rejected; the setting was removed.

## Session 3: what changed and why (the table above is this code)

| version (16 cases of the first run, 39 dislocated fragments) | mean mm / deg | median mm / deg | success | CPU s |
|---|---|---|---|---|
| session 2 (numpy splatting, 2 levels) | 3.21 / 2.86 | 0.63 / 0.50 | 89.7% | 31.7 |
| + numba splatting kernel (measured on case_024 only: 24.5 -> 13.3 CPU s, same search) | | | | |
| + fixed image high-passed (6 mm), still bodies' DRR gradient subtracted | 1.23 / 0.93 | 0.60 / 0.50 | 94.9% | 13.7 |

On the 7 hardest of those cases (small fragments that failed before; 17 fragments):

| version | mean mm / deg | median mm / deg | success | CPU s (load ~4) |
|---|---|---|---|---|
| 2 levels, high-pass 10 mm | 1.22 / 1.25 | 0.91 / 0.64 | 94.1% | 13.6 |
| 3 levels, geometry on the first two only | 1.25 / 0.99 | 1.02 / 0.75 | 100% | 26 |
| 3 levels (third: 2x, 1.5 mm requested = 2 mm voxel blocks, smoothed as 1.5 mm) | 3.11 / 2.90 | 2.29 / 1.87 | 82.4% | 23 |
| 3 levels (third: 2x, 1 mm samples, population 12, 15 generations): the defaults | 0.86 / 1.05 | 0.64 / 0.49 | 100% | 28 |

Diagnosis of the small-fragment failures (case_008, fragment 22, 15 ml, which moved only 1.8 mm /
1.9 deg but ended 20 mm / 14 deg off): GO at the found pose was 0.27 against 0.15 at the true pose, at
both coarse levels. The search was right; the objective was wrong. Plotting the DRR edges over the image
showed the found pose laying the thin fragment's long outline along the smooth ramp of the body outline
(soft tissue, which the bone DRR does not model), and the mask holding that ramp (strong |g_F|). Two
changes: the fixed image loses its Gaussian blur at ``highpass_mm`` before gradients, and where bodies are
held still their DRR gradient, scaled to the image by least squares (fitted scale 1.04-1.12 here), is
subtracted from the fixed gradient, so a fragment is scored against the edges nothing else explains (a
first attempt that only counted the fragment's own edge pixels, but compared the composite gradient,
still let a fragment gain by lying over the neighbours' edges). After both, GO at the true pose beats
the found one at every level (0.386 vs 0.249 at 8x). A third pyramid level (2x binning, 1 mm samples)
then brought the medians down; requesting 1.5 mm samples on the 1 mm CT made 2 mm voxel blocks whose
ripple the 1.5 mm smoothing did not remove (the row with 3.11 mm), so smoothing now follows the samples'
true block spacing (``Body.spacing_mm``).

## Session 2 diagnosis and profile (case_000, unilateral-2, AP + inlet; measured while developing)

| version | AP / inlet geometry reprojection mm | fragment 21 (264 ml) | fragment 22 (27 ml) | seconds |
|---|---|---|---|---|
| before (cos^2 GO, 1 px gradients, whole-detector mask, levels 8x/4x, 9-DoF) | 1.57 / 11.79 | 3.35 mm / 11.00 deg | 3.96 mm / 0.69 deg | 389 wall, 192 CPU |
| + gradients smoothed by half the projected sample spacing, cos(2 angle) GO, footprint mask | 0.17 / 0.33 | 0.10 mm / 0.20 deg | 0.68 mm / 2.06 deg | 184 wall, 59 CPU |
| + per-body searches with motion bounds, no 9-DoF, smaller populations (bench settings) | 0.50 / 0.27 | 0.23 mm / 0.20 deg | 1.71 mm / 0.49 deg | 169 wall, 42 CPU |
| + one-bincount splatting, cached samples (final code) | 0.20 / 0.33 | 0.26 mm / 0.24 deg | 0.69 mm / 0.44 deg | 122 wall, 27 CPU |

Why accuracy was poor: a splatted DRR is only as fine as its samples; its gradients at sigma = 1 px
showed the sample grid (2-3 px apart), so GO did not peak at the truth (AP view, reference bones at the true
geometry: GO rose monotonically from 0.41 to 0.49 over a 4 deg turn about the vertical axis). Smoothing both
images by half the projected sample spacing made GO peak at the true pose along every probed direction
(depth, in-plane, tilt; e.g. AP 0.543 at the truth, 0.527 at 3 mm depth, 0.31 at 3 mm in-plane). cos^2 GO
scores unrelated edges 0.5 on average, so poses with more DRR edges scored higher; cos(2 angle) scores them 0.
The geometry mask now leaves out the pixels around the fragments that moved, and every mask is restricted to
the optimised bodies' footprint (no skin line, no table). In the 3-body case_001 the joint 18-DoF coarse search
let a 108 ml fragment flip (10.5 mm / 29.5 deg); per-body searches with a motion bound gave 0.20 mm / 0.50 deg.

Profile (pyinstrument): splatting took 80% of the time before (4 masked bincounts per sample, float64); the
padded one-bincount splat is 3x faster (14.4 -> 4.7 ms CPU per candidate, 60k samples, 256 x 256 px);
sampling the bodies (np.unique over 3D block keys) took ~10% and is now keyed in 1D and cached. In the final
code the geometry step is ~55% of the time (the reference bones are ~68k samples at 2 mm), the Gaussian
gradients ~15%.

2026-12-15, after the three-level pyramid and the numba splat: on the demo case (AP + inlet) the four
scipy Gaussian passes per DRR and GO's numpy temporaries took 12 of 24 CPU s. They are now one numba kernel
(reflect-padded separable smoothing, derivative taps at the mask pixels only, GO summed in the same pass;
the same scores to 4e-8): 24.1 -> 18.0 CPU s per registration, splatting now ~2/3 of the remainder.
The 40-case table above predates it.

## Changes after this run (not yet in the table above)

The run above used a motion bound per pyramid level (30 mm / 20 deg from where each level starts), so a
fragment could drift up to twice that; case_021's 38 ml fragment 13 ended 18.2 mm / 28.4 deg off and was
not flagged. The code now bounds each fragment's total motion from its preoperative pose (25 mm / 15 deg)
and flags a fragment whose motion ends within 90% of the bound as unreliable. Re-run of the cases with a
failed fragment, final code (label, volume: error, flag):

| case | fragment | run above | final code | final code flag |
|---|---|---|---|---|
| case_021 | 13, 38 ml | 18.22 mm / 28.42 deg | 3.78 mm / 15.39 deg | unreliable (at bound) |
| case_024 | 12, 73 ml | 38.99 mm / 22.79 deg | 27.00 mm / 11.30 deg | unreliable (at bound) |
| case_008 | 22, 15 ml | 32.09 mm / 32.15 deg | 20.01 mm / 13.10 deg | unreliable (at bound) |
| case_007 | 13, 44 ml | 7.67 mm / 7.21 deg | 9.90 mm / 10.59 deg | reliable (missed) |
| case_006 | 12, 15 ml | 3.97 mm / 0.61 deg | 10.47 mm / 6.33 deg | reliable (missed) |

The bound limits and mostly reports these failures but does not fix them: small (15-75 ml) fragments that
moved 10-13 mm fall into wrong optima of the coarse search, and the outcome varies between runs. The splatting speed-up also came after the
run: the table's CPU seconds are the slower code's (with it, case_000: 26.7 s CPU, 122 s wall at load 9).
Single view (AP only, case_001, with the faster splatting, before the total bound): in-plane 0.43 / 0.51 / 0.81 mm, out-of-plane 0.05 / 1.77 /
5.66 mm for the 108 / 83 / 79 ml fragments, 13 s CPU: one view does not see depth.
"""


def _mean_sd(values) -> str:
    values = np.asarray(values, dtype=float)
    return f"{values.mean():.2f} +- {values.std():.2f}" if len(values) else "-"


def table(results: list[dict], names, settings: RegistrationSettings, started: str, notes: bool = True) -> str:
    """The markdown report of ``results``."""
    lines = ["# 3D-2D registration benchmark", "",
             f"Run {started} on {describe()}; load average (the run's own threads "
             f"included) during the run {min(r['load'] for r in results):.1f}-{max(r['load'] for r in results):.1f}. "
             f"{len(results)} simulated cases ({', '.join(sorted({r['category'] for r in results}))}), views "
             f"{' + '.join(names)}, started from the preoperative poses and "
             + ("the true geometry, kept (`known_geometry`: a calibrated C-arm)" if settings.known_geometry else
                "the nominal geometry (C-arm placed with 10 mm / 2 deg SD error)")
             + ", ground-truth labels, CT-weighted DRRs.", "",
             f"Settings: levels {[tuple(vars(l).values()) for l in settings.levels]} (downsample, sample mm, "
             f"population, sigma mm, sigma deg, max generations), geometry sigma {settings.geometry_sigma_mm} mm / "
             f"{settings.geometry_sigma_deg} deg, geometry searches per level {[tuple(vars(g).values()) for g in settings.geometry_searches]} "
             f"(similarity, generations, starts), the bodies' "
             f"similarities per level {settings.body_searches} (the first picks), 9-DoF refinement "
             f"{tuple(vars(settings.refine_geometry).values()) if settings.refine_geometry else 'off'}, voxel blocks "
             f"at least {settings.depth_block} voxels long along the views' common depth axis, fragments under "
             f"{settings.small_fragment_ml:g} mL searched for up to {settings.small_fragment_generations} generations "
             f"at the last level and once more with a step of {settings.small_fragment_sigma[0]:g} mm / "
             f"{settings.small_fragment_sigma[1]:g} deg, the DRRs' gradients smoothed by the image's own blur of "
             f"{settings.image_blur_mm:g} mm"
             + (f", the soft tissue's DRR (cast at {settings.tissue_downsample}x) in the background"
                if settings.tissue_background else "") + ".", "",
             "Errors of the dislocated fragments (mean +- SD over fragments):", "",
             "| category | fragments | translation mm | rotation deg | median mm / deg | success (<5 mm, <5 deg) "
             "| flagged reliable |", "|---|---|---|---|---|---|---|"]
    groups = {"all": results}
    for category in sorted({r["category"] for r in results}):
        groups[category] = [r for r in results if r["category"] == category]
    for name, group in groups.items():
        rows = [f for r in group for f in r["fragments"]]
        success = [f["translation_mm"] < 5 and f["rotation_deg"] < 5 for f in rows]
        lines.append(f"| {name} | {len(rows)} | {_mean_sd([f['translation_mm'] for f in rows])} | "
                     f"{_mean_sd([f['rotation_deg'] for f in rows])} | "
                     f"{np.median([f['translation_mm'] for f in rows]):.2f} / {np.median([f['rotation_deg'] for f in rows]):.2f} | "
                     f"{100 * np.mean(success):.1f}% | "
                     f"{sum(f['reliable'] for f in rows)}/{len(rows)} |")
    rows = [f for r in results for f in r["fragments"]]
    lines += ["", "In-plane / out-of-plane split per view (all dislocated fragments, mean +- SD):", "",
              "| view | in-plane mm | out-of-plane mm | in-plane deg | out-of-plane deg |", "|---|---|---|---|---|"]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(_mean_sd([f["views"][n][k] for f in rows]) for k in
                                              ("in_plane_mm", "out_of_plane_mm", "in_plane_deg", "out_of_plane_deg")) + " |")
    large = [f for f in rows if f["volume_ml"] >= 50]
    small = [f for f in rows if f["volume_ml"] < 50]
    lines += ["", "By fragment size:", "", "| fragments | n | translation mm | rotation deg |", "|---|---|---|---|",
              f"| >= 50 ml | {len(large)} | {_mean_sd([f['translation_mm'] for f in large])} | "
              f"{_mean_sd([f['rotation_deg'] for f in large])} |",
              f"| < 50 ml | {len(small)} | {_mean_sd([f['translation_mm'] for f in small])} | "
              f"{_mean_sd([f['rotation_deg'] for f in small])} |"]
    geometry = [g for r in results for g in r["geometry_reprojection_mm"]]
    lines += ["", f"Geometry step: mean reprojection distance of the fragment centroids, solved vs true geometry, at "
              f"the detector: {_mean_sd(geometry)} mm.", "",
              f"Time per registration (register_files, incl. reading and overlays): wall {_mean_sd([r['seconds'] for r in results])} s, "
              f"CPU {_mean_sd([r['cpu_seconds'] for r in results])} s (CPU seconds are the process's own, summed over "
              "its threads: the DRR and GO kernels share the candidates out among the cores).", "",
              "| case | fragments (label: mm / deg) | geometry mm | wall s | CPU s | load |", "|---|---|---|---|---|---|"]
    for r in results:
        frags = ", ".join(f"{f['label']}: {f['translation_mm']:.2f} / {f['rotation_deg']:.2f}" for f in r["fragments"])
        lines.append(f"| {r['case']} | {frags} | {' / '.join(f'{g:.2f}' for g in r['geometry_reprojection_mm'])} | "
                     f"{r['seconds']:.1f} | {r['cpu_seconds']:.1f} | {r['load']:.1f} |")
    return "\n".join(lines) + "\n" + (NOTES if notes else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=40)
    parser.add_argument("--minutes", type=float, default=60.0, help="start no new case after this long")
    parser.add_argument("--cached-only", action="store_true",
                        help="register only cases already simulated (e.g. by another process), waiting for new ones")
    parser.add_argument("--views", nargs="+", default=["ap", "inlet"])
    parser.add_argument("--resume", action="store_true",
                        help="keep the cases already in results/registration.json and run only the others")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="a RegistrationSettings field (Python literal), e.g. geometry_sample_mm=1.5")
    parser.add_argument("--name", default="registration", help="results/NAME.md and NAME.json")
    parser.add_argument("--report-only", metavar="STARTED",
                        help="rewrite registration.md from results/registration.json (STARTED: the run's start time)")
    args = parser.parse_args()
    settings = RegistrationSettings(**{k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in args.option)})
    out = ROOT / "results"
    json_path, md_path = out / f"{args.name}.json", out / f"{args.name}.md"
    if args.report_only:
        results = json.loads(json_path.read_text())
        md_path.write_text(table(results, args.views, settings, args.report_only, args.name == "registration"))
        return
    started, deadline = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), time.time() + 60 * args.minutes
    results, done = [], set()
    if args.resume:
        results = json.loads(json_path.read_text())
        done = {int(r["case"].split("_")[1]) for r in results}
    while len(done) < args.cases and time.time() < deadline:
        # with --cached-only, take cases as another process simulates them, until the time is up
        pending = [k for k in range(args.cases) if k not in done and case_folder(k, False) is not None]
        if not pending and args.cached_only:
            time.sleep(30)
            continue
        k = pending[0] if pending else min(set(range(args.cases)) - done)
        folder = case_folder(k, simulate=True)
        done.add(k)
        results.append(run_case(folder, settings, tuple(args.views)))
        print(json.dumps({k: v for k, v in results[-1].items() if k != "fragments"}),
              [(f["label"], round(f["translation_mm"], 2), round(f["rotation_deg"], 2)) for f in results[-1]["fragments"]],
              flush=True)
        json_path.write_text(json.dumps(results, indent=1) + "\n")
        md_path.write_text(table(results, args.views, settings, started, args.name == "registration"))

if __name__ == "__main__":
    main()
