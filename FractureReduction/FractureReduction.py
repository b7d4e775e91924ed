"""FractureReduction: the 3D Slicer scripted module (Slicer's template: module, widget, logic, test).

It is a thin layer over ``fracture_reduction.logic``: MRML nodes become SimpleITK images (sitkUtils)
and LPS arrays, the same functions as the command line run on them, and their results become nodes:
a segmentation (one segment per fragment), one linear transform node per fragment holding its plan
(the fragment's model, under it, moves to the planned pose), a table node of the plan, and per
fluoroscopy view the registered and guidance transforms and an overlay image.

Coordinates: the logic works in LPS millimetres; Slicer's world is RAS. Images cross the boundary
through sitkUtils (which converts their geometry); points and matrices through the Slicer-free
helpers below, the only place where RAS appears.

Outside Slicer this file imports (so its Slicer-free helpers can be used and tested); creating the
module, widget, logic or test there raises :class:`SlicerRequired` with a one-line message.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import anatomical_terms

try:
    import sitkUtils
    import slicer
    import vtk
    from slicer.ScriptedLoadableModule import (ScriptedLoadableModule, ScriptedLoadableModuleLogic,
                                               ScriptedLoadableModuleTest, ScriptedLoadableModuleWidget)
    from slicer.util import VTKObservationMixin
    IN_SLICER = True
except ImportError:
    IN_SLICER = False


CATEGORY = "IGT"
PLAN_METHODS = ("adaptive", "mirror")
# Python packages the logic needs that a stock Slicer may lack (pip name -> import name)
PYTHON_DEPENDENCIES = {"cma": "cma", "itk-elastix": "itk", "scipy": "scipy", "matplotlib": "matplotlib"}
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])  # its own inverse
PLAN_TABLE_COLUMNS = ("fragment", "bone", "LR mm", "AP mm", "SI mm", "rot LR deg", "rot AP deg", "rot SI deg")


class SlicerRequired(RuntimeError):
    """Raised when a Slicer-only part of the module is used outside 3D Slicer."""


def require_slicer(what: str) -> None:
    """Raise SlicerRequired naming ``what`` when not running inside 3D Slicer."""
    if not IN_SLICER:
        raise SlicerRequired(f"{what} needs 3D Slicer (the 'slicer' module is not importable); outside "
                             f"Slicer use the fracture-reduction command line")


# --- Slicer-free helpers: the RAS <-> LPS boundary and the data the nodes carry ------------------

def ras_lps_matrix(matrix) -> np.ndarray:
    """A 4x4 motion in LPS as the same motion in RAS, or one in RAS as LPS (the flip is its own inverse)."""
    return RAS_FROM_LPS @ np.asarray(matrix, dtype=float) @ RAS_FROM_LPS


def ras_lps_points(points) -> np.ndarray:
    """(N, 3) RAS points as LPS, or LPS points as RAS."""
    return np.atleast_2d(np.asarray(points, dtype=float)) * RAS_FROM_LPS[0:3, 0:3].diagonal()


def rgb(color: str) -> tuple[float, float, float]:
    """'#rrggbb' as three floats in [0, 1]."""
    return tuple(int(color[k:k + 2], 16) / 255.0 for k in (1, 3, 5))


def fragment_label(text: str, where: str) -> int:
    """The fragment number of a control point label or a segment name: its last integer ("21",
    "fragment 21", "F-21" -> 21)."""
    numbers = re.findall(r"\d+", str(text))
    if not numbers or int(numbers[-1]) <= 0:
        raise InputError(f"{where}: {text!r} names no fragment number (label points 1-10 sacrum, "
                         f"11-20 left innominate, 21-30 right innominate)")
    return int(numbers[-1])


def seeds_from_control_points(points) -> dict[int, np.ndarray]:
    """Seeds ``{label: (k, 3) LPS mm}`` from ``(label text, node name, RAS position)`` triples: the
    point's label names the fragment, or, when it has no number, its node's name does."""
    seeds: dict[int, list] = {}
    for number, (label, node_name, ras) in enumerate(points, start=1):
        where = f"seed point {number} of {node_name!r}"
        text = label if re.search(r"\d", str(label or "")) else node_name
        seeds.setdefault(fragment_label(text, where), []).append(ras_lps_points(ras)[0])
    if not seeds:
        raise InputError("seed points: the markups hold no control points")
    return {label: np.array(group) for label, group in sorted(seeds.items())}


def label_image(masks: dict[int, np.ndarray], reference: sitk.Image) -> sitk.Image:
    """A uint8 label map on ``reference``'s grid from per-label (z, y, x) masks (later labels win)."""
    array = np.zeros(sitk.GetArrayViewFromImage(reference).shape, np.uint8)
    for label, mask in masks.items():
        if mask.shape != array.shape:
            raise InputError(f"segment of fragment {label}: shape {mask.shape} differs from the CT {array.shape}")
        array[np.asarray(mask) > 0] = label
    image = sitk.GetImageFromArray(array)
    image.CopyInformation(reference)
    return image


def plan_fragments(plan) -> list[dict]:
    """``[{label, matrix (4x4 LPS), ...}]`` of a plan: a plan.json dict or an object with
    ``fragments`` (the format of planning's output)."""
    fragments = plan.get("fragments") if isinstance(plan, dict) else getattr(plan, "fragments", None)
    if not fragments:
        raise InputError("plan: holds no fragments")
    return [{**f, "label": int(f["label"]), "matrix": io.read_matrix(f["matrix"], f"plan fragment {f['label']}")}
            for f in fragments]


def plan_rows(fragments: list[dict], labels: sitk.Image) -> list[list[str]]:
    """Rows of the plan table (:data:`PLAN_TABLE_COLUMNS`): the motion of each fragment's centroid
    in anatomical terms, taken from the plan or computed about the centroid in ``labels``."""
    statistics = sitk.LabelShapeStatisticsImageFilter()
    statistics.Execute(labels)
    rows = []
    for f in fragments:
        terms = f if "translation_mm" in f and "rotation_deg" in f else \
            anatomical_terms(f["matrix"], statistics.GetCentroid(f["label"]))
        rows.append([str(f["label"]), str(f.get("bone", ""))]
                    + [f"{v:.1f}" for v in list(terms["translation_mm"]) + list(terms["rotation_deg"])])
    return rows


def run_segmentation(ct: sitk.Image, seeds: dict, method: str = "cmf", rim_mm: float = 0.0) -> tuple:
    """``(label map, warnings)`` of the fragments: ``fracture_reduction.logic.segmentation.segment``, as
    the CLI (``rim_mm``: ``segment --rim``); the warnings name what the user should check (a fragment
    that kept little more than its seeds, a click another fragment overruled)."""
    from fracture_reduction.logic import segmentation
    result = segmentation.segment(ct, seeds, method, **({"rim_mm": rim_mm} if rim_mm else {}))
    return result.labels, list(result.info["warnings"])


def run_planning(labels: sitk.Image, template_path, method: str = "adaptive") -> list[dict]:
    """The plan's fragments as plan.json records: ``fracture_reduction.logic.planning.plan`` (the
    template folder for "adaptive", none for "mirror") and ``planning.plan_record``, as the CLI."""
    from fracture_reduction.logic import planning
    if method not in PLAN_METHODS:
        raise InputError(f"plan method {method!r}: choose from {', '.join(PLAN_METHODS)}")
    result = planning.plan(labels, template_path if method == "adaptive" else None, method)
    return plan_fragments(planning.plan_record(result))


def run_registration(labels: sitk.Image, views: list[tuple[sitk.Image, Path]], plan: list[dict] | None,
                     ct: sitk.Image | None = None, known_geometry: bool = False) -> dict:
    """registration.json of ``fracture_reduction.logic.registration.register_files`` run on the label
    map, (2D image, geometry JSON) views and plan written to a scratch folder, as the CLI does;
    ``known_geometry``: the geometries are exact (``RegistrationSettings.known_geometry``)."""
    from fracture_reduction.logic import registration
    with tempfile.TemporaryDirectory(prefix="fracture-reduction-") as scratch:
        scratch = Path(scratch)
        io.write_image(scratch / "labels.nii.gz", labels)
        pairs = []
        for number, (image, geometry) in enumerate(views, start=1):
            io.write_image(scratch / f"view{number}.mha", image)
            pairs.append((scratch / f"view{number}.mha", Path(geometry)))
        plan_dir = None
        if plan:
            plan_dir = scratch / "plan"
            plan_dir.mkdir()
            io.write_json(plan_dir / "plan.json", {"fragments": plan})
        if ct is not None:
            io.write_image(scratch / "ct.nii.gz", ct)
        registration.register_files(scratch / "labels.nii.gz", pairs, scratch / "registration", plan_dir=plan_dir,
                                    ct_path=scratch / "ct.nii.gz" if ct is not None else None,
                                    settings=registration.RegistrationSettings(known_geometry=known_geometry))
        return io.read_json(scratch / "registration" / "registration.json")


def resource_path(name: str) -> Path:
    """A file of the module's resources: beside the module (built extension) or in the installed
    ``fracture_reduction.resources`` package (Resources/ of the source tree)."""
    beside = Path(__file__).resolve().parent / "Resources" / name
    if beside.exists():
        return beside
    import fracture_reduction.resources
    return Path(fracture_reduction.resources.__file__).resolve().parent / name


# --- the module (Slicer only) ---------------------------------------------------------------------

if IN_SLICER:
    from slicer.parameterNodeWrapper import parameterNodeWrapper

    @parameterNodeWrapper
    class FractureReductionParameterNode:
        """The widget's state, saved with the scene."""
        ctVolume: slicer.vtkMRMLScalarVolumeNode
        seeds: slicer.vtkMRMLMarkupsFiducialNode
        segmentationMethod: str = "cmf"
        segmentationRimMm: float = 0.0
        templatePath: Path
        planMethod: str = "adaptive"
        view1Image: slicer.vtkMRMLScalarVolumeNode
        view1Geometry: Path
        view2Image: slicer.vtkMRMLScalarVolumeNode
        view2Geometry: Path
        knownGeometry: bool = False
        segmentation: slicer.vtkMRMLSegmentationNode
else:
    class _OutsideSlicer:
        """Stands in for Slicer's base classes: using any of them says Slicer is needed."""

        def __init__(self, *args, **kwargs):
            require_slicer(f"{type(self).__name__}")

    ScriptedLoadableModule = ScriptedLoadableModuleWidget = _OutsideSlicer
    ScriptedLoadableModuleLogic = ScriptedLoadableModuleTest = _OutsideSlicer

    class VTKObservationMixin:
        """Placeholder of slicer.util.VTKObservationMixin outside Slicer."""


class FractureReduction(ScriptedLoadableModule):
    """Module metadata."""

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = "Fracture Reduction"
        self.parent.categories = [CATEGORY]
        self.parent.dependencies = ["Segmentations", "Markups"]
        self.parent.contributors = ["fracture-reduction developers"]
        self.parent.helpText = (
            "Plan and guide the reduction of a pelvic fracture. <b>Segment</b>: fragments of the CT from "
            "seed points (one markups point list; each point's label is the fragment number, PENGWIN "
            "convention). <b>Plan</b>: register the fragments to the adaptive template (or the mirrored "
            "contralateral side): one transform node per fragment moves its model to the planned pose, "
            "and a table lists each motion in mm and degrees along left-right, anterior-posterior and "
            "superior-inferior. <b>Register</b>: multi-body 3D-2D registration to one or two fluoroscopy "
            "images with their C-arm geometry files, and the guidance still to apply.")
        self.parent.acknowledgementText = (
            "After R. Han, A. Uneri, R. C. Vijayan, P. Wu, P. Vagdargi, N. Sheth, S. Vogt, G. Kleinszig, "
            "G. M. Osgood and J. H. Siewerdsen, \"Fracture reduction planning and guidance in orthopaedic "
            "trauma surgery via multi-body image registration\". "
            "This is an independent open-source implementation, not the authors' software.")


class FractureReductionWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """The module panel: .ui file, parameter node, three actions."""

    def __init__(self, parent=None):
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._plan = None

    def setup(self):
        ScriptedLoadableModuleWidget.setup(self)
        panel = slicer.util.loadUI(str(resource_path("UI/FractureReduction.ui")))
        self.layout.addWidget(panel)
        self.ui = slicer.util.childWidgetVariables(panel)
        panel.setMRMLScene(slicer.mrmlScene)
        self.logic = FractureReductionLogic()
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)
        self.ui.segmentButton.connect("clicked(bool)", self.onSegment)
        self.ui.planButton.connect("clicked(bool)", self.onPlan)
        self.ui.registerButton.connect("clicked(bool)", self.onRegister)
        self.initializeParameterNode()

    def cleanup(self):
        self.removeObservers()

    def enter(self):
        self.initializeParameterNode()

    def exit(self):
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)

    def onSceneStartClose(self, caller, event):
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event):
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self):
        self.setParameterNode(self.logic.getParameterNode())
        if not self._parameterNode.ctVolume:
            self._parameterNode.ctVolume = slicer.mrmlScene.GetFirstNodeByClass("vtkMRMLScalarVolumeNode")

    def setParameterNode(self, inputParameterNode):
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._updateButtons)
            self._updateButtons()

    def _updateButtons(self, caller=None, event=None):
        p = self._parameterNode
        self.ui.segmentButton.enabled = bool(p and p.ctVolume and p.seeds)
        self.ui.planButton.enabled = bool(p and p.ctVolume and p.segmentation
                                          and (p.planMethod == "mirror" or _given(p.templatePath)))
        self.ui.registerButton.enabled = bool(p and p.ctVolume and p.segmentation and p.view1Image
                                              and _given(p.view1Geometry))

    def _run(self, what, action):
        """Run ``action`` with a wait cursor; an error is shown in a dialog and its first line kept
        on the panel."""
        self.ui.statusLabel.text = f"{what} ..."
        slicer.app.processEvents()
        if not self.logic.ensureDependencies():
            self.ui.statusLabel.text = f"{what}: missing Python packages were not installed"
            return
        try:
            with slicer.util.tryWithErrorDisplay(f"{what} failed.", waitCursor=True):
                self.ui.statusLabel.text = f"{what}: {action()}"
        except Exception as error:  # already displayed by tryWithErrorDisplay; a GUI handler must not raise
            self.ui.statusLabel.text = f"{what} failed: {(str(error).splitlines() or [type(error).__name__])[0]}"

    def onSegment(self):
        p = self._parameterNode

        def segment():
            p.segmentation, warnings = self.logic.segment(p.ctVolume, [p.seeds], p.segmentationMethod,
                                                          p.segmentation, p.segmentationRimMm)
            if warnings:
                slicer.util.warningDisplay("\n\n".join(warnings), windowTitle="Segmentation: check these")
            count = p.segmentation.GetSegmentation().GetNumberOfSegments()
            return f"{count} fragments" + (f", {len(warnings)} warning(s)" if warnings else "")
        self._run("Segment", segment)

    def onPlan(self):
        p = self._parameterNode

        def plan():
            self._plan, table = self.logic.plan(p.segmentation, p.ctVolume, p.templatePath, p.planMethod)
            return f"plan of {len(self._plan)} fragments in table '{table.GetName()}'"
        self._run("Plan", plan)

    def onRegister(self):
        p = self._parameterNode
        views = [(p.view1Image, p.view1Geometry)]
        if p.view2Image and _given(p.view2Geometry):
            views.append((p.view2Image, p.view2Geometry))

        def register():
            result = self.logic.register(p.segmentation, p.ctVolume, views, self._plan, p.knownGeometry)
            unreliable = [f["label"] for f in result["fragments"] if not f.get("reliable", True)]
            return "registered" + (f"; unreliable: {unreliable}" if unreliable else "")
        self._run("Register", register)


class FractureReductionLogic(ScriptedLoadableModuleLogic):
    """MRML nodes in and out; the computation is fracture_reduction.logic's (see the run_* helpers)."""

    def __init__(self):
        ScriptedLoadableModuleLogic.__init__(self)

    def getParameterNode(self):
        return FractureReductionParameterNode(super().getParameterNode())

    @staticmethod
    def ensureDependencies(ask: bool = True) -> bool:
        """Install missing Python packages into Slicer's Python (after asking); True when all present."""
        import importlib.util
        missing = [pip for pip, name in PYTHON_DEPENDENCIES.items() if importlib.util.find_spec(name) is None]
        if not missing:
            return True
        if ask and not slicer.util.confirmOkCancelDisplay(
                f"Fracture Reduction needs the Python packages {', '.join(missing)}. Install them now?"):
            return False
        slicer.util.pip_install(" ".join(missing))
        return True

    # -- nodes <-> images --

    @staticmethod
    def controlPoints(markupsNodes) -> list[tuple[str, str, np.ndarray]]:
        """(label, node name, RAS world position) of every control point of the markups nodes."""
        points = []
        for node in markupsNodes:
            for index in range(node.GetNumberOfControlPoints()):
                position = [0.0, 0.0, 0.0]
                node.GetNthControlPointPositionWorld(index, position)
                points.append((node.GetNthControlPointLabel(index), node.GetName(), np.array(position)))
        return points

    @staticmethod
    def labelsFromSegmentation(segmentationNode, ctNode) -> sitk.Image:
        """The segmentation as a label map on the CT's grid, each segment valued by the fragment number
        its name ends with."""
        ct = sitkUtils.PullVolumeFromSlicer(ctNode)
        segmentation = segmentationNode.GetSegmentation()
        masks = {}
        for index in range(segmentation.GetNumberOfSegments()):
            segment_id = segmentation.GetNthSegmentID(index)
            name = segmentation.GetSegment(segment_id).GetName()
            masks[fragment_label(name, f"segment {name!r}")] = \
                slicer.util.arrayFromSegmentBinaryLabelmap(segmentationNode, segment_id, ctNode)
        return label_image(masks, ct)

    # -- actions --

    def segment(self, ctNode, markupsNodes, method: str = "cmf", segmentationNode=None, rimMm: float = 0.0):
        """Segment the CT from the seeds; fills (or creates) a segmentation node, one segment per
        fragment named "fragment N" (``rimMm``: see :func:`run_segmentation`). Returns (the node, the
        segmentation's warnings)."""
        from fracture_reduction.widgets.plan_view import fragment_colors
        ct = sitkUtils.PullVolumeFromSlicer(ctNode)
        labels, warnings = run_segmentation(ct, seeds_from_control_points(self.controlPoints(markupsNodes)),
                                            method, rimMm)
        labelmapNode = sitkUtils.PushVolumeToSlicer(labels, None, "fragments", "vtkMRMLLabelMapVolumeNode")
        if segmentationNode is None:
            segmentationNode = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", "Fragments")
        segmentationNode.GetSegmentation().RemoveAllSegments()
        segmentationNode.SetReferenceImageGeometryParameterFromVolumeNode(ctNode)
        slicer.modules.segmentations.logic().ImportLabelmapToSegmentationNode(labelmapNode, segmentationNode)
        slicer.mrmlScene.RemoveNode(labelmapNode)
        segmentation = segmentationNode.GetSegmentation()
        segments = [segmentation.GetNthSegment(k) for k in range(segmentation.GetNumberOfSegments())]
        colors = fragment_colors([segment.GetLabelValue() for segment in segments])
        for segment in segments:
            segment.SetName(f"fragment {segment.GetLabelValue()}")
            segment.SetColor(*rgb(colors[segment.GetLabelValue()]))
        segmentationNode.CreateClosedSurfaceRepresentation()
        return segmentationNode, warnings

    def plan(self, segmentationNode, ctNode, templatePath, method: str = "adaptive"):
        """Plan the reduction. Makes per fragment a transform node "plan N" (the motion to the planned
        pose, RAS) with the fragment's model under it (green), and a table node "Reduction plan".
        Returns (plan fragments, table node)."""
        labels = self.labelsFromSegmentation(segmentationNode, ctNode)
        fragments = run_planning(labels, templatePath, method)
        shNode = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(slicer.mrmlScene)
        folderItem = shNode.CreateFolderItem(shNode.GetSceneItemID(), "Planned fragments")
        slicer.modules.segmentations.logic().ExportAllSegmentsToModels(segmentationNode, folderItem)
        models = {fragment_label(shNode.GetItemName(item), "model"): shNode.GetItemDataNode(item)
                  for item in _children(shNode, folderItem)}
        for fragment in fragments:
            transform = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLLinearTransformNode", f"plan {fragment['label']}")
            transform.SetMatrixTransformToParent(slicer.util.vtkMatrixFromArray(ras_lps_matrix(fragment["matrix"])))
            model = models.get(fragment["label"])
            if model is not None:
                model.SetAndObserveTransformNodeID(transform.GetID())
                model.GetDisplayNode().SetColor(0.235, 0.706, 0.294)
                model.GetDisplayNode().SetOpacity(0.5)
        table = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLTableNode", "Reduction plan")
        fill_table(table, PLAN_TABLE_COLUMNS, plan_rows(fragments, labels))
        return fragments, table

    def register(self, segmentationNode, ctNode, views, plan=None, knownGeometry: bool = False) -> dict:
        """Register the fragments to the fluoroscopy ``views`` [(volume node, geometry JSON path)].
        Makes per fragment transform nodes "registered N" (preoperative -> intraoperative) and, with a
        plan, "guidance N", and per view an overlay volume "guidance overlay K"; ``knownGeometry``: the
        geometry files are exact (calibrated C-arm), only the fragments are solved. Returns
        registration.json's content."""
        from fracture_reduction.logic.projection import CArmGeometry
        from fracture_reduction.widgets.guidance_view import guidance_layers, overlay
        from fracture_reduction.widgets.plan_view import fragment_colors
        labels = self.labelsFromSegmentation(segmentationNode, ctNode)
        ct = sitkUtils.PullVolumeFromSlicer(ctNode)
        images = [(_view_image(node), Path(geometry)) for node, geometry in views]
        result = run_registration(labels, images, plan, ct, knownGeometry)
        poses = {int(f["label"]): io.read_matrix(f["matrix"]) for f in result["fragments"]}
        for label, matrix in poses.items():
            transform = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLLinearTransformNode", f"registered {label}")
            transform.SetMatrixTransformToParent(slicer.util.vtkMatrixFromArray(ras_lps_matrix(matrix)))
        planned = {}
        for entry in result.get("guidance", []):
            label, matrix = int(entry["label"]), io.read_matrix(entry["matrix"])
            planned[label] = matrix @ poses.get(label, np.eye(4))
            transform = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLLinearTransformNode", f"guidance {label}")
            transform.SetMatrixTransformToParent(slicer.util.vtkMatrixFromArray(ras_lps_matrix(matrix)))
        for number, ((image, _), geometry) in enumerate(zip(images, result["views"]), start=1):
            layers = guidance_layers(sitk.GetArrayFromImage(image), CArmGeometry.from_dict(geometry), ct, labels,
                                     poses, planned)
            rgb = sitk.GetImageFromArray(overlay(layers, fragment_colors(layers.edges))[None], isVector=True)
            sitkUtils.PushVolumeToSlicer(rgb, None, f"guidance overlay {number}", "vtkMRMLVectorVolumeNode")
        return result


def _given(path) -> bool:
    """Whether a path parameter was filled in (an empty one reads as Path('.'))."""
    return bool(path) and str(path) not in ("", ".")


def _children(shNode, folderItem) -> list:
    ids = vtk.vtkIdList()
    shNode.GetItemChildren(folderItem, ids)
    return [ids.GetId(k) for k in range(ids.GetNumberOfIds())]


def _view_image(volumeNode) -> sitk.Image:
    """A fluoroscopy volume node (one slice) as the 2D image the logic reads."""
    image = sitkUtils.PullVolumeFromSlicer(volumeNode)
    if image.GetDimension() == 3:
        if image.GetSize()[2] != 1:
            raise InputError(f"{volumeNode.GetName()}: a fluoroscopy image has one slice, got {image.GetSize()[2]}")
        image = image[:, :, 0]
    image.SetOrigin((0.0, 0.0))
    image.SetDirection((1.0, 0.0, 0.0, 1.0))
    return image


def fill_table(tableNode, columns, rows) -> None:
    """Fill a table node with string columns."""
    table = tableNode.GetTable()
    for name in columns:
        column = vtk.vtkStringArray()
        column.SetName(name)
        table.AddColumn(column)
    for row in rows:
        index = tableNode.AddEmptyRow()
        for column, text in enumerate(row):
            tableNode.SetCellText(index, column, text)


class FractureReductionTest(ScriptedLoadableModuleTest):
    """Runs inside Slicer (Reload and Test): segmentation of a small synthetic case through the nodes,
    and the plan transform of a known motion moving a model where the LPS logic says."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_seeds_and_segmentation_through_nodes()
        self.test_plan_transform_moves_a_point_as_in_lps()

    def _synthetic_ct(self) -> sitk.Image:
        array = np.full((40, 48, 64), 20.0, np.float32)
        array[12:28, 14:34, 8:26] = 900.0   # fragment 21 (patient right: low LPS x)
        array[12:28, 14:34, 38:56] = 900.0  # fragment 11
        image = sitk.GetImageFromArray(array)
        image.SetSpacing((2.0, 2.0, 2.0))
        image.SetOrigin((-63.0, -47.0, -39.0))
        return image

    def test_seeds_and_segmentation_through_nodes(self):
        self.delayDisplay("Segment a synthetic two-fragment CT through MRML nodes")
        ct = self._synthetic_ct()
        ctNode = sitkUtils.PushVolumeToSlicer(ct, None, "CT")
        seeds = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", "seeds")
        for label, index in ((21, (17, 24, 20)), (11, (47, 24, 20))):
            lps = np.array(ct.TransformIndexToPhysicalPoint(index))
            seeds.AddControlPoint(vtk.vtkVector3d(*ras_lps_points(lps)[0]), str(label))
        segmentation, _ = FractureReductionLogic().segment(ctNode, [seeds], "region-grow")
        labels = FractureReductionLogic.labelsFromSegmentation(segmentation, ctNode)
        array = sitk.GetArrayFromImage(labels)
        self.assertEqual(sorted(int(v) for v in np.unique(array) if v), [11, 21])
        self.assertTrue((array[20, 24, 15] == 21) and (array[20, 24, 45] == 11))
        self.delayDisplay("Segmentation through nodes passed")

    def test_plan_transform_moves_a_point_as_in_lps(self):
        from fracture_reduction.logic.geometry import apply_transform, rigid_matrix
        motion = rigid_matrix([10.0, -5.0, 3.0, 0.1, 0.0, 0.2])
        transform = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "plan test")
        transform.SetMatrixTransformToParent(slicer.util.vtkMatrixFromArray(ras_lps_matrix(motion)))
        point_lps = np.array([12.0, -30.0, 45.0])
        moved_ras = [0.0, 0.0, 0.0]
        transform.GetTransformToParent().TransformPoint(ras_lps_points(point_lps)[0].tolist(), moved_ras)
        np.testing.assert_allclose(ras_lps_points(moved_ras)[0], apply_transform(motion, point_lps)[0], atol=1e-6)
        self.delayDisplay("Plan transform convention passed")
