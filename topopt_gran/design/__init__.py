"""Design parametrisation: interpolation laws, design maps with symmetry and
fixed regions, penalty, volume and SRV constraints (MODEL.md section 6;
docs/design.md)."""
from .constraints import SRV, SRV_ETA, Constraint, Penalty, Volume, srv_constraints
from .laws import P_DEFAULT, Q_DEFAULT, Law, MaterialLaw, ModulusLaw, ThreePhase, TwoPhase, local_frequency_ratio
from .maps import GREY_TOL, X_MIN, DesignMap, Parametrisation, greyness, mirror_pairs, parametrise

__all__ = [
    "Constraint", "DesignMap", "GREY_TOL", "Law", "MaterialLaw", "ModulusLaw", "P_DEFAULT", "Parametrisation",
    "Penalty", "Q_DEFAULT", "SRV", "SRV_ETA", "ThreePhase", "TwoPhase", "Volume", "X_MIN", "greyness",
    "local_frequency_ratio", "mirror_pairs", "parametrise", "srv_constraints",
]
