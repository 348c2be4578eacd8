"""Data-driven identification: nonparametric BLA, subspace fit, PNLSS fit, model files.

The chain of thesis section 2.2.3 is :func:`identify`; its stages are public too:
:func:`bla` (2.20)–(2.26), :func:`subspace` / :func:`refine_lm` / :func:`parametric_bla`
(2.22)–(2.25), :func:`fit_pnlss` (2.27)–(2.29) on top of the compiled :func:`simulate`,
:func:`simulate_periodic` and :func:`steady_state_jacobian`.
"""

from .bla import BLAEstimate, bla
from .io import load_model, model_from_dict, model_to_dict, save_model
from .model import PNLSSModel
from .pnlss import (
    fit_pnlss,
    identify,
    n_params,
    pack,
    simulate,
    simulate_periodic,
    steady_state_jacobian,
    unpack,
)
from .subspace import frf, parametric_bla, refine_lm, subspace, weighted_cost
from .thesis_models import table_b1_model, table_b2_model

__all__ = [
    "BLAEstimate",
    "PNLSSModel",
    "bla",
    "fit_pnlss",
    "frf",
    "identify",
    "load_model",
    "model_from_dict",
    "model_to_dict",
    "n_params",
    "pack",
    "parametric_bla",
    "refine_lm",
    "save_model",
    "simulate",
    "simulate_periodic",
    "steady_state_jacobian",
    "subspace",
    "table_b1_model",
    "table_b2_model",
    "unpack",
    "weighted_cost",
]
