"""Frequency-domain analysis of periodic experiments (pure numerics)."""

from ..systems.frf import state_space_frf
from .distortion import (
    POWER_FLOOR,
    DistortionAnalysis,
    DistortionSummary,
    band_mask,
    distortion_analysis,
    linear_dynamics_deviation,
    power_db,
    summarise,
    suppression,
)

__all__ = [
    "POWER_FLOOR",
    "DistortionAnalysis",
    "DistortionSummary",
    "band_mask",
    "distortion_analysis",
    "linear_dynamics_deviation",
    "power_db",
    "state_space_frf",
    "summarise",
    "suppression",
]
