"""``dispersion``: 20 x 20 steel square packing, TC intruders at any of the 361 sites (symmetric, 190 variables): minimise the peak total energy of the last-column beads (PROBLEMS.md).

``n_max = 0``: unconstrained; ``n_max > 0`` (the reference variant is 20):
volume equality plus SRV constraint, so the optimum is a 0/1 design with
exactly ``n_max`` intruders; ``srv = False`` keeps the volume constraint
alone (the relaxed problem, e.g. for MMA with ``--option equalities=upper``). Benchmarks: no intruders, intruders at every
site, and the educated guess (a 20-intruder triangle pointing at the striker,
see ``problems/_grid.py``).
"""
from ._grid import F0_SQUARE, X0_AUTO, energy_problem

PARAMETERS = {"x0": X0_AUTO, "F0": F0_SQUARE}


def build(rows: int = 20, cols: int = 20, v0: float = 0.095, t_end: float = 1.5e-3, n_max: int = 0,
          S: float = 8.0, T: float = 8.0, p: float = 3.0, q: float = 1.0, x0: float = 0.0, w: float = 0.0,
          guess_k: int = 5, srv: bool = True, integrator: str = "newmark", dt: float = 1e-6, time: str = "sum",
          F0: float = 0.0):
    last = [r * cols + cols - 1 for r in range(rows)]
    return energy_problem("dispersion", {"last_column": last}, 1.0, rows=rows, cols=cols, v0=v0, t_end=t_end,
                          n_max=n_max, S=S, T=T, mode="pnorm", p=p, q=q, x0=x0, w=w, guess_k=guess_k, srv=srv,
                          integrator=integrator, dt=dt, time=time, F0=F0,
                          description="square packing, TC intruders: minimise the peak energy of the last column")
