"""Plant definitions, discretisation and simulation kernels (pure numerics)."""

from .backlash import BacklashPlant, backlash_duffing, play_operator
from .beam import BEAM_MODES, BeamPlant, beam, beam_fast_soa, modal_state_space, simulate_beam
from .discretise import zoh, zoh_input_matrix
from .lure import LureSystem, duffing, linear_natural_frequency
from .plant import Plant, check_plant
from .simulate import (
    plant_arrays,
    rk4_hold,
    rk4_hold_batch,
    rk4_hold_soa,
    rk4_hold_soa_n2,
    rk4_substeps,
    simulate,
)

__all__ = [
    "BEAM_MODES",
    "BacklashPlant",
    "BeamPlant",
    "LureSystem",
    "Plant",
    "backlash_duffing",
    "beam",
    "beam_fast_soa",
    "check_plant",
    "duffing",
    "linear_natural_frequency",
    "modal_state_space",
    "plant_arrays",
    "play_operator",
    "rk4_hold",
    "rk4_hold_batch",
    "rk4_hold_soa",
    "rk4_hold_soa_n2",
    "rk4_substeps",
    "simulate",
    "simulate_beam",
    "zoh",
    "zoh_input_matrix",
]
