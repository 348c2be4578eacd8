"""Data-driven identification: nonparametric BLA, subspace fit, PNLSS fit, model files."""

from .model import PNLSSModel

__all__ = ["PNLSSModel"]
