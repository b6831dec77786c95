"""``layered``: 20 x 20 steel square packing, a particle at any of the 361 sites (symmetric): maximise the reaction force on the top and bottom walls, minimise it on the end wall (PROBLEMS.md).

``variant = "three_phase"`` (default): each site empty, steel or brass
(``ThreePhase``, fields xi and phi, 380 variables). ``variant = "two_phase"``:
sites in the left half may hold TC, those in the right half brass
(``TwoPhase`` with per-site materials, 190 variables; the middle site column
counts as right half). Objective: nested p-norm (``S = T = 8`` default) of the
wall-contact forces, ``alpha = -1`` for top + bottom, ``+1`` for the end wall,
forces scaled by the striker-on-bead peak Hertz force. Reported peak: the
end-wall reaction force (N).
"""
from topopt_gran.model.parameters import Param

from ._grid import F0_SQUARE, layered_problem

PARAMETERS = {"variant": Param("three_phase: each site empty, steel or brass; two_phase: left sites TC, right brass",
                               choices=("three_phase", "two_phase")),
              "F0": F0_SQUARE}


def build(rows: int = 20, cols: int = 20, v0: float = 0.095, t_end: float = 1.5e-3, variant: str = "three_phase",
          S: float = 8.0, T: float = 8.0, p: float = 3.0, q: float = 1.0, x0: float = 0.5, w: float = 0.0,
          integrator: str = "newmark", dt: float = 1e-6, time: str = "sum", F0: float = 0.0):
    return layered_problem("layered", rows=rows, cols=cols, v0=v0, t_end=t_end, variant=variant, S=S, T=T,
                           mode="pnorm", p=p, q=q, x0=x0, w=w, integrator=integrator, dt=dt, time=time, F0=F0)
