"""Controllers and state estimators on identified PNLSS models (thesis section 2.1).

:mod:`.mpc` holds the linearising MPC with integral action (velocity form, analytic
law, dynamic horizon); :mod:`.ukf` the unscented Kalman filter that feeds it;
:mod:`.joint_ukf` the joint UKF that also estimates the scales of the nonlinearity and
corrections of the linear part, and the robust MPC step built on it.
"""

from .closed_loop import closed_loop_kernel, kernel_state, observe_and_control
from .feedback_linearisation import (
    INVERSE_FEEDTHROUGH,
    IOLaw,
    chain_gains,
    inverse_gain,
    io_law,
    io_linearisation,
    lie_derivatives,
    matched_cancellation,
    matched_gains,
    one_step_inverse,
    physics_cancellation,
    target_outer_law,
)
from .joint_ukf import (
    JointUKF,
    disturbance_gain,
    joint_ukf_filter,
    linear_terms,
    observe_and_control_joint,
)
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
    "INVERSE_FEEDTHROUGH",
    "UKF",
    "AugmentedModel",
    "IOLaw",
    "JointUKF",
    "LinearisingMPC",
    "MPCGains",
    "MPCTuning",
    "PredictionMatrices",
    "augment",
    "chain_gains",
    "closed_loop_kernel",
    "disturbance_gain",
    "inverse_gain",
    "io_law",
    "io_linearisation",
    "joint_ukf_filter",
    "kernel_state",
    "lie_derivatives",
    "linear_terms",
    "matched_cancellation",
    "matched_gains",
    "merwe_weights",
    "mpc_control",
    "mpc_gains",
    "observe_and_control",
    "observe_and_control_joint",
    "one_step_inverse",
    "physics_cancellation",
    "prediction_matrices",
    "target_outer_law",
    "ukf_filter",
    "ukf_noise",
    "ukf_predict",
    "ukf_update",
]
