"""Batches of independent transient analyses (GA generations, sweeps, finite differences)."""
from topopt_gran.batch.engines import (BatchEvaluator, BatchResult, ProblemSpec, attach_batch,
                                       evaluate_many, map_tasks)

__all__ = ["BatchEvaluator", "BatchResult", "ProblemSpec", "attach_batch", "evaluate_many", "map_tasks"]
