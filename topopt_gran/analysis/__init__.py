"""Forward analyses: what a problem reports from a transient."""
from .collision_model import collision_fractions, collision_model, collision_series
from .equipartition import Equipartition, run_equipartition
from .partition import EnergyPartition
from .wave import WaveSpeed, nesterenko_speed

__all__ = ["EnergyPartition", "Equipartition", "run_equipartition", "collision_model",
           "collision_fractions", "collision_series", "WaveSpeed", "nesterenko_speed"]
