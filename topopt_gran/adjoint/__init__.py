"""The transient discrete adjoint: history recorded in the forward run, the backward
sweeps (Python and compiled) and the gradient with respect to the particle properties."""
