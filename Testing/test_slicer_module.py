"""The 3D Slicer module outside Slicer: it imports, its Slicer-free parts (RAS <-> LPS at the
boundary, seeds from control points, segmentation, the plan table) run on a small case, its Slicer-only
parts fail with a clear message, and its .ui, icon and CMake files are consistent with the code."""

import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from conftest import REPO
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, rigid_matrix
from test_widgets import BONES, write_small_demo

MODULE_SOURCE = (REPO / "FractureReduction" / "FractureReduction.py").read_text()


@pytest.fixture(scope="module")
def module():
    import fracture_reduction.FractureReduction as module
    return module


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder = tmp_path_factory.mktemp("slicer") / "demo"
    return folder, write_small_demo(folder)


def test_slicer_only_parts_say_they_need_slicer(module):
    assert module.IN_SLICER is False
    for cls, args in ((module.FractureReduction, (None,)), (module.FractureReductionWidget, ()),
                      (module.FractureReductionLogic, ()), (module.FractureReductionTest, ())):
        with pytest.raises(module.SlicerRequired, match=rf"^{cls.__name__} needs 3D Slicer .*command line$"):
            cls(*args)


def test_ras_lps_flip_moves_points_consistently_and_is_its_own_inverse(module):
    rng = np.random.default_rng(3)
    motion = rigid_matrix([10.0, -4.0, 7.0, 0.2, -0.1, 0.3], [5.0, 6.0, 7.0])
    points = rng.normal(0, 50, (20, 3))
    ras = module.ras_lps_points(points)
    assert np.allclose(ras[:, :2], -points[:, :2]) and np.allclose(ras[:, 2], points[:, 2])
    # the RAS matrix moves RAS points as the LPS matrix moves LPS points
    moved_ras = apply_transform(module.ras_lps_matrix(motion), ras)
    assert np.allclose(module.ras_lps_points(moved_ras), apply_transform(motion, points))
    assert np.allclose(module.ras_lps_matrix(module.ras_lps_matrix(motion)), motion)
    # 10 mm toward the patient's left is +x in LPS and -x (away from Right) in RAS
    assert np.allclose(module.ras_lps_matrix(rigid_matrix([10, 0, 0, 0, 0, 0]))[:3, 3], [-10, 0, 0])


def test_seeds_from_control_points_agree_with_reading_a_ras_markups_file(module, tmp_path):
    seeds = {21: np.array([[-50.0, 3.0, 12.0], [-40.0, 0.0, 20.0]]), 11: np.array([[55.0, 1.0, 2.0]])}
    path = io.write_seeds(tmp_path / "seeds.mrk.json", seeds, coordinate_system="RAS")
    points = [(p["label"], "seeds", p["position"]) for p in io.read_json(path)["markups"][0]["controlPoints"]]
    from_points = module.seeds_from_control_points(points)
    expected = io.read_seeds(path)
    assert from_points.keys() == expected.keys() == seeds.keys()
    for label in seeds:
        assert np.allclose(from_points[label], expected[label], atol=1e-3)
        assert np.allclose(from_points[label], seeds[label], atol=1e-3)
    # a point label "fragment 22", or an unnumbered point in a node named for its fragment
    named = module.seeds_from_control_points([("fragment 22", "x", [1, 2, 3]), ("", "F-11", [4, 5, 6])])
    assert sorted(named) == [11, 22] and np.allclose(named[22], [[-1, -2, 3]])
    with pytest.raises(InputError, match="seed point 1 of 'points'.*names no fragment number"):
        module.seeds_from_control_points([("tip", "points", [0, 0, 0])])


def test_segmentation_of_a_small_case_through_the_module_helpers(module, demo):
    folder, truth = demo
    ct = io.read_image(folder / "case" / "ct.nii.gz")
    # the seeds as a Slicer markups node would hand them over: RAS world positions
    points = [(str(label), "seeds", module.ras_lps_points(p)[0])
              for label, group in io.read_seeds(folder / "case" / "seeds.mrk.json").items() for p in group]
    labels, warnings = module.run_segmentation(ct, module.seeds_from_control_points(points), "cmf")
    assert warnings == []  # every fragment claimed its bone, and no click was overruled
    found, expected = sitk.GetArrayFromImage(labels), sitk.GetArrayFromImage(truth["preop"])
    for label in BONES:
        overlap = 2 * np.sum((found == label) & (expected == label)) / (np.sum(found == label) + np.sum(expected == label))
        assert overlap > 0.95, f"fragment {label}: Dice {overlap:.3f}"
    # per-segment masks (as arrayFromSegmentBinaryLabelmap gives them) back into one label map
    rebuilt = module.label_image({label: found == label for label in BONES}, ct)
    assert np.array_equal(sitk.GetArrayFromImage(rebuilt), found) and io.same_grid(rebuilt, ct)


def test_plan_table_rows_in_anatomical_terms(module, demo):
    folder, truth = demo
    fragments = module.plan_fragments(io.read_json(folder / "plan" / "plan.json"))
    rows = {row[0]: row for row in module.plan_rows(fragments, truth["preop"])}
    assert rows["21"][1] == "right_innominate"
    assert [float(v) for v in rows["21"][2:]] == pytest.approx([15, 0, 0, 0, 0, 0], abs=0.05)
    # without stored terms they are computed about the fragment's centroid in the label map
    bare = [{"label": f["label"], "matrix": f["matrix"]} for f in fragments]
    recomputed = {row[0]: row for row in module.plan_rows(bare, truth["preop"])}
    assert all(recomputed[k][2:] == rows[k][2:] for k in rows)
    assert len(module.PLAN_TABLE_COLUMNS) == len(rows["21"])
    with pytest.raises(InputError, match="holds no fragments"):
        module.plan_fragments({"fragments": []})
    with pytest.raises(InputError, match="plan method 'best'"):
        module.run_planning(truth["preop"], None, "best")


def test_ui_file_has_every_widget_and_parameter_the_module_uses(module):
    ui = ElementTree.parse(module.resource_path("UI/FractureReduction.ui"))
    widgets = {w.get("name") for w in ui.iter("widget")}
    used = set(re.findall(r"self\.ui\.(\w+)", MODULE_SOURCE))
    assert used and used <= widgets, used - widgets
    parameters = {p.find("string").text for p in ui.iter("property") if p.get("name") == "SlicerParameterName"}
    declared = set(re.findall(r"^        (\w+): ", MODULE_SOURCE.split("class FractureReductionParameterNode")[1]
                              .split("\nelse:")[0], re.M))
    assert parameters == declared


STUB_SLICER_CONFIG = """
# test stub of Slicer's CMake API: just enough to configure and install the extension
set(Slicer_USE_FILE ${CMAKE_CURRENT_LIST_DIR}/empty.cmake)
set(Slicer_EXTENSION_GENERATE_CONFIG ${CMAKE_CURRENT_LIST_DIR}/empty.cmake)
set(Slicer_EXTENSION_CPACK ${CMAKE_CURRENT_LIST_DIR}/empty.cmake)
set(Slicer_QTSCRIPTEDMODULES_LIB_DIR lib/Slicer-5.6/qt-scripted-modules)
set(Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR lib/Slicer-5.6/qt-scripted-modules)
function(slicerMacroBuildScriptedModule)
  cmake_parse_arguments(M "WITH_GENERIC_TESTS" "NAME" "SCRIPTS;RESOURCES" ${ARGN})
  foreach(script ${M_SCRIPTS})
    install(FILES ${CMAKE_CURRENT_SOURCE_DIR}/${script} DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR})
  endforeach()
endfunction()
"""


def test_icon_and_extension_metadata(module):
    icon = sitk.ReadImage(str(module.resource_path("Icons/FractureReduction.png")))
    assert icon.GetSize() == (128, 128)
    top = (REPO / "CMakeLists.txt").read_text()
    assert "project(FractureReduction)" in top and 'set(EXTENSION_CATEGORY "IGT")' in top
    assert module.CATEGORY == "IGT" and "Han" in MODULE_SOURCE.split("acknowledgementText")[1][:200]


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake is not installed")
def test_extension_installs_a_module_that_finds_its_package_and_resources(tmp_path):
    """Configure and install the extension against a stub of Slicer's CMake API; in the installed
    qt-scripted-modules folder the module imports, its resources resolve beside it and
    fracture_reduction.logic comes from the installed copy."""
    stub = tmp_path / "stub"
    stub.mkdir()
    (stub / "SlicerConfig.cmake").write_text(STUB_SLICER_CONFIG)
    (stub / "empty.cmake").write_text("")
    build, prefix = tmp_path / "build", tmp_path / "install"
    for command in (["cmake", "-S", str(REPO), "-B", str(build), f"-DSlicer_DIR={stub}",
                     f"-DCMAKE_INSTALL_PREFIX={prefix}"], ["cmake", "--install", str(build)]):
        result = subprocess.run(command, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stdout[-1000:] + result.stderr[-1000:]
    modules = prefix / "lib" / "Slicer-5.6" / "qt-scripted-modules"
    code = ("import sys; sys.path.insert(0, sys.argv[1])\n"
            "import FractureReduction as m, fracture_reduction.logic.segmentation as s\n"
            "print(m.resource_path('UI/FractureReduction.ui')); print(m.resource_path('Icons/FractureReduction.png'))\n"
            "print(s.__file__)")
    result = subprocess.run([sys.executable, "-c", code, str(modules)], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-1000:]
    ui, icon, logic = result.stdout.split()
    assert ui == str(modules / "Resources" / "UI" / "FractureReduction.ui") and Path(ui).is_file()
    assert icon == str(modules / "Resources" / "Icons" / "FractureReduction.png") and Path(icon).is_file()
    assert logic == str(modules / "fracture_reduction" / "logic" / "segmentation.py")
    assert (modules / "fracture_reduction" / "resources" / "bone_intensity_model.json").is_file()


# --- the Slicer-only code paths, against minimal stand-ins of Slicer's Python API -------------------

class _Base:
    def __init__(self, *args):
        pass


class _Parent:
    """The module's parent object: attributes set by the module's __init__."""


class _Markups:
    """A markups point list: (label, RAS position) control points."""

    def __init__(self, name, points):
        self.name, self.points = name, points

    def GetName(self):
        return self.name

    def GetNumberOfControlPoints(self):
        return len(self.points)

    def GetNthControlPointLabel(self, index):
        return self.points[index][0]

    def GetNthControlPointPositionWorld(self, index, position):
        position[:] = list(self.points[index][1])


class _Segmentation:
    """A segmentation node whose segments are named and hold (z, y, x) masks."""

    def __init__(self, masks):
        self.masks = masks  # name -> mask

    def GetSegmentation(self):
        return self

    def GetNumberOfSegments(self):
        return len(self.masks)

    def GetNthSegmentID(self, index):
        return list(self.masks)[index]

    def GetSegment(self, segment_id):
        return type("Segment", (), {"GetName": lambda _: segment_id})()


@pytest.fixture
def in_fake_slicer(monkeypatch):
    """The module imported as if inside Slicer, with stand-ins for the few Slicer calls under test."""
    import importlib.util
    import types
    volumes = {}
    slicer = types.ModuleType("slicer")
    slicer.util = types.SimpleNamespace(
        VTKObservationMixin=_Base,
        arrayFromSegmentBinaryLabelmap=lambda node, segment_id, reference: node.masks[segment_id].astype(np.uint8))
    for name in ("vtkMRMLScalarVolumeNode", "vtkMRMLMarkupsFiducialNode", "vtkMRMLSegmentationNode"):
        setattr(slicer, name, type(name, (), {}))
    loadable = types.ModuleType("slicer.ScriptedLoadableModule")
    for name in ("ScriptedLoadableModule", "ScriptedLoadableModuleWidget", "ScriptedLoadableModuleLogic",
                 "ScriptedLoadableModuleTest"):
        setattr(loadable, name, type(name, (_Base,), {}))
    wrapper = types.ModuleType("slicer.parameterNodeWrapper")
    wrapper.parameterNodeWrapper = lambda cls: cls
    sitk_utils = types.ModuleType("sitkUtils")
    sitk_utils.PullVolumeFromSlicer = lambda node: volumes[node]
    modules = {"slicer": slicer, "slicer.ScriptedLoadableModule": loadable, "slicer.util": slicer.util,
               "slicer.parameterNodeWrapper": wrapper, "sitkUtils": sitk_utils}
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("FractureReductionInSlicer", REPO / "FractureReduction" / "FractureReduction.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, volumes


def test_inside_slicer_the_module_declares_itself_and_reads_nodes_in_lps(in_fake_slicer, demo):
    module, volumes = in_fake_slicer
    assert module.IN_SLICER is True
    parent = _Parent()
    module.FractureReduction.__init__(type("M", (), {"parent": parent})(), parent)
    assert parent.categories == ["IGT"] and "Han" in parent.acknowledgementText and parent.title
    assert {"ctVolume", "seeds", "templatePath", "segmentation"} <= set(module.FractureReductionParameterNode.__annotations__)
    # control points of markups nodes (RAS, world) -> the seeds the logic gets (LPS)
    nodes = [_Markups("seeds", [("21", (50.0, -3.0, 12.0)), ("fragment 21", (40.0, 0.0, 20.0))]),
             _Markups("F-11", [("", (-55.0, -1.0, 2.0))])]
    seeds = module.seeds_from_control_points(module.FractureReductionLogic.controlPoints(nodes))
    assert sorted(seeds) == [11, 21] and np.allclose(seeds[11], [[55.0, 1.0, 2.0]]) and len(seeds[21]) == 2
    unnumbered = [_Markups("seeds", [("21", (0.0, 0.0, 0.0)), ("", (1.0, 1.0, 1.0))])]
    with pytest.raises(InputError, match="seed point 2 of 'seeds'"):
        module.seeds_from_control_points(module.FractureReductionLogic.controlPoints(unnumbered))
    # a segmentation node's segments -> the label map the logic gets, on the CT's grid
    folder, truth = demo
    ct_node = object()
    volumes[ct_node] = io.read_image(folder / "case" / "ct.nii.gz")
    expected = sitk.GetArrayFromImage(truth["preop"])
    segmentation = _Segmentation({f"fragment {label}": expected == label for label in BONES})
    labels = module.FractureReductionLogic.labelsFromSegmentation(segmentation, ct_node)
    assert np.array_equal(sitk.GetArrayFromImage(labels), expected) and io.same_grid(labels, volumes[ct_node])
