"""Headless computation: every stage of the workflow, one module per stage.

Nothing here imports vtk, pyvista, qt or slicer (Testing/test_layout.py asserts it).
"""
