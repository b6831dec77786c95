"""The compiled loops generated as module files in a cache directory (issue 18, item 3: no cold start).

The generated modules are written where ``TOPOPT_GRAN_CACHE_DIR`` says, a new process loads
their machine code from numba's disk cache instead of compiling it (numba's own statistics say
so), the cached loops give bitwise the states and gradients of the same source compiled in
memory, kernels that cannot be imported by name fall back to memory, and a changed kernel gives
a new module. Timings are left to benchmarks/cold_start.py.
"""
import importlib
import json
import logging
import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from topopt_gran.elements.hertz_wall import HertzWall, _wall_add_force, _wall_adjoint_acc
from topopt_gran.model.element import CompiledKernels
from topopt_gran.solve import compiled
from topopt_gran.solve.assembly import System
from topopt_gran.solve.compiled import CACHE_ENV, KernelSet, cache_dir, generated
from topopt_gran.solve.integrators import explicit, explicit_adjoint
from topopt_gran.solve.simulate import simulate

from test_adjoint import DT, hex_scene, reduced
from test_compiled import exact_hex

T_END = 1.5e-4
TESTS = Path(__file__).resolve().parent

LOOPS = {"verlet": explicit.block_loop, "rk4": explicit.rk4_block_loop,
         "verlet adjoint": explicit_adjoint.backward_loop, "rk4 adjoint": explicit_adjoint.rk4_backward_loop}


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    """One cache directory for the in-process tests of this file (each kernel set compiles once)."""
    return tmp_path_factory.mktemp("loops")


def _source_file(get, scene) -> str:
    """Where the loop ``get`` hands out for ``scene`` was compiled from."""
    return get(System(scene).compiled).dispatcher.py_func.__code__.co_filename


def _transient(scene, param, target, integrator, history):
    run = simulate(scene, T_END, integrator, DT[integrator])
    rp = reduced(scene, param, target, integrator, "pnorm", "energy", t_end=T_END, history=history)
    return run.final_state, rp.grad(rp.x0)


def test_the_default_cache_directory(monkeypatch):
    for k in (CACHE_ENV, "XDG_CACHE_HOME"):
        monkeypatch.delenv(k, raising=False)
    assert cache_dir() == Path.home() / ".cache" / "topopt_gran" / "loops"
    monkeypatch.setenv("XDG_CACHE_HOME", "/somewhere")
    assert cache_dir() == Path("/somewhere/topopt_gran/loops")
    monkeypatch.setenv(CACHE_ENV, "~/loops")
    assert cache_dir() == Path.home() / "loops"
    monkeypatch.setenv(CACHE_ENV, "off")
    assert cache_dir() is None


def test_the_loops_are_module_files_in_the_cache_directory(shared_cache, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(shared_cache))
    sc = hex_scene()[0]
    simulate(sc, T_END, "verlet", DT["verlet"], step_hook=lambda n, state: None)  # every state: the rows loop
    origin = Path(_source_file(explicit.block_loop, sc))
    assert origin.parent == shared_cache and origin.name.startswith("loops_")
    source = origin.read_text()
    assert "from topopt_gran.elements.hertz_sphere import _touch_add_force_2d as force_kernel_0" in source
    assert "_jit = njit(nogil=True, error_model='numpy', cache=True)" in source and "def verlet_block(" in source
    if not os.environ.get("NUMBA_CACHE_DIR"):  # numba's index beside it
        assert list((shared_cache / "__pycache__").glob(f"{origin.stem}.verlet_block-*.nbi"))
    assert not list(shared_cache.glob(".*.tmp")), "no temporary file is left behind"


@pytest.mark.parametrize("history", ["store", "checkpoint"])
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_the_cached_loops_are_bitwise_the_in_memory_ones(integrator, history, shared_cache, monkeypatch):
    sc, param, target = hex_scene()
    results = {}
    for where in (str(shared_cache), "off"):
        monkeypatch.setenv(CACHE_ENV, where)
        results[where] = _transient(sc, param, target, integrator, history)
        origins = [_source_file(LOOPS[name], sc) for name in (integrator, f"{integrator} adjoint")]
        assert all(o.startswith("<") == (where == "off") for o in origins), origins
    (s_disk, g_disk), (s_mem, g_mem) = results.values()
    for f in ("u", "v", "a"):
        np.testing.assert_array_equal(getattr(s_disk, f), getattr(s_mem, f))
    assert np.abs(g_mem).max() > 0
    np.testing.assert_array_equal(g_disk, g_mem)


def test_force_only_kernels_are_cached_too(shared_cache, monkeypatch):
    """The exact-geometry contact (a force kernel, no adjoint one): forward loops only."""
    sc = exact_hex()[0]
    states = {}
    for where in (str(shared_cache), "off"):
        monkeypatch.setenv(CACHE_ENV, where)
        assert System(sc).compiled.adjoint is None
        states[where] = simulate(sc, T_END, "verlet", DT["verlet"]).final_state
    disk, mem = states.values()
    np.testing.assert_array_equal(disk.u, mem.u)
    np.testing.assert_array_equal(disk.v, mem.v)


def test_kernels_not_importable_by_name_fall_back_to_memory(shared_cache, monkeypatch):
    """A user's kernels defined in a function (as here) or in ``__main__`` step in loops compiled
    in memory, with the same results as the cached loops of the kernels they call."""
    sc, param, target = hex_scene()
    monkeypatch.setenv(CACHE_ENV, str(shared_cache))
    reference = _transient(sc, param, target, "verlet", "store")

    @njit
    def local_force(U, nodes, n, delta0, A, out):
        return _wall_add_force(U, nodes, n, delta0, A, out)

    @njit
    def local_adjoint(U, nodes, n, delta0, A, lam, out, g):
        _wall_adjoint_acc(U, nodes, n, delta0, A, lam, out, g)

    real = HertzWall.compiled
    monkeypatch.setattr(HertzWall, "compiled", lambda self, group, params, X: CompiledKernels(
        local_force, local_adjoint, real(self, group, params, X).data))
    before = sorted(shared_cache.glob("loops_*.py"))
    state, grad = _transient(sc, param, target, "verlet", "store")
    assert _source_file(explicit.block_loop, sc).startswith("<")
    assert _source_file(explicit_adjoint.backward_loop, sc).startswith("<")
    assert sorted(shared_cache.glob("loops_*.py")) == before, "nothing written for them"
    np.testing.assert_array_equal(state.u, reference[0].u)
    np.testing.assert_array_equal(state.v, reference[0].v)
    np.testing.assert_array_equal(grad, reference[1])


def test_a_changed_kernel_gives_a_new_module(tmp_path, monkeypatch):
    """The key hashes the kernels' source files: an edit is compiled afresh, never loaded stale."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.syspath_prepend(str(tmp_path))
    kernel_file = tmp_path / "user_kernel_for_cold_start.py"

    def force_with(scale):
        kernel_file.write_text(textwrap.dedent(f"""
            from numba import njit

            @njit
            def add_force(U, out):
                out[0, 0] += {scale} * U[0, 0]
                return 0.0
        """))
        importlib.invalidate_caches()
        module = importlib.reload(sys.modules[kernel_file.stem]) if kernel_file.stem in sys.modules \
            else importlib.import_module(kernel_file.stem)
        ns = generated(KernelSet((module.add_force,), None))
        out = np.zeros((1, 1))
        ns.force(np.ones((1, 1)), ((),), out)
        return Path(ns.__file__), out[0, 0]

    try:
        first, f1 = force_with(2.0)
        second, f2 = force_with(30.0)  # another length too: the .pyc check looks at size and mtime
    finally:
        sys.modules.pop(kernel_file.stem, None)
    assert (f1, f2) == (2.0, 30.0)
    assert first != second and first.exists() and second.exists()
    assert first.parent == second.parent == tmp_path / "cache"


def test_an_unusable_cache_directory_falls_back_to_memory(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(CACHE_ENV, str(blocker / "loops"))
    kernels = System(hex_scene()[0]).compiled.kernels
    with caplog.at_level(logging.WARNING, logger=compiled.__name__):
        ns = generated(kernels)
    assert isinstance(ns, types.SimpleNamespace)
    assert "compiling in memory" in caplog.text


_PROCESS = """
import json
import sys

from test_adjoint import hex_scene, reduced
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators import explicit, explicit_adjoint

sc, param, target = hex_scene()
grads = {}
for integrator in sys.argv[1:]:
    rp = reduced(sc, param, target, integrator, "pnorm", "energy", t_end=1.5e-4)
    rp.f(rp.x0)
    grads[integrator] = rp.grad(rp.x0).tolist()
cs = System(sc).compiled
loops = {"verlet": explicit.block_loop, "rk4": explicit.rk4_block_loop,
         "verlet adjoint": explicit_adjoint.backward_loop, "rk4 adjoint": explicit_adjoint.rk4_backward_loop}
dispatchers = {name: get(cs).dispatcher for name, get in loops.items() if name.split()[0] in sys.argv[1:]}
print(json.dumps({"grads": grads, "files": {k: d.py_func.__code__.co_filename for k, d in dispatchers.items()},
                  "hits": {k: sum(d.stats.cache_hits.values()) for k, d in dispatchers.items()},
                  "misses": {k: sum(d.stats.cache_misses.values()) for k, d in dispatchers.items()}}))
"""


def test_a_new_process_loads_the_loops_from_the_cache(tmp_path):
    """Two processes start at once on an empty directory (both write the Verlet modules), a third
    loads them and compiles RK4's, a fourth compiles nothing."""
    env = {**os.environ, CACHE_ENV: str(tmp_path), "PYTHONPATH": str(TESTS)}
    env.pop("NUMBA_CACHE_DIR", None)  # numba's index beside the modules

    def start(*integrators):
        return subprocess.Popen([sys.executable, "-c", _PROCESS, *integrators], env=env, cwd=tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(proc):
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
        return json.loads(out.strip().splitlines()[-1])

    racing = [result(p) for p in [start("verlet"), start("verlet")]]
    assert all(sum(r["misses"].values()) > 0 for r in racing), "an empty cache: compiled"
    third = result(start("verlet", "rk4"))
    assert third["hits"]["verlet"] > 0 and third["hits"]["verlet adjoint"] > 0, third
    assert third["misses"]["verlet"] == third["misses"]["verlet adjoint"] == 0, third
    fourth = result(start("verlet", "rk4"))
    assert all(n > 0 for n in fourth["hits"].values()) and len(fourth["hits"]) == 4, fourth
    assert all(n == 0 for n in fourth["misses"].values()), fourth
    assert racing[0]["grads"] == racing[1]["grads"] == {"verlet": third["grads"]["verlet"]}
    assert third["grads"] == fourth["grads"]
    assert all(Path(f).parent == tmp_path for f in fourth["files"].values()), fourth["files"]
    assert not list(tmp_path.glob(".*.tmp"))
