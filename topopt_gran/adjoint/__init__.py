"""The transient discrete adjoint: the history the forward run records and the gradient with respect
to the particle properties (forward run with history, the integrator's own backward sweep, df/dprops).

The sweeps themselves belong to their integrators (``topopt_gran.solve.integrators``); the static
problem's adjoint of a precompressed scene is ``static.py``."""
