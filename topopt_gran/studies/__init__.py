"""Studies as library code: a problem run forward with its outputs, optimisation runs,
comparisons, gradient checks and parameter sweeps. The CLI is a thin layer over these.

One job per module: :mod:`.forward` (a problem run forward), :mod:`.prepare` (the problem,
reduced problem and optimiser a study checks and builds), :mod:`.optimize` (one optimisation
run and its run directory), :mod:`.postprocess` (the figures of ``result.json``),
:mod:`.pictures` (its pictures and VTK files), :mod:`.compare` (several optimisers side by
side), :mod:`.gradcheck` (adjoint against finite differences), :mod:`.sweep` (the rows of a
parameter sweep), :mod:`.sweep_report` (what a sweep writes), :mod:`.defaults` (the defaults
the CLI's help shows)."""
