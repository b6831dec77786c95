"""Batches of independent transient analyses (GA generations, sweeps, finite differences): in-process,
local processes or ``dask.distributed``.

A GA generation, a parameter sweep, a multi-start and a finite-difference
check are all batches of independent transients. :func:`evaluate_many` runs
the objective (and, if asked, the adjoint gradient) of many designs of one
problem; :func:`map_tasks` runs any picklable function over many argument
tuples (the ``sweep`` command uses it). Both return one record per task:
``status`` ``'ok'`` or ``'failed'`` with the error message, the wall time in
the worker, the number of attempts and the worker that ran it; a failure
never loses the other tasks.

Executors (``executor=``):

- ``'inprocess'``: a plain loop here (the default, and used for batches
  smaller than ``min_batch`` whatever the executor);
- ``'processes'``: a ``concurrent.futures.ProcessPoolExecutor`` (spawned
  workers, one BLAS/numba thread each);
- ``'dask'``: a ``dask.distributed.Client``: ``scheduler=None | 'local'``
  starts a ``LocalCluster`` on loopback (``n_workers`` processes, one thread
  each); ``scheduler='tcp://host:port'`` connects to an existing cluster; a
  ``Client`` instance is used as is (and not closed).

What a worker is sent: a :class:`ProblemSpec` (problem name or module path,
overrides, integrator, dt, history, t_end: a few hundred bytes) and the
design vector. It rebuilds the :class:`~topopt_gran.reduced.functional.ReducedProblem`
once per process (:func:`~.spec.problem_for`, a cache keyed by the spec) and a warm-up task
(a two-step transient) loads the numba kernels from their on-disk cache
once per worker before the first real task, so no task pays for imports,
scene assembly or compilation.

Failures and retries (``retries``, default 1; one record shape, :mod:`.results`, and one
policy, :mod:`.retry`, for every engine):

- an exception raised by a task is reported with ``"Type: message"``; a
  :class:`~topopt_gran.errors.TopoptGranError` (bad input, a diverging or
  non-converging transient, a non-finite objective) is deterministic (same
  code, same inputs) and is not retried; any other exception (e.g.
  ``MemoryError``, ``OSError``) is retried up to ``retries`` times;
- a lost worker (the process died): on ``'processes'`` the pool is restarted
  and the tasks that were running are resubmitted up to ``retries`` times;
  on ``'dask'`` the scheduler itself reschedules the tasks of a dead worker
  (``distributed.scheduler.allowed-failures``, set to ``retries`` for the
  ``LocalCluster`` started here) and a task that exhausts them is reported
  as lost (``KilledWorker``); other communication failures are resubmitted
  up to ``retries`` times.

The GA hook: ``ReducedProblem.f_many(X)`` delegates to ``rp.batch`` when one
is attached (:func:`attach_batch`), so ``BreederGA`` (which evaluates each
generation's new designs in one ``f_many`` call through
``RunContext.f_many``) runs them in parallel; failed designs come back as
``inf`` (``RunContext`` saves them to ``failed_design.json`` and gives them
fitness ``inf``). See docs/parallel.md.

The package, one job per module: :mod:`.spec` (the spec and its per-process
cache), :mod:`.worker` (what runs in a worker), :mod:`.results` (the task record
and the batch results), :mod:`.retry` (the retry policy), :mod:`.engines` (one
module per executor), :mod:`.evaluator` (map_tasks, BatchEvaluator,
evaluate_many, attach_batch), :mod:`.scheduler_check` (``--scheduler`` refused
before any run), :mod:`.differences` (the finite-difference stencil),
:mod:`.environment` (the workers' environment).
"""
from topopt_gran.batch.engines import EXECUTORS, resolve_executor
from topopt_gran.batch.evaluator import BatchEvaluator, attach_batch, evaluate_many, map_tasks
from topopt_gran.batch.results import BatchResult, TaskResults
from topopt_gran.batch.scheduler_check import check_scheduler
from topopt_gran.batch.spec import ProblemSpec, problem_for

__all__ = ["BatchEvaluator", "BatchResult", "EXECUTORS", "ProblemSpec", "TaskResults", "attach_batch",
           "check_scheduler", "evaluate_many", "map_tasks", "problem_for", "resolve_executor"]
