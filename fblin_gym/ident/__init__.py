"""Data-driven identification: nonparametric BLA, subspace fit, PNLSS fit, model files.

The chain of thesis section 2.2.3 is :func:`identify`; measured data files are read by
:func:`load_data` (:mod:`fblin_gym.ident.data`).  The stages are public too:
:func:`bla` (2.20)–(2.26), :func:`subspace` / :func:`refine_lm` / :func:`parametric_bla`
(2.22)–(2.25), :func:`fit_pnlss` (2.27)–(2.29) on top of the compiled :func:`simulate`,
:func:`simulate_periodic` and :func:`steady_state_jacobian`.
"""

from .bla import BLAEstimate, bla
from .data import (
    PeriodicData,
    check_experiment,
    check_periodic,
    excited_bins,
    load_data,
    save_npz,
    steady_state,
)
from .io import load_model, model_from_dict, model_to_dict, save_model
from .model import PNLSSModel
from .pnlss import (
    choose_lead,
    fit_pnlss,
    identify,
    n_params,
    pack,
    prepare_data,
    simulate,
    simulate_periodic,
    steady_state_jacobian,
    unpack,
    validate_model,
)
from .subspace import frf, parametric_bla, refine_lm, subspace, weighted_cost
from .thesis_models import table_b1_model, table_b2_model

__all__ = [
    "BLAEstimate",
    "PNLSSModel",
    "PeriodicData",
    "bla",
    "check_experiment",
    "check_periodic",
    "choose_lead",
    "excited_bins",
    "fit_pnlss",
    "frf",
    "identify",
    "load_data",
    "load_model",
    "model_from_dict",
    "model_to_dict",
    "n_params",
    "pack",
    "parametric_bla",
    "prepare_data",
    "refine_lm",
    "save_model",
    "save_npz",
    "simulate",
    "simulate_periodic",
    "steady_state",
    "steady_state_jacobian",
    "subspace",
    "table_b1_model",
    "table_b2_model",
    "unpack",
    "validate_model",
    "weighted_cost",
]
