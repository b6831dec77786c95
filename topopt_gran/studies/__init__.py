"""Studies as library code: a problem run forward with its outputs, optimisation runs,
comparisons and gradient checks. The CLI is a thin layer over these."""
