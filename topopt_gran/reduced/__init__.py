"""The reduced problem ``x -> f, grad f, g, jac g`` over a problem's design variables."""
from topopt_gran.reduced.functional import (CRITERIA, OptimizationSpec, ReducedProblem, check_criterion,
                                            start_design)

__all__ = ["CRITERIA", "OptimizationSpec", "ReducedProblem", "check_criterion", "start_design"]
