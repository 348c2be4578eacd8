"""What the plants behind an actuator nonlinearity share (dead zone, backlash).

An :class:`ActuatorPlant` is a continuous :class:`~fblin_gym.systems.LureSystem` (``lure``)
behind an actuator nonlinearity of one width (``width``, in the input's unit): the units,
the feed-through ``D`` and the RK4 substeps are the inner plant's, and ``continuous_lure()``
is the inner plant without the actuator (so ``exact_lure`` is False).  Subclasses give the
state layout (``A``, ``B``, ``C``, ``order``), the linear part and the name's ``suffix``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

from .._validate import as_float
from .lure import LureSystem

__all__ = ["ActuatorPlant"]


@dataclass(frozen=True, eq=False)
class ActuatorPlant:
    """A :class:`~fblin_gym.systems.LureSystem` behind an actuator nonlinearity of ``width``.

    Attributes
    ----------
    lure : LureSystem
        The plant behind the actuator.
    width : float
        Width of the nonlinearity [input unit], >= 0.
    """

    lure: LureSystem
    width: float

    integrated: ClassVar[bool] = True
    exact_lure: ClassVar[bool] = False
    suffix: ClassVar[str] = "-actuator"
    """Appended to the inner plant's name."""

    def __post_init__(self):
        if not isinstance(self.lure, LureSystem):
            raise TypeError(f"lure must be a LureSystem, got {type(self.lure).__name__}")
        object.__setattr__(self, "width", as_float("width", self.width, ge=0))

    D = property(lambda self: self.lure.D)
    name = property(lambda self: self.lure.name + self.suffix)
    input_unit = property(lambda self: self.lure.input_unit)
    output_unit = property(lambda self: self.lure.output_unit)

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """The inner plant's RK4 substeps (the held actuator output does not change them)."""
        return self.lure.substeps(dt, max_substeps)

    def continuous_lure(self) -> LureSystem:
        """The inner plant, without the actuator nonlinearity (an approximation of this plant)."""
        return self.lure

    def describe(self) -> dict:
        """JSON-ready description: the class, the width and the inner plant's description."""
        return {"type": type(self).__name__, "name": self.name, "order": self.order,
                "width": self.width, "plant": self.lure.describe()}

    def replace(self, **changes):
        """A copy with ``lure`` or ``width`` replaced (validated)."""
        return dataclasses.replace(self, **changes)
