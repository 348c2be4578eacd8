"""The identified models published in the thesis, Appendix B (Tables B.1 and B.2).

Values are transcribed from the tables (four significant digits as printed).  Both are
discrete-time PNLSS models (1.3) with ``y = C x + D u``; matrix indices in the tables are
1-based ``(row, column)``.
"""

from __future__ import annotations

import numpy as np

from .model import PNLSSModel

__all__ = ["table_b1_model", "table_b2_model"]


def table_b1_model() -> PNLSSModel:
    """Thesis Table B.1: the Duffing simulation model (ts = 1/1000 s, ζ = [y², y³]).

    Returns
    -------
    PNLSSModel
        ``A`` (2, 2), ``B`` (2,), ``C`` (2,), ``D``, ``E`` (2, 2), exponents ``(2, 3)``.
    """
    A = np.array([[9.992e-1, 2.428e-2],
                  [-2.070e-2, 9.994e-1]])
    B = np.array([-2.468e-3, 2.916e-4])
    C = np.array([2.467e-3, 1.854e-2])
    D = 5.190e-7
    E = np.array([[1.326e2, 2.598e5],
                  [7.221, -4.306e4]])
    return PNLSSModel(A=A, B=B, C=C, D=D, E=E, exponents=(2, 3), dt=1.0 / 1000.0,
                      meta={"source": "thesis Table B.1", "system": "duffing"})


def table_b2_model() -> PNLSSModel:
    """Thesis Table B.2: the experimental flexible-beam model (ts = 1/1024 s, ζ = [y³]).

    Returns
    -------
    PNLSSModel
        ``A`` (4, 4), ``B`` (4,), ``C`` (4,), ``D``, ``E`` (4, 1), exponents ``(3,)``.
    """
    A = np.array([[9.739e-1, 2.421e-1, -7.025e-3, 9.026e-4],
                  [-2.270e-1, 9.631e-1, -8.304e-3, -2.339e-2],
                  [-4.9715e-4, 5.329e-3, 1.001, -3.508e-2],
                  [-7.984e-4, -4.458e-3, 1.393e-2, 9.913e-1]])
    B = np.array([1.287e-3, -3.121e-3, 1.750e-3, 5.684e-3])
    C = np.array([-1.297e-2, 1.534e-3, -5.293e-2, 9.680e-3])
    D = 1.318e-4
    E = np.array([[2.245e6], [7.039e6], [-2.326e6], [-1.112e7]])
    return PNLSSModel(A=A, B=B, C=C, D=D, E=E, exponents=(3,), dt=1.0 / 1024.0,
                      meta={"source": "thesis Table B.2", "system": "beam"})
