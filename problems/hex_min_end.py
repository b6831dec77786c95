"""``hex_min_end``: hexagonal packing of 61 beads, steel/PTFE design: minimise the peak total energy of the beads along the right face (opposite the impact) (PROBLEMS.md)."""
from ._hex import F0_HEX, hex_problem

PARAMETERS = {"F0": F0_HEX}


def build(k: int = 5, v0: float = 0.155, t_end: float = 3e-3, w: float = 0.0, E0_ratio: float = 0.25,
          p: float = 3.0, S: float = 8.0, T: float = 8.0, integrator: str = "newmark", dt: float = 1e-6,
          time: str = "sum", F0: float = 0.0):
    return hex_problem("hex_min_end", [("right", 1.0)], k=k, v0=v0, t_end=t_end, w=w, E0_ratio=E0_ratio,
                       p=p, S=S, T=T, mode="pnorm", integrator=integrator, dt=dt, time=time, F0=F0)
