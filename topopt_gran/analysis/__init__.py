"""Forward analyses: what a problem reports from a transient."""
from .partition import EnergyPartition
from .wave import WaveSpeed, nesterenko_speed

__all__ = ["EnergyPartition", "WaveSpeed", "nesterenko_speed"]
