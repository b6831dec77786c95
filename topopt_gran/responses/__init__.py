"""Response functions of the transient (nested p-norm objectives) and their derivatives."""
from topopt_gran.responses.pnorm import (BlockPartials, NestedPNorm, ParticleEnergy, Partials, PeakTrace,
                                         PeakValue, ReactionForce, Target, merge)

__all__ = ["BlockPartials", "NestedPNorm", "ParticleEnergy", "Partials", "PeakTrace", "PeakValue",
           "ReactionForce", "Target", "merge"]
