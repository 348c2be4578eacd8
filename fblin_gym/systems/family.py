"""Plant families: a plant constructor, its parameters and their defaults.

An environment built on a family accepts the family's parameters as keywords
(``gym.make("fblin_gym/Duffing-v0", kc=3e8, kq=0.0)``); the plant is rebuilt by the
family's constructor, so the accepted keywords are exactly the constructor's documented
parameters (:func:`~fblin_gym.systems.duffing`, :func:`~fblin_gym.systems.beam`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

__all__ = ["BEAM_FAMILY", "DUFFING_FAMILY", "PlantFamily"]


@dataclass(frozen=True, eq=False)
class PlantFamily:
    """A parametrised plant.

    Attributes
    ----------
    name : str
        Family name (``"duffing"``, ``"beam"``).
    build : callable
        ``build(**params) -> plant``; validates its arguments.
    params : Mapping
        Default parameters (a subset of ``build``'s keywords: the ones environments expose).
    units : Mapping
        Unit of each parameter, for documentation and leaderboards.
    """

    name: str
    build: Callable
    params: Mapping
    units: Mapping = field(default_factory=dict)

    def __post_init__(self):
        sig = inspect.signature(self.build)
        bad = sorted(set(self.params) - set(sig.parameters))
        if bad:
            raise ValueError(f"family {self.name!r}: {bad} are not parameters of "
                             f"{self.build.__name__}")
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))
        object.__setattr__(self, "units", MappingProxyType(dict(self.units)))

    # mappingproxy fields cannot be pickled: rebuild from plain dicts (environments pickle)
    def __reduce__(self):
        return (PlantFamily, (self.name, self.build, dict(self.params), dict(self.units)))

    def make(self, **params):
        """Build the plant with some parameters changed (unknown names rejected)."""
        bad = sorted(set(params) - set(self.params))
        if bad:
            raise TypeError(f"unknown {self.name} plant parameter(s) {bad}; accepted: "
                            f"{sorted(self.params)}")
        return self.build(**{**self.params, **params})

    def describe(self, params: Mapping | None = None) -> str:
        """``name(p=value [unit], …)``: the defaults, or ``params`` where given."""
        values = {**self.params, **dict(params or {})}
        items = ", ".join(f"{k}={v!r}" + (f" {self.units[k]}" if self.units.get(k) else "")
                          for k, v in values.items())
        return f"{self.name}({items})"


def _duffing_family() -> PlantFamily:
    from .lure import duffing

    sig = inspect.signature(duffing)
    return PlantFamily("duffing", duffing,
                       {k: p.default for k, p in sig.parameters.items()},
                       {"m": "kg", "c": "N s/m", "k": "N/m", "kq": "N/m²", "kc": "N/m³",
                        "D": "m/N"})


def _beam_family() -> PlantFamily:
    from .beam import beam

    sig = inspect.signature(beam)
    # sensor noise is the environment's noise_std, not a plant parameter there
    params = {k: p.default for k, p in sig.parameters.items() if k != "sensor_noise"}
    return PlantFamily("beam", beam, params,
                       {"f1": "Hz", "zeta1": "", "r1": "m/(V s²)", "f2": "Hz", "zeta2": "",
                        "r2": "m/(V s²)", "kc": "V/m³", "delay": "sensor samples",
                        "fs_sensor": "Hz"})


DUFFING_FAMILY = _duffing_family()
"""The Duffing oscillator of thesis Table 3.1 (:func:`~fblin_gym.systems.duffing`)."""

BEAM_FAMILY = _beam_family()
"""The flexible beam with digital cubic spring (:func:`~fblin_gym.systems.beam`)."""
