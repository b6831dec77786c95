"""Material table (MODEL.md section 1). SI units throughout."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError


@dataclass(frozen=True)
class Material:
    """An isotropic linear-elastic material: density, Young's modulus, Poisson ratio."""

    name: str
    rho: float  # kg/m^3
    E: float  # Pa
    nu: float  # -

    def __post_init__(self):
        if not (np.isfinite(self.rho) and self.rho > 0):
            raise InputError(f"material {self.name!r}: density rho={self.rho} must be positive (kg/m^3)")
        if not (np.isfinite(self.E) and self.E > 0):
            raise InputError(f"material {self.name!r}: Young's modulus E={self.E} must be positive (Pa)")
        if not (-1.0 < self.nu < 0.5):
            raise InputError(
                f"material {self.name!r}: Poisson ratio nu={self.nu} must lie in (-1, 0.5) "
                "(the range of a stable isotropic elastic solid); fix the material's nu"
            )

    @property
    def lame(self) -> tuple[float, float]:
        """Lamé constants (mu, lambda)."""
        mu = self.E / (2.0 * (1.0 + self.nu))
        lam = self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))
        return mu, lam


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("tc", 15800.0, 400e9, 0.28),  # tungsten carbide
        Material("steel", 8000.0, 193e9, 0.30),  # stainless steel 316
        Material("brass", 8500.0, 103e9, 0.37),  # brass 260
        Material("ptfe", 2200.0, 1.26e9, 0.46),
        Material("delrin", 1410.0, 3.1e9, 0.35),  # wall; typical values
    )
}

# Standard sizes (MODEL.md section 1).
BEAD_RADIUS = 9.52e-3
INTRUDER_RADIUS = (np.sqrt(2.0) - 1.0) * BEAD_RADIUS  # touches its 4 neighbours exactly


def get_material(name: str | Material) -> Material:
    """Look a material up by name; a Material passes through unchanged."""
    if isinstance(name, Material):
        return name
    try:
        return MATERIALS[name]
    except KeyError:
        known = ", ".join(sorted(MATERIALS))
        raise InputError(f"unknown material {name!r}; known materials: {known}") from None
