"""``deflection``: 20 x 20 steel square packing, TC intruders at any of the 361 sites (symmetric, 190 variables): maximise the average total energy of the central 8 beads of the top row and of the bottom row (PROBLEMS.md).

``mode = "average"`` (``S = T = 1``); the objective is the time-averaged
fraction of the input energy carried by the 16 target beads, negated
(optimisers minimise). ``n_max`` and benchmarks as in ``dispersion``.
"""
from topopt_gran.model.parameters import Param

from ._grid import F0_SQUARE, X0_AUTO, central, energy_problem

PARAMETERS = {"x0": X0_AUTO, "F0": F0_SQUARE,
              "n_side": Param("target beads in the middle of the top and of the bottom row (a row of fewer beads: all of them)", "beads",
                              1, 1000)}


def build(rows: int = 20, cols: int = 20, v0: float = 0.155, t_end: float = 2e-3, n_max: int = 0,
          n_side: int = 8, p: float = 3.0, q: float = 1.0, x0: float = 0.0, w: float = 0.0, guess_k: int = 5, srv: bool = True,
          integrator: str = "newmark", dt: float = 1e-6, time: str = "sum", F0: float = 0.0):
    cs = central(cols, n_side)
    top = [int(c) for c in cs]
    bottom = [(rows - 1) * cols + int(c) for c in cs]
    return energy_problem("deflection", {"top_middle": top, "bottom_middle": bottom}, -1.0, rows=rows, cols=cols,
                          v0=v0, t_end=t_end, n_max=n_max, S=1.0, T=1.0, mode="average", p=p, q=q, x0=x0, w=w,
                          guess_k=guess_k, srv=srv, integrator=integrator, dt=dt, time=time, F0=F0,
                          description="square packing, TC intruders: maximise the average energy of the middle "
                                      "of the top and bottom rows")
