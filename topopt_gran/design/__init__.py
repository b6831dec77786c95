"""Design parametrisation: interpolation laws, design maps with symmetry and
fixed regions, penalty, volume and SRV constraints (MODEL.md section 6;
docs/design.md)."""
from topopt_gran.design.constraints import SRV, SRV_ETA, Constraint, Penalty, Volume, srv_constraints
from topopt_gran.design.laws import P_DEFAULT, Q_DEFAULT, Law, MaterialLaw, ModulusLaw, ThreePhase, TwoPhase, local_frequency_ratio
from topopt_gran.design.maps import GREY_TOL, X_MIN, DesignMap, Parametrisation, greyness, mirror_pairs, parametrise

__all__ = [
    "Constraint", "DesignMap", "GREY_TOL", "Law", "MaterialLaw", "ModulusLaw", "P_DEFAULT", "Parametrisation",
    "Penalty", "Q_DEFAULT", "SRV", "SRV_ETA", "ThreePhase", "TwoPhase", "Volume", "X_MIN", "greyness",
    "local_frequency_ratio", "mirror_pairs", "parametrise", "srv_constraints",
]
