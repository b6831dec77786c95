"""The forward solve: assembly of the element groups, compiled kernels, time integrators,
observers, stability and cost estimates, and ``simulate``."""
