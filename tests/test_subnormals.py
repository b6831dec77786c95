"""Subnormal numbers flushed to zero while a run steps (``topopt_gran/solve/subnormals.py``).

Inside a run every thread that steps it (the caller, numba's pool for a threaded run, the
adjoint's prefetch thread) has x86's FTZ and DAZ on, so no state a run produces holds a subnormal
number; outside, the process keeps IEEE gradual underflow. The test scene's wave front makes
subnormal values (kept with ``TOPOPT_GRAN_SUBNORMALS=keep``), and flushing them moves no value of
the run by more than ``ATOL``.
"""
import threading

import numba
import numpy as np
import pytest

from topopt_gran.adjoint.gradient import transient_gradient
from topopt_gran.errors import InputError
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve import mxcsr, subnormals
from topopt_gran.solve.integrators import explicit_adjoint, make_integrator
from topopt_gran.solve.simulate import simulate

from helpers import filled_packing_2d

pytestmark = pytest.mark.skipif(not subnormals.supported(), reason="MXCSR is x86-64's")
needs_two = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba sees one CPU here (NUMBA_NUM_THREADS = 1)")

TINY = np.finfo(float).tiny  # the smallest normal double, 2.2e-308
SUB = 1e-310  # a subnormal double
DT, STEPS = 5e-8, 800  # the wave crosses the 6 x 6 packing (tests/helpers.py)
#: the most that flushing may move a value of the test run (m, m/s, m/s^2): far below any physical
#: value, far above the smallest normal (2.2e-308) that flushed values come from
ATOL = 1e-300


@pytest.fixture(autouse=True)
def _default_setting(monkeypatch):
    """Each test starts from the default (``flush``), whatever the shell that runs the tests set."""
    monkeypatch.delenv(subnormals.ENV, raising=False)


def _flushes() -> bool:
    """Whether this thread's arithmetic flushes: a subnormal times one (DAZ) and a product that
    underflows into the subnormals (FTZ) both give zero."""
    daz = float(np.float64(SUB) * np.float64(1.0)) == 0.0
    ftz = float(np.float64(1e-300) * np.float64(1e-10)) == 0.0
    assert daz == ftz, "FTZ and DAZ are set together"
    return daz


def _subnormals(*arrays) -> int:
    return sum(int(((x != 0) & (np.abs(x) < TINY)).sum()) for x in arrays)


def test_the_scope_flushes_on_the_calling_thread_and_gives_the_setting_back():
    assert not _flushes(), "the process keeps gradual underflow outside a run"
    with subnormals.flushed():
        assert _flushes()
        assert mxcsr.get() & subnormals.FTZ_DAZ == subnormals.FTZ_DAZ
    assert not _flushes()
    with pytest.raises(RuntimeError), subnormals.flushed():
        raise RuntimeError("a run that fails")
    assert not _flushes(), "restored when the run raises"


@needs_two
def test_a_threaded_scope_flushes_on_every_thread_of_numbas_pool_and_restores_them():
    before = mxcsr.get_pool()
    assert all(csr & subnormals.FTZ_DAZ == 0 for csr in before)
    with subnormals.flushed(threads=2):
        inside = mxcsr.get_pool()
    assert len(inside) >= 2 and all(csr & subnormals.FTZ_DAZ == subnormals.FTZ_DAZ for csr in inside)
    assert all(csr & subnormals.FTZ_DAZ == 0 for csr in mxcsr.get_pool())


@needs_two
def test_nested_scopes_give_each_pool_thread_its_own_setting_back():
    """A threaded run inside a serial scope (its caller flushed, the workers not): leaving it gives
    the workers theirs, not the caller's."""
    with subnormals.flushed():
        before = mxcsr.get_pool()
        assert any(csr & subnormals.FTZ_DAZ == 0 for csr in before), "a worker is not flushed yet"
        with subnormals.flushed(threads=2):
            assert all(csr & subnormals.FTZ_DAZ for csr in mxcsr.get_pool())
        assert mxcsr.get_pool() == before
        assert _flushes()
    assert not _flushes()
    assert all(csr & subnormals.FTZ_DAZ == 0 for csr in mxcsr.get_pool())


def test_keep_leaves_gradual_underflow(monkeypatch):
    monkeypatch.setenv(subnormals.ENV, " Keep ")
    with subnormals.flushed(threads=2):
        assert not _flushes()
        assert all(csr & subnormals.FTZ_DAZ == 0 for csr in mxcsr.get_pool())


@pytest.mark.parametrize("value", ["", "no", "0", "1", "nan", "inf", "-1", "flush,keep", "true"])
def test_a_setting_that_is_neither_flush_nor_keep_is_refused_before_the_run(monkeypatch, value):
    monkeypatch.setenv(subnormals.ENV, value)
    with pytest.raises(InputError, match=f"{subnormals.ENV}=.*flush.*keep"):
        simulate(filled_packing_2d(), 10 * DT, "verlet", DT, energy_drift=False)


def _run(threads=1, keep=False, monkeypatch=None):
    """The test run's states, every row through a hook (the rows loop), and its subnormal count."""
    if keep:
        monkeypatch.setenv(subnormals.ENV, "keep")
    rows = []
    res = simulate(filled_packing_2d(), STEPS * DT, "verlet", DT, energy_drift=False, stability_check="off",
                   integrator_options={"threads": threads},
                   step_hook=lambda n, s: rows.append(np.concatenate([s.u, s.v, s.a])))
    if keep:
        monkeypatch.delenv(subnormals.ENV)
    rows = np.array(rows)
    return rows, res.final_state, _subnormals(rows)


@pytest.mark.parametrize("threads", [1, pytest.param(2, marks=needs_two)])
def test_no_state_of_a_run_holds_a_subnormal_and_each_moves_by_less_than_atol(monkeypatch, threads):
    kept, kept_end, n_kept = _run(threads, keep=True, monkeypatch=monkeypatch)
    flushed, end, n_flushed = _run(threads)
    assert n_kept > 0, "the wave front makes subnormal values when they are kept"
    assert n_flushed == 0, "a flushed run's states hold none"
    assert np.abs(flushed).max() > 1e-9, "the wave moved the packing"
    assert np.abs(flushed - kept).max() <= ATOL
    for field in ("u", "v", "a"):
        assert np.abs(getattr(end, field) - getattr(kept_end, field)).max() <= ATOL
    assert not _flushes(), "the run gave the setting back"


@pytest.mark.parametrize("integrator", ["verlet", "newmark"])
def test_a_run_no_observer_reads_steps_flushed_too(monkeypatch, integrator):
    """The bare loops (``Integrator.advance``) keep no state to look at, and the test run's end
    state is the same either way: the loop is called inside the scope, on the calling thread,
    which is where compiled code runs."""
    cls = type(make_integrator(integrator))
    advance, calls = cls.advance, []

    def spy(self, *args, **kwargs):
        calls.append(_flushes())
        return advance(self, *args, **kwargs)

    monkeypatch.setattr(cls, "advance", spy)
    simulate(filled_packing_2d(), 40 * DT, integrator, DT, energy_drift=False, stability_check="off")
    assert calls and all(calls)


def test_the_adjoints_prefetch_thread_recomputes_flushed(monkeypatch):
    """The worker thread beside the sweep, started inside the run's scope, inherits its flags: what
    it runs (a checkpointed history's recomputation, the response's partials) sees the run's
    arithmetic."""
    seen = []

    class History:
        recomputes = True

        def backward_blocks(self, n_buffers=2):
            for k in range(3):
                seen.append((threading.current_thread().name, _flushes()))
                yield k

        def release(self, blk):
            pass

    class Response:
        def block_partials(self, blk):
            seen.append((threading.current_thread().name, _flushes()))
            return blk

    with subnormals.flushed():
        got = list(explicit_adjoint._prefetched(History(), Response()))
    assert [blk for blk, _ in got] == [0, 1, 2]
    assert seen and all(name == "adjoint-prefetch" and flushes for name, flushes in seen)


def test_a_gradient_is_computed_flushed_and_moves_by_less_than_atol(monkeypatch):
    """The gradient of the test scene's response with a checkpointed history (recomputed on the
    prefetch thread where there are two CPUs) against the same with subnormals kept."""
    sc = filled_packing_2d()
    last = [int(i) for i in np.argsort(sc.X[:, 0])[-3:]]
    response = lambda: NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)  # noqa: E731
    flushed = transient_gradient(sc, response(), STEPS * DT, "verlet", DT, history="checkpoint", checkpoint_every=100)
    monkeypatch.setenv(subnormals.ENV, "keep")
    kept = transient_gradient(sc, response(), STEPS * DT, "verlet", DT, history="checkpoint", checkpoint_every=100)
    assert flushed.grad_props.keys() == kept.grad_props.keys() and flushed.grad_props
    for prop, g in flushed.grad_props.items():
        gk = kept.grad_props[prop]
        assert np.abs(gk).max() > 0
        np.testing.assert_allclose(g, gk, rtol=1e-12, atol=1e-12 * np.abs(gk).max())
    assert not _flushes()
