"""The model: what is simulated. Scene (particles, element groups, sets), the element
contract and registry, lattices (``lattice``: chains and 2-D packings; ``lattice3d``:
SC/BCC/FCC/HCP packings), materials, problem parameters and the problem loader.

Imports only ``errors`` and ``checks``; every later stage builds on it."""
