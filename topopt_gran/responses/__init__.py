"""Response functions of the transient (nested p-norm objectives) and their derivatives."""
from topopt_gran.responses.pnorm import (Aggregate, NestedPNorm, PeakTrace, PeakValue, Response, Target,
                                         TimeMeasure)
from topopt_gran.responses.quantities import (BlockPartials, ParticleEnergy, Partials, Quantity, QuantityKind,
                                              ReactionForce, merge)

__all__ = ["Aggregate", "BlockPartials", "NestedPNorm", "ParticleEnergy", "Partials", "PeakTrace", "PeakValue",
           "Quantity", "QuantityKind", "ReactionForce", "Response", "Target", "TimeMeasure", "merge"]
