"""Controllers and state estimators on identified PNLSS models (thesis section 2.1).

:mod:`.mpc` holds the linearising MPC with integral action (velocity form, analytic
law, dynamic horizon); :mod:`.ukf` the unscented Kalman filter that feeds it.
"""

from .mpc import (
    BEAM_TUNING,
    DUFFING_TUNING,
    FEEDTHROUGH_CONVENTIONS,
    AugmentedModel,
    LinearisingMPC,
    MPCGains,
    MPCTuning,
    PredictionMatrices,
    augment,
    mpc_control,
    mpc_gains,
    prediction_matrices,
)
from .ukf import UKF, merwe_weights, ukf_filter, ukf_noise, ukf_predict, ukf_update

__all__ = [
    "BEAM_TUNING",
    "DUFFING_TUNING",
    "FEEDTHROUGH_CONVENTIONS",
    "UKF",
    "AugmentedModel",
    "LinearisingMPC",
    "MPCGains",
    "MPCTuning",
    "PredictionMatrices",
    "augment",
    "merwe_weights",
    "mpc_control",
    "mpc_gains",
    "prediction_matrices",
    "ukf_filter",
    "ukf_noise",
    "ukf_predict",
    "ukf_update",
]
