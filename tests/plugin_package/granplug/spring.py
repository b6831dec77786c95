"""The element type of the plugin: a linear contact spring whose stiffness scales with the beads' E."""
import numpy as np

from topopt_gran.model.element import ElementType, register


class PlugSpring(ElementType):
    """Contact spring F = k delta (k = kappa sqrt(E_i E_j), data e, delta0, kappa) while delta > 0."""

    name, n_nodes, param_names = "plug_spring", 2, ("k",)
    data_shapes = {"e": ("d",), "delta0": (), "kappa": ()}

    def parameters(self, group, props):
        i, j = group.nodes.T
        return (group.data["kappa"] * np.sqrt(props.E[i] * props.E[j]))[:, None]

    def param_prop_grad(self, group, props):
        i, j = group.nodes.T
        k = group.data["kappa"] * np.sqrt(props.E[i] * props.E[j])
        zero = np.zeros((len(group), 1, 2))
        dE = np.stack([0.5 * k / props.E[i], 0.5 * k / props.E[j]], axis=1)[:, None, :]
        return {"E": dE, "nu": zero, "rho": zero, "R": zero}

    def _delta_g(self, u, group):
        i, j = group.nodes.T
        e = group.data["e"]
        return (np.maximum(group.data["delta0"] + np.einsum("kc,kc->k", u[i] - u[j], e), 0.0),
                np.concatenate([e, -e], axis=1))

    def local_force(self, u, X, group, params):
        d, g = self._delta_g(u, group)
        return (params[:, 0] * d)[:, None] * g

    def local_stiffness(self, u, X, group, params):
        d, g = self._delta_g(u, group)
        return (params[:, 0] * (d > 0))[:, None, None] * g[:, :, None] * g[:, None, :]

    def energy(self, u, X, group, params):
        return 0.5 * params[:, 0] * self._delta_g(u, group)[0] ** 2

    def force_magnitude(self, u, X, group, params):
        return params[:, 0] * self._delta_g(u, group)[0]

    def force_magnitude_grad(self, u, X, group, params):
        d, g = self._delta_g(u, group)
        return (params[:, 0] * (d > 0))[:, None] * g

    def force_param_grad(self, u, X, group, params):
        d, g = self._delta_g(u, group)
        return (d[:, None] * g)[:, None, :]

    def force_magnitude_param_grad(self, u, X, group, params):
        return self._delta_g(u, group)[0][:, None]

    def energy_param_grad(self, u, X, group, params):
        return 0.5 * self._delta_g(u, group)[0][:, None] ** 2


register(PlugSpring())
