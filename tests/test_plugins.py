"""A user's package, installed into a throw-away virtual environment with entry points, gives
topopt_gran an element type and a problem with no edit to this package: ``list`` shows both,
``simulate`` and ``gradcheck`` run them.

The venv is made without pip (fast, offline) and sees this environment's packages through a
``.pth`` file (``site.addsitedir``); the package goes in with this environment's pip: ``pip --python VENV install
--no-deps --no-build-isolation -e tests/plugin_package``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

PLUGIN = Path(__file__).resolve().parent / "plugin_package"


@pytest.fixture(scope="module")
def plugin_python(tmp_path_factory):
    root = tmp_path_factory.mktemp("plugin")
    env = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env)
    py = env / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    # this environment's site-packages as a site dir of the new one (its own .pth files included:
    # topopt_gran is installed editable here)
    parent = sysconfig.get_paths()["purelib"]
    (Path(site) / "parent_env.pth").write_text(f"import site; site.addsitedir({parent!r})\n")
    pkg = root / "plugin_package"
    shutil.copytree(PLUGIN, pkg, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__", "build"))
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        "--no-build-isolation", "--no-index", "-e", str(pkg)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return py, root


def run(py, *args, cwd):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([str(py), "-m", "topopt_gran.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=env)


def test_list_shows_the_plugin_problem_and_element(plugin_python):
    py, root = plugin_python
    r = run(py, "list", cwd=root)
    assert r.returncode == 0, r.stderr
    assert "plug_chain: a chain of plugin springs" in r.stdout and "[package granplug (granplug.chain)]" in r.stdout
    assert "    n = 6" in r.stdout and "beads" in r.stdout  # its parameters, with their specs
    assert "plug_spring: 2 node(s), parameters k;" in r.stdout and "[module granplug.spring]" in r.stdout
    # and the package under test does not know of it: nothing was edited
    assert "plug_chain" not in run(Path(sys.executable), "list", cwd=root).stdout


def test_simulate_and_gradcheck_run_the_plugin_problem(plugin_python):
    py, root = plugin_python
    r = run(py, "simulate", "plug_chain", "--quiet", "--json", str(root / "sim.json"), cwd=root)
    assert r.returncode == 0, r.stderr
    out = json.loads((root / "sim.json").read_text())
    assert out["problem"] == "plug_chain" and out["energy_drift"] < 1e-3
    assert "objective" in out  # simulate of an optimisation problem reports it
    r = run(py, "gradcheck", "plug_chain", "--n-check", "2", "--h", "1e-6", cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["verdict"] == "PASS" and "PASS" in r.stderr
    for integrator in ("verlet", "rk4"):  # its stability estimate comes from its own tangent
        r = run(py, "simulate", "plug_chain", "--integrator", integrator, "--quiet", cwd=root)
        assert r.returncode == 0, r.stderr


def test_a_plugin_that_fails_to_load_is_named_with_its_package(monkeypatch):
    """A broken installed package is one message naming it and its entry point, not a traceback."""
    from topopt_gran.model import element, problem
    from topopt_gran.errors import InputError

    class Dist:
        name = "brokenplug"

    class BrokenEP:
        name, value, dist = "broken", "brokenplug.module", Dist()

        def load(self):
            raise ImportError("No module named 'brokenplug'")

    monkeypatch.setattr(element, "entry_points", lambda group: [BrokenEP()])
    monkeypatch.setattr(element, "_PLUGINS_LOADED", set())
    with pytest.raises(InputError, match="element plugin 'broken' = 'brokenplug.module' .*package brokenplug.* "
                                         "failed to load: ImportError"):
        element.load_plugins()
    with pytest.raises(InputError, match="problem 'broken' of package brokenplug .* failed to load"):
        problem.load_problem_module("broken")
    assert "broken" in problem.known_problems() and problem.problem_origin("broken").startswith("package brokenplug")
