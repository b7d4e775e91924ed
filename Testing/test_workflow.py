"""Scoring of a case against its ground truth, and the study's bookkeeping (Dask, resume, failures)."""

import csv
import json

import numpy as np
import pytest

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, invert, rigid_matrix
from fracture_reduction.logic.projection import nominal_view
from fracture_reduction.logic.study import check_choices, report_rows, run_study, summary_markdown
from fracture_reduction.logic.workflow import plan_errors, registration_errors

CENTROID = np.array([60.0, 10.0, -20.0])


def case_with(dislocation, intraoperative, tmp_path):
    ap = nominal_view("ap", np.zeros(3), 600.0, 1100.0, (64, 64), 4.0)
    ap.save(tmp_path / "ap_true.json")
    return {"fragments": [{"label": 1, "bone": "sacrum", "dislocated": False, "centroid_mm": np.zeros(3),
                           "dislocation": np.eye(4), "intraoperative": np.eye(4)},
                          {"label": 11, "bone": "left_innominate", "dislocated": True,
                           "centroid_mm": apply_transform(dislocation, CENTROID)[0], "dislocation": dislocation,
                           "intraoperative": intraoperative}],
            "views": [{"name": "ap", "true_geometry": tmp_path / "ap_true.json"}]}


def test_a_perfect_plan_has_no_error_and_a_known_miss_is_measured(tmp_path):
    dislocation = rigid_matrix([8.0, -3.0, 5.0, 0.1, -0.05, 0.2], CENTROID)
    case = case_with(dislocation, np.eye(4), tmp_path)
    perfect = plan_errors({1: np.eye(4), 11: invert(dislocation)}, case)
    assert perfect[1]["error_translation_mm"] < 1e-6 and perfect[1]["error_rotation_deg"] < 1e-6
    # A plan 2 mm short along x and 3 deg off about z at the healthy centroid
    miss = rigid_matrix([2.0, 0, 0, 0, 0, np.radians(3.0)], CENTROID) @ invert(dislocation)
    error = plan_errors({1: np.eye(4), 11: miss}, case)[1]
    assert error["error_translation_mm"] == pytest.approx(2.0, abs=1e-3)
    assert error["error_rotation_deg"] == pytest.approx(3.0, abs=1e-3)
    # Moving the whole plan rigidly (reference bone included) is no reduction error
    shift = rigid_matrix([5.0, 5.0, 5.0, 0.1, 0.0, 0.0], np.zeros(3))
    shifted = plan_errors({1: shift, 11: shift @ invert(dislocation)}, case)
    assert shifted[1]["error_translation_mm"] < 1e-6


def test_registration_error_splits_in_plane_and_out_of_plane(tmp_path):
    truth = rigid_matrix([3.0, 1.0, -2.0, 0.02, 0.0, 0.01], CENTROID)
    case = case_with(np.eye(4), truth, tmp_path)
    view = nominal_view("ap", np.zeros(3), 600.0, 1100.0, (64, 64), 4.0).view_direction
    along = 1.5 * view / np.linalg.norm(view)
    estimate = rigid_matrix(np.concatenate([along, np.zeros(3)]), np.zeros(3)) @ truth
    row = registration_errors({1: np.eye(4), 11: estimate}, {11: False}, case)[1]
    assert row["error_out_of_plane_mm"] == pytest.approx(1.5, abs=1e-3)
    assert row["error_in_plane_mm"] == pytest.approx(0.0, abs=1e-3)
    assert row["reliable"] is False and set(row["views"]) == {"ap"}


def test_choices_are_checked_with_one_line_naming_the_value():
    assert check_choices("cmf, truth", ("cmf", "region-grow", "truth"), "segmentation") == ("cmf", "truth")
    with pytest.raises(InputError, match="segmentation watershed"):
        check_choices("cmf,watershed", ("cmf", "truth"), "segmentation")


def fake_report(subject, category, plan_mm):
    return {"case": {"subject": subject, "category": category, "seed": 0},
            "segmentation": {"method": "truth", "seconds": 1.0, "success": True,
                             "fragments": [{"label": 1, "dice": 1.0, "hausdorff_mm": 0.0},
                                           {"label": 11, "dice": 0.9, "hausdorff_mm": 2.0}]},
            "plans": {"adaptive": {"method": "adaptive", "seconds": 2.0, "fragments": [
                {"label": 1, "bone": "sacrum", "dislocated": False, "error_translation_mm": 0.0,
                 "error_rotation_deg": 0.0},
                {"label": 11, "bone": "left_innominate", "dislocated": True, "error_translation_mm": plan_mm,
                 "error_rotation_deg": 1.0}]}},
            "registration": {"seconds": 3.0, "fragments": [
                {"label": 11, "error_translation_mm": 1.0, "error_rotation_deg": 0.2, "error_in_plane_mm": 0.5,
                 "error_out_of_plane_mm": 0.8}]}}


def test_summary_gives_mean_sd_and_the_fraction_within_5_mm():
    rows = report_rows(fake_report(0, "unilateral-2", 2.0)) + report_rows(fake_report(1, "unilateral-2", 6.0))
    assert len(rows) == 4
    text = summary_markdown(rows, 60.0, 2)
    line = next(l for l in text.splitlines() if l.startswith("| unilateral-2 | truth | adaptive"))
    assert "| 2 | 4.00 +- 2.00 |" in line and line.endswith("50% |")
    assert "100% of 2 cases" in text
    # a failed segmentation (a fragment at Dice 0.5) puts its case's plan error in the split table's last column
    failed = fake_report(1, "unilateral-2", 6.0)
    failed["segmentation"]["fragments"][1]["dice"] = 0.5
    text = summary_markdown(report_rows(fake_report(0, "unilateral-2", 2.0)) + report_rows(failed), 60.0, 2)
    assert ("| unilateral-2 | truth | adaptive | 1, 2.00 +- 0.00, 1.00 +- 0.00 | 1, 6.00 +- 0.00, 1.00 +- 0.00 |"
            in text.splitlines())
    assert "50% of 2 cases" in text


def test_study_on_dask_resumes_finished_cases_and_records_failures(tmp_path):
    """Case 0 is finished (its report exists) and is not recomputed; case 1 cannot be simulated (its
    atlas entry has no label map) and is recorded as failed while the study goes on."""
    atlas = tmp_path / "atlas"
    atlas.mkdir()
    io.write_json(atlas / "atlas.json", {"seed": 0, "subjects": [{"labels": "missing_0.nii.gz"},
                                                                 {"labels": "missing_1.nii.gz"}]})
    out = tmp_path / "study"
    for subject in (0, 1):  # templates present, so none is built
        folder = out / "templates" / f"exclude-{subject}"
        folder.mkdir(parents=True)
        (folder / "template.json").write_text("{}")
    finished = out / "cases" / "000_unilateral-2"
    (finished / "case").mkdir(parents=True)
    (finished / "case" / "case.json").write_text("{}")
    (finished / "truth").mkdir()
    (finished / "truth" / "report.json").write_text(json.dumps(fake_report(0, "unilateral-2", 1.5)))
    run_study(out, atlas=atlas, categories="unilateral-2", methods="adaptive", segmentations="truth", workers=1)
    with open(out / "results.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["plan_error_mm"] for r in rows if r["subject"] == "0"] == ["0.0", "1.5"]
    failed = [r for r in rows if r["subject"] == "1"]
    assert len(failed) == 1 and failed[0]["error"]
    assert (out / "cases" / "001_unilateral-2" / "truth.error.txt").exists()
    summary = (out / "summary.md").read_text()
    assert "Failed runs (1)" in summary and "| unilateral-2 | truth | adaptive | 1 | 1.50 +- 0.00" in summary
    assert (out / "planning.png").exists()
    # finished_only: no cluster, nothing computed; only the finished case is summarised
    (out / "cases" / "001_unilateral-2" / "truth.error.txt").unlink()
    run_study(out, atlas=atlas, categories="unilateral-2", methods="adaptive", segmentations="truth",
              finished_only=True)
    with open(out / "results.csv") as handle:
        assert {r["subject"] for r in csv.DictReader(handle)} == {"0"}
    assert not (out / "cases" / "001_unilateral-2" / "truth.error.txt").exists()  # case 1 was not tried again
    assert "1 cases (the finished ones of 2 selected)" in (out / "summary.md").read_text()
