"""The package layout promises of README's "Layout" section."""

import importlib
import importlib.metadata
import subprocess
import sys

from conftest import REPO

FORBIDDEN_IN_LOGIC = ("vtk", "vtkmodules", "pyvista", "qt", "PyQt5", "PySide2", "PySide6", "slicer")


def test_logic_imports_no_gui_or_rendering_library():
    code = (
        "import importlib, pkgutil, sys\n"
        "import fracture_reduction.logic as logic\n"
        "for module in pkgutil.walk_packages(logic.__path__, 'fracture_reduction.logic.'):\n"
        "    importlib.import_module(module.name)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN_IN_LOGIC!r})\n"
        "print(','.join(bad))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"Logic pulled in {result.stdout.strip()}"


def test_only_one_top_level_import_name_is_installed():
    distribution = importlib.metadata.distribution("fracture-reduction")
    top_level = (distribution.read_text("top_level.txt") or "fracture_reduction").split()
    assert top_level == ["fracture_reduction"]
    import fracture_reduction.logic
    import fracture_reduction.widgets
    assert fracture_reduction.logic.__file__.endswith("Logic/__init__.py") or "site-packages" in \
        fracture_reduction.logic.__file__


def test_readme_starts_with_exactly_two_set_up_commands_and_ci_runs_the_second():
    from readme_commands import readme_commands
    commands = readme_commands()
    assert len(commands) == 2
    assert "fracture-reduction demo" in commands[0] and "pytest" in commands[1]
    assert "readme_commands.py 2" in (REPO / ".ci" / "run").read_text()


def test_every_source_package_is_listed_for_installation():
    import tomllib
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {folder: name for name, folder in config["package-dir"].items()}
    on_disk = set()
    for folder, name in folders.items():
        for init in (REPO / folder).rglob("__init__.py"):
            relative = init.parent.relative_to(REPO / folder).parts
            on_disk.add(".".join((name,) + relative))
    assert on_disk <= set(config["packages"]), on_disk - set(config["packages"])
