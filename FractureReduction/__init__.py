"""fracture_reduction: pelvic fracture segmentation, reduction planning and fluoroscopy guidance.

Import layout (see README, "Layout"):
  fracture_reduction.logic      <- Logic/      all computation, headless (no vtk, pyvista, qt, slicer)
  fracture_reduction.widgets    <- Widgets/    VTK/pyvista rendering, offscreen-capable
  fracture_reduction.resources  <- Resources/  shipped data
  fracture_reduction.cli        <- FractureReduction/cli.py, the `fracture-reduction` command
"""

__version__ = "0.1.0"
