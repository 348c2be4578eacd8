"""Plant definitions, discretisation and simulation kernels (pure numerics)."""

from .discretise import zoh, zoh_input_matrix
from .lure import LureSystem, duffing, linear_natural_frequency
from .simulate import plant_arrays, rk4_hold, rk4_hold_batch, rk4_hold_soa, rk4_substeps, simulate

__all__ = [
    "LureSystem",
    "duffing",
    "linear_natural_frequency",
    "plant_arrays",
    "rk4_hold",
    "rk4_hold_batch",
    "rk4_hold_soa",
    "rk4_substeps",
    "simulate",
    "zoh",
    "zoh_input_matrix",
]
