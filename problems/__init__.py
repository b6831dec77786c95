"""Problem-definition modules. Register a new one with one line below
(name -> module file name, without ``.py``); or pass a path to any module
that defines ``build(**params) -> Problem``."""

PROBLEMS = {
    "chain_1d": "chain_1d",
    "single_intruder": "single_intruder",
    "two_intruders": "two_intruders",
    "equipartition": "equipartition",
    "hex_min_end": "hex_min_end",
    "hex_min_center": "hex_min_center",
    "hex_max_sides": "hex_max_sides",
    "dispersion": "dispersion",
    "deflection": "deflection",
    "layered": "layered",
    "diatomic_chain": "diatomic_chain",
    "chain_precompressed": "chain_precompressed",
    "cube_single_intruder": "cube_single_intruder",
    "cube_dispersion": "cube_dispersion",
    "fcc_material": "fcc_material",
}
