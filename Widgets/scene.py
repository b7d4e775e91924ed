"""3D scenes of label maps: smoothed surfaces in LPS millimetres, rendered offscreen to PNG.

Surfaces are extracted in voxel-index space (discrete flying edges) and then mapped to LPS with the
image's own index-to-physical matrix, so spacing, origin and direction are honoured whatever VTK's
image support for directions is.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv
import SimpleITK as sitk
import vtk
from vtk.util.numpy_support import numpy_to_vtk

from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import apply_transform, index_to_physical_matrix
from fracture_reduction.logic.io import atomic_path

def _prefer_headless_opengl() -> None:
    """Without a display on Linux, ask VTK for its EGL window first (where libEGL exists), so that it
    does not try X and warn "bad X server connection" before falling back to offscreen rendering."""
    import ctypes.util
    import os
    import sys
    if (sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")
            and ctypes.util.find_library("EGL")):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


_prefer_headless_opengl()

# Camera presets for a supine patient: (direction from the focal point to the camera, view-up), LPS.
CAMERAS = {
    "ap": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),          # from the front, superior up
    "lateral": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),      # from the patient's left
    "inlet": ((0.0, -0.5, 0.866), (0.0, 0.866, 0.5)),    # from anterior-superior, 60 deg from AP
    "outlet": ((0.0, -0.707, -0.707), (0.0, -0.707, 0.707)),  # from anterior-inferior
}

FRAGMENT_COLORS = ["#e6194b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45", "#9a6324"]
BONE_COLOR = "#f2f0e6"
PLAN_COLOR = "#3cb44b"


def label_surfaces(labels: sitk.Image, values=None, smoothing_iterations: int = 20,
                   decimate: float = 0.5) -> dict[int, pv.PolyData]:
    """Surface of each label value (default: every non-zero value) as LPS-mm polydata."""
    array = sitk.GetArrayFromImage(labels)
    values = sorted(int(v) for v in np.unique(array) if v != 0) if values is None else list(values)
    image = vtk.vtkImageData()
    image.SetDimensions(*labels.GetSize())
    image.GetPointData().SetScalars(numpy_to_vtk(array.ravel().astype(np.int32), deep=True))
    to_physical = index_to_physical_matrix(labels)
    surfaces = {}
    for value in values:
        flying_edges = vtk.vtkDiscreteFlyingEdges3D()
        flying_edges.SetInputData(image)
        flying_edges.SetValue(0, value)
        flying_edges.Update()
        surface = pv.wrap(flying_edges.GetOutput())
        if surface.n_points == 0:
            continue
        surface = surface.smooth_taubin(n_iter=smoothing_iterations, pass_band=0.1)
        if decimate:
            surface = surface.decimate(decimate)
        surface.points = apply_transform(to_physical, surface.points)
        surfaces[value] = surface.compute_normals(auto_orient_normals=True)
    return surfaces


def moved(surface: pv.PolyData, matrix) -> pv.PolyData:
    """A copy of ``surface`` moved by a 4x4 LPS matrix."""
    copy = surface.copy()
    copy.points = apply_transform(matrix, surface.points)
    return copy.compute_normals(auto_orient_normals=True)


def scene_plotter(meshes: list[tuple[pv.PolyData, str, float]], camera: str = "ap", size=(800, 800),
                  title: str | None = None, legend: list[tuple[str, str]] | None = None,
                  off_screen: bool = True) -> pv.Plotter:
    """A plotter showing ``(mesh, colour, opacity)`` triples from a camera preset, with an optional
    title and ``(text, colour)`` legend entries; ``off_screen=False`` for an interactive window."""
    if camera not in CAMERAS:
        raise InputError(f"camera {camera!r}: choose from {', '.join(CAMERAS)}")
    if not meshes:
        raise InputError("nothing to render: no surfaces")
    plotter = pv.Plotter(off_screen=off_screen, window_size=list(size))
    plotter.set_background("white")
    for mesh, color, opacity in meshes:
        plotter.add_mesh(mesh, color=color, opacity=opacity, smooth_shading=True, specular=0.2)
    bounds = np.array(pv.merge([m for m, _, _ in meshes]).bounds).reshape(3, 2)
    center = bounds.mean(1)
    direction, up = (np.array(v) for v in CAMERAS[camera])
    distance = 2.6 * np.linalg.norm(bounds[:, 1] - bounds[:, 0])
    plotter.camera_position = [tuple(center + distance * direction), tuple(center), tuple(up)]
    plotter.camera.view_angle = 25.0
    if title:
        plotter.add_text(title, font_size=12, color="black")
    if legend:
        plotter.add_legend([[text, color] for text, color in legend], bcolor="white", face="rectangle",
                           size=(0.3, 0.04 * len(legend)), loc="lower left")
    return plotter


def render(meshes: list[tuple[pv.PolyData, str, float]], path, camera: str = "ap",
           size=(800, 800), title: str | None = None, legend: list[tuple[str, str]] | None = None,
           overwrite: bool = True) -> str:
    """Render ``(mesh, colour, opacity)`` triples offscreen from a camera preset and save a PNG
    (atomically; an existing file is replaced only with ``overwrite``)."""
    plotter = scene_plotter(meshes, camera, size, title, legend)
    try:
        with atomic_path(path, overwrite) as temporary:
            plotter.screenshot(str(temporary))
    finally:
        plotter.close()
    return str(path)
