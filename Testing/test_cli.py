import subprocess
import sys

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


def test_quick_demo_simulates_a_case_and_says_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("FRACTURE_REDUCTION_CACHE", str(tmp_path / "cache"))
    result = subprocess.run([sys.executable, "-m", "fracture_reduction", "demo", "--quick", "--out",
                             str(tmp_path / "demo")], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "demo" / "case" / "case.json").exists()
    assert "stages not built yet" in result.stdout


def test_a_stage_not_built_yet_exits_2_naming_it(tmp_path, capsys):
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "images")]) == 2
    message = capsys.readouterr().err.strip()
    assert "rendering stage is not built" in message and "\n" not in message
    assert not (tmp_path / "images").exists()


def test_bad_input_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    result = run_cli("simulate", "--atlas", tmp_path / "nowhere", "--subject", "0", "--category", "unilateral-2",
                     "--out", tmp_path / "case")
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "does not exist" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "case").exists()
