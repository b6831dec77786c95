"""Forward analyses: what a problem reports from a transient."""
from topopt_gran.analysis.collision_model import collision_fractions, collision_model, collision_series
from topopt_gran.analysis.equipartition import Equipartition, run_equipartition
from topopt_gran.analysis.partition import EnergyPartition
from topopt_gran.analysis.wave import WaveSpeed, nesterenko_speed

__all__ = ["EnergyPartition", "Equipartition", "run_equipartition", "collision_model",
           "collision_fractions", "collision_series", "WaveSpeed", "nesterenko_speed"]
