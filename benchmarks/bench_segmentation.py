"""Fragment segmentation accuracy and time (issue 4): CMF against the region-grow baseline.

    python benchmarks/bench_segmentation.py [--cases 30] [--workers 2] [--methods cmf,region-grow,region-grow-every-click]
                                            [--no-real | --real-only] [--real-draws 4,5,6,7] [--only 3,12]
                                            [--option NAME=VALUE] [--save DIR] [--corrective]
                                            [--out benchmarks/results/segmentation.md]

Simulated cases: subject k of the built-in 1 mm atlas (40 subjects, seed 0), fractured by
``simulate_fracture`` in category ``CATEGORIES[k % 3]`` (so every category gets a third of the cases),
with the simulator's seed clicks (``fracture.place_seeds``: 1 seed in small fragments, 2-3 in large ones,
plus clicks just inside each patch where the fragment touches another without a visible gap, until 90%
of the patch is within 15 mm of a click). Cases are generated once into the cache
(``$FRACTURE_REDUCTION_CACHE/segmentation-bench-v5``; v4 was cut from atlas v1, whose truth left out
the thin bone that its CT shows at half bone; v3 pasted moved fragments soft-edged, without
their partial-volume rim; v2 held one contact click per patch, v1 none).

Real cases: the two PENGWIN fracture CTs of ``../shared/data/pelvic-fracture-ct`` (README there): the
three masked bone CTs are summed and a soft-tissue background is added outside the bones (a smooth field
in 0-60 HU plus noise of SD 10 HU), cropped to the pelvis + 30 mm; fragments get PENGWIN labels
(LI -> 11.., RI -> 21.., SA -> 1..) and each gets its seeds by the simulator's protocol,
``fracture.place_seeds(mask, image, count, rng, others=<the other fragments>)``: 1 seed, or 2-3 for a
fragment of a fractured bone holding 30% of it or more, at least 4 mm deep and spread apart, plus the
contact clicks along where it touches another fragment.

Cases are segmented one at a time (SimpleITK's filters use every core, numpy one); the table reports
Dice, Hausdorff distance and HD95 per fragment (mean +- SD over fragments), the same with the bones
separated perfectly and with every fragment separated perfectly (``metrics.with_reference_labels``: the
shares of the swaps between bones and of the boundary), the success rate (cases with every fragment
Dice > 0.70), and seconds per case (wall clock and this process's CPU time). Methods:
``cmf``; ``region-grow``, the study's baseline, whose graph cut starts from each fragment's first click
as in Fornaro et al.; ``region-grow-every-click``, the same baseline given every click that CMF gets.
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
from fracture_reduction.logic.simulation.anatomy import bone_of_fragment
from fracture_reduction.logic.simulation.atlas import builtin_atlas, cache_dir, load_atlas
from fracture_reduction.logic.simulation.fracture import CATEGORIES, place_seeds
from machine import describe

BENCH_SEED = 4
REPO = Path(__file__).resolve().parents[1]
REAL_CT_DIR = REPO.parent / "shared" / "data" / "pelvic-fracture-ct"


# Hand-written notes of past runs, newest first; the report carries them below its table.
NOTES = """
## 2026-12-25, session 33: a new machine draws 2 of the 30 cases differently; the swaps split by bone; four levers on D2 measured, none adopted

**This machine** (2 cores, AMD EPYC, numba compiles for znver5; session 32's compiled for znver3) built
the atlas and the 30 cases afresh. Run on the same code, the table at the top (this session's run)
gives Hausdorff 4.350 mm against session 32's 4.174. The difference is in the cases, not in the
segmentation:
- 2 of the 30 cases are drawn differently here. case_002's four fragments and case_026's 21 and 22
  have other volumes (the records' `voxels_reference`: case_002's 12 holds 34.8 k voxels against 17.3 k,
  case_026's 22 23.3 k against 34.4 k), so a dissection or dislocation draw went another way. The
  simulator's rejection loops repeat a draw when a test fails (a speck, a collision), so one borderline
  test that the CPU's rounding flips changes every draw after it.
- In the other 28 cases every fragment's segmentation has the same voxel count as session 32's, and the
  same Dice and Hausdorff distance.
- case_002's new draw has a swap within the right innominate (21 / 22 16.7 / 18.9 mm): 21 takes a
  3.0 k voxel piece of 22's thin ramus, which one of 22's clicks touches (1 voxel) and one of 21's
  nearly does (2.2 voxels).
- The real CTs give every fragment the same Dice under the four click draws as in session 32.

So figures from two machines compare only on the cases whose truth matches (compare
`voxels_reference` in the two runs' JSON).

**The swaps split by bone** (new row). Each segmented voxel whose bone (PENGWIN decade) differs from
that of the nearest true fragment takes that fragment's label, and the rest of the separation stays the
segmentation's (`metrics.with_reference_labels(..., groups=bone_of_fragment)`). On the 140 fragments:

| | Hausdorff mean, mm | fragments within 2 mm (of 140) |
|---|---|---|
| as segmented | 4.350 | 26 |
| the bones separated perfectly | 3.807 | 29 |
| every fragment separated perfectly (the boundary alone) | 2.433 | 64 |

So the swaps between bones (sacroiliac joints, symphysis) cost 0.54 mm of the mean, and 14 fragments
lose more than 0.3 mm to them. The swaps between the fragments of one bone cost 1.38 mm, and 47
fragments lose more than 0.3 mm to them. A prior on where each bone lies (the adaptive template, named
in sessions 14 and 32) could remove at most the first share: 3.81 mm would be left.

**Measured and not adopted: D2 made more telling in the fragments stage.** Near a contact clicked on both
sides, D2 has saturated for both fragments and the regulariser places the cut (session 32). Four ways
of making the fragments' D2 differ more there, each a full run on the 30 cases (4.350 mm with the
defaults, this machine):

| lever | Hausdorff mean, mm | what moved |
|---|---|---|
| fine level: the coarse D2 interpolated trilinearly per fine voxel instead of constant over each 2 mm block (both stages) | 4.792 | case_026's 11 / 12 17.7 / 13.9 -> 43.6 / 33.3; case_005's 21 7.7 -> 11.6, case_015's 12 3.2 -> 6.8, case_023's 22 4.1 -> 8.3 |
| fragments stage: L = 50 mm instead of 20 (D2 saturates later) | 4.850 | case_026's 11 / 12 -> 41.1 / 30.6; case_016's 21 / 22 6.5 / 6.8 -> 19.6 / 20.5; case_023's 21 / 22 4.4 / 4.1 -> 3.6 / 3.0 |
| fragments stage: D2 from a fast marching at 1 mm (`fine_geodesic`, with the valley term) | 5.750 (10.4 s per case) | case_026's 11 / 12 -> 42.6 / 32.4; case_014's 11 / 12 2.2 / 2.8 -> 28.0 / 49.8; case_017's 21 5.4 -> 25.2 |
| fragments stage: the bones stage's wide window (top at the trabecular mean + 2 SD, each click's front released 3 mm) instead of the flat one | 9.691 | case_026's 11 / 12 -> 61.4 / 125.0, case_010's 21 / 22 5.2 / 6.7 -> 91.6 / 100.6, case_004's 11 / 12 5.1 / 6.7 -> 92.7 / 65.5, case_022's 21 / 22 2.2 / 2.2 -> 65.4 / 63.8; case_005's 21 7.7 -> 2.2 |

The first three break case_026 the same way, as did s_w 30 in session 32 (41.1 / 29.8). There 12
takes a 5.7 k voxel tip of 11. At the clicks the contact is a dense ridge (822 HU in 12's last voxel,
787 in 11's first, against 360-375 and 675-360 HU behind them), with 12's click 1 voxel above it and
11's 1 voxel below. That each of these three takes more of 11 suggests that, where the clicks sit
right at a contact, the arrival times mislead more than they help. There the saturated D2, which
leaves the cut to the regulariser, is the better of the two. The wide window
(without the release it falls back to the flat one, as every bone has a click above its top) loses
whole fragments to their neighbours, as session 7 found before it chose the flat window. The dev
options of these runs are not in the code.

## 2026-12-22, session 32: the baseline given every click; six levers on the separation measured, none adopted

**The baseline under the same clicks.** The study's region-grow cuts the fragments apart from one seed
each (Fornaro et al.), so on these cases it got the first click of each fragment and CMF all of them.
A new method column, `region-grow-every-click` (`RegionGrowParameters.one_seed = False`), gives the
baseline's min-cut every click. On the 30 cases: Dice 0.676 -> 0.862 +- 0.098, success 10% -> 63%,
Hausdorff 59.3 -> 22.4 mm (median 51.2 -> 14.8); the bone / background boundary is the same (Dice 0.918
with every fragment separated perfectly), so only the separation changes. On the real CTs (the bench's
draw), Dice per fragment 0.744 (min 0.379) -> 0.934 (min 0.833). The study's baseline: 0.90 +- 0.07, 91%.
Its warnings name clicks overruled by a neighbour's in the same 2 mm block of the cut. CMF is the same
as in session 31, to every fragment's score.

**Where the separation's share of the Hausdorff distance lies** (session 31's labels, re-run: the same
figures). It adds 1.73 mm to the mean; 58 fragments lose more than 0.3 mm to it, 37 are over 2 mm only
because of it. Its pieces are 50-1000 voxels at a contact, 2-7 mm deep, mostly dense bone (900-1300 HU),
and in each the other fragment's contact click lies 2-3 mm away: both sides' clicks sit next to the
contact. Inside such a piece the fragments stage's arrival times are alike (case_016's 21 / 22: T 52 /
45; case_026's 11 / 12: 50 / 55), because the trabecular texture costs e^1.3-e^2.7 per mm: D2 has
saturated a few mm from every click (1 - exp(-50 / 20) = 0.92), and the regulariser places the cut. A
nearest-click (Euclidean) partition is worse than the segmentation in those zones (70-80% right
against 91-94%).

Measured on the 30 cases (140 fragments; mean Hausdorff 4.174 mm with the defaults):

| lever | Hausdorff mean, mm | what moved |
|---|---|---|
| bones stage: release 2 mm instead of 3 (`bone_seed_release_mm`) | 4.354 | case_003's 1: 7.9 -> 3.0, but its 11 2.4 -> 12.4, case_005's 21 7.7 -> 11.6, case_023's 22 4.1 -> 8.3 |
| bones stage: a click's release only on its side of the bisector with other bones' clicks | 4.177 | no fragment by more than 0.5 mm |
| fine level: fragments compete 4 coarse voxels into bone instead of 2 (`fragment_band`) | 4.174 | case_016's 22 6.8 -> 6.1, case_025's 23 5.4 -> 6.0 |
| fragments stage: s_w 30 HU/mm instead of 15 (texture half as dear) | 4.614 | case_005's 21 / 22 7.7 / 5.1 -> 2.8 / 2.8; but case_026's 11 / 12 21.0 / 14.8 -> 41.1 / 29.8, case_017's 21 5.4 -> 26.0 |
| fragments stage solved at 1 mm (no coarse level) | 5.539 | case_026's 11 / 12 -> 9.4 / 4.5; but case_014's 11 / 12 2.2 / 2.8 -> 54.4 / 95.9, case_005's 21 / 22 -> 30.6 / 26.2; 13.7 s per case |
| regulariser gamma 2 instead of 3 (both stages) | 4.193 | case_023's 21 / 22 4.4 / 4.1 -> 2.2 / 2.2, case_026's 11 21.0 -> 17.5; but case_016's 21 / 22 6.5 / 6.8 -> 17.1 / 20.1 |

Each fixes some swaps and makes others: where the image shows nothing at a contact, which fragment
wins a piece depends on details that no one of these terms gets right for every case.

**The bone's boundary.** With perfect separation 62 fragments are within 2 mm, 31 exactly at 2.24 mm
(sqrt 5 voxels). The sacrum, the same reference bone deformed in every case, misses in the same places
every time: the tip's faint spike (140-220 HU, under half bone) and 1-voxel crevices of the truth whose
blurred walls fill them with 1000-1400 HU, which no rule of the CT alone can tell from bone.

## 2026-12-21, session 31: the valley between pressed cortices is dearer, and no longer hidden under the gradient's cap

**Diagnosis (case_003: the sacrum took 9.0 k voxels of fragment 22, sacrum 28.5 mm, 22 15.5 mm).** The
bones stage's pointwise labelling already gave the piece to the sacrum (1128 of its 1134 coarse voxels),
so the max-flow only kept it. Inside the pipeline's crop, the sacrum's front entered the piece at T 191
(median 16.4 k) and 22's own front at T 2148 (median 17.8 k), although 22's clicks lie 3-6 mm from it.
The piece is a thin plate: under the bones stage's fine barriers every coarse block of it holds an edge,
so its gradient term is at the cap (e^8 per mm) for every front. The pressed sacroiliac contact beside
it (841 HU at the contact against 1360-1430 one voxel in) is a valley 400-550 HU deep, which cost only
exp((500 - 300) / 50) = e^4 per mm, and where an edge was next to it, nothing at all: the valley's excess
was added to the gradient term under one shared cap. So crossing the joint was cheaper than walking
the bone's own plate.

**Change.** The valley's excess is capped on its own (`valley_cap`, e^8) and added to the capped
gradient term, and it rises faster (`valley_scale_hu` 50 -> 30). The threshold stays 300 HU. Test: where
the contact meets the bone's surface, the edge alone takes the gradient term to the cap, and the valley
still adds its excess there; it adds nothing elsewhere along the surface.

The variants, on the 30 cases (140 fragments):

| variant | Hausdorff mean (median), mm | Dice | what moved |
|---|---|---|---|
| session 30 | 4.649 (3.08) | 0.9693 | |
| valley scale 30 HU | 4.402 (3.00) | 0.9701 | case_003's 1 / 22: 28.5 / 15.5 -> 8.4 / 5.1; no losses |
| valley scale 20 HU | 4.418 (3.16) | 0.9701 | as 30, but case_003's 11 4.1 -> 5.5, case_005's 1 4.5 -> 5.1 |
| valley capped on its own (scale 50) | 4.498 (3.00) | 0.9694 | case_022's 21 10.4 -> 2.2 (its 47-voxel island of thin bone), case_012's 21 10.0 -> 7.3, case_016's 11 4.2 -> 2.2; no losses |
| **both: capped on its own, scale 30 (adopted)** | **4.174 (3.00)** | **0.9703** | the gains of both; no fragment worse by more than 0.5 mm |
| both, scale 20 | 4.188 (3.00) | 0.9703 | case_003's 11 / 21 2.4 / 2.2 -> 5.5 / 4.5 |
| both, threshold 250 HU | 4.112 (3.00) | 0.9704 | case_029's 21 / 1 9.0 / 7.7 -> 2.8 / 3.5, but case_003's 11 / 21 -> 5.5 / 4.5 |
| both, threshold 200 HU | 4.348 (3.00) | 0.9699 | case_016's 21 / 22 swap: 5.9 / 6.1 -> 25.5 / 23.7 |

I kept the 300 HU threshold. 250 HU is 0.06 mm better on the mean, but it moves fragments both ways,
and 200 HU breaks case_016: the threshold sits near a cliff there. The real CTs under click draws 4-7
give every fragment the same Dice and Hausdorff distance with the adopted change as before it.

**Measured and not adopted:** the fragments stage's edge weight g from the CT under the geodesic's flat
window (clipped at the trabecular mean), so that a cut between one bone's fragments would not follow the
cheap cortex / marrow edges inside the bone: 4.649 -> 5.020 mm (case_017's 21 5.4 -> 25.1, case_023's 22
4.1 -> 12.0). Those edges help the cut more often than they mislead it.

**What is left of the same-bone swaps (case_026's 11 / 12 at 21.0 / 14.8, case_014's 22 / 21 at 15.7 /
12.8).** The contact between the fragments shows nothing in the CT: HU 545 at it against 465-527 two to
five voxels in, on both sides (case_026). In the fragments stage the piece's arrival times are T_11 49.8
and T_12 55.4 (medians; T_11 is smaller in 79% of its coarse voxels), so D2 differs by 0.001 there and
the regulariser places the cut.

case_006's 21, now the largest swap between two bones (12.9 mm: 0.9 k voxels of the sacrum), is the same
kind: the pressed sacroiliac contact shows no valley there (880 HU at it, 860 one voxel in), a click of
each bone lies 3 voxels apart across it, and the two fronts reach the piece equally late (T medians 3081
and 3090).

**Measured and not adopted: a longer reclaim reach** (`reclaim_mm` 300 instead of 120). Only case_000's
21 changes (12.7 -> 5.7 mm: 721 voxels of its wing lay beyond 120 face steps of free bone), mean 4.174 ->
4.124 mm, reclaim time unchanged (0.66 s). The reach is also what bounds a label's crawl through bone-like
voxels into a bone nobody clicked (a femoral head, the fifth lumbar vertebra). Neither bench has those
bones (the real CTs are the masked pelvic bones), so that risk cannot be measured here; the reach stays.

## 2026-12-21, session 30: how much of the Hausdorff distance the bone's boundary sets; no contest far past the midline

**The error split (new row under HD95).** Each segmented bone voxel takes the label of its nearest true
fragment (`metrics.with_reference_labels`): the segmentation with every fragment separated perfectly, and
only its bone / background boundary its own. On the 30 cases this gives Dice 0.972 and Hausdorff 2.738 mm
(median 2.24), against 4.903 (3.08) as segmented (session 29's labels). So the separation accounts for
2.2 mm of the mean. The boundary alone is also above the 2 mm goal: 60 of the 140 fragments are within
2 mm with perfect separation, 25 as segmented. A plain threshold of the CT, within 3 voxels of the true
bone and relabelled the same way, does worse than the segmentation's boundary: 3.21 / 7.05 / 10.50 /
11.43 mm at 100 / 150 / 200 / 250 HU, and no fragment is within 2 mm at 100 HU. Region-grow's boundary:
0.918; 2.712 mm.

**Where the boundary's errors over 2 mm lie** (bone against background, first 10 cases, 146 pieces):
- 38 are small pieces of added bone at 140-260 HU just outside the truth (1-12 voxels);
- 28 are true surfaces inside the segmentation: a crevice of the truth 1-2 voxels wide whose walls' blur
  fills it with 250-700 HU (case_009 at [135, 175, 142-146]: 471-670 HU under cortex of 1300, beside a
  thin spike);
- 28 are missed pieces of true bone (the largest: case_000's 265 voxels at 717 HU, 12.7 mm);
- 22 are surfaces of the segmentation inside the true bone (a notch or hole it leaves);
- 30 lie at contacts between fragments.

**Measured and not adopted:**
- The partial-volume rule also where soft tissue lies 3 steps away through the halo (the crevices'
  halo): the sacrum goes 3.0 -> 2.2-2.4 mm in 8 cases, but 21 innominate fragments go from 1.4-2.2 to
  2.0-5.0 mm, and some further ones get worse by up to 6.6 mm (case_023's 22, 4.1 -> 10.7); mean 4.903 ->
  5.029.
- As post-processing of the saved labels: the same crevice rule, 5.076; dropping faint protrusions
  (voxels below the trabecular mean - 1 SD that an opening with the 6-neighbourhood removes), 4.892
  (fragments within 2 mm 25 -> 30); both, 5.010.
- `bone_midline_mm` 1 instead of 5: 4.900.
- Closing the coarse fronts' domain also where a block holds a fine voxel brighter than the trabecular
  mean: no change in 6 cases. case_001's coarse domain is connected along the thin ramus. The path there
  is dear, not cut: each coarse block of the ramus pays its dearest fine voxel, which is an edge. The
  closing before session 29 gave the front a route through flat soft tissue, which the clipped window
  makes cheap; that is also why a closing across tissue leaks.
- The existing `fine_geodesic` option (D2 from a fast marching at the CT's resolution): cases 001, 003
  and 026 break (Dice down to 0.21-0.83, case_003's sacrum 0.540).

**Change: an innominate contests no bone far past the midline.** case_001's right pubic body (4.2 k
voxels of 21) lies 9.5-56 mm right of the mid-sagittal plane (median 19). 1.5 k of it went to the left
innominate in the max-flow. The other 2.7 k stayed background because both innominates reach it in the
reclaim, the left one across the symphysis. Now, in the reclaim, an innominate does not contest bone past
the midline prior's ramp (`bone_midline_mm` + `midline_ramp_mm`, 15 mm) on the other's side. The other
bone then takes it. Bone that only the barred one reaches stays its own. The variants, on the 9 cases
that any of them changes (43 fragments; Hausdorff in mm):

| reclaim | case_001's 21 | case_012's 21 | losses | mean of the 43 |
|---|---|---|---|---|
| session 29 | 47.7 | 19.1 | | 5.589 |
| the barred bone's front does not enter past 5 mm | 12.1 | 5.8 | the 21s of case_002, case_005 and case_013 lost their own bone 5-19 mm past the plane (5.2 / 7.7 / 3.2 -> 9.5 / 16.8 / 8.5); case_016's 11 4.2 -> 16.6; case_023's 11 5.2 -> 9.8 | 5.262 |
| no contest past 5 mm | 12.1 | 5.8 | case_016's 11 4.2 -> 16.6 (its fragment 23, pushed inwards past the plane, went to 11); case_028's 11 2.0 -> 3.0 | 4.718 |
| no contest past 10 mm | 16.2 | 7.0 | case_016's 11 -> 15.8 | 4.843 |
| **no contest past 15 mm (adopted)** | **21.2** | **10.0** | none | **4.761** |

**Result on the 30 cases:** Hausdorff 4.903 -> **4.649 mm** (SD 5.445 -> 4.141; median 3.08; HD95 1.085),
Dice 0.9692 -> 0.9693, success 100%; with every fragment separated perfectly, 2.738 -> 2.561 mm (the
pubic body is now bone of its own bone's label). The real CTs are unchanged under every click draw (each
fragment's Dice and Hausdorff distance). The same
9 cases took 11.2 s and then 8.6 s wall per case in two runs with identical labels: on this shared machine
wall time varies by that much from run to run.

## 2026-12-21, session 29: no closing of the fronts' domain across soft tissue; the real CTs under four click draws

**Diagnosis (real 001 under click draw 5: the sacrum took 53 k voxels of the right innominate, 21 at
0.912; session 28 took the cause to be a front stuck in fatty marrow, which it was not).** The right
innominate's one click (57 HU) lies 1.0 mm from the fronts' domain, and the 3 mm release starts its front
from the bone around it. The sacrum's front instead crossed the right sacroiliac joint: the coarse
geodesic's domain was closed by a 3 x 3 x 3 box, which fills gaps of up to two coarse voxels (4 mm), and
so the joint space (two coarse voxels of 12-21 HU between fatty bone of 110-190 HU, whose gradient is a
weak barrier). The front crossed at T 512-654 and reached the ilium's posterior part (7.0 k coarse voxels,
18 mm from the sacrum) at T 1048, before the ilium's own front from its click at the pubis, 50 mm and
more away (T 1123). Draw 4's click lies near the joint, which is why the bench's draw did not show it.

**Change.** The closing fills only voxels brighter than soft tissue's mean + 1 SD (the level that
`front_domain` already keeps out): the partial-volume voxels of thin bone, never a joint space of tissue.
Test: fronts do not cross a joint space two voxels wide between two bones, with the atlas model or the
fatty one.

| fronts' domain | real 001's sacrum, draws 4 / 5 / 6 | real 002's min, draws 5 / 7 | simulated: Dice; Hausdorff mean (median), mm |
|---|---|---|---|
| closed by a 3 x 3 x 3 box (session 28) | 0.955 / 0.723 / 0.768 | 0.916 / 0.963 | 0.9690; 4.655 (3.00) |
| not closed | 0.956 / 0.954 / 0.954 | 0.970 / 0.970 | 0.9693; 4.889 (3.00) |
| **closed where the CT > tissue mean + 1 SD (now the default)** | **0.956 / 0.954 / 0.954** | **0.970 / 0.970** | **0.9692; 4.903 (3.08)** |

- Not closing at all lost case_015's 12 (3.2 -> 6.8 mm) and case_023's 22 (4.1 -> 10.7), which the
  partial-volume closing keeps.
- **Gains on the simulated cases** (the adopted rule, Hausdorff): case_017's 21 and 22 26.0 / 11.5 -> 5.4 /
  7.1 mm (Dice 0.960 / 0.923 -> 0.967 / 0.947), case_005's 21 and 22 9.1 / 6.4 -> 7.7 / 5.1, case_016's 21
  7.0 -> 6.5.
- **Losses:** case_001's 11 and 21 2.0 / 9.1 -> 15.8 / 47.7 mm (Dice 0.980 / 0.967 -> 0.976 / 0.961): the
  right pubic body (3.9 k voxels) goes 1.5 k to the left innominate and 2.3 k to background, session 26's
  case again. Its path from the right innominate's seeds along the thin inferior ramus crosses coarse voxels
  of 19-50 HU, a break in the simulated CT's ramus that only the old closing bridged: T_21 at the pubic
  body 19.3 k with it, 32.8 k now, against the left innominate's 31.1 k across the symphysis. case_022's 21
  2.2 -> 10.4 (a 47-voxel island of thin bone left to background), its 1 3.5 -> 5.4; case_016's 22 6.1 ->
  6.8; case_021's 22 4.2 -> 5.0.
- The real CTs under the bench's draw are unchanged to 0.001; the other draws are now a bench option
  (`--real-draws 5,6,7`) with a row of their own in the table.
- **Time:** 13.9 s wall per simulated case (20.0 s CPU; median 13.1, the first case 28.5 s as numba
  recompiled the changed module). This machine is another 2-core AMD EPYC, compiling for znver3 and about
  twice as fast as sessions 20-28's (three 3000 x 3000 matrix products 2.9 s against 6.1), so the figure is
  not comparable with their 20-23 s.

## 2026-12-21, session 28: the real CTs' goal met - fronts kept out of soft tissue, marrow behind a cortical gap filled

Real CTs, Dice per fragment, on the bench's click draw: mean 0.940 -> 0.974, min 0.812 -> 0.955 (goal >= 0.93; other draws below). The 30 simulated
cases are unchanged (mean Dice 0.9690, mean Hausdorff 4.655 mm, per fragment the same to 0.5 mm).

**Diagnosis 1 (real 001: 23.0 k voxels of the right innominate labelled sacrum, 21 at 0.915).** The
sacrum's clicks lie in fatty marrow (one at -107 HU), so `adapt_to_seeds` widened the trabecular component
to 264 +- 142 HU, and P(bone) of all soft tissue (0-100 HU) rose to 0.175, above the geodesic's domain
threshold of 0.1. Every front then ran through the soft tissue: the sacrum's arrived at the right
ilium's medial rim from outside (T 170-560 at the entry points) before the ilium's own front from its
single click (T 610-2000), the competition gave the rim to the sacrum, and the regulariser bridged the
3-5 mm joint space between them. **Change:** the fronts move where P(bone) >= 0.1 and above what the model
gives soft tissue one SD above its mean (`front_domain`). On the 30 simulated cases that value is
0.003-0.051 (< 0.1), so their domain and labels are the same; real 001's swap is gone (21: 0.915 ->
0.982, Hausdorff 23.9 -> 0.9 mm) and its case takes 35.5 s instead of 73 s (the fronts no longer fill the
tissue).

**Diagnosis 2 (real 001's sacrum, 0.812: 73.7 k voxels of fatty marrow, median 50 HU, left to
background).** The marrow pockets of the sacral alae are walled by cortex in most slices but open through
gaps, so no 3D hole fill took them. An axial slice-wise fill took them (sacrum 0.895, 11 0.977) but also
the hollows that tangent slices cut from a cup or a channel: on the simulated cases 1-7 slices thick, in
the acetabulum, Dice -0.001 to -0.003 per fragment. **Change:** a label takes the background it encloses
within its slices in two of the three orientations (`enclosed_in_slices`, `cavity_orientations` 2),
after the reclaim (the plates it gives back close some walls; before it, the rule took nothing on real
001). A cavity closed in 3D is enclosed in all three; marrow behind a gap in two or three, except in line
with the gap; a channel (the sacral canal) or a cup's hollow in one. On saved labels (real 001, 002 and
the first 7 simulated cases):

| voxels taken where the label encloses them in | real 001 (1, 11, 12, 21) | real 002's sacrum | simulated |
|---|---|---|---|
| 3D (before) | 0.812, 0.923, 0.971, 0.915 | 0.935 | |
| >= 1 of 3 orientations | 0.912, 0.976, 0.972, 0.949 | 0.948 | Dice -0.003 to +0.001 per fragment, Hausdorff up to +5.3 mm (case_006's 11; acetabula) |
| >= 2 of 3 (adopted) | 0.916, 0.978, 0.971, 0.952 | 0.974 | Hausdorff unchanged, Dice +0.0002 / +0.0001 on two fragments |
| 3 of 3 | 0.871, 0.978, 0.971, 0.951 | 0.963 | unchanged |

With both changes, this run: real 001 0.955, 0.979, 0.975, 0.982 (Hausdorff 4.3, 0.9, 0.9, 0.9 mm);
real 002 0.974, 0.975, 0.970, 0.980, 0.979. Tried first and not adopted: the template's sacrum (the
shipped adaptive template, fitted by `fit_to_labels`) as a shape prior for the marrow. Fitted to the
truth itself it reaches Dice 0.777 with it (the atlas is one subject's pelvis deformed), and the union of
the segmentation with its interior 0.871 at best.

**Other click draws (the same protocol, other generator seeds for the clicks and the soft tissue).** The goal
holds on the bench's draw, not on every draw. Measured with this code (not with the code before it):

| draw | real 001 (1, 11, 12, 21) | real 002 (1, 11, 12, 13, 21) |
|---|---|---|
| 4 (the bench's) | 0.955, 0.979, 0.975, 0.982 | 0.974, 0.975, 0.970, 0.980, 0.979 |
| 5 | **0.723**, 0.979, 0.964, 0.912 | 0.972, 0.969, **0.916**, 0.980, 0.979 |
| 6 | **0.768**, 0.979, 0.976, 0.971 | 0.973, 0.975, 0.970, 0.980, 0.979 |
| 7 | 0.959, 0.980, 0.978, 0.982 | 0.963, 0.975, 0.970, 0.980, 0.972 |

In draw 5 the right innominate's one click lies in fatty marrow (57 HU), which the new domain leaves out,
so its front cannot leave the click and the sacrum takes 53 k voxels of it. Tried and reverted: letting the
fronts also into tissue-like voxels that denser voxels enclose in 2 of 3 slice orientations. It mended
draw 6 (001's sacrum 0.768 -> 0.954) and helped draw 5 (0.723 -> 0.815), but it broke draw 7 of real 002
(sacrum 0.61, 21 0.355), because the pelvic ring and the joint spaces enclose soft tissue between two bones
too. A click in fatty marrow needs its own rule, for example a release into the marrow around the click
only.

**Time.** The cavity stage takes 0.92 s per case (the old 3D fill ~0.3 s); computing the labels'
enclosures on threads (`concurrently`, then filled in the labels' order, the same labels) takes it to
about 0.5 s. This run's 23.0 s per case (33.3 CPU) ran on a machine 1.25x slower than usual (three 3000
x 3000 matrix products 7.65 s, against 6.1): its max-flow stages took 17% longer than session 26's, with
the same labels.

## 2026-12-21, session 27: a click another label overruled is reported; two levers measured, not adopted

**Where the large swaps within one bone come from (case_026's 11 at 21.0 mm, 12 at 14.8; case_014's 22
at 15.7; case_017's 21 at 26.0).** The worst voxel of each is a tip of bone left to background, but the
piece behind it (2.3-6.4 k voxels, median 650-720 HU, 1-2 voxels deep) went to the touching fragment of
the same bone. In case_026 a click of 11 and a click of 12 lie 3 voxels apart at the contact, with no
valley between them: on the coarse grid T_11 and T_12 differ by 3-6 mm over the whole of 11's plate
(T ~ 30-50 mm), so D2 differs by ~0.02 there and the regulariser places the cut; 11 kept only its
click's voxel. This is the limit named in session 4 (Eq. 1 with these terms does not separate fragments
that touch without an image gap).

**Built: the result names such a click** (`overruled_clicks`, `info["warnings"]`, on stderr from the
command line): a click whose own label holds less than half the labelled voxels within 2 mm of it, with
its LPS point and the label that took the bone. Measured on session 26's labels of the 30 v5 cases
(350 clicks): the own share is 0.03, 0.03 and 0.08 for three clicks (case_014's 22, case_026's 11 twice,
the two cases whose swap sets a fragment above 15 mm) and at least 0.67 for every other click; no click
of real CT 001 is flagged. The segmentation itself is unchanged (labels identical).

**Measured and not adopted:**
- The competition term in the fragments stage too (`seed_costs`' w, 0.25 and 0.5; the bones stage has
  0.5): on the first 12 cases case_005's 21 / 22 went 9.1 / 6.4 -> 29.4 / 21.2 mm and case_011's 12
  1.7 -> 11.8 (w = 0.25); stopped there. Nor does it mend the overruled cases (w = 0.5 / 1.0 on 014 and
  026: 026's 11 21.0 -> 19.7 / 20.0 but 12 14.8 -> 19.1 / 18.5; 014's 22 15.7 -> 13.7 / 13.3, 21 12.8 ->
  14.7 / 16.6, 11 and 12 to 49 and 96 mm).
- Bone that two bones reach going to the first to arrive in the reclaim (`grow_rim`; it stays background
  unless the detached record names a bone), on the labels before the reclaim of all 30 cases: mean HD
  4.655 -> 4.818 mm as is (case_001's 11 2.0 -> 32.6 mm: the left innominate reaches the right pubic
  body first); 4.619 when an innominate may not take it more than 5 mm past the mid-sagittal plane
  (`midline_costs`), 4.584 at 0 mm (better: case_001's 21 9.1 -> 2.4, case_012's 21 19.4 -> 9.7,
  case_027's 11 7.0 -> 6.1; worse: case_001's 11 2.0 -> 8.7, case_029's 21 9.0 -> 9.9), 4.600 / 4.610
  when the first must also lead by 5 / 10 face steps. Dice +0.0002. A gain of 0.07 mm for a second
  midline rule; left for now.
- The typical fragment's 3 mm: the sacrum's worst voxel lies inside both masks in 17 of the 30 cases
  ("boundary", 2.2-3.7 mm). In case_001 (at [139, 183, 150], 3.0 mm) the truth leaves out a notch 3
  voxels deep of 290-650 HU under the cortex, which the segmentation fills; the other 16 not inspected.

## 2026-12-21, session 26: no orphan across the midline; a thin wing's marrow is no contact

**Diagnosis 1 (case_001: 11 and 21 at 32.3 / 47.7 mm).** The bones stage's max-flow had given the right
pubic body (3 k voxels, up to 30 mm right of the mid-sagittal plane) to the right innominate, as its T
said (median 20.6 k against the left's 29.0 k), but cut it loose from that bone's seeds through the
thin inferior ramus; the connectivity rule then handed the orphan to the label it touched most, the
left innominate across the symphysis. **Change:** where the midline prior makes a label pay, that label
takes no orphan either (`keep_seeded_components(..., barred)`; an orphan lying mostly there goes to
background, recorded as detached, and the reclaim gives it back to its bone). Refusing every orphan to
another bone (measured first) broke real 001 (21: 0.915 -> 0.849): there the bones stage had given
230 k voxels of its right innominate to the sacrum, cut loose from the sacrum's seeds, with the sacrum's
T the smallest there (2.1 k against 2.5 k), and the old rule's hand-over to the right innominate it
touches is what mends it; the midline rule leaves that alone.

**Diagnosis 2 (case_016: 21 and 22 at 33.1 / 30.1 mm since session 25's valley term).** Both fragments'
clicks lie at their contact, 9 mm apart, and 22 took 14 k voxels of 21's thin wing: the black top-hat
(a 3 x 3 x 3 box) also finds the wing's marrow, a sheet darker than the two cortices across it. **Change:**
in the fragments stage a valley counts only where bone (> soft tissue + 150 HU) goes on 3 mm past it
along the axis it dips across, the depth taken along each axis alone (`valley_depth(..., solid_mm)`,
`fragment_valley_solid_mm` 3): two pressed fragments have bone on both sides of their contact, the wing
soft tissue just past its cortices (with the scanner's blur a 2 mm reach still counted the cortex's halo
as bone). Tests: an orphan is refused where its taker is barred; the solid rule keeps the pressed
contact's valley and drops the marrow of a blurred 4-voxel plate.

30 v5 cases and the real CTs, 2 cores (znver1), each run alone unless said:

| | Dice, mean +- SD | Hausdorff (mm), mean +- SD; median | HD95 (mm) | fragments over 10 / 20 mm | better / worse than session 25 by > 0.5 mm | real CTs mean; min |
|---|---|---|---|---|---|---|
| session 25 (re-run today: identical) | 0.968 +- 0.016 | 5.46 +- 6.87; 3.00 | 1.20 | 15 / 7 | | 0.940; 0.812 |
| any orphan refused to another bone | (only case_001 changed) | | | | | 0.932; 0.812 (real 001's 21 0.849) |
| that, and the solid rule in both stages (run beside others) | 0.968 | 4.91 +- 4.71; 3.08 | 1.14 | | 4 / 16 | not run |
| **the midline rule, and the solid rule in the fragments stage (now the default)** | **0.969 +- 0.014** | **4.66 +- 4.39; 3.00** | **1.10** | **11 / 3** | **4 / 7** | **0.940; 0.812** |

- **Gains:** case_001's 11 and 21 32.3 / 47.7 -> 2.0 / 9.1 mm (Dice 0.973 / 0.961 -> 0.980 / 0.967);
  case_016's 21 and 22 33.1 / 30.1 -> 7.0 / 6.1 (Dice 0.924 / 0.895 -> 0.962 / 0.965), session 24's
  figures; case_014, which the valley term mended in session 25, keeps 2.2 / 2.8 mm.
- **Losses,** all under 1.5 mm: case_026's 12 13.5 -> 14.8, case_010's 21 and 22 (+0.7, +0.8), case_023's
  11 and 12 (+0.6 each), case_022's 23 and case_019's 11 (+0.5).
- **The solid rule in the bones stage too** lost at the sacroiliac joints and the symphysis (case_027's 11
  7.0 -> 15.9, case_012's 21 19.4 -> 24.4, case_021's 1 and 22 +4): there a joint space between two
  thin plates of bone is what the valley term must see.
- **Time:** the bench run averaged 20.4 s wall (29.0 s CPU) per case, against 23.7 (30.6) for this
  morning's re-run of session 25's code, which had dev scripts beside it for part of its run.
  In one warm process, cases 3, 14, 20 and 7 with the solid rule off and on interleaved: 23.2 / 25.6 s
  wall (33.7 / 36.9 CPU), while the machine ran 1.6x slower than usual (3 x 3000^2 matrix products 10.0 s
  against 6.1); the geodesic stage, the only one the rule touches, took 4.3-5.5 s either way, and the
  difference lies in stages it does not touch (the max-flow's), i.e. in the machine's speed.
- **Region-grow re-run on v5** (first time since session 14's older cases): Dice 0.676 +- 0.265, success
  10%, real CTs 0.744 / 0.379, 11.7 s per case; session 14 measured 0.658 and 10% on the older cases.

## 2026-12-21, session 25: the fragments stage pays for the valley between pressed cortices

**Diagnosis (case_014, the one failing case: 12 took 58 k voxels of 11).** Fragments 11 and 12 touch
over only 33 voxels, and the simulated user's clicks of both lie at that contact, 10 mm apart. Under
the fragments stage's flat window (the CT clipped at the trabecular mean) the contact is invisible, so
both fronts reach 11's wing about equally late (T 137-159 mm, 12's slightly earlier); D2 has saturated
there, and the regulariser cut 11 off just past its click, where the bone is narrowest.

**Change.** The fragments stage's geodesic pays for the thin darker sheet where two cortices press
together, with the bones stage's valley term (`bone_valley_hu` 300, `valley_scale_hu` 50). A valley one
voxel thick vanishes in the coarse grid's block mean, so each coarse block pays for its deepest fine
valley (`seed_distances(..., fine_valleys=True)`), while its gradient cost stays the block mean's
(`fragment_valleys`, on). Test: a bar broken where its cortices press together, with clicks 4 mm and
36 mm from the contact, is cut at the contact (the midpoint, 18 mm off, without the valley or without
a valley in the CT).

Four variants on the 30 v5 cases and the real CTs (2 cores, znver1; the three valley runs side by
side, the default's run alone):

| fragments stage | Dice, mean +- SD | Hausdorff (mm), mean +- SD; median | HD95 | success | better / worse than session 24 by > 0.5 mm | real CTs mean; min |
|---|---|---|---|---|---|---|
| session 24 (flat window) | 0.966 +- 0.032 | 6.22 +- 10.85; 3.16 | 1.87 | 97% | | 0.940; 0.812 |
| **+ valley, each block's deepest (now the default)** | **0.968 +- 0.016** | **5.46 +- 6.87; 3.00** | **1.20** | **100%** | 13 / 4 | 0.940; 0.812 |
| + valley of the block-mean CT | 0.966 | 6.82; 3.32 | | 100% | 9 / 7 | 0.940; 0.812 |
| + valley and the gradient at each block's dearest | 0.966 | 6.24; 3.08 | | 100% | 8 / 22 | 0.940; 0.812 |
| the bones stage's window, 3 mm release, fine barriers and valley | 0.936 (Dice only) | | | 83% | | not run |

- **The default's gains:** case_014's 11 and 12 53.0 / 100.2 -> 2.2 / 2.8 mm (Dice 0.82 / 0.66 -> 0.97 /
  0.97); case_017's 21 29.4 -> 26.0; small gains in cases 010, 026, 029.
- **Its losses:** case_016's 21 and 22 7.0 / 6.1 -> 33.1 / 30.1 mm (Dice 0.96 -> 0.92 / 0.90: 22 takes
  14 k voxels of 21; again both fragments' clicks lie at a contact, 9 mm apart, and a thin wing's two
  cortices around its thin marrow look like a pressed contact); case_026's 11 15.9 -> 21.0; case_023's 11
  3.6 -> 4.6.
- **The gradient at each block's dearest fine voxel too** makes every block of thin bone dear: case_020's
  22 4.1 -> 48.6 mm, case_004's 11 and 12 5.1 / 6.7 -> 19.8 / 22.4.
- **The bones stage's wide window for fragments** was measured before (below); it still loses whole
  fragments (case_026's 11 Dice 0.07, case_010's 21 0.003): fronts from clicks in thin, dense bone hardly
  leave them.
- **Time,** one warm process, the valley term off and on interleaved: later in the day, cases 3, 14, 20, 7,
  0, 12: 13.3 / 14.3 s per case (CPU 19.1 / 20.5); earlier, while this machine ran 1.7x slower (3 x
  3000^2 matrix products 10.4 s against 6.1; v4's case_003 22.7 s where session 22 measured 16.1), cases
  3, 14, 20, 7: 26.6 / 26.4 s. The default's bench run (table above) was made in the slow spell: 26.6 s.
- Unchanged: the real CTs (real 001's fatty sacrum 0.812), the bones stage.
## 2026-12-21, session 24: a piece the bones stage cut loose goes back to its bone

**Diagnosis (case_000's fragment 21, 39.5 mm).** The missed piece is 6.9 k voxels of wing, 53 mm across
and up to 5.8 mm thick, P(bone) 1 throughout. The bones stage's max-flow gave it to the right
innominate, but the connectivity rule (`keep_seeded_components`) took it away: it lay 12 mm from the
bone's seeded component and touched no other label, so it went to background. The reclaim then stopped
at its reach (60 mm in face steps) 1 mm short of it, and the sacrum reaches the same free bone.

**Change.** `keep_seeded_components` records the pieces it sends to background (`detached`), and the
reclaim gives bone that two bones reach to the one whose max-flow piece it was (`reclaim_detached`, on);
the reach is 120 mm. On the 30 v5 cases and the real CTs (2 cores, two or three bench runs side by side):

| | reach 60 mm (session 23) | **reach 120 mm + detached pieces (now the default)** |
|---|---|---|
| Dice, mean | 0.9655 | 0.9656 |
| Hausdorff (mm), mean; median | 6.42; 3.16 | **6.22; 3.16** |
| fragments better / worse by > 0.5 mm | | 1 / 0 (case_000's 21: 39.5 -> 12.7 mm) |
| success; real CTs mean; min | 97%; 0.940; 0.812 | 97%; 0.940; 0.812 |
| reclaim stage, s per case (mean) | 0.48 | 0.70 |

The two parts were not measured apart.

**Measured and not adopted: the coarse level's background paying a block's largest P(bone) instead of
its mean** (`bone_coarse_max`, off; in the first run it applied to both stages). Both stages: the real
CTs gain (mean 0.940 -> 0.954, real 001's sacrum 0.812 -> 0.845, its 11 0.923 -> 0.966) and case_001's
lost plates come back (fragments 21 47.7 -> 3.0 mm, 11 32.3 -> 2.0), but fragments of one bone swap
pieces in bilateral cases (case_020's 22 4.1 -> 22.8 mm, case_029's 12 5.7 -> 18.4, case_010's 22
7.1 -> 17.7): 12 fragments better, 15 worse, mean 6.42 -> 6.37 mm. In the bones stage only (with the
new reclaim): mean 6.20 mm, but 3 fragments better and 7 worse than session 23 (case_023's 22 4.1 ->
11.6 mm), and real 001's fragments 11 and 12 fell to 0.733 and 0.691. A thin-plate phantom is unchanged
by it: its fine level shaves the plate either way.

## 2026-12-21, session 23: the simulator's truth, and the reclaim by first arrival

**The truth left out thin bone that its CT shows.** The sacrum's Hausdorff distance was 4.4-5.8 mm in 27
of 30 cases, always at the same spot (its inferior-posterior tip), where the CT shows 450-630 HU up to
5 mm beyond the truth. The reference's signed distances (SimpleITK's Maurer map) are 0 on its boundary
voxels, so a sheet of bone one or two voxels thick is 0 throughout; `synthesize_ct` gives such voxels
half bone (occupancy 0.5 - d, ~700 HU), while `labels_from_distances` took only d < 0. The label maps
now hold d <= 0, the voxels the CT shows at least half bone: 211-422 more voxels of sacrum and
137-271 per innominate in each subject (test: a plate two voxels thick beside a block). Atlas generator
version 2; cache segmentation-bench-v5, whose fracture draws are new (the dissection draws from the
bone's voxels); registration-bench-v4; the template cache is keyed by the atlas version. Session 22's
sacrum segmentations scored against the corrected truth (20 cases): HD 4.4-5.8 -> 2.8-4.6 mm. On the
new cases, with session 22's code, the sacrum's HD has median 3.1 mm (4.9 on v4) and "added" bone
(segmentation where the truth has none) is 7% of the summed HD (25% on v4). The shipped template, and
the template, planning and registration results, are still atlas 1's.

**Bone that two fragments of one bone reach goes to the first to arrive** (`grow_rim`,
`_first_arrival`: compiled breadth-first fronts in face steps; a tie stays background). Until now such
bone stayed background, however large. Bone that two bones reach still stays background: giving it to
the first arrival too (tried on session 22's labels) gave case_023 2.4 k voxels of fragment 21 to 11.
The stage takes 0.38-0.48 s instead of 0.93 (mean over the 30 cases).

**The reclaim reaches 60 mm** (was 30): case_000's fragment 21 had lost a plate of its wing
9.3 k voxels and 64 mm across, joined to it over 68 voxel faces, of which 30 mm took back only a
quarter.

Three runs on the 30 v5 cases and the real CTs (2 cores, znver1; other jobs beside each run, so the
wall times are pessimistic):

| | goal | session 22's code | + first arrival | + reach 60 mm (default) |
|---|---|---|---|---|
| Dice, mean +- SD | >= 0.95 | 0.965 +- 0.032 | 0.965 +- 0.032 | 0.966 +- 0.032 |
| Hausdorff (mm), mean +- SD; median | <= 2.0 | 6.85 +- 11.34; 3.32 | 6.55 +- 11.32; 3.32 | 6.42 +- 11.19; 3.16 |
| HD95 (mm) | | 1.87 | 1.87 | 1.87 |
| success | >= 99% | 97% | 97% | 97% |
| real CTs: mean; min (with the annotators' rim) | >= 0.93 | 0.938; 0.812 (0.959; 0.825) | 0.940; 0.812 (0.960; 0.825) | 0.940; 0.812 (0.960; 0.825) |
| fragments better / worse by > 0.5 mm than the column before | | | 16 / 5 | 4 / 2 |
| reclaim stage, s per case | | 0.93 | 0.38 | 0.48 |
| wall (CPU) s per case | <= 20 | 26.7 (35.6) | 25.9 (32.6) | 31.0 (33.0) |

- First arrival's largest gains: case_025's 21 16.8 -> 7.6 mm, case_004's 11 12.7 -> 5.1, case_009's 11
  12.6 -> 5.9; losses: case_009's 12 1.4 -> 6.4, case_025's 23 1.7 -> 5.4 (bone the truth gives to the
  fragment that arrives later).
- Reach 60: case_001's 23 18.4 -> 2.0, case_000's 21 45.7 -> 39.5; case_012's 21 12.7 -> 19.4.
- Where the Hausdorff distance is now (session 22's code on v5): missed bone 45% of the summed HD, pieces
  swapped within a bone 23%, between bones 18%, added bone 7%, the boundary 7%.
- The one failing case is case_014 (bilateral-2): fragment 12 took 50 k voxels of 11 (Dice 0.66), a
  same-bone swap.

## 2026-12-20, session 22: the same segmentation in two thirds of the time

Profiled (pyinstrument, line_profiler) on case_003, one warm process: 23.5 s, of which the max-flow
iterations 6.3, ITK's recursive Gaussian gradient magnitude 4.3 (four calls), building the band graphs
3.4 (numpy searchsorted and argsort), scipy's 3 x 3 x 3 maximum / minimum filters 1.9, block means 0.8 and
binary_fill_holes 1.3. Changed, each checked on its own:

| change | how checked |
|---|---|
| band graph: nodes, edges, boundary pull and CSR rows by compiled loops (numba) | every array identical to the old builder's on random bands; labels of cases 0, 3, 12, 17 voxel-identical |
| enclosed cavities from one labelling of the background instead of binary_fill_holes | identical on random masks; labels identical |
| box maximum / minimum (partial-volume rule, valley depth) as compiled passes per axis (`box_extreme`) | identical to scipy's filters; labels identical |
| block means and maxima of the coarse grid by one compiled pass | maxima identical; means within 6e-5 HU (float64 sums instead of float32); labels identical |
| Gaussian gradient magnitude from scipy's separable derivatives, scaled to a ramp's exact slope, instead of ITK's recursive Gaussian (1.4 s against 2.1 s on a case's region) | 16-373 voxels differ per case; all 30 cases below |

Fusing the max-flow kernel's source-flow, multiplier and next-step loops into one pass over voxels gave
no gain that showed (8.4 / 9.2 s median of six runs of a case's four solves), so it was left as it was;
the iterations (6.2 s of case_003's 16.1) are now the largest part.

| | e523ac4 (session 21) | **now** |
|---|---|---|
| time per case, one warm process, cases 0, 3, 12, 17, interleaved A/B: wall (CPU) s | 23.1 (33.1) | **15.8 (23.1)** |
| time per case, bench run, 30 cases: mean wall (CPU) s | 30.0 (38.1), dev scripts beside it | 21.6 (31.5); 20.6 without case_000, which paid 30 s of numba compiling |
| Dice, mean +- SD | 0.962 +- 0.053 | 0.962 +- 0.053 |
| Hausdorff (mm) | 7.03 +- 8.52 | 7.01 +- 8.51 |
| success | 97% | 97% |
| real CTs, mean; min | 0.930; 0.769 | 0.931; 0.770 |

The machine is shared and noisy (up to 25% steal time): the same code measured 22.3-29.6 s per case in
runs an hour apart, so only interleaved A/B runs in one process compare code.

**The reclaim's reach, 6 -> 30 mm.** A fragment's largest missed pieces were strips of thin plate (case_023's
fragment 11: 1.1 k voxels, P(bone) 1, up to 3.2 mm deep, reaching 33 mm from the label, joined to it over
19 voxel faces): the coarse grid lost the neck, and the reclaim took back only its first 6 mm. Each label
now takes back the D1 bone it alone reaches within 30 mm (a piece that two labels reach stays background,
as before). Full runs, the same code otherwise (the 30 mm run had the test suite beside its first half):

| | reclaim 6 mm | **30 mm (default)** |
|---|---|---|
| Dice, mean +- SD | 0.962 +- 0.053 | 0.962 +- 0.053 |
| Hausdorff (mm), mean; median | 7.01 +- 8.51; 4.1 | **6.50 +- 7.76**; 4.3 |
| HD95 (mm) | 1.80 | 1.78 |
| success | 97% | 97% |
| real CTs, mean; min | 0.931; 0.770 | **0.938; 0.812** (real 001's sacrum 0.770 -> 0.812) |
| ... with the annotators' rim | 0.954; 0.793 | 0.959; 0.825 |
| reclaim stage, s per case | 0.49 | 0.90 |

The gains are large and few (case_013's fragment 23 16.6 -> 2.2 mm, case_010's 21 16.3 -> 4.0, case_020's
11 20.5 -> 7.5, case_023's 11 33.2 -> 18.8, real 002's 11 14.9 -> 2.9); the losses small and more
spread (31 of 158 fragments worse by more than 0.5 mm, at most 4.1 mm: bone the truth gives another
fragment or none, now taken further; 35 better), so the median moves 4.1 -> 4.3 mm. A reach between
the two was not measured. Timed again with the 30 mm reach (interleaved A/B against e523ac4, cases 0, 3,
12, 17, one warm process): 15.9 s per case (CPU 23.1) against 23.4 (33.6).

## 2026-12-20, session 21: the midline prior (bones stage); what the same-bone swaps are

**The change.** At the symphysis a click next to the contact lets one innominate's front into the other's
pubic ramus before that bone's own front arrives along the ramus (case_012: the right innominate's click
on the ramus's tip sits behind the tip's dense cortex, the left's front enters below it). Each innominate
now pays for lying more than `bone_midline_mm` (5 mm) past the mid-sagittal plane, up to beta +
bone_competition (1.0, the most the other labels' geodesic terms cost) over `midline_ramp_mm` (10 mm)
more (`segmentation.midline_costs`). The plane is the bisector of the two innominates' centroids in the
pointwise labelling of the bones stage, estimated again from the voxels more than 25 mm from it until it
settles. Measured on the saved labels of session 20's run: the plain bisector is off by up to 3.8 deg /
4.5 mm (case_023) against the truth's, the trimmed one by at most 0.4 deg / 0.4 mm over the 30 cases. The
truth's innominates cross the trimmed plane by up to 19.4 mm (case_017: a hemipelvis pushed inwards;
13.1, 11.1 and 10.8 mm in cases 016, 003, 008); the swapped pubic bone lay 0-45 mm past it (median 12-16).

The margin, on the 9 cases with symphysis swaps or truth crossing the plane (3, 8, 12, 16, 17, 18, 19, 23,
27), mean Hausdorff over their 39 fragments (session 20's code: 11.86 mm):

| margin (ramp 10 mm) | mean HD | case_012 11 / 21 | case_023 11 / 21 | case_027 11 / 21 | case_017 21 | worse |
|---|---|---|---|---|---|---|
| off (session 20) | 11.86 | 28.2 / 14.2 | 59.4 / 36.7 | 11.0 / 26.6 | 18.2 | |
| 15 mm | 10.80 | 24.9 / 11.6 | 33.2 / 29.7 | 9.4 / 22.6 | 16.8 | 017's 12: 38.5 -> 40.9 |
| 10 mm (three trimmed estimates) | 10.32 | 20.3 / 11.4 | 33.2 / 23.6 | 9.2 / 15.8 | 8.8 | 017's 12: -> 47.4 |
| **5 mm (default)** | **9.65** | 14.2 / 7.1 | 33.2 / 16.2 | 7.9 / 9.5 | 8.8 | 017's 12: -> 47.4 |
| 0 mm | 9.16 | 3.6 / 4.7 | 33.2 / 13.6 | 6.0 / 4.5 | 13.3 | 017's 21 (the hemipelvis pushed inwards, Dice 0.954 -> 0.940), 016's 23 and 11 |

0 mm cuts a pubis pushed over the other, which lateral-compression injuries do; 5 mm keeps it. Case_023's
fragment 11 now owes its 33 mm to a separate island of its iliac wing that no label claims (`missed`, 9.4 k
voxels, no seed in it), which the swap had hidden. Case_017's fragment 12 (38.5 -> 47.4 mm) is a same-bone
swap that moves with the bones map.

All 30 cases, the same seeds, this machine (2 cores, znver1), CMF; dev scripts ran beside the run:

| | goal | session 20 | **midline prior (default)** |
|---|---|---|---|
| Dice, mean +- SD | >= 0.95 | 0.961 +- 0.053 | **0.962 +- 0.053** |
| Hausdorff (mm) | <= 2.0 | 7.67 +- 9.74 (median 4.12) | **7.03 +- 8.52** (median 4.12) |
| HD95 (mm) | | 1.79 | 1.80 |
| fragments with HD <= 2 / <= 3 mm; over 10 mm | | 16% / 34%; 26 | 15% / 33%; 21 |
| success | >= 99% | 97% | 97% (case_017, a same-bone swap) |
| real CTs, mean; min | >= 0.93 | 0.930; 0.769 | 0.930; 0.769 (identical per fragment) |

| worst error | session 20: fragments, summed HD | midline prior |
|---|---|---|
| swap across a sacroiliac joint | 11, 74 mm | 11, 74 mm |
| swap across the symphysis | 11, 218 mm | **6, 44 mm** |
| swap with a fragment of the same bone | 24, 337 mm | 24, 346 mm |
| missed bone | 37, 217 mm | 41, 282 mm (case_023's island) |
| added bone | 46, 205 mm | 46, 213 mm |

Time: one warm process per run, cases 0, 3, 12 and 17, one round each: 24.2 s per case with the prior
(CPU 35.4), 23.6 s without (33.7). Only case_012 pays visibly, 26.8 against 21.3 s: its coarse max-flow
takes 8.7 s instead of 3.1, started from a labelling that the prior then changes. Starting it from the
labelling with the prior instead brought that back to 2.9 s but the solve then stopped nearer its start:
on all 30 cases the Hausdorff distance was 7.19 mm, not 7.03 (case_023's fragment 21 16.2 -> 32.3 mm, a
symphysis swap again; case_001's 11 3.2 -> 14.0), so the start stays the labelling without the prior.
That the result depends on the start says the coarse solve stops short of the optimum of its convex
problem (the bones stage's coarse solve stops at 70 iterations, its mean residual under 1e-4). A tighter
tolerance (1e-5) barely moves it: on the 9 cases the mean Hausdorff distance goes 9.65 -> 9.60 mm, for
about 30% more CPU (36 -> 46 s per case); not adopted.

**The same-bone swaps, now the largest share (35% of the summed HD).** Solving each broken bone's
fragments inside its true bone (a dev script, so that the bones stage plays no part) and comparing with
the pointwise nearest-geodesic labelling:
- case_004 (11 -> 12, 21.5 k voxels): the pointwise labelling swaps too. Both clicks sit at a contact patch
  with no gap, 4-5 mm apart; each front crosses to the other's click for 10-17 mm-equivalent, and in the
  swapped piece the two arrival times differ by 2.4 mm (medians 96.7 / 92.9 with fine barriers). The
  regulariser then shrinks fragment 11 there to its click. Fine barriers or a competition term (0.5, 1.0)
  in the fragments stage change little (20.0-21.5 k voxels swapped).
- case_026 and case_018: the pointwise labelling is nearly right (178 and 659 coarse voxels swapped), the
  solve swaps 5.3 k and 2.2 k voxels: the regulariser, where D2 has saturated. A competition term of 0.5
  made case_017 far worse (5.6 k -> 48 k voxels), so it was not adopted.
- case_016 and case_017: inside the true bone the fragments stage swaps little (78 and 5.6 k voxels); the
  pipeline's 17 k and 60 k come with the bones map.
A click near each end of such a contact patch (one round of corrective clicks) is what fixed these in
session 14.

## 2026-12-20, session 20: the valley where two cortices press together (bones stage); real CT 001's sacrum

**The change.** Where two bones press together (a sacroiliac joint closed by a dislocation) the bones
stage's wide window clips both cortices to one plateau, and a front ran along it from one bone into a
thin plate of the other: in case_003 a plate of the sacrum touching fragment 22 went to 22 across a
contact that the CT shows plainly, as a sheet of about 500-650 HU between cortices of 1200-1300. The
bones stage's geodesic now also pays exp((d - 300) / 50) per mm where d, the valley depth (black top-hat
of the CT clipped to [tissue, cortical mean + 2 SD], a 3-voxel box at 1 mm), exceeds 300 HU
(`bone_valley_hu`, `valley_scale_hu`). Measured on case_003 and case_005: d's 99th percentile inside
bone (deeper than 2 mm, away from contacts) is 320-340 HU, at contacts between bones the median is
320-370 and the 90th percentile 720-760.

Same 30 cases, same seeds, this machine (2 cores, numba target znver1), CMF:

| | goal | session 14's code | valley 300 / 100 HU | **valley 300 / 50 HU (default)** |
|---|---|---|---|---|
| Dice, mean +- SD | >= 0.95 | 0.960 +- 0.051 | 0.961 +- 0.052 | **0.961 +- 0.053** |
| Hausdorff (mm) | <= 2.0 | 8.66 +- 10.61 (median 4.24) | 8.07 +- 10.20 | **7.67 +- 9.74** (median 4.12) |
| HD95 (mm) | | 1.88 | 1.83 | **1.79** |
| fragments with HD <= 2 / <= 3 mm | | 15% / 30% | 16% | 16% / 34% |
| fragments over 10 mm | | 32 | | 26 |
| success | >= 99% | 97% | 97% | 97% (case_017, a same-bone swap) |

By the kind of each fragment's worst error (the dev script that classifies the voxel setting the
Hausdorff distance):

| worst error | session 14's code: fragments, summed HD | valley 300 / 50 |
|---|---|---|
| swap across a sacroiliac joint | 25, 222 mm | **11, 74 mm** |
| swap across the symphysis (left / right innominate) | 11, 237 mm | 11, 218 mm |
| swap with a fragment of the same bone | 22, 329 mm | 24, 337 mm |
| missed bone (truth bone, segmentation background) | 38, 245 mm | 37, 217 mm |
| added bone | 36, 163 mm | 46, 205 mm |

- Largest gains: case_014 fragment 11, 38.4 -> 1.7 mm; case_002 fragment 12, 14.9 -> 6.7 mm (Dice
  0.938 -> 0.965); case_003 fragment 22, 11.4 -> 6.4 mm. Worse: case_003's sacrum, 6.6 -> 9.9 mm (12.7 at
  the 100 HU scale).
- The real CTs are unchanged to the third decimal: 0.930 mean, 0.769 min (0.953 / 0.792 with the
  annotators' rim).
- **What is left at the symphysis**: case_012's right pubic ramus (8.9 k voxels, 28 mm; 47.5 mm before)
  and case_027's (3.5 k voxels, 27 mm; 34 mm before) go to the left innominate, which touches the ramus's tip over a small patch; the
  right innominate's front has to run the ramus's whole length. There is no valley at that patch to
  see. A prior that a bone does not cross the mid-sagittal plane (estimated from the two innominates'
  first labelling) by more than ~10 mm would cut both; not built.
- Time: no cost that shows. Interleaved A/B, one warm process per run, cases 0, 3, 12 and 17, two rounds:
  27.2 / 25.5 s per case for session 14's code, 26.1 / 25.2 s with the valley term (CPU 38.4 / 36.6 and
  36.7 / 36.0 s). The closing is done by separable 1D max / min filters; SimpleITK's grey closing had
  added 2.4 s. Labels of cases 3 and 12 are identical under both closings.

**This machine is slower.** numba compiles for znver1 here (znver3 in sessions 14-19): session 14's code
takes 23.5-27.2 s per case in one warm process (means of cases 0, 3, 12, 17 in three runs) and 35.1 s
wall in the bench run (with dev scripts beside it), against 18.4 s in session 14. The <= 20 s goal is not
met on this machine.

**Real CT 001's sacrum (Dice 0.769) is fatty marrow.** The largest missed piece is 82 k voxels, 28% of
the sacrum, with HU median 63 (5th-95th percentile -52 to 312); one of the clicks lies at -107 HU. It
borders the truth's background over 7.5 k voxels with no cortex between, where the bench's synthetic
soft tissue is 0-60 HU, so no intensity separates them. A closing of the labels (2-6 mm) gains at most
0.03; filling enclosed holes in 3D gains nothing (the pocket is open), and in 2D slices of all three
orientations 0.04 (0.812), which would also fill the sacral canal. Its 23.8 k voxels of right innominate
labelled sacrum are a sacroiliac swap the valley term did not change. Left as they are.

## 2026-12-19, session 14: what the Hausdorff goal needs, two levers that did not move it, one click that does

No default changed; the table at the top is this session's re-run on a new machine. The atlas and the
v4 cases were rebuilt there (the cache does not travel): Dice, HD95, success and the real CTs are session
13's to the last digit; cases 002 and 026 differ (mean Hausdorff 8.55 -> 8.66 mm), all else is
identical. This machine is slower: 18.4 s wall (25.7 CPU s) per case against 13.0 (18.5) in session
13, for the same work. (`--workers 2` on a fresh machine failed before: the pool's
workers, being daemons, could not build the atlas with a pool of their own; the atlas is now built
first.)

**The budget.** Each fragment's farthest error voxel, its error piece (the connected component of the
symmetric difference that holds it) and the Hausdorff distance with that one piece corrected (dev script,
the 140 fragments of the run):

| worst error | fragments with HD > 2 mm | > 5 mm | > 10 mm | share of the summed HD |
|---|---|---|---|---|
| a swap with another bone (sacroiliac joint, symphysis) | 35 | 26 | 14 | 38% |
| a swap with a fragment of the same bone | 23 | 14 | 11 | 28% |
| a missed rim or thin plate (truth bone, segmentation background) | 29 | 15 | 5 | 20% |
| added bone (segmentation bone, truth background) | 32 | 4 | 2 | 13% |

Correcting only each fragment's worst piece would take the mean Hausdorff from 8.66 to 3.66 mm (median
4.24 -> 2.64): the swaps carry most of it, but the <= 2 mm goal also needs the rim and plate misses of
about a third of the fragments closed.

**Clicks whose 3 mm release reaches another bone.** On the 2 mm grid the release ball of some click
covers voxels of another bone's truth in 6 of the 30 cases (3, 5, 6, 12, 16, 27), four of them among the
swaps. Measured on those 6 cases (26 fragments, dev changes, not kept):

| bones stage | mean Hausdorff (mm) |
|---|---|
| default | 11.42 |
| release only to the bone a click sees: a straight segment from the click along which the CT stays within a trabecular SD (71 HU) of its ends' range (no gap or ridge between), at 1 mm; coarse starts where a block is half released | 11.47 (case_006 21: 12.7 -> 7.3; case_027 21: 34.3 -> 37.3) |
| the same, and the click's own coarse voxel dropped when its block is not half released | 12.96 |

Why not: in case_012 the 12 mL piece of the right pubis that goes to the left innominate touches it with
no gap and no ridge between (179 face contacts, 310 HU at the junction); both bones' fronts reach the
piece only through dear voxels (T 14,000 against 17,000 mm-equivalent, D2 saturated for both), and the
competition gives it to the left innominate, whose contact click's 2 mm block straddles the symphysis.
Nothing local in the image separates them there; a prior on where each bone lies would.

**With the user in the loop: one round of corrective clicks** (`--corrective`, CMF only, the 30 cases).
After the first segmentation, each connected piece of a fragment's truth that another fragment took
(1 mL or more) gets one click at its deepest voxel, labelled with the true fragment, and the case is
segmented again:

| | clicks added | Dice, mean +- SD | Hausdorff (mm) | fragments over 10 mm | success |
|---|---|---|---|---|---|
| the simulated user's clicks (table at the top) | | 0.960 +- 0.051 | 8.66 +- 10.61 (median 4.24) | 32 of 140 | 97% |
| + one round of corrective clicks | 19 in 16 cases (0.63 per case) | **0.968 +- 0.019** | 6.45 +- 7.63 (median 4.12) | 15 | **100%** |

- A click fixes most swaps: case_004 fragments 11 / 12 go from 38 / 42 mm to 5 / 3 mm, case_016's
  fragments 21 / 22 from 33 / 31 to 9 / 4 mm, and case_017's failure becomes a success (Dice 0.77 / 0.43 ->
  0.93 / 0.80).
- Some remain: case_012 fragment 11 stays at 48-50 mm with a click inside the piece, and case_019's
  fragment 11 got worse (9 -> 41 mm).
- So the study's success criterion is met with the tool used as intended, by a user who looks at the
  result and clicks once where it is wrong; the Hausdorff goal is not, even then.

**A competition term in the fragments stage** (0.5, as the bones stage has; a dev monkeypatch) on the 6
cases with same-bone swaps (4, 16, 17, 18, 24, 26; 28 fragments): mean Hausdorff 13.93 -> 15.38 mm, Dice
down in 8 of 12 changed fragments; case_017's failure stays (Dice 0.77 / 0.43). Not kept.

## 2026-12-16, session 13: where the large Hausdorff distances come from now

The default (reclaim 6 mm) on cases 0-14 of the v4 cache (70 fragments; mean Hausdorff 10.6 mm, median
4.8), the farthest error voxel of each fragment classified by what the other map holds there (dev script,
no code change):

| farthest error against | fragments with HD > 5 mm | with HD > 10 mm |
|---|---|---|
| a fragment of another bone (sacroiliac joint, symphysis) | 22 | 15 |
| background (a missed or added rim, a thin process) | 7 | 3 |
| a fragment of the same bone | 4 | 1 |

Fragments whose worst error is a swap with another bone carry 68% of the summed Hausdorff distance. The
swapped pieces are 0.2-22 mL of bone (the farthest voxel at 560-1520 HU) at a sacroiliac joint (cases 2,
3, 5, 6, 8, 11, 12, 13, 14) or at the symphysis (3, 4, 6, 10, 12), placed by the bones stage on its 2 mm grid, beyond the
reach of the fine level (one coarse voxel, plus `fragment_band` within a bone). Examples: case_004, 15 mL of
the right pubis (the right innominate's one click is 149 mm away, the left innominate's nearest 82 mm)
went to the left innominate across a visible symphysis gap (3 mm, median 72 HU); case_002, 11 mL of the
left ilium went to the sacrum at a sacroiliac joint whose bones touch (408 face contacts), 5 mm from a
contact click of the ilium. Reassigning the pieces of a label that D1's bone does not connect to its
seeded piece (to the label whose bone they touch) moved nothing: the pieces are bone-connected to the
label that took them. What would reach them: a bones stage that sees 1 mm gaps (`bone_fine_barriers`,
session 8: Hausdorff 14.5 -> 13.1 mm, but real 001 lost its bones), or a prior on where each bone is (the
atlas registered to the CT). Re-measured today, fine barriers on real 001: the sacrum takes 85% of the right
innominate (Dice 1: 0.462, 21: 0.078; real 002 unchanged), through the sacrum's dense clicks (712, 499 HU),
not its fatty-marrow one; the innominate has a single click (345 HU). Taking the dearest fine cost only in
blocks holding both bone-like and tissue-like voxels (a gap or a surface; texture inside bone keeps the
block-mean cost; a dev monkeypatch) changed nothing (1: 0.467, 21: 0.106). So it is not the texture, as
session 8 guessed, but the click (below).

**Then built: every click released, and the fine barriers on.** Why the fine barriers broke real 001:
at the CT's resolution its right innominate's only click (345 HU, on the steep edge of the cortex) reached
one voxel within T < 80 mm, so the sacrum took the bone, at 1 mm (`coarse_mm=1`: 1: 0.493, 21: 0.130) as
with the fine barriers; the 2 mm block mean had smoothed that edge away. The bones stage's release
(`bone_seed_release_mm`, 3 mm), which let a click on dense cortex start from the bone around it, now
does so for every click (`seed_distances` with `release_mm`); test: a click on the wall of a fatty-marrow
pocket reaches the bone beyond it as cheaply as a click 2 mm deeper, and without release pays more than
twice as much. With that, `bone_fine_barriers` is on by default. The same 30 cases and seeds:

| | session 12 | release every click + fine barriers (default) |
|---|---|---|
| Dice, simulated, mean +- SD | 0.955 +- 0.054 | **0.960 +- 0.051** |
| Hausdorff, simulated (mm) | 11.2 +- 13.2 | **8.6 +- 10.6** (median per fragment 5.0 -> 4.2; over 10 mm: 46 -> 31 of 140) |
| HD95 (mm) | 2.58 +- 4.92 | **1.88 +- 4.00** |
| fragments better / worse (Hausdorff by 0.5 mm; Dice by 0.005) | | 44 / 7; 29 / 0 |
| success | 97% | 97% (case_017's within-bone contact) |
| real CTs, mean; min | 0.934; 0.770 | 0.930; 0.769 (001: 0.769, 0.906, 0.968, 0.905; 002: 0.933, 0.974, 0.968, 0.973, 0.978) |
| real CTs with the annotators' 3 mm rim | 0.956; 0.793 | 0.953; 0.792 |
| time per case, wall (CPU) s | 14.5 (19.7) | 13.0 (18.5) (the D1 reuse of session 12's last commit included) |

Largest gains: case_003 fragment 22 (Hausdorff 47.8 -> 11.4 mm, Dice 0.795 -> 0.919), case_004 21 (30.2
-> 2.2), case_014 11 (70.3 -> 38.4). Worst: case_023 21 (32.3 -> 38.7), case_006 1 (6.7 -> 8.8). On the
real CTs 001's left innominate lost 0.025 (0.931 -> 0.906); the rest moved by 0.006 or less. On cases 0-14
(the table of the diagnosis above) the mean Hausdorff went from 10.6 to 7.2 mm. On those cases, against
the new default: a release of 5 mm instead of 3 gives 7.20 mm (5 fragments better, 3 worse), a bones
competition of 1.0 instead of 0.5 gives 7.28 (1 / 3), Dice unchanged in both; neither is the lever for the
swaps that remain.

## 2026-12-16, session 12: thin bone taken back after the solve (reclaim_mm = 6)

Where the Hausdorff distance comes from (cases 0-3, CMF, the farthest error voxel of each fragment): for
most fragments a miss of the segmentation, 3-8 mm from its surface, in voxels of 180-600 HU that the truth
holds and the segmentation calls background, in pieces of a few voxels: thin plates and tips of bone
(a 1-2 voxel wing) that the regulariser shaves off, since a plate thinner than about 2 mm costs more
boundary than its data term pays. Large swaps between touching fragments (6-13 mL) set it in the others
(cases 2 and 3).

So each label now takes back, after the solve, the background voxels that D1 (with the partial-volume rule)
calls bone and that it alone reaches through such voxels within `reclaim_mm` (`grow_rim`, the mechanism of
`rim_mm` with the stricter bone test). On the saved predictions of cases 0-2, 4 mm took the fragments'
Hausdorff from 5.4-8.2 to 3.0-4.5 mm, 10 mm to 1.7-2.2 mm, but let the sacrum grow (3.0 -> 5.1 mm); 6 mm is
the default. Test: a plate 2.4 mm thick standing 8 mm out of a fragment is 12% kept without, 100% with.

The same 30 cases (v4), CMF, the bench run with `--option reclaim_mm=6.0` (its timing on a loaded machine;
interleaved on cases 0-3: 11.3 s without, 12.7 s with, the step itself 0.9-1.2 s):

| | before (session 11) | reclaim 6 mm |
|---|---|---|
| Dice, simulated, mean +- SD | 0.952 +- 0.055 | 0.955 +- 0.054 |
| Hausdorff, simulated (mm) | 12.2 +- 12.9 | 11.2 +- 13.2 |
| ... median per fragment; share <= 2 mm | 7.0; 6% | 5.1; 14% |
| HD95 (mm) | 2.62 +- 4.88 | 2.58 +- 4.92 |
| fragments better / worse (Hausdorff, of 140) | | 61 / 28 |
| fragments better / worse (Dice) | | 89 / 6 |
| success | 97% | 97% (case_017's within-bone contact) |
| real CTs, mean; min | 0.914; 0.723 | **0.934; 0.770** |
| real CTs with the annotators' 3 mm rim | 0.947; 0.764 | 0.956; 0.793 |

Real 001: 0.770, 0.931, 0.974, 0.902 (was 0.723, 0.907, 0.962, 0.881); real 002: 0.934, 0.974, 0.968,
0.973, 0.978 (was 0.909, 0.966, 0.947, 0.962, 0.973). The table at the top is the re-run with the new
default.

## 2026-12-16, session 11: moved fragments carry their rim, not their neighbour (cache v4)

The simulator used to paste a moved fragment with its mask dilated by one voxel and blurred. That paste
carried whatever the CT held around the fragment, and at a fracture surface this is the neighbouring
fragment's bone. Where two fragments ended up within about a voxel, the truth's one-voxel background line
between them held bone HU (diagnosis 1 below). Now `fracture.carried` moves a fragment with its own voxels
and its partial-volume rim (unlabelled face-neighbours touching no other bone), nothing of its neighbours.
Registration notes, session 11, give the reason and a test. Every cached case changed, hence
segmentation-bench-v4.

The table at the top is this session's run: cache v4, the same 30 subjects, categories and seed clicks,
CMF defaults unchanged. The machine ran nothing else (its 2 workers simulated the cases first).

| cases | Dice mean +- SD | Hausdorff mm | HD95 mm | success | wall (CPU) s |
|---|---|---|---|---|---|
| v3 (session 9's table) | 0.939 +- 0.079 | 14.5 +- 16.1 | 4.6 +- 10.2 | 93% | 15.8 (17.8), loaded |
| v4 (this session) | 0.952 +- 0.055 | 12.2 +- 12.9 | 2.6 +- 4.9 | 97% | 12.1 (17.0) |

The failure left is case_017 (bilateral-2): fragments 11 / 12 (0.78 / 0.42), two fragments of one
innominate pressed together, the known within-bone contact. The real CTs are unchanged (the simulator does
not touch them): 0.914 mean, 0.723 min; with the annotators' 3 mm rim, 0.947 and 0.764.

## 2026-12-15, session 9: real CTs, the partial-volume rule, and the annotators' rim

Where real CT 001 loses Dice (default options, the bench's seeds): its sacrum misses 82 mL (of 215) to
background, median 92 HU (fatty marrow, bone probability ~0); but its innominates miss a 1-3 mm shell over
the whole bone (fragment 11: 34 mL in one piece, 21: 44 mL; median 196-219 HU, bone probability 0.99-1.0,
median depth 2.6-2.7 mm inside the annotation). That shell is the partial-volume rule at work
(`partial_volume_occupancy`): the data set's annotators include the rim voxels between cortex and tissue,
the rule (and the simulator's labels) count a surface voxel as bone only if it is at least half bone. Real
CTs, CMF Dice per fragment (001: 1, 11, 12, 21; 002: 1, 11, 12, 13, 21), idle machine:

| partial-volume rule | real 001 | real 002 | mean; min |
|---|---|---|---|
| occupancy 0.5 (default) | 0.723, 0.907, 0.962, 0.881 | 0.909, 0.966, 0.947, 0.962, 0.973 | 0.914; 0.723 |
| occupancy 0.3 | 0.743, 0.940, 0.972, 0.903 | 0.755, 0.986, 0.978, 0.976, 0.836 | 0.899; 0.743 |
| occupancy 0.15 | 0.751, 0.963, 0.976, 0.920 | 0.759, 0.992, 0.986, 0.978, 0.841 | 0.907; 0.751 |
| off | 0.752, 0.964, 0.977, 0.930 | 0.759, 0.992, 0.986, 0.979, 0.841 | 0.909; 0.752 |
| only in gaps narrower than 3 or 5 mm between dense cortices (a dev variant) | as off | as off | 0.909; 0.752 |

Without the rule 7 of the 9 fragments gain (to 0.93-0.99), but real 002's bones stage gives 71.5 mL of the
right innominate (one click) to the sacrum (two clicks) across the sacroiliac joint, which the trimmed rim
had kept apart. Restricting the rule to voxels with cortex above the rule's threshold (cortical mean - 1 SD
of the shipped model) on both sides within 3-5 mm behaves as no rule at all: at that joint the rule does
not act through such a gap (or the real cortex there is below the threshold). Next: keep the annotators' rim at free
surfaces while the bones stage still sees the sacroiliac joint (the joint's cost on the 2 mm grid).

Done so, as an option: `rim_mm` (`segment --rim MM`), off by default. After the segmentation each label
takes the background voxels that the intensity model calls bone (before the partial-volume rule) and
that it reaches through such voxels within `rim_mm`, unless another label reaches them too (so a joint
gap or fracture cleft stays open). It is a label convention, not a better segmentation: on simulated
cases, whose labels hold the voxels at least half bone, it costs Dice (10 cases, 0, 3, ..., 27, CMF:
0.958 -> 0.901, success 100% both, HD95 2.4 -> 3.1 mm); on the real CTs, whose annotators count the rim:

| rim | real 001 (1, 11, 12, 21) | real 002 (1, 11, 12, 13, 21) | mean; min |
|---|---|---|---|
| off (default) | 0.723, 0.907, 0.962, 0.881 | 0.909, 0.966, 0.947, 0.962, 0.973 | 0.914; 0.723 |
| 2 mm | 0.757, 0.939, 0.985, 0.911 | 0.940, 0.995, 0.995, 0.985, 0.998 | 0.945; 0.757 |
| 3 mm (the table's "annotators' convention" row) | 0.764, 0.943, 0.987, 0.914 | 0.942, 0.996, 0.996, 0.985, 0.998 | 0.947; 0.764 |

What is left on the real CTs is 001's fatty sacral marrow (0.76) and its right innominate (0.91).
Measured and not adopted (a dev monkeypatch of `fill_cavities`): fatty marrow taken in as the background
voxels that one label brackets within 30 mm along two of the three axes. Real CTs 0.914 -> 0.922 (with
the 3 mm rim 0.947 -> 0.951, min 0.764 -> 0.787: 001's sacrum 0.76 -> 0.79), simulated 10 cases 0.958 ->
0.955 (HD95 2.4 -> 2.5 mm): too little for a new default. Along all three axes (15 or 30 mm) it left
001's sacrum where it was (0.72-0.74): the missed marrow is not bracketed by cortex.

The table at the top is this session's re-run (same cache v3, same seeds): every accuracy figure is
session 8's to the last digit; its times ran beside the leave-one-out study and the template bench
(load 3.3-4.0): 15.8 s wall (17.8 CPU) per case, against 11.0 (15.0) on the idle machine in session 8.

## 2026-12-15, session 8: clicks along contacts, and vacated gaps filled with soft tissue

The table at the top is this session's run: cache v3, 30 cases (10 per category), idle machine, 2 cores.

**Why the Hausdorff distance stays high where Dice is good.** In the 40 registration-bench cases of
session 7, fragments with Dice > 0.9 still had a median Hausdorff distance of 5.2 mm (10% over 27 mm).
The farthest misassigned pieces of 12 such cases fall into four kinds:
- The two innominates confused where a dislocated fragment presses on the other pubis at the symphysis
  (6-20 mL; cases 1, 18, 27, 30). There the gap is closed (up to 221 face contacts) or filled by
  partial-volume voxels of 300-400 HU.
- A 150-250 HU smear that CMF took for bone, left where a fragment moved away from a bone that stays
  (6-12 mL; cases 21, 27, 30). This was a simulator artefact: the gap was inpainted from every voxel
  around it, the still bone's included.
- Two fragments of one bone that touch (cases 9, 26). This is the known within-bone contact failure.
- A thin dense process lost to background (case 25, a 0.6 mL piece joined to its fragment by a neck
  that the coarse grid does not see). `keep_seeded_components` with 26- instead of 6-connectivity did not
  change it: the piece is 21 mm from its fragment in the labels.

**Measured and not adopted: fine barriers in the bones stage** (option `bone_fine_barriers`, off). The
bones stage's coarse geodesic (2 mm) takes its local cost from the block-mean CT, in which a 1 mm joint
gap or the ridge where a dislocated pubis presses on the other nearly vanishes. With the option each
coarse voxel takes the dearest local cost of its fine voxels (block maximum of the fine exponent); the
fragments stage is unchanged (there a ridge must not trap a front). Tested on a 1 mm gap between two
trabecular blocks: crossing it on the 2 mm grid costs 3.7 x more. The 40 registration-bench cases (v2),
CMF:

| bones stage | Dice mean +- SD | success | Hausdorff mm, mean (median) | HD95 mm, mean (median) | wall s |
|---|---|---|---|---|---|
| block-mean costs (default) | 0.941 +- 0.076 | 90.0% | 14.3 (6.0) | 4.8 (1.0) | (shared machine) |
| fine barriers | 0.944 +- 0.075 | 90.0% | 12.6 (5.0) | 4.3 (1.0) | 11.7 |

Hausdorff drops where the bones met: case 18 (11: 30 -> 6 mm), 30 (11: 61 -> 27; 21: 50 -> 20), 34
(21: 51 -> 17), 7 (21: 45 -> 10), 33 (sacrum 18 -> 4.6); case 19's fragment 12 0.75 -> 0.91. The 30-case
bench with the option: Dice 0.941 +- 0.079, Hausdorff 13.1 +- 16.2 mm, HD95 4.5, success 93%, 13.2 s
(18.3 CPU) per case, against 0.939 / 14.5 / 4.6 / 93% / 11.0 s (15.0) without. But real CT 001 lost its
sacrum and right innominate (1: 0.723 -> 0.426, 21: 0.881 -> 0.076; real mean 0.914 -> 0.784), so it stays
off. Not diagnosed: a guess is that the maximum over a block of the noisier real bone's texture slows
every front alike, and a single click in fatty marrow then loses its bone. A block percentile instead of
the maximum (a dev monkeypatch, real CTs only): the 75th percentile breaks real 001 too (1: 0.444, 21:
0.156); the median leaves it near the default (1: 0.696, 11: 0.898, 12: 0.957, 21: 0.859, against 0.723 /
0.907 / 0.962 / 0.881); real 002 is the same under all three. So real 001's bones balance on a knife's
edge, and its sacrum (the click in fatty marrow) wants fixing before this lever is tried again.

**Simulator changes.** Every cached case changed, hence the cache versions (segmentation-bench-v3,
registration-bench-v2).
- A vacated gap is inpainted from the soft tissue around it only; the bones and their 2-voxel
  partial-volume rim are excluded. In case 27, the voxels that were 150-250 HU now have a median of 42 HU.
- The simulated user clicks along a contact. Seeds are added just inside each contact patch (>= 20
  voxels within 1.5 mm of another fragment) by a greedy cover, until 90% of the patch is within 15 mm of
  a click. Before, there was one click per patch, unless one was within 10 mm of it. This gives 10.0 ->
  10.4 clicks per case.

The 40 registration-bench cases (unilateral-2 and -3), CMF defaults:

| cases | Dice mean +- SD | success | Hausdorff mm, mean (median) | HD95 mm, mean (median) |
|---|---|---|---|---|
| v1 (session 7; one contact click per patch, smeared gaps) | 0.930 +- 0.094 | 87.5% | 15.5 (7.5) | 5.4 (1.0) |
| v2 (this session) | 0.941 +- 0.076 | 90.0% | 14.3 (6.0) | 4.8 (1.0) |

Fixed: case 036 (22: 0.32 -> 0.79). Gained more than 0.05: 004, 005, 011, 015, 018, 025, 035. Lost more
than 0.05: 009 (11 / 12: 0.87 / 0.91 -> 0.80 / 0.80) and 032 (11 / 12: 0.87 / 0.88 -> 0.76 / 0.80).
Still failing: 001, 002, 013, 039.

Real CTs: the new contact clicks take 001 from 1: 0.726, 11: 0.793, 12: 0.239, 21: 0.884 (session 7) to
1: 0.723, 11: 0.907, 12: 0.962, 21: 0.881. The mean per fragment over both CTs goes from 0.819 to 0.914.
The sacrum of 001 (fatty marrow, a click at -107 HU) is what remains.

Measured and not adopted:
- **Denser contact clicks** (15 -> 10 mm). This was estimated on 39 of the v2 cases by adding the 10 mm
  cover's clicks to the cases' own (10.4 -> 14.5 clicks per case). Dice 0.943 -> 0.947, success 92.3%
  either way (fixes 002, breaks 026), Hausdorff 14.3 -> 12.8 mm. 40% more clicks for little gain.
- **The bones stage on a full-resolution geodesic** (fast marching at the CT's grid without a stop, the
  coarse costs its block means), 4 cases with symphysis or sacroiliac confusion, before the fine
  barriers. Hausdorff 45 -> 2.2 mm (case 1, fragment 11), 17.5 -> 2.8 (27, sacrum), 48 -> 23 (30, 21),
  but 43 -> 56 (18, 21). The geodesic takes 9-13 s instead of about 2, so the case takes 17-25 s, over
  the 20 s goal.

## 2026-12-15, session 7: bones first, then each bone's fragments

The session-6 finding was that the geodesic's window must depend on the pair of labels that meet: the
dense ridge where two bones press together has to be a barrier, a contact inside one bone must not be.
`cmf_segment_array` now solves in two stages when the seeds name fragments of more than one bone and
one bone is broken: (1) the bones (each seeded with all its fragments' seeds; PENGWIN decades) under
the wide window, a click on dense cortex starting its front from the bone within 3 mm, plus a competition
term `0.5 * (1 - exp(-(T_n - T_min) / L))` so the nearer bone stays preferred where D2 has saturated;
(2) each broken bone's fragments inside that bone alone (the CT outside set to soft tissue) under the flat
window (top at the trabecular mean). Option `bones_first=False` gives the one-stage solve of before.

40 simulated cases of the registration bench (`bench_registration.py`'s cases: unilateral-2 and -3, the
simulator's seeds), `segment(ct, seeds)` with default options and `metrics.dice` per fragment, one case at a
time on an idle machine, 2 cores:

| variant | Dice mean over fragments | success (every fragment > 0.70) | wall s per case |
|---|---|---|---|
| one stage (session 6 default) | 0.916 | 85% | 11.3 |
| competition term 0.5 on all labels, one stage | 0.900 | 72% | 16.1 |
| bones first, no competition | 0.931 | 85% | 13.7 |
| **bones first + competition between bones (new default)** | **0.930** | **87.5%** (35 / 40) | **12.1** |
| goal | >= 0.95 | >= 99% | <= 20 |

The default re-run with Hausdorff distances (same labels, Dice identical per fragment; idle machine): Dice
0.930 +- 0.094 (median 0.959), Hausdorff 15.5 +- 19.3 mm (median 7.5), HD95 5.4 +- 13.2 mm (median 1.0),
wall 11.0 +- 1.8 s per case. Study CMF: Hausdorff 2.7 +- 1.7 mm; goal <= 2.0 mm: not met (the failing
fragments' misassigned regions give Hausdorff distances of 40-90 mm).

- Fixed: cases 019 (sacrum 0.00 -> 0.89), 023 (fragment 13 0.00 -> 0.92), 002 (fragment 12 0.00 -> 0.69,
  still short of 0.70), 031, 005, 006 (sacrum 0.88-0.93 -> 0.97-0.98). No sacrum is lost in the 40 cases.
- Broken: case 013 (fragments 21 / 22 0.96 -> 0.60 / 0.47) and 036 (22: 0.63 -> 0.32): the flat window
  inside the bone, where the old rule had kept the wide one.
- Failing now: 001, 002, 013, 036, 039 - every one two fragments of one innominate pressed together
  (contacts of 160-600 voxels within 1.5 mm). Within a bone the image has no cue at such a contact:
  the geodesic Voronoi partition is 22-49% wrong there whatever the local cost (tried: the current one,
  a 2 mm gradient, a cost from P(bone), a gradient excess over the texture level), so a competition term
  pulls toward a wrong partition (the second row) and without it the regulariser chooses. What would
  help: more clicks along a large contact (the simulated user puts one seed per contact patch), or a
  shape cue (fracture surfaces are smooth, the cortex shell is cut where the fragment ends).
- The competition term applies between bones only, where the geodesic is a reliable cue (bone-level
  Voronoi 0-19% wrong under the wide window; 56% for case 019 under the flat one).

Real CTs (`../shared/data/pelvic-fracture-ct`, the simulator's seed protocol), CMF:

| case | one stage (session 6) | bones first, no competition | bones first + competition (default) | wall s |
|---|---|---|---|---|
| 001 | 1: 0.621, 11: 0.936, 12: 0.297, 21: 0.914 | 1: 0.000, 11: 0.924, 12: 0.879, 21: 0.770 | 1: 0.726, 11: 0.793, 12: 0.239, 21: 0.884 | 28.1 |
| 002 | 1: 0.898, 11: 0.969, 12: 0.957, 13: 0.967, 21: 0.974 | 1: 0.898, 11: 0.966, 12: 0.948, 13: 0.963, 21: 0.974 | 1: 0.903, 11: 0.965, 12: 0.947, 13: 0.961, 21: 0.972 | 25.4 |

Real 001 stays the hard case: without the competition term its sacrum is lost in the bones stage (the
shrinking bias: a seed ball is a cheaper cut than the sacroiliac joints); with it the sacrum improves but
its left innominate's fragments 11 / 12 split worse. Mean Dice per fragment over both CTs 0.816 -> 0.819.
The 30-case table at the top (with Hausdorff distances) was not re-run this session.

Also fixed: `metrics.evaluate(truth, segment(...).labels)` read freed memory (the array views outlived
the last reference to the image, so a temporary result scored Dice 0); it now copies the arrays.

Region-grow baseline on the real CTs: it failed outright (its sacrum label empty, every fragment scored 0)
because its min-cut starts from each fragment's first seed, and real 001's first sacrum click lies in fatty
marrow at -107 HU, outside the grown bone. The cut now starts from each fragment's first seed inside the
bone. Region-grow, real CTs (seconds wall on an idle machine):

| case | region-grow Dice per fragment | wall s |
|---|---|---|
| 001 | 1: 0.599, 11: 0.506, 12: 0.561, 21: 0.925 | 7.4 |
| 002 | 1: 0.871, 11: 0.583, 12: 1.000, 13: 0.336, 21: 1.000 | 6.9 |

Measured and not adopted: the fragments stage under the wide window with the 3 mm release (as the bones
stage) instead of the flat one, 39 of the 40 cases: Dice 0.932 -> 0.915, success 89% -> 84% (fixes 013 and
036, loses whole fragments in 001, 003, 023, 030).
The competition term between one bone's fragments too (weight 0.15 in the fragments stage), 40 cases:
Dice 0.923, success 77% (fragments pulled toward the wrong geodesic Voronoi partition in 006, 021, 033).
Not adopted. Nor was a slice-wise hole filling of each label (axial, or all three planes): real 001's sacrum
0.726 -> 0.736, mean per fragment over both real CTs +0.005, simulated cases unchanged; the marrow it
loses to background (80 of 215 mL) is not enclosed in any plane.

More clicks along large contacts (a measurement of the seed protocol, not a change to it): the same 40 cases
with extra seeds for each fragment that touches another fragment of its bone over >= 20 voxels (within
1.5 mm): inner voxels (>= 2 mm deep, within 4 mm of the contact), chosen farthest-point until every such
voxel is within 15 mm of a seed of that fragment - a user clicking "at the boundaries of the fragments"
(study section 3.1) every 1.5 cm. 10.0 -> 13.1 clicks per case:

| clicks | Dice mean | success | wall s |
|---|---|---|---|
| the simulator's (one per contact patch) | 0.930 | 87.5% | 12.1 |
| + along large contacts, every 15 mm | 0.944 | 95.0% | 10.6 |

Fixed 002, 013, 036, 039; 001 reaches 0.69 (21); 009 breaks (13: 0.88 -> 0.69). The within-bone failures
are a matter of where the clicks are: the simulated user (`fracture.place_seeds`, one seed per contact
patch) is sparser than the study's instructions. Changing it changes every cached case (cache version)
and the benchmark protocol; both protocols should then be reported.

## 2026-12-15, session 6: the max-flow iterations compiled

Profile of one simulated case (case_001 unilateral-3 of the registration bench, idle machine): 12.2 of 20.5 s
in `continuous_max_flow`, 7.1 s of it in five scipy sparse products per iteration, the rest in numpy passes.
The iterations are now one numba loop over label-nodes, edges and voxels, parallel over the cores; the band
graph holds edge and adjacency arrays instead of sparse matrices. The labels are the same (u within 6e-7 on
a random band; Dice identical to four decimals on every case below).

| cases (idle machine, 2 cores) | before: wall s (CPU s) | after: wall s (CPU s) | max-flow before / after s |
|---|---|---|---|
| 7 simulated cases of the registration bench (0, 2, 3, 5-8) | 17.5 +- 2.2 (18.3) | 11.4 +- 1.4 (16.8) | 13.9 / 8.1 |
| real 001 (the seeds of the table above) | 71.2 (42.5), a loaded machine | 29.9 (41.0) | |
| real 002 | 58.9 (36.6), a loaded machine | 23.7 (33.8) | |

An eighth simulated case (004) ran beside another job and is left out. The 30-case table at the top was not
re-run: the labels do not change, only the time (goal <= 20 s per case: simulated cases now 11.4 s).

Measured and not adopted (session 6): when a seed lies on dense cortex above the geodesic's window, the window
narrows to the trabecular mean for every label (so the dense ridge of a contact stops being a barrier). A
variant kept the wide window and let such a seed's front start from the bone-like voxels within 3 mm inside
the window. On the 40 cases of the registration bench (ground-truth seeds of the simulator, idle machine):

| dense seeds | Dice mean over fragments | success (every fragment > 0.70) | wall s |
|---|---|---|---|
| narrow the window (unchanged) | 0.916 | 85% | 11.3 |
| released within 3 mm, wide window | 0.908 | 80% | 11.8 |

The sacrum gains where it had leaked (case 019: 0.00 -> 0.98, 031: 0.88 -> 0.98, 005: 0.91 -> 0.98) and
cases 019 and 036 succeed, but fragments of one innominate lose to each other (024: 0.89 / 0.90 -> 0.52 /
0.49; 030: fragment 12 0.95 -> 0.00; 001 loses fragment 23). The two uses of the window pull apart: the
sacroiliac joint needs its dense ridge seen, fractures inside an innominate need it flat. A window per
pair of labels (wide between bones, narrow within a bone) would follow from this. Its simplest form was
tried: the wide window (with the 3 mm release) for the sacrum's front only, the old rule for the
innominates' fragments. Worse: Dice 0.859, success 65%, the sacrum 0.949 -> 0.754 on average, lost wholly
in 9 of the 40 cases (its slower front then loses the sacrum to the innominates' fronts, which cross
the flat ridge). The windows have to match where two fronts meet, so it is the arrival times that would
need a per-pair barrier, not the fronts' speeds.


## 2026-12-15: real CTs with the simulator's seed protocol

Command: `python3 benchmarks/bench_segmentation.py --real-only --methods cmf,region-grow` (2 cores, beside the
leave-one-out study: load 3.6-4.1, so wall seconds are pessimistic). The real CTs' seeds now come from
`fracture.place_seeds` as the simulated cases' do (a random voxel at least 4 mm deep, 2-3 spread seeds in a
large fragment of a fractured bone, plus a seed near each contact with a touching fragment) instead of the
deepest voxel first. The simulated cases were not re-run (the leave-one-out study in `results/study/`
measures CMF on them with the same protocol).

| case | method | wall s | CPU s | success | Dice per fragment | HD95 per fragment (mm) |
|---|---|---|---|---|---|---|
| real 001 | cmf | 71.2 | 42.5 | no | 1: 0.621, 11: 0.936, 12: 0.297, 21: 0.914 | 1: 25.1, 11: 3.4, 12: 70.1, 21: 5.0 |
| real 001 | region-grow | 11.8 | 7.7 | no | 1: 0.000, 11: 0.000, 12: 0.000, 21: 0.000 | 1: inf, 11: inf, 12: inf, 21: inf (error: label 1 came out empty (its seeds lie in no bone-like region); nothing written) |
| real 001 | cmf, masked-CT options | 82.5 | 51.2 | no | 1: 0.611, 11: 0.990, 12: 0.302, 21: 0.955 | 1: 26.6, 11: 0.9, 12: 69.9, 21: 4.6 |
| real 002 | cmf | 58.9 | 36.6 | yes | 1: 0.898, 11: 0.969, 12: 0.957, 13: 0.967, 21: 0.974 | 1: 3.6, 11: 0.7, 12: 0.8, 13: 1.8, 21: 0.7 |
| real 002 | region-grow | 16.6 | 8.9 | no | 1: 0.000, 11: 0.000, 12: 0.000, 13: 0.000, 21: 0.000 | 1: inf, 11: inf, 12: inf, 13: inf, 21: inf (error: label 1 came out empty (its seeds lie in no bone-like region); nothing written) |
| real 002 | cmf, masked-CT options | 90.1 | 55.1 | yes | 1: 0.899, 11: 0.991, 12: 0.987, 13: 0.978, 21: 0.995 | 1: 4.4, 11: 0.7, 12: 0.7, 13: 1.8, 21: 0.7 |

CMF Dice per fragment over both CTs: mean 0.837, min 0.297 (0.886 / 0.652 with the previous seeds); with
the masked-CT options 0.857 / 0.302. Case 002 improved (fragment 13 0.886 -> 0.967, sacrum 0.852 -> 0.898);
case 001's fragment 12 fell from 0.876 to 0.297: CMF is sensitive to where the seeds land. The
region-grow baseline fails outright with these seeds: its sacrum label comes out empty on both CTs
(the segmentation's own error, so every fragment scores 0; not diagnosed further - with the
deepest-voxel seeds it reached 0.743 / 0.484).


## Sessions 2-4: diagnosis of the first 30-case run (CMF Dice 0.897, success 70%)

### What the failures are (diagnosis)

Every failure is a whole region of one fragment given to a touching neighbour (Hausdorff 40-140 mm),
never a boundary off by a voxel. Measured on the failing cases of the previous run (004, 012, 024):

1. **The fragments touch where the image shows no gap.** The simulator pastes each moved fragment with a
   soft edge, so where two fragments come within ~1 mm the one-voxel "background" line between them in
   the truth has bone HU (465-1030 HU in case 024). Case 024: fragments 11 and 12 share only 7 voxels
   within 1.5 mm, yet 80 k voxels of 11 went to 12. The sacro-iliac joint and the symphysis behave alike.
2. **The gradient-weighted geodesic cannot see such a contact.** With I_w clipped at the trabecular mean
   the contact ridge is flat: 12's arrival time rises only 34 -> 44 mm crossing into 11, while 11's own
   seeds are ~127 mm away. The geodesic Voronoi partition (nearest seed by T) was already wrong on the
   coarse grid and equally wrong at full resolution (case 024: 77 k voxels of 11 nearer 12's seeds;
   case 004: 23 k of 11 and 32 k of 12 swapped), so a finer geodesic does not help (tried:
   geodesic stage 1.2 -> 9-11 s, Dice unchanged to 0.02 on 004, 012, 024).
3. **The solver kept the Voronoi partition**, for two reasons: (a) a fragment only competed where its T
   was within 50 mm of the nearest fragment's, so in the far part of its own bone (T_11 - T_12 = 59 mm
   in case 024) the rightful fragment was no candidate at all; (b) where it is a candidate the energy
   hardly prefers the truth: with D2 saturating at L = 20 mm both fragments cost ~beta far from the
   seeds, and g in [1, 2] makes a cut on an edge only half the price of one through bone. Case 004 on a
   4 mm grid, solved to convergence from the truth and from the Voronoi start: final energies 8.3441e6
   and 8.3431e6 - the wrong partition is as good as the truth under Eq. (1) with these terms.
4. Shorter L (6-12 mm) lets the regulariser place the cut (fixed 012 and 024) but brings the min-cut
   shrinking bias: the cheapest cut is a small ball round a single seed, and whole sacra were lost
   (cases 010, 014: Dice 0.000). Not adopted.

### What changed

- Every fragment competes wherever its front arrives (`contest_margin_mm` now unlimited; it was 50 mm).
- The geodesic's window reaches the contact ridge: I_w clipped to [soft-tissue mean, trabecular mean +
  2 SD] (`distance_window_sd` = 2), so climbing onto the dense line where fragments press together
  costs like crossing a gap. Measured on the coarse geodesic Voronoi, worst wrong fraction per case
  (cases 004, 012, 024, 000, 010, 014, 017, 019): 0.47, 0.40, 0.47, 0.29, 0.41, 0.63, 0.45, 0.28 before,
  0.19, 0.13, 0.08, 0.007, 0.07, 0.37, 0.16, 0.21 after. If a seed lies above the window's top (a click
  on dense cortex) the window falls back to the trabecular mean, as its own front could not leave it
  (the unit phantom lost its fragment 12 entirely without this rule).
- Net effect on the 30 cases: 4 cases fixed (012, 014, 024, 025), 4 broken (003, 007, 022, 029):
  a fragment whose seed is 4 mm deep in a thin or dense part of bone now pays to leave the cortex /
  trabecular step the window no longer flattens, and loses to its neighbour (case 003: fragment 22's
  Voronoi error 0.16 -> 0.91; in 003 and 007 fragment 22 comes out with Dice 0.000). Mean Dice
  +0.008, mean Hausdorff -4.9 mm, median per-category Hausdorff 17 -> 4 mm (unilateral-2), success
  unchanged, CPU time up (the coarse level now solves every fragment over the whole bone).

### What remains

- The model itself (Eq. 1 with this D1, D2 and g) does not separate fragments that touch without an
  image gap: fixing it needs a cue the geodesic distance lacks (e.g. a boundary term that sees necks,
  or more seeds at the contact, which the study recommends for connected fragments but the simulated
  clicks do not do), or seed-local windows that keep the contact ridge dear without trapping a seed
  near cortex.
- Time: 21 CPU s per case; the fine max-flow band (0.8 M voxels, 1.6 M label nodes) and the now global
  coarse level dominate.
- Region-grow baseline unchanged (0.68 Dice vs the study's 0.90): its graph cut uses one seed per
  fragment (Fornaro et al.), and its bone mask leaks at the same contacts.
"""

def case_folder() -> Path:
    return cache_dir() / "segmentation-bench-v5"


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
        builtin_atlas()  # generated here if missing: pool workers are daemons and cannot start its own pool
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return [Path(p) for p in pool.map(_make_case, range(count))]
    return [Path(_make_case(k)) for k in range(count)]


def real_cases(draw: int = BENCH_SEED) -> list[dict]:
    """The real fracture CTs as composed volumes: ``{"name", "ct", "labels", "seeds", "fractured"}``; ``draw``
    seeds the soft tissue and the clicks."""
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
        rng = np.random.default_rng([draw, int(name)])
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


# What --methods can name: the segment() method and its options. The study's baseline cuts the fragments
# apart from one seed each; the second variant gives it every click that CMF gets.
METHODS = {"cmf": ("cmf", {}), "region-grow": ("region-grow", {}),
           "region-grow-every-click": ("region-grow", {"one_seed": False})}

# The real CTs' annotators count the partial-volume rim as bone; the simulator's labels and the CMF's
# partial-volume rule hold the voxels at least half bone. This variant takes the rim back (rim_mm).
ANNOTATION_OPTIONS = {"rim_mm": 3.0}


def run_case(ct: sitk.Image, truth: sitk.Image, seeds: dict, method: str, save=None,
             **options) -> tuple[dict, sitk.Image]:
    """Segment one case: (record of per-fragment metrics and seconds (wall and CPU of this process), the
    label map); with ``save`` (a path), the label map is written there."""
    from fracture_reduction.logic.errors import InputError
    from fracture_reduction.logic.segmentation import segment
    wall, cpu = time.perf_counter(), time.process_time()
    error, warnings = None, []
    try:
        result = segment(ct, seeds, method, **options)
        labels, stages, warnings = result.labels, result.seconds, result.info["warnings"]
    except InputError as failure:  # e.g. a label that comes out empty: the case fails, every fragment scores 0
        error, stages = str(failure), {}
        labels = sitk.Image(truth.GetSize(), sitk.sitkUInt8)
        labels.CopyInformation(truth)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    if save is not None and error is None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        io.write_image(save, labels, overwrite=True)
    scores = metrics.evaluate(truth, labels)
    # the same labels with the bones separated perfectly, and the same bone with every fragment separated
    # perfectly: the shares of the error that are the swaps between bones and the boundary's
    for prefix, groups in (("bones", bone_of_fragment), ("boundary", None)):
        separated = metrics.evaluate(truth, metrics.with_reference_labels(truth, labels, groups=groups))
        for label, fragment in scores["fragments"].items():
            fragment[f"{prefix}_dice"] = separated["fragments"][label]["dice"]
            fragment[f"{prefix}_hausdorff_mm"] = separated["fragments"][label]["hausdorff_mm"]
    return {"method": method, "wall_s": wall, "cpu_s": cpu, "stages": stages, "error": error, "warnings": warnings,
            "fragments": scores["fragments"], "success": scores["success"] and error is None}, labels


# A piece of one fragment that another took, this large or more, gets a corrective click (--corrective).
CORRECTIVE_MIN_ML = 1.0


def corrective_clicks(truth: sitk.Image, labels: sitk.Image) -> dict:
    """The clicks a user correcting ``labels`` would add, ``{label: (k, 3) LPS}``: one at the deepest
    voxel of each connected piece of a fragment's truth that another fragment took (at least
    CORRECTIVE_MIN_ML), labelled with the true fragment."""
    from scipy import ndimage
    truth_array, labels_array = sitk.GetArrayViewFromImage(truth), sitk.GetArrayViewFromImage(labels)
    spacing = np.array(truth.GetSpacing()[::-1])
    taken = (truth_array > 0) & (labels_array > 0) & (truth_array != labels_array)
    clicks = {}
    for label in np.unique(truth_array[taken]):
        pieces, _ = ndimage.label(taken & (truth_array == label))
        for number, box in enumerate(ndimage.find_objects(pieces), start=1):
            piece = pieces[box] == number
            if np.count_nonzero(piece) * spacing.prod() / 1000.0 < CORRECTIVE_MIN_ML:
                continue
            depth = ndimage.distance_transform_edt(np.pad(piece, 1), sampling=spacing)[1:-1, 1:-1, 1:-1]
            kji = np.add(np.unravel_index(np.argmax(depth), piece.shape), [b.start for b in box])
            clicks.setdefault(int(label), []).append(truth.TransformIndexToPhysicalPoint([int(i) for i in kji[::-1]]))
    return {label: np.array(points) for label, points in clicks.items()}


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
        lambda m: _mean_sd(fragments(m, False, "hausdorff_mm")))
    row("HD95, simulated (mm)", "", "", "", lambda m: _mean_sd(fragments(m, False, "hd95_mm")))
    def separated(prefix):
        def cell(m):
            if any(f"{prefix}_hausdorff_mm" not in f for r in pick(m, False) for f in r["fragments"].values()):
                return "-"  # records from before sessions 30 (boundary) and 33 (bones) lack it
            hds = fragments(m, False, f"{prefix}_hausdorff_mm")
            if not hds:
                return "-"
            return f"{np.mean(fragments(m, False, f'{prefix}_dice')):.3f}; {_mean_sd(hds)}; {np.median(hds):.2f}"
        return cell
    row("... the same labels with the bones separated perfectly (the share of the swaps between bones): "
        "Dice; Hausdorff; its median (mm)", "", "", "", separated("bones"))
    row("... the same bone with every fragment separated perfectly (the boundary's share): Dice; Hausdorff; "
        "its median (mm)", "", "", "", separated("boundary"))
    row("success rate (every fragment Dice > 0.70)", "96%", "91%", ">= 99%",
        lambda m: f"{100 * np.mean([r['success'] for r in pick(m, False)]):.0f}%" if pick(m, False) else "-")
    row("Dice per fragment, real fracture CTs (mean; min)", "0.87-0.95 (clinical)", "", ">= 0.93",
        lambda m: (f"{np.mean(fragments(m, True, 'dice')):.3f}; {np.min(fragments(m, True, 'dice')):.3f}"
                   if pick(m, True) else "-"))
    rim = [f["dice"] for r in records if r["method"] == "cmf, annotators' rim" for f in r["fragments"].values()]
    if rim:
        rows.append(f"| ... real CTs, CMF with {ANNOTATION_OPTIONS} (the annotators' convention) | | | >= 0.93 | "
                    f"{np.mean(rim):.3f}; {np.min(rim):.3f} |" + " |" * (len(methods) - 1))
    other_draws = sorted({r["draw"] for r in records if r["method"].startswith("cmf, click draw")})
    if other_draws:
        cells = []
        for draw in other_draws:
            dices = [f["dice"] for r in records if r["method"] == f"cmf, click draw {draw}" for f in r["fragments"].values()]
            cells.append(f"draw {draw}: {np.mean(dices):.3f}, min {np.min(dices):.3f}")
        rows.append(f"| ... real CTs, CMF, other draws of the clicks and soft tissue | | | >= 0.93 | "
                    f"{'; '.join(cells)} |" + " |" * (len(methods) - 1))
    corrected = [r for r in records if r["method"] == "cmf, corrected"]
    if corrected:
        dices = [f["dice"] for r in corrected for f in r["fragments"].values()]
        hds = [f["hausdorff_mm"] for r in corrected for f in r["fragments"].values()]
        rows.append(f"| ... CMF after one round of corrective clicks ({np.mean([r['clicks'] for r in corrected]):.2f} "
                    f"per case, one per piece >= {CORRECTIVE_MIN_ML:g} mL that another fragment took): Dice; "
                    f"Hausdorff (mm); success | | | | {_mean_sd(dices)}; {_mean_sd(hds)}; "
                    f"{100 * np.mean([r['success'] for r in corrected]):.0f}% |" + " |" * (len(methods) - 1))
    row("time per case, simulated: wall (CPU) s", "1.4 min", "", "<= 20 s",
        lambda m: f"{np.mean([r['wall_s'] for r in pick(m, False)]):.1f} ({np.mean([r['cpu_s'] for r in pick(m, False)]):.1f})"
        if pick(m, False) else "-")
    # the median is what a warm process takes: the first case of a run pays numba's compiling when the code changed
    row("... wall s per case, simulated: median; CPU s: median; max", "", "", "",
        lambda m: f"{np.median([r['wall_s'] for r in pick(m, False)]):.1f}; "
                  f"{np.median([r['cpu_s'] for r in pick(m, False)]):.1f}; {np.max([r['cpu_s'] for r in pick(m, False)]):.1f}"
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
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    parser.add_argument("--no-real", action="store_true", help="skip the real fracture CTs")
    parser.add_argument("--only", default="", help="comma-separated simulated case numbers (of the first --cases)")
    parser.add_argument("--real-only", action="store_true", help="skip the simulated cases")
    parser.add_argument("--real-draws", default=str(BENCH_SEED),
                        help=f"comma-separated draws of the real CTs' clicks and soft tissue; the table's real-CT row "
                             f"is draw {BENCH_SEED}'s, the others get a row of their own")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="a CMF option (Python literal), for experiments; repeatable")
    parser.add_argument("--save", default="", help="folder to write each label map into (diagnosis)")
    parser.add_argument("--corrective", action="store_true",
                        help="simulated cases: segment again after one round of corrective clicks (CMF)")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "segmentation.md"))
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if set(methods) - set(METHODS):
        parser.error(f"--methods {args.methods}: unknown {', '.join(sorted(set(methods) - set(METHODS)))}")
    folders = [] if args.real_only else simulated_cases(args.cases, args.workers)
    if args.only:
        chosen = {int(k) for k in args.only.split(",")}
        folders = [f for k, f in enumerate(folders) if k in chosen]
    cmf_options = {}
    for item in args.option:
        name, _, value = item.partition("=")
        cmf_options[name.strip()] = ast.literal_eval(value.strip())

    def method_and_options(name):
        method, options = METHODS[name]
        return method, dict(options, **(cmf_options if method == "cmf" else {}))
    records = []
    load_before = os.getloadavg()
    started, cpu_started = time.perf_counter(), time.process_time()
    for folder in folders:
        ct = io.read_image(folder / "ct.nii.gz")
        truth = io.read_image(folder / "labels.nii.gz")
        seeds = io.read_seeds(folder / "seeds.mrk.json")
        for method in methods:
            save = Path(args.save) / f"{folder.name}_{method}.nii.gz" if args.save else None
            segment_method, options = method_and_options(method)
            record, labels = run_case(ct, truth, seeds, segment_method, save, **options)
            record.update(name=folder.name, real=False, method=method)
            case_records = [record]
            if args.corrective and method == "cmf":
                clicks = corrective_clicks(truth, labels)
                if clicks:
                    merged = {label: np.concatenate([points] + ([clicks[label]] if label in clicks else []))
                              for label, points in seeds.items()}
                    corrected, _ = run_case(ct, truth, merged, segment_method, None, **options)
                else:  # nothing to correct: the same segmentation
                    corrected = dict(record)
                corrected.update(name=folder.name, real=False, method="cmf, corrected",
                                 clicks=sum(len(v) for v in clicks.values()))
                case_records.append(corrected)
            records += case_records
            for r in case_records:
                print(f"{folder.name} {r['method']}: wall {r['wall_s']:.1f} s cpu {r['cpu_s']:.1f} s, Dice " +
                      ", ".join(f"{k} {f['dice']:.3f}" for k, f in r["fragments"].items()), flush=True)
    draws = [] if args.no_real else [int(d) for d in args.real_draws.split(",")]
    for draw in draws:
        for case in real_cases(draw):
            if draw == BENCH_SEED:
                variants = [(m, *method_and_options(m)) for m in methods]
                if "cmf" in methods:
                    variants.append(("cmf, annotators' rim", "cmf", dict(cmf_options, **ANNOTATION_OPTIONS)))
            else:  # the robustness to where the user clicks: CMF only
                variants = [(f"cmf, click draw {draw}", "cmf", cmf_options)] if "cmf" in methods else []
            for name, method, options in variants:
                suffix = {"cmf, annotators' rim": "cmf_rim"}.get(name, name.replace(", click draw ", "_draw"))
                save = Path(args.save) / f"{case['name'].replace(' ', '_')}_{suffix}.nii.gz" if args.save else None
                record, _ = run_case(case["ct"], case["labels"], case["seeds"], method, save, **options)
                record.update(name=case["name"], real=True, fractured=case["fractured"], method=name, draw=draw)
                records.append(record)
                print(f"{case['name']} {name}: wall {record['wall_s']:.1f} s, Dice " +
                      ", ".join(f"{k} {f['dice']:.3f}" for k, f in record["fragments"].items()), flush=True)
    load_after = os.getloadavg()
    lines = ["# Fragment segmentation benchmark (issue 4)", "",
             f"Machine: {describe()}; load average {load_before[0]:.1f} before, {load_after[0]:.1f} "
             f"after (shared with other jobs, so wall-clock times are pessimistic; CPU seconds are this "
             f"process's). Command: `python3 benchmarks/bench_segmentation.py "
             f"{' '.join(argv if argv is not None else sys.argv[1:])}`; "
             f"total {time.perf_counter() - started:.0f} s wall, {time.process_time() - cpu_started:.0f} s CPU.", "",
             table(records, methods), "", NOTES, "## Per case", "",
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
