"""Files: atomic writes and JSON, run locks, VTK (meshio), pictures (pyvista, matplotlib),
plots and the LAMMPS bridge. Nothing below this stage writes a file."""
