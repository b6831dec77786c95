"""linear_spring: two beads colliding through a linear contact spring of your own (plus, with c > 0, the built-in dashpot); measures the coefficient of restitution."""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.analysis.restitution import linear_dashpot_restitution
from topopt_gran.model.element import ElementType, register
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Analysis, Problem
from topopt_gran.solve.observers import ProbeSignals


class LinearSpring(ElementType):
    """Contact spring F = k delta while delta = delta0 + (u_i - u_j) . e > 0 (data: e, delta0, k)."""

    name, n_nodes, param_names = "linear_spring", 2, ("k",)
    data_shapes = {"e": ("d",), "delta0": (), "k": ()}

    def parameters(self, group, props):                       # k (N/m) from the static data
        return group.data["k"][:, None]

    def param_prop_grad(self, group, props):                  # k does not depend on E, nu, rho, R
        return {p: np.zeros((len(group), 1, 2)) for p in ("E", "nu", "rho", "R")}

    def _delta_g(self, u, group):                              # compression (>= 0) and d delta / d u_e
        i, j = group.nodes.T
        e = group.data["e"]
        delta = group.data["delta0"] + np.einsum("kc,kc->k", u[i] - u[j], e)
        return np.maximum(delta, 0.0), np.concatenate([e, -e], axis=1)

    def force_magnitude(self, u, X, group, params):
        return params[:, 0] * self._delta_g(u, group)[0]

    def force_magnitude_grad(self, u, X, group, params):
        delta, g = self._delta_g(u, group)
        return (params[:, 0] * (delta > 0))[:, None] * g

    def force_magnitude_param_grad(self, u, X, group, params):
        return self._delta_g(u, group)[0][:, None]

    def local_force(self, u, X, group, params):                # S_e = F g
        delta, g = self._delta_g(u, group)
        return (params[:, 0] * delta)[:, None] * g

    def local_stiffness(self, u, X, group, params):           # K_e = k g g^T in contact
        delta, g = self._delta_g(u, group)
        return (params[:, 0] * (delta > 0))[:, None, None] * g[:, :, None] * g[:, None, :]

    def energy(self, u, X, group, params):
        return 0.5 * params[:, 0] * self._delta_g(u, group)[0] ** 2

    def force_param_grad(self, u, X, group, params):           # d S_e / d k
        delta, g = self._delta_g(u, group)
        return (delta[:, None] * g)[:, None, :]

    def energy_param_grad(self, u, X, group, params):
        return 0.5 * self._delta_g(u, group)[0][:, None] ** 2


register(LinearSpring())


class Restitution(Analysis):
    """Coefficient of restitution (v1 - v0) / v_impact at t_end, against the closed form."""

    outputs = ("restitution", "restitution_closed_form", "zeta")

    def observers(self, problem):
        return [ProbeSignals([0, 1], "v")]

    def evaluate(self, problem, run, observers):
        v = observers[0].result()["v"][-1, :, 0]
        k, c, v0 = problem.params["k"], problem.params["c"], problem.params["v0"]
        m_eff = 1.0 / np.sum(1.0 / problem.scene.props.mass)
        return {"restitution": float((v[1] - v[0]) / v0), "zeta": float(c / (2.0 * np.sqrt(k * m_eff))),
                "restitution_closed_form": linear_dashpot_restitution(k, c, m_eff)}


PARAMETERS = {"k": Param("contact spring stiffness", "N/m", 0.0, None, low_open=True),
              "c": Param("dashpot in parallel (0: none)", "N s/m", 0.0, None),
              "v0": Param("impact speed", "m/s", 0.0, 100.0, low_open=True),
              "t_end": Param("end time (after the contact ends)", "s", 0.0, 1.0, low_open=True)}


def build(k: float = 3e7, c: float = 0.0, v0: float = 0.2, t_end: float = 2e-4):
    layout = lattice.chain_layout(2, material="steel")          # two touching steel beads
    scene = lattice.build_scene(layout)                          # (Hertz contacts) ...
    contacts = scene.elements["contacts"]
    contacts.kind = "linear_spring"                              # ... made linear springs
    contacts.data["k"] = np.full(len(contacts), k)
    if c > 0:
        lattice.add_dashpots(scene, c)                           # the built-in dashpot in parallel
    scene.velocity0[0, 0] = v0
    return Problem("linear_spring", scene, t_end, analyses=[Restitution()], description="two-bead collision")
