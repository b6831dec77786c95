"""Small scenes shared by the tests, and the CLI run in this process."""
import contextlib
import io

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.solve.observers import Observer
from topopt_gran.model.materials import BEAD_RADIUS


def two_spheres(v=0.2, material="steel", geometry="linearised"):
    lay = lattice.chain_layout(2, BEAD_RADIUS, material)
    sc = lattice.build_scene(lay, geometry=geometry)
    sc.velocity0[0, 0] = v
    return sc


def small_packing(rows=3, cols=3, sites=((0, 0),), intruder="tc", v0=0.1, walls=True,
                  striker=("row", 0), geometry="linearised"):
    return lattice.square_packing(rows, cols, list(sites), intruder, striker=striker, v0=v0,
                                  walls=walls, geometry=geometry)


def mirror_pairs(X, y0=None, tol=1e-9):
    """Index of each point's mirror image about y = y0."""
    y0 = X[:, 1].mean() if y0 is None else y0
    Xm = X.copy()
    Xm[:, 1] = 2 * y0 - X[:, 1]
    d = np.linalg.norm(X[:, None, :] - Xm[None, :, :], axis=2)
    j = d.argmin(axis=1)
    assert np.all(d[np.arange(len(X)), j] < tol * np.abs(X).max())
    return j


def assert_stays_at_rest(scene, label: str, t_end: float = 1e-4) -> None:
    """A precompressed ``scene`` with its striker stopped stays in its static state under the
    transient (Verlet, every dof, wall and contact): ``max |u| <= 1e-12`` of the largest overlap
    (at least 1e-7 m: a real load), ``max |v| <= 1e-12`` m/s (printed with -s)."""
    from topopt_gran.solve.simulate import simulate

    scene.velocity0[:] = 0.0
    run = simulate(scene, t_end, integrator="verlet")
    delta0 = scene.elements["contacts"].data["delta0"].max()
    u, v = np.abs(run.final_state.u).max(), np.abs(run.final_state.v).max()
    print(f"\n{label}: max |u| = {u:.1e} m, max |v| = {v:.1e} m/s after {t_end:g} s; largest overlap {delta0:.1e} m")
    assert delta0 > 1e-7
    assert u <= 1e-12 * delta0
    assert v <= 1e-12


def cli(argv: list[str]) -> tuple[int, str]:
    """``topopt-gran ARGV`` in this process: (exit status, what it wrote on stderr)."""
    from topopt_gran.cli.app import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    return rc, err.getvalue()


def filled_packing_2d(geometry="linearised"):
    """A 6 x 6 packing with an intruder in every site, walls and a centred striker at 0.5 m/s: the
    fast-path tests' 2-D scene (800 steps of 5e-8 s take the wave to the walls)."""
    sites = [(r, c) for r in range(5) for c in range(5)]
    return small_packing(6, 6, sites, striker="centre", v0=0.5, geometry=geometry).scene


def crystal_3d():
    """A 4 x 4 x 4 simple-cubic crystal in walls, struck at a face bead: the fast-path tests' 3-D scene."""
    from topopt_gran.model import lattice3d

    return lattice3d.crystal_packing("sc", (4, 4, 4), aim=("bead", (0, 1, 1)), v0=0.5).scene


#: the scenes every fast path is checked on against its reference path
FAST_PATH_SCENES = {"2-D, walls and intruders": filled_packing_2d,
                    "2-D exact geometry": lambda: filled_packing_2d("exact"), "3-D, walls": crystal_3d,
                    # fixed dofs: the Verlet loops divide by M_inf (inf there) where Python multiplies by free
                    "2-D, x only": lambda: filled_packing_2d().restrict_dofs("x")}


class Reads(Observer):
    """An observer that counts the states it reads, from whole rows: a run must hand it every block
    (it has no columns and no recording)."""

    def start(self, system, n_steps, dt):
        self.rows = 0

    def record(self, n, state):
        self.rows += 1

    def record_block(self, blk):
        self.rows += len(blk)

    def result(self):
        return {"rows": self.rows}
