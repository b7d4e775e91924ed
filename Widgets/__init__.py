"""VTK/pyvista rendering of plans and guidance, offscreen-capable."""
