"""The defaults of the optimisation studies, import-light: the CLI's ``--help`` reads them."""

#: The optimiser ``optimize`` runs when none is named: the adjoint-ranked discrete search,
#: chosen by the measurements of docs/optimisers.md (0/1 designs, the best plain peaks, fewest analyses).
DEFAULT_OPTIMIZER = "discrete"

#: ``gradcheck``'s defaults: the finite-difference step and the relative error it calls a PASS. Central
#: differences of these objectives at h = 1e-5 carry ~2e-5 of truncation error (it falls as h^2:
#: 1.6e-7 at 1e-6, hex_min_end k = 3), so the default step is 1e-6 and the tolerance 1e-5.
GRADCHECK_H = 1e-6
GRADCHECK_TOL = 1e-5
