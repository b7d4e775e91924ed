import json
import subprocess
import sys

import numpy as np
import SimpleITK as sitk

import pytest

from fracture_reduction import __version__
from fracture_reduction.cli import SUBCOMMANDS, main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "fracture_reduction", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_version():
    result = run_cli("--version")
    assert result.returncode == 0 and __version__ in result.stdout


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as caught:
        main([name, "--help"])
    assert caught.value.code == 0
    assert "usage: fracture-reduction" in capsys.readouterr().out


def test_unknown_subcommand_exits_2(capsys):
    with pytest.raises(SystemExit) as caught:
        main(["fly"])
    assert caught.value.code == 2


def test_quick_demo_runs_every_stage_and_reports_finite_figures(tmp_path, monkeypatch):
    """The README's first command, with short settings: every report.json key of issue 9 holds numbers."""
    monkeypatch.setenv("FRACTURE_REDUCTION_CACHE", str(tmp_path / "cache"))
    result = subprocess.run([sys.executable, "-m", "fracture_reduction", "demo", "--quick", "--out",
                             str(tmp_path / "demo")], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert report["case"] == {"subject": 0, "category": "unilateral-2", "seed": 0}
    numbers = []
    for f in report["segmentation"]["fragments"]:
        numbers += [f["dice"], f["hausdorff_mm"]]
    for f in report["planning"]["fragments"]:
        numbers += [f["error_translation_mm"], f["error_rotation_deg"]]
    for f in report["registration"]["fragments"]:
        numbers += [f["error_translation_mm"], f["error_rotation_deg"], f["error_in_plane_mm"],
                    f["error_out_of_plane_mm"]]
        assert isinstance(f["reliable"], bool)
    for f in report["guidance"]["fragments"]:
        numbers += [*f["translation_mm"], *f["rotation_deg"]]
    for stage in ("segmentation", "planning", "registration", "guidance"):
        numbers.append(report[stage]["seconds"])
    assert numbers and np.all(np.isfinite(numbers))
    assert report["segmentation"]["method"] == "cmf" and report["planning"]["method"] == "adaptive"
    assert len(report["guidance"]["fragments"]) >= 2
    assert (tmp_path / "demo" / "report.html").stat().st_size > 10_000
    assert (tmp_path / "demo" / "plan_ap.png").exists() and (tmp_path / "demo" / "guidance_ap.png").exists()
    assert "still to do" in result.stdout


def test_render_of_a_folder_without_results_exits_2_in_one_line(tmp_path, capsys):
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "images")]) == 2
    message = capsys.readouterr().err.strip()
    assert "holds no case.json" in message and "\n" not in message
    assert not (tmp_path / "images").exists()


def test_bad_input_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    result = run_cli("simulate", "--atlas", tmp_path / "nowhere", "--subject", "0", "--category", "unilateral-2",
                     "--out", tmp_path / "case")
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "does not exist" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "case").exists()


@pytest.mark.parametrize("args, expected", [
    (["segment", "{tmp}/no_ct.nii.gz", "{tmp}/seeds.csv", "--out", "{tmp}/out.nii.gz"], "no_ct.nii.gz"),
    (["plan", "{tmp}/labels.nii.gz", "--out", "{tmp}/plan"], "needs a template"),
    (["register", "{tmp}/labels.nii.gz", "--views", "a.mha", "a.json", "b.mha", "--out", "{tmp}/reg"], "one or two pairs"),
    (["register", "{tmp}/labels.nii.gz", "--views", "a.mha", "a.json", "--image-blur", "-0.5", "--out", "{tmp}/reg"],
     "--image-blur -0.5"),
    (["atlas", "build", "{tmp}/no_atlas", "--out", "{tmp}/template"], "does not exist"),
    (["study", "--atlas", "builtin", "--categories", "tripartite", "--out", "{tmp}/study"], "category tripartite"),
])
def test_each_stage_refuses_bad_input_in_one_line_and_writes_nothing(args, expected, tmp_path, capsys):
    labels = sitk.Image(8, 8, 8, sitk.sitkUInt8)
    labels[4, 4, 4] = 21
    sitk.WriteImage(labels, str(tmp_path / "labels.nii.gz"))  # a valid input beside the bad one
    before = set(tmp_path.iterdir())
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    message = capsys.readouterr().err.strip()
    assert expected in message and "\n" not in message
    assert set(tmp_path.iterdir()) == before
