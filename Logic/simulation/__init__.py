"""The bench: synthetic atlas of healthy pelvises, fracture simulator and fluoroscopy simulator.

Every accuracy figure of the project is measured on these simulated cases, whose ground truth is known.
"""
