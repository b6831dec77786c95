"""Interpolation laws: design fields -> particle properties (MODEL.md section 6).

A law acts per entity (site or particle), elementwise. Every law has

* ``fields``: the names of the design fields it reads, e.g. ``("xi", "phi")``;
* ``__call__(fields) -> {"E": (n,), "nu": (n,), "rho": (n,)}``;
* ``grad(fields) -> {prop: {field: (n,)}}``: the exact elementwise derivative
  ``d prop_i / d field_i`` (laws never couple entities, so the Jacobian is
  diagonal and is returned as its diagonal).

Materials may be one material (name or :class:`Material`) for all entities, or
a sequence of them, one per entity (e.g. TC sites on the left half and brass
sites on the right half under one two-phase law).

Default exponents ``p = 3`` (stiffness) and ``q = 1`` (density): the local
frequency of a near-void intruder scales as ``x^((p - q)/2)``, so ``p >= q``
keeps voids slow (docs/design.md has the analysis).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.materials import Material, get_material

P_DEFAULT = 3.0
Q_DEFAULT = 1.0

PROPS = ("E", "nu", "rho")


def _constants(material, attr: str):
    """A material constant as a float, or a ``(n,)`` array for per-entity materials."""
    if isinstance(material, (str, Material)):
        return getattr(get_material(material), attr)
    return np.array([getattr(get_material(m), attr) for m in material])


def _lame(material):
    """Lamé constants ``(mu, lam)``, floats or ``(n,)`` arrays like ``_constants``."""
    if isinstance(material, (str, Material)):
        return get_material(material).lame
    pairs = np.array([get_material(m).lame for m in material])
    return pairs[:, 0], pairs[:, 1]


def _check_exponent(name: str, value: float, minimum: float) -> float:
    value = float(value)
    if not (np.isfinite(value) and value >= minimum):
        raise InputError(f"interpolation exponent {name}={value} must be a finite number >= {minimum}")
    return value


def _field(fields: dict, name: str) -> np.ndarray:
    try:
        return np.asarray(fields[name], dtype=float)
    except KeyError:
        raise InputError(
            f"the interpolation law needs design field {name!r} but got only {sorted(fields)}; "
            f"declare it in the design map"
        ) from None


def _E_nu_from_lame(mu, lam):
    """``E = mu (3 lam + 2 mu)/(lam + mu)``, ``nu = lam / (2 (lam + mu))``."""
    s = lam + mu
    return mu * (3.0 * lam + 2.0 * mu) / s, lam / (2.0 * s)


def _E_nu_lame_partials(mu, lam):
    """Partials of ``(E, nu)`` with respect to ``(mu, lam)``, each ``(n,)``."""
    s2 = (lam + mu) ** 2
    dE_dmu = (3.0 * lam**2 + 4.0 * lam * mu + 2.0 * mu**2) / s2
    dE_dlam = mu**2 / s2
    dnu_dmu = -lam / (2.0 * s2)
    dnu_dlam = mu / (2.0 * s2)
    return dE_dmu, dE_dlam, dnu_dmu, dnu_dlam


def material_names(material) -> str:
    """``"tc"``, or ``"tc/brass"`` for per-entity materials (first-seen order)."""
    if isinstance(material, (str, Material)):
        return get_material(material).name
    return "/".join(dict.fromkeys(get_material(m).name for m in material))


class Law:
    """Base of the interpolation laws (see the module docstring for the protocol).

    ``phases()``: ``[(design value, name), ...]`` of the pure phases on the picture scale of
    ``topopt_gran.studies.postprocess.design_values`` (0 = first phase ... 1 = last), for legends.
    """

    fields: tuple[str, ...] = ()

    def phases(self) -> list[tuple[float, str]]:
        raise NotImplementedError

    def field_phases(self, field: str) -> tuple[str, str]:
        """What field ``field`` at 0 and at 1 makes of an entity (``result.json``'s
        ``design_variables``). Default: the first and the last phase (one-field laws)."""
        ph = self.phases()
        return ph[0][1], ph[-1][1]

    def __call__(self, fields: dict) -> dict:
        raise NotImplementedError

    def grad(self, fields: dict) -> dict:
        raise NotImplementedError


class TwoPhase(Law):
    """SIMP, empty or material A:  ``E = xi^p E_A``, ``rho = xi^q rho_A``, ``nu = nu_A``.

    Field ``xi`` (existence) in ``(0, 1]``; ``xi = 1`` is exactly material A.
    """

    fields = ("xi",)

    def phases(self):
        return [(0.0, "empty"), (1.0, material_names(self.A))]

    def __init__(self, A: str | Material | Sequence = "tc", p: float = P_DEFAULT, q: float = Q_DEFAULT):
        self.A = A
        self.p = _check_exponent("p", p, 0.0)
        self.q = _check_exponent("q", q, 0.0)
        self.E_A, self.nu_A, self.rho_A = (_constants(A, a) for a in PROPS)

    def __call__(self, fields):
        xi = _field(fields, "xi")
        return dict(
            E=xi**self.p * self.E_A,
            nu=np.broadcast_to(self.nu_A, xi.shape).astype(float),
            rho=xi**self.q * self.rho_A,
        )

    def grad(self, fields):
        xi = _field(fields, "xi")
        return dict(
            E=dict(xi=self.p * xi ** (self.p - 1.0) * self.E_A),
            nu=dict(xi=np.zeros_like(xi)),
            rho=dict(xi=self.q * xi ** (self.q - 1.0) * self.rho_A),
        )


class ThreePhase(Law):
    """Empty, material A or material B, through the Lamé constants (MODEL.md 6)::

        mu  = xi^p (phi^p mu_A  + (1 - phi)^p mu_B)
        lam = xi^p (phi^p lam_A + (1 - phi)^p lam_B)
        E   = mu (3 lam + 2 mu) / (lam + mu),   nu = lam / (2 (lam + mu))
        rho = xi^q (phi rho_A + (1 - phi) rho_B)

    Fields ``xi`` (existence) in ``(0, 1]`` and ``phi`` (phase, 1 = A, 0 = B) in
    ``[0, 1]``. ``p >= 1`` so that ``d/dphi (1 - phi)^p`` is finite at ``phi = 1``.
    """

    fields = ("xi", "phi")

    def phases(self):
        return [(0.0, "empty"), (0.5, material_names(self.B)), (1.0, material_names(self.A))]

    def field_phases(self, field):
        a, b = material_names(self.A), material_names(self.B)
        return ("empty", f"{b} or {a} (as phi says)") if field == "xi" else (b, a)

    def __init__(self, A="steel", B="brass", p: float = P_DEFAULT, q: float = Q_DEFAULT):
        self.A, self.B = A, B
        self.p = _check_exponent("p", p, 1.0)
        self.q = _check_exponent("q", q, 0.0)
        self.mu_A, self.lam_A = _lame(A)
        self.mu_B, self.lam_B = _lame(B)
        self.rho_A, self.rho_B = _constants(A, "rho"), _constants(B, "rho")

    def _lame_fields(self, xi, phi):
        """``(mu, lam)`` and the phase-mixture factors needed by the derivative."""
        p = self.p
        s = xi**p
        mix_mu = phi**p * self.mu_A + (1.0 - phi) ** p * self.mu_B
        mix_lam = phi**p * self.lam_A + (1.0 - phi) ** p * self.lam_B
        return s * mix_mu, s * mix_lam, mix_mu, mix_lam

    def __call__(self, fields):
        xi, phi = _field(fields, "xi"), _field(fields, "phi")
        mu, lam, _, _ = self._lame_fields(xi, phi)
        E, nu = _E_nu_from_lame(mu, lam)
        rho = xi**self.q * (phi * self.rho_A + (1.0 - phi) * self.rho_B)
        return dict(E=E, nu=nu, rho=rho)

    def grad(self, fields):
        xi, phi = _field(fields, "xi"), _field(fields, "phi")
        p, q = self.p, self.q
        mu, lam, mix_mu, mix_lam = self._lame_fields(xi, phi)
        dE_dmu, dE_dlam, dnu_dmu, dnu_dlam = _E_nu_lame_partials(mu, lam)
        ds = p * xi ** (p - 1.0)  # d xi^p / d xi
        s = xi**p
        dmu = dict(xi=ds * mix_mu, phi=s * p * (phi ** (p - 1.0) * self.mu_A - (1.0 - phi) ** (p - 1.0) * self.mu_B))
        dlam = dict(xi=ds * mix_lam, phi=s * p * (phi ** (p - 1.0) * self.lam_A - (1.0 - phi) ** (p - 1.0) * self.lam_B))
        rho_mix = phi * self.rho_A + (1.0 - phi) * self.rho_B
        return dict(
            E={f: dE_dmu * dmu[f] + dE_dlam * dlam[f] for f in self.fields},
            nu={f: dnu_dmu * dmu[f] + dnu_dlam * dlam[f] for f in self.fields},
            rho=dict(
                xi=q * xi ** (q - 1.0) * rho_mix,
                phi=xi**q * (self.rho_A - self.rho_B) * np.ones_like(phi),
            ),
        )


class MaterialLaw(Law):
    """Every entity exists (``xi = 1``); field ``phi`` mixes A (1) and B (0) by the
    three-phase formulas: ``mu = phi^p mu_A + (1 - phi)^p mu_B`` (same for ``lam``),
    ``rho = phi rho_A + (1 - phi) rho_B``."""

    fields = ("phi",)

    def phases(self):
        return [(0.0, material_names(self.B)), (1.0, material_names(self.A))]

    def __init__(self, A="steel", B="ptfe", p: float = P_DEFAULT):
        self._three = ThreePhase(A, B, p=p, q=1.0)  # q is irrelevant at xi = 1
        self.A, self.B, self.p = A, B, self._three.p

    def _full(self, fields):
        phi = _field(fields, "phi")
        return dict(xi=np.ones_like(phi), phi=phi)

    def __call__(self, fields):
        return self._three(self._full(fields))

    def grad(self, fields):
        g = self._three.grad(self._full(fields))
        return {prop: dict(phi=g[prop]["phi"]) for prop in PROPS}


class ModulusLaw(Law):
    """Modulus-valued design: field ``e`` in ``[0, 1]`` is the normalised Young's modulus::

        E   = E_B   + e (E_A - E_B)
        rho = rho_B + e (rho_A - rho_B)      (linear in E)
        nu  = nu_B  + e (nu_A - nu_B)        (linear in E)

    so ``e = 0`` is exactly B and ``e = 1`` exactly A. This is the parametrisation
    of the genetic-algorithm comparison and of initial guesses like
    ``E = E_steel / 4`` (use :meth:`e_of_E`). There is no built-in penalisation:
    grey designs are pushed out by the penalty term.
    """

    fields = ("e",)

    def phases(self):
        return [(0.0, material_names(self.B)), (1.0, material_names(self.A))]

    def __init__(self, A="steel", B="ptfe"):
        self.A, self.B = A, B
        self.lo = {k: _constants(B, k) for k in PROPS}
        self.hi = {k: _constants(A, k) for k in PROPS}

    def e_of_E(self, E):
        """The field value that gives Young's modulus ``E`` (inverse of the law)."""
        return (np.asarray(E, dtype=float) - self.lo["E"]) / (self.hi["E"] - self.lo["E"])

    def __call__(self, fields):
        e = _field(fields, "e")
        return {k: self.lo[k] + e * (self.hi[k] - self.lo[k]) for k in PROPS}

    def grad(self, fields):
        e = _field(fields, "e")
        return {k: dict(e=np.broadcast_to(self.hi[k] - self.lo[k], e.shape).astype(float)) for k in PROPS}


def local_frequency_ratio(law: Law, fields: dict, reference: dict) -> np.ndarray:
    """``sqrt(E/rho)`` at ``fields`` relative to ``reference``: how the local contact
    frequency ``sqrt(k/m)`` (``k ~ E`` for a soft particle, ``m ~ rho``) changes.
    A ratio above 1 at near-void values would signal a spurious fast mode."""
    a, b = law(fields), law(reference)
    return np.sqrt((a["E"] / a["rho"]) / (b["E"] / b["rho"]))
