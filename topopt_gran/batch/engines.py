"""Batches of independent transient analyses: in-process, local processes or ``dask.distributed``.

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
once per process (module-level cache keyed by the spec) and a warm-up task
(a two-step transient) loads the numba kernels from their on-disk cache
once per worker before the first real task, so no task pays for imports,
scene assembly or compilation.

Failures and retries (``retries``, default 1):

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
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from topopt_gran.errors import InputError, InstabilityError, TopoptGranError

EXECUTORS = ("inprocess", "processes", "dask")
#: environment of worker processes started here: one thread per worker
#: (the transient kernels are serial; two workers per two cores, not four threads).
_ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMBA_NUM_THREADS": "1"}


# ----------------------------------------------------------------------------- problem spec
@dataclass(frozen=True)
class ProblemSpec:
    """What a worker needs to rebuild a reduced problem: cheap to ship, rebuilt once per process.

    ``overrides`` maps problem parameters to values (or ``--set`` strings);
    ``integrator``, ``dt``, ``history``, ``t_end``, ``criterion``: ``None`` = the problem's.
    """

    name_or_path: str
    overrides: dict = field(default_factory=dict)
    integrator: str | None = None
    dt: float | None = None
    history: str | None = None
    t_end: float | None = None
    criterion: str | None = None

    def __hash__(self):
        return hash(self.key())

    def key(self) -> str:
        """Cache key: equal for specs that build the same reduced problem."""
        path = self.name_or_path
        if path.endswith(".py") or os.sep in path:
            path = os.path.abspath(path)
        return json.dumps([path, sorted((str(k), repr(v)) for k, v in self.overrides.items()),
                           self.integrator, None if self.dt is None else repr(float(self.dt)), self.history,
                           None if self.t_end is None else repr(float(self.t_end)), self.criterion])

    def build(self):
        """A fresh :class:`ReducedProblem` (not cached; see :func:`problem_for`)."""
        from topopt_gran.model.problem import build_problem
        from topopt_gran.reduced.functional import ReducedProblem

        prob = build_problem(self.name_or_path, dict(self.overrides))
        return ReducedProblem(prob, integrator=self.integrator, dt=self.dt, history=self.history,
                              t_end=self.t_end, criterion=self.criterion)

    @classmethod
    def from_reduced(cls, rp, name_or_path: str | None = None) -> "ProblemSpec":
        """The spec that rebuilds ``rp`` (its problem's parameters, integrator, dt, history, t_end).

        ``name_or_path`` is needed when the problem came from a module file
        (its ``Problem.name`` is then not a registered name).
        """
        from topopt_gran.model.problem import known_problems

        name = name_or_path or rp.problem.name
        if name_or_path is None and name not in known_problems():
            raise InputError(f"problem {name!r} is not a registered problem; give name_or_path (the module "
                             "file it was built from) so that workers can rebuild it")
        return cls(name, dict(rp.problem.params), rp.integrator, float(rp.dt), rp.history, float(rp.t_end),
                   rp.criterion)


#: spec key -> ReducedProblem, per process (a worker rebuilds a problem once)
_PROBLEMS: "OrderedDict[str, Any]" = OrderedDict()
_PROBLEM_CACHE_SIZE = 4
_WARMED: set = set()


def problem_for(spec: ProblemSpec):
    """The cached :class:`ReducedProblem` of ``spec`` in this process (built on first use)."""
    key = spec.key()
    rp = _PROBLEMS.get(key)
    if rp is None:
        rp = spec.build()
        _PROBLEMS[key] = rp
        while len(_PROBLEMS) > _PROBLEM_CACHE_SIZE:
            _PROBLEMS.popitem(last=False)
    _PROBLEMS.move_to_end(key)
    return rp


def clear_cache() -> None:
    """Forget the cached problems of this process."""
    _PROBLEMS.clear()
    _WARMED.clear()


def warm_worker(spec: ProblemSpec | None = None, gradients: bool = False) -> dict:
    """Import the kernels, build ``spec``'s problem and run a two-step transient (loads numba's cache).

    Runs once per worker process and spec (later calls return at once).
    Never raises: a problem that cannot be built is reported by the tasks.
    """
    t0 = time.perf_counter()
    key = (None if spec is None else spec.key(), bool(gradients))
    out = {"worker": _worker_name(), "warmed": False, "error": None}
    if key in _WARMED:
        return {**out, "wall_time_s": 0.0}
    try:
        from topopt_gran import elements
        from topopt_gran.solve import integrators, simulate  # noqa: F401  (the kernels' modules)

        if spec is None:  # no problem to build: a two-bead transient loads the common kernels
            from topopt_gran.model import lattice
            from topopt_gran.model.materials import BEAD_RADIUS
            from topopt_gran.solve.simulate import simulate as _simulate

            scene = lattice.build_scene(lattice.chain_layout(2, BEAD_RADIUS, "steel"))
            scene.velocity0[0, 0] = 0.1
            _simulate(scene, 2e-6, "newmark", 1e-6, energy_drift=False)
        else:
            from topopt_gran.reduced.functional import ReducedProblem

            rp = problem_for(spec)
            rp.evaluate(rp.x0, t_end=2 * rp.dt)
            if gradients:
                short = ReducedProblem(rp.problem, integrator=rp.integrator, dt=rp.dt, history=rp.history,
                                       t_end=2 * rp.dt)
                short.f(short.x0)
                short.grad(short.x0)
        out["warmed"] = True
        _WARMED.add(key)
    except Exception as exc:  # reported per task instead
        out["error"] = f"{type(exc).__name__}: {exc}"
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


# ----------------------------------------------------------------------------- tasks
def design_task(spec: ProblemSpec, x: np.ndarray, gradients: bool = False) -> dict:
    """One design on a worker: objective (forward only, as ``rp.evaluate``) or ``f`` and ``grad``."""
    rp = problem_for(spec)
    if gradients:
        f = float(rp.f(x))
        g = rp.grad(x)
    else:
        f, g = float(rp.evaluate(x)["criterion"]), None
    if not np.isfinite(f):
        raise InstabilityError(f"non-finite objective {f}")
    if g is not None and not np.isfinite(g).all():
        raise InstabilityError(f"non-finite gradient ({int((~np.isfinite(g)).sum())} components)")
    return {"objective": f, "gradient": g, "fingerprint": rp.fingerprint}


def _call(func: Callable, args: tuple, hook: Callable | None, index: int, attempt: int) -> dict:
    """Run one task, turning an exception into a ``'failed'`` record (runs in the worker)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = {"index": index, "attempt": attempt, "worker": _worker_name()}
    try:
        if hook is not None:
            hook(index, attempt)
        value = func(*args)
    except Exception as exc:  # reported per task, the batch goes on
        return {**out, "status": "failed", "value": None, "error": f"{type(exc).__name__}: {exc}",
                "retry": not isinstance(exc, TopoptGranError), "wall_time_s": time.perf_counter() - t0,
                "cpu_time_s": time.process_time() - c0}
    return {**out, "status": "ok", "value": value, "error": None, "retry": False,
            "wall_time_s": time.perf_counter() - t0, "cpu_time_s": time.process_time() - c0}


def _done(on_done: Callable | None, index: int, record: dict) -> dict:
    """A task's final record; ``on_done(index, record)`` sees it as soon as it is known (``sweep``)."""
    if on_done is not None:
        on_done(index, record)
    return record


# ----------------------------------------------------------------------------- engines
class _InProcess:
    name = "inprocess"
    n_workers = 1

    def warm(self, spec, gradients):
        return [warm_worker(spec, gradients)]

    def run(self, func, arglist, hook, retries, on_done=None):
        results = [None] * len(arglist)
        for i, args in enumerate(arglist):
            attempt = 1
            while True:
                r = _call(func, args, hook, i, attempt)
                if r["status"] == "ok" or not r["retry"] or attempt > retries:
                    break
                attempt += 1
            results[i] = _done(on_done, i, r)
        return results

    def close(self):
        pass


@contextlib.contextmanager
def _environ(values: dict):
    """Set environment variables (unless already set) while worker processes start."""
    old = {k: os.environ.get(k) for k in values}
    for k, v in values.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _Processes:
    """``ProcessPoolExecutor`` (spawn): at most ``n_workers`` tasks in flight, restarted when broken."""

    name = "processes"

    def __init__(self, n_workers: int):
        self.n_workers = int(n_workers)
        self.pool = None
        self.warm_args = (None, False)

    def _start(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, wait

        with _environ(_ONE_THREAD):
            self.pool = ProcessPoolExecutor(self.n_workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=warm_worker, initargs=self.warm_args)
            # start every worker now (inside the one-thread environment) and wait for the warm-up
            futs = [self.pool.submit(warm_worker, *self.warm_args) for _ in range(self.n_workers)]
            wait(futs)
        return [f.result() for f in futs if f.exception() is None]

    def warm(self, spec, gradients):
        # the pool's initializer warms every worker (restarted ones too); a pool
        # already running for another spec builds it lazily in each worker
        if self.pool is not None:
            return []
        self.warm_args = (spec, gradients)
        return self._start()

    def run(self, func, arglist, hook, retries, on_done=None):
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        if self.pool is None:
            self._start()
        results = [None] * len(arglist)
        attempts = [0] * len(arglist)
        pending = deque(range(len(arglist)))
        inflight = {}

        def lost(i, exc):
            if attempts[i] <= retries:
                pending.appendleft(i)
            else:
                results[i] = _done(on_done, i, {"index": i, "attempt": attempts[i], "worker": None,
                                                "status": "failed", "value": None, "retry": False,
                                                "wall_time_s": float("nan"),
                                                "error": f"lost worker: {type(exc).__name__}: {exc}"})

        def finish(fut, i):
            try:
                r = fut.result()
            except BrokenProcessPool as exc:
                lost(i, exc)
                return True
            except Exception as exc:  # e.g. an argument that cannot be pickled
                lost(i, exc)
                return False
            if r["status"] != "ok" and r["retry"] and attempts[i] <= retries:
                pending.appendleft(i)
            else:
                results[i] = _done(on_done, i, r)
            return False

        while pending or inflight:
            while pending and len(inflight) < self.n_workers:
                i = pending.popleft()
                attempts[i] += 1
                try:
                    fut = self.pool.submit(_call, func, arglist[i], hook, i, attempts[i])
                except BrokenProcessPool:  # broke since the last wait: not this task's fault
                    attempts[i] -= 1
                    pending.appendleft(i)
                    if inflight:
                        break  # the wait below collects the broken tasks and restarts the pool
                    self._restart()
                    continue
                inflight[fut] = i
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                broken |= finish(fut, inflight.pop(fut))
            if broken:
                # every task in flight on a broken pool fails; take the ones that finished first
                rest, _ = wait(list(inflight))
                for fut in rest:
                    finish(fut, inflight.pop(fut))
                self._restart()
        return results

    def _restart(self):
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = None
        self._start()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


class _Dask:
    """A ``dask.distributed`` client: own ``LocalCluster`` (``None``/``'local'``), an address, or a Client."""

    name = "dask"

    def __init__(self, scheduler, n_workers: int, retries: int):
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise InputError("the dask executor needs dask.distributed: pip install 'dask[distributed]'") from None
        self.cluster = None
        self.own_client = True
        if scheduler is None or scheduler == "local":
            with dask.config.set({"distributed.scheduler.allowed-failures": int(retries)}), _environ(_ONE_THREAD):
                self.cluster = LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                                            dashboard_address=None, host="127.0.0.1",
                                            # no dashboard; its health/metrics server on a free loopback port
                                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            self.client = Client(self.cluster, set_as_default=False)
        elif isinstance(scheduler, str):
            try:
                self.client = Client(scheduler, set_as_default=False, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot connect to the dask scheduler at {scheduler!r}: {exc}") from None
        else:  # a Client
            self.client, self.own_client = scheduler, False
        self._warmed = set()

    @property
    def n_workers(self) -> int:
        return len(self.client.nthreads())

    def warm(self, spec, gradients):
        # client.run: on every worker now; a worker started later warms lazily on its first task
        key = (None if spec is None else spec.key(), bool(gradients))
        if key in self._warmed:
            return []
        out = self.client.run(warm_worker, spec, gradients)
        self._warmed.add(key)
        return list(out.values())

    def run(self, func, arglist, hook, retries, on_done=None):
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        token = os.urandom(4).hex()
        results = [None] * len(arglist)
        attempts = [0] * len(arglist)
        futs = {}

        def submit(i):
            attempts[i] += 1
            f = self.client.submit(_call, func, arglist[i], hook, i, attempts[i], pure=False,
                                   key=f"topopt-task-{token}-{i}-{attempts[i]}")
            futs[f] = i
            return f

        ac = as_completed([submit(i) for i in range(len(arglist))], loop=self.client.loop)
        for fut in ac:
            i = futs.pop(fut)
            try:
                r = fut.result()
            except KilledWorker as exc:  # the scheduler's own retries are spent
                r = {"status": "failed", "retry": False, "error": f"lost worker: KilledWorker: {exc}"}
            except Exception as exc:  # communication, cancellation
                r = {"status": "failed", "retry": True, "error": f"lost worker: {type(exc).__name__}: {exc}"}
            fut.release()
            if r["status"] != "ok" and r["retry"] and attempts[i] <= retries:
                ac.add(submit(i))
                continue
            if "index" not in r:
                r = {"index": i, "attempt": attempts[i], "worker": None, "value": None,
                     "wall_time_s": float("nan"), **r}
            results[i] = _done(on_done, i, r)
        return results

    def close(self):
        if self.own_client:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.cluster = None


def _engine(executor: str, scheduler, n_workers: int, retries: int):
    if executor != "inprocess" and not (isinstance(n_workers, (int, np.integer)) and n_workers >= 1):
        raise InputError(f"n_workers={n_workers!r}: give at least one worker (--workers 1 or more)")
    if executor == "inprocess":
        return _InProcess()
    if executor == "processes":
        return _Processes(n_workers)
    if executor == "dask":
        return _Dask(scheduler, n_workers, retries)
    raise InputError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")


def resolve_executor(executor: str | None, scheduler) -> tuple[str, Any]:
    """``(executor, scheduler)`` from the pair or a CLI-style ``--scheduler`` value.

    ``executor=None``: ``'dask'`` if a scheduler is given, else ``'inprocess'``.
    ``scheduler`` ``'inprocess'`` / ``'processes'`` name those executors
    (the ``--scheduler`` option of the CLI).
    """
    if isinstance(scheduler, str) and scheduler in ("inprocess", "processes"):
        if executor not in (None, scheduler):
            raise InputError(f"scheduler {scheduler!r} contradicts executor {executor!r}")
        return scheduler, None
    if executor is None:
        executor = "dask" if scheduler is not None else "inprocess"
    if executor not in EXECUTORS:
        raise InputError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
    if scheduler is not None and executor != "dask":
        raise InputError(f"a scheduler ({scheduler!r}) is only used by the dask executor, not {executor!r}")
    return executor, scheduler


SCHEDULER_NAMES = ("inprocess", "processes", "local")
#: seconds a ``--scheduler`` address has to answer before it is refused
SCHEDULER_TIMEOUT_S = 5.0


def check_scheduler(scheduler, option: str = "--scheduler", timeout: float = SCHEDULER_TIMEOUT_S) -> None:
    """Refuse a malformed or unreachable scheduler before any evaluation (within ``timeout`` s).

    Accepted: ``None``, ``inprocess``, ``processes``, ``local``, a dask ``Client``, or the
    address of a running dask scheduler, ``tcp://host:port`` / ``tls://host:port`` /
    ``host:port``, which must accept a connection now.
    """
    if scheduler is None or scheduler in SCHEDULER_NAMES or not isinstance(scheduler, str):
        if scheduler is not None and not isinstance(scheduler, str) and not hasattr(scheduler, "submit"):
            raise InputError(f"{option} {scheduler!r}: give one of {', '.join(SCHEDULER_NAMES)}, a dask "
                             "scheduler address (tcp://host:port) or a dask Client")
        return
    host, port = _parse_address(scheduler, option)
    t0 = time.perf_counter()
    try:  # a plain connection first: "refused" is known at once (dask's connect retries until its timeout)
        with socket.create_connection((host, port), timeout=timeout):
            pass
        why = None
    except OSError as exc:
        why = f"timed out after {timeout:g} s" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
    if why is None:
        left = max(0.5, timeout - (time.perf_counter() - t0))
        why = _dask_handshake(scheduler if "://" in scheduler else f"tcp://{scheduler}", left)
    if why is not None:
        raise InputError(f"{option} {scheduler!r}: no dask scheduler answers at {host}:{port} ({why}); "
                         f"start one (`dask scheduler`) or use {', '.join(SCHEDULER_NAMES)}")


def _dask_handshake(address: str, timeout: float) -> str | None:
    """None if a dask scheduler at ``address`` completes dask's connection handshake within
    ``timeout`` s, else why not (refused, timed out, something else listening)."""
    import asyncio

    try:
        from distributed.comm import connect
    except ImportError:
        return "dask.distributed is not installed: pip install 'dask[distributed]'"

    async def probe():
        comm = await connect(address, timeout=timeout)
        await comm.close()

    try:
        asyncio.run(asyncio.wait_for(probe(), timeout))
    except (asyncio.TimeoutError, TimeoutError):
        return f"timed out after {timeout:.3g} s"
    except OSError as exc:
        cause = exc.__cause__ if isinstance(exc.__cause__, OSError) else exc
        return cause.strerror or str(exc)
    except Exception as exc:  # a server that does not speak dask's protocol, e.g. an HTTP proxy
        return f"the server there does not speak dask's protocol ({type(exc).__name__})"
    return None


def _parse_address(address: str, option: str) -> tuple[str, int]:
    """``(host, port)`` of ``[tcp|tls]://host:port`` or ``host:port``, or InputError saying what is wrong."""
    want = f"one of {', '.join(SCHEDULER_NAMES)}, or the address of a dask scheduler, tcp://host:port"
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        raise InputError(f"{option} {address!r}: unknown scheme {scheme!r}; give {want}")
    host, colon, port_text = rest.rpartition(":")
    host = host.strip("[]")
    if not colon or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise InputError(f"{option} {address!r} is not a scheduler name or host:port address; give {want}")
    return host, int(port_text)


# ----------------------------------------------------------------------------- results
@dataclass
class TaskResults:
    """One record per task of :func:`map_tasks` (in input order)."""

    values: list
    status: list  # 'ok' | 'failed'
    errors: list  # None or "Type: message"
    wall_time_s: np.ndarray  # per task, measured in the worker (nan: lost)
    attempts: list
    workers: list
    executor: str
    n_workers: int
    total_wall_time_s: float
    setup_time_s: float = 0.0  # starting workers, shipping and warming up
    cpu_time_s: np.ndarray = None  # per task, CPU time of the worker process (nan: lost)

    @property
    def ok(self) -> np.ndarray:
        return np.array([s == "ok" for s in self.status], dtype=bool)

    @property
    def failed(self) -> list[int]:
        """Indices of the failed tasks."""
        return [i for i, s in enumerate(self.status) if s != "ok"]

    def tasks(self) -> list[dict]:
        return [{"index": i, "status": s, "error": e, "wall_time_s": float(t), "attempts": a, "worker": w}
                for i, (s, e, t, a, w) in enumerate(zip(self.status, self.errors, self.wall_time_s,
                                                        self.attempts, self.workers))]


@dataclass
class BatchResult(TaskResults):
    """:func:`evaluate_many`: per design objective (nan if failed) and gradient (rows; nan if failed)."""

    objectives: np.ndarray = None
    gradients: np.ndarray | None = None

    def objectives_or_inf(self) -> np.ndarray:
        return np.where(self.ok, self.objectives, np.inf)

    def summary(self) -> dict:
        return {"executor": self.executor, "n_workers": self.n_workers, "n": len(self.status),
                "n_failed": len(self.failed), "total_wall_time_s": self.total_wall_time_s,
                "setup_time_s": self.setup_time_s, "task_wall_time_s": float(np.nansum(self.wall_time_s)),
                "failures": {i: self.errors[i] for i in self.failed}}


def _collect(records, executor, n_workers, t_total, t_setup) -> TaskResults:
    return TaskResults(values=[r["value"] for r in records], status=[r["status"] for r in records],
                       errors=[r["error"] for r in records],
                       wall_time_s=np.array([r["wall_time_s"] for r in records], dtype=float),
                       attempts=[r["attempt"] for r in records], workers=[r["worker"] for r in records],
                       executor=executor, n_workers=n_workers, total_wall_time_s=t_total, setup_time_s=t_setup,
                       cpu_time_s=np.array([r.get("cpu_time_s", np.nan) for r in records], dtype=float))


# ----------------------------------------------------------------------------- evaluator
class BatchEvaluator:
    """Evaluates batches of designs of one :class:`ProblemSpec` on a persistent set of workers.

    The pool or cluster is started on first use and kept until :meth:`close`
    (or the end of a ``with`` block), so GA generations reuse warm workers.
    ``min_batch``: batches smaller than this run in this process.
    ``fingerprint``: if given, each result's problem fingerprint must match
    (the worker rebuilt the same problem).
    """

    def __init__(self, spec: ProblemSpec, executor: str | None = None, scheduler=None, n_workers: int = 2,
                 retries: int = 1, min_batch: int = 2, fingerprint: str | None = None):
        self.spec = spec
        self.executor, self.scheduler = resolve_executor(executor, scheduler)
        self.n_workers, self.retries, self.min_batch = int(n_workers), int(retries), int(min_batch)
        self.fingerprint = fingerprint
        self._engine = None
        self._local = None
        self.last_result: BatchResult | None = None

    def engine(self):
        if self._engine is None:
            self._engine = _engine(self.executor, self.scheduler, self.n_workers, self.retries)
        return self._engine

    def evaluate(self, designs, gradients: bool = False, before_task: Callable | None = None) -> BatchResult:
        """Objective (and gradient) of each row of ``designs``.

        ``before_task(index, attempt)``: called in the worker before each task
        (fault injection and instrumentation; must be picklable).
        """
        t_start = time.perf_counter()
        X = [np.array(x, dtype=float) for x in designs]
        if len(X) < self.min_batch or self.executor == "inprocess":
            if self._local is None:
                self._local = _InProcess()
            eng = self._local
        else:
            eng = self.engine()
        t0 = time.perf_counter()
        eng.warm(self.spec, gradients)
        t_setup = time.perf_counter() - t0
        records = eng.run(design_task, [(self.spec, x, bool(gradients)) for x in X], before_task, self.retries)
        base = _collect(records, eng.name, eng.n_workers, time.perf_counter() - t_start, t_setup)
        n = len(X)
        objectives = np.full(n, np.nan)
        grads = None
        for i, v in enumerate(base.values):
            if v is None:
                continue
            if self.fingerprint is not None and v["fingerprint"] != self.fingerprint:
                raise InputError(f"a worker rebuilt a different problem (fingerprint {v['fingerprint']} "
                                 f"instead of {self.fingerprint}); the spec {self.spec} does not rebuild it")
            objectives[i] = v["objective"]
            if gradients:
                if grads is None:
                    grads = np.full((n, len(v["gradient"])), np.nan)
                grads[i] = v["gradient"]
        res = BatchResult(**{k: getattr(base, k) for k in TaskResults.__dataclass_fields__},
                          objectives=objectives, gradients=grads)
        self.last_result = res
        return res

    def f_many(self, rp, X) -> np.ndarray:
        """``ReducedProblem.f_many`` with this evaluator attached: objectives, ``inf`` where a design failed.

        Adds one forward analysis per design to ``rp.n_forward``.
        """
        res = self.evaluate(np.asarray(X, dtype=float).reshape(len(X), -1))
        rp.n_forward += len(res.status)
        return res.objectives_or_inf()

    def close(self) -> None:
        if self._engine is not None:
            self._engine.close()
            self._engine = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def evaluate_many(problem_spec: ProblemSpec, designs, gradients: bool = False, executor: str | None = None,
                  scheduler=None, retries: int = 1, n_workers: int = 2, min_batch: int = 2,
                  before_task: Callable | None = None) -> BatchResult:
    """Objective (and gradient) of each design of ``problem_spec``; see the module docstring.

    Starts and stops its own workers; for repeated batches keep a
    :class:`BatchEvaluator` (or pass a dask ``Client`` as ``scheduler``).
    """
    if not isinstance(problem_spec, ProblemSpec):
        raise InputError(f"evaluate_many needs a ProblemSpec, not {type(problem_spec).__name__}")
    with BatchEvaluator(problem_spec, executor, scheduler, n_workers, retries, min_batch) as ev:
        return ev.evaluate(designs, gradients, before_task)


def map_tasks(func: Callable, arglist: Sequence[tuple], executor: str | None = None, scheduler=None,
              retries: int = 1, n_workers: int = 2, before_task: Callable | None = None,
              warm: ProblemSpec | None = None, on_done: Callable | None = None) -> TaskResults:
    """``func(*args)`` for each tuple of ``arglist`` (``func`` picklable: a module-level function).

    Same executors, failure records and retries as :func:`evaluate_many`.
    ``on_done(index, record)`` is called here, in this process, as each task's
    final record arrives (``sweep`` writes its rows as they finish).
    """
    executor, scheduler = resolve_executor(executor, scheduler)
    arglist = [tuple(a) for a in arglist]
    t_start = time.perf_counter()
    if len(arglist) < 2:
        executor = "inprocess"
    eng = _engine(executor, scheduler, n_workers, retries)
    try:
        t0 = time.perf_counter()
        eng.warm(warm, False)
        t_setup = time.perf_counter() - t0
        records = eng.run(func, arglist, before_task, retries, on_done)
        return _collect(records, eng.name, eng.n_workers, time.perf_counter() - t_start, t_setup)
    finally:
        eng.close()


# ----------------------------------------------------------------------------- hooks
def attach_batch(rp, executor: str | None = None, scheduler=None, n_workers: int = 2, retries: int = 1,
                 spec: ProblemSpec | None = None, name_or_path: str | None = None,
                 min_batch: int = 2) -> BatchEvaluator:
    """Make ``rp.f_many`` (the GA's population evaluation) run on a batch evaluator; returns it.

    ``spec`` defaults to :meth:`ProblemSpec.from_reduced` (``name_or_path``
    for a problem built from a module file). Use as a context manager to
    stop the workers and detach afterwards::

        with attach_batch(rp, scheduler=args.scheduler, name_or_path=args.problem):
            BreederGA().run(rp, ...)
    """
    if spec is None:
        spec = ProblemSpec.from_reduced(rp, name_or_path)
    elif problem_for(spec).fingerprint != rp.fingerprint:  # built once here, reused for small batches
        raise InputError(f"the spec {spec} builds a problem with fingerprint {problem_for(spec).fingerprint}, "
                         f"not this problem's {rp.fingerprint}")
    ev = _AttachedEvaluator(rp, spec, executor, scheduler, n_workers, retries, min_batch,
                            fingerprint=rp.fingerprint)
    rp.batch = ev
    return ev


class _AttachedEvaluator(BatchEvaluator):
    def __init__(self, rp, *args, **kw):
        super().__init__(*args, **kw)
        self.rp = rp

    def close(self) -> None:
        super().close()
        if getattr(self.rp, "batch", None) is self:
            self.rp.batch = None


def central_differences(rp, x, indices, h: float = 1e-5) -> np.ndarray:
    """``(f(x + h e_i) - f(x - h e_i)) / 2h`` for ``i`` in ``indices``, all points in one ``rp.f_many``.

    With a batch evaluator attached (:func:`attach_batch`) the ``2 len(indices)``
    transients run in parallel (``gradcheck``'s finite differences).
    ``f`` is the forward-only objective, the same as ``rp.evaluate(x)["objective"]``.
    """
    x = np.asarray(x, dtype=float)
    idx = [int(i) for i in indices]
    X = np.empty((2 * len(idx), x.size))
    for k, i in enumerate(idx):
        X[2 * k], X[2 * k + 1] = x, x
        X[2 * k, i] += h
        X[2 * k + 1, i] -= h
    f = np.asarray(rp.f_many(X), dtype=float)
    return (f[0::2] - f[1::2]) / (2 * h)


__all__ = ["ProblemSpec", "BatchEvaluator", "BatchResult", "TaskResults", "evaluate_many", "map_tasks",
           "attach_batch", "central_differences", "problem_for", "warm_worker", "design_task",
           "resolve_executor", "EXECUTORS"]
