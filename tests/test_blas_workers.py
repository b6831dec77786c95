"""BLAS stays on the calling thread while several threads of ours compute, and OpenBLAS's idle
workers are stopped first (``integrators.base.blas_on_the_caller``): after a threaded call they
spin for about 0.1 s, and a threaded run or a pipelined sweep would share its cores with them."""
from __future__ import annotations

import contextlib
import os
import threading

import numba
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from topopt_gran.solve.integrators import base, explicit_adjoint, make_integrator


def _openblas_threads() -> list[int]:
    """The thread counts of the loaded pthreads OpenBLAS libraries."""
    return [i["num_threads"] for i in threadpool_info()
            if i["internal_api"] == "openblas" and i.get("threading_layer") == "pthreads"]


def _os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def _wake_openblas_workers() -> tuple[np.ndarray, np.ndarray]:
    """``(a, a @ a)``, a product large enough that OpenBLAS runs it on its threads (its workers then spin)."""
    a = np.random.default_rng(0).random((400, 400))
    return a, a @ a


needs_workers = pytest.mark.skipif(
    not os.path.isdir("/proc/self/task") or not any(n > 1 for n in _openblas_threads()),
    reason="needs Linux and a pthreads OpenBLAS that runs on more than one thread")


@needs_workers
def test_the_scope_stops_openblas_workers_limits_blas_to_one_thread_and_gives_both_back():
    _wake_openblas_workers()
    awake = _os_threads()
    before = _openblas_threads()
    with base.blas_on_the_caller():
        assert _os_threads() < awake  # the workers are gone, not only told to use one thread
        assert all(n == 1 for n in _openblas_threads())
        a, product = _wake_openblas_workers()  # BLAS works in the scope, on the caller
        np.testing.assert_allclose(product, np.einsum("ij,jk->ik", a, a), rtol=1e-12)
        assert _os_threads() < awake  # one thread: no worker started again
        inside = _os_threads()
    assert _openblas_threads() == before
    assert _os_threads() == inside  # leaving starts no worker: none spins after the scope
    a, product = _wake_openblas_workers()  # the next threaded call starts them again
    np.testing.assert_allclose(product, np.einsum("ij,jk->ik", a, a), rtol=1e-12)
    # more threads than inside the scope (not ">= awake": a thread of an earlier test that was
    # ending when ``awake`` was counted made that flaky, 2 runs in 6 at stop 36)
    assert _os_threads() > inside


@needs_workers
def test_scopes_back_to_back_start_no_worker_between_them():
    """Leaving gives the thread count back without starting OpenBLAS's workers (threadpoolctl's limit
    would), so a second threaded run does not wait for workers to end."""
    _wake_openblas_workers()
    with base.blas_on_the_caller():
        quiet = _os_threads()
    for _ in range(3):
        assert _os_threads() == quiet
        with base.blas_on_the_caller():
            assert _os_threads() == quiet


def test_the_scope_is_harmless_with_no_worker_running():
    with base.blas_on_the_caller():
        with base.blas_on_the_caller():  # nested: the inner one finds no worker to stop
            a, product = _wake_openblas_workers()
    np.testing.assert_allclose(product, np.einsum("ij,jk->ik", a, a), rtol=1e-12)


@pytest.fixture
def entered(monkeypatch):
    """Replace the scope by a spy that counts its entries (in base, and where the sweep imported it)."""
    count = [0]

    @contextlib.contextmanager
    def spy():
        count[0] += 1
        yield

    monkeypatch.setattr(base, "blas_on_the_caller", spy)
    monkeypatch.setattr(explicit_adjoint, "blas_on_the_caller", spy)
    return count


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba sees one CPU: no threaded run")
def test_a_threaded_run_enters_the_scope_and_a_serial_one_does_not(entered):
    with make_integrator("verlet").run_scope():
        pass
    assert entered[0] == 0
    with make_integrator("verlet", threads=2).run_scope():
        pass
    assert entered[0] == 1


def test_the_pipelined_sweep_runs_its_worker_inside_the_scope(entered):
    seen = []

    class History:
        recomputes = True

        def backward_blocks(self, n_buffers=2):
            for k in range(3):
                seen.append((threading.current_thread().name, entered[0]))
                yield k

        def release(self, blk):
            pass

    class Response:
        def block_partials(self, blk):
            return blk

    got = [blk for blk, _ in explicit_adjoint._prefetched(History(), Response())]
    assert got == [0, 1, 2]
    assert seen and all(name == "adjoint-prefetch" and n == 1 for name, n in seen)
