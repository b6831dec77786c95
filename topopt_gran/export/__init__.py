"""Export: ParaView-ready VTK files (meshio) and design pictures.

``vtk`` writes designs and time series; ``render`` draws design pictures
(pyvista off-screen, imported only when rendering; matplotlib fallback).
"""
from .render import View, render_design, render_design_mpl
from .vtk import (MATERIAL_CODES, contact_cells, contact_prefactors, point_data, write_design,
                  write_pvd, write_series)

__all__ = ["MATERIAL_CODES", "View", "contact_cells", "contact_prefactors", "point_data",
           "render_design", "render_design_mpl", "write_design", "write_pvd", "write_series"]
