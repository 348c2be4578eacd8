"""What a plant must provide to be simulated, identified, observed and controlled.

:class:`Plant` is a :class:`typing.Protocol`: the members the environments, the task spec
and the baselines read from a plant, and nothing else.  :class:`~fblin_gym.systems.LureSystem`
(continuous Lur'e plants, integrated with RK4) and :class:`~fblin_gym.systems.BeamPlant`
(a linear plant with a digital cubic feedback, stepped exactly) implement it; neither code
path tests a plant's type.  A new plant type is a class with these members plus the
registration of its environment kernel
(:func:`fblin_gym.envs.register_plant_kernel`, and :func:`fblin_gym.envs.register_row_kernel`
for perturbed tasks); :func:`check_plant` is the check a task spec runs.

The measurement noise is not a plant member: an environment's noise is its spec's
``noise_std`` (a plant whose own loop feeds the sensor reading back, such as the beam, gets
it from the spec through its kernel).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from .lure import LureSystem

__all__ = ["PLANT_MEMBERS", "Plant", "check_plant", "missing_members", "same_plant"]


@runtime_checkable
class Plant(Protocol):
    """The members every plant type provides.

    Attributes
    ----------
    A : ndarray, shape (n, n)
        Continuous state matrix of the underlying linear part.
    B : ndarray, shape (n,)
        Input vector.
    C : ndarray, shape (n,)
        Output matrix (``y = C x + D u``): the observed output and the output of the target.
    D : float
        Direct feedthrough (the target dynamics exclude it).
    name, input_unit, output_unit : str
        Name for listings and records; units of ``u`` and ``y``.
    integrated : bool
        Class attribute.  True: the environments integrate the continuous dynamics with RK4
        (a spec's ``n_sub`` substeps, or :meth:`substeps`); False: the kernel steps the
        plant exactly and ``n_sub`` does not apply.
    exact_lure : bool
        Class attribute.  Whether :meth:`continuous_lure` *is* the plant (True) or an
        approximation of it (False: the exact-ZOH reference model is refused).
    order : int
        State dimension n (property).

    Notes
    -----
    Optional: ``discrete_target(dt) -> (Ad, Bd, C)``, the target at the agent rate when
    the linear part is not the ZOH of ``(A, B, C)`` (an input delay of whole samples,
    :class:`~fblin_gym.systems.input_delay.InputDelayPlant`); the task spec's
    :meth:`~fblin_gym.envs.spec.TaskSpec.target` uses it when present.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    name: str
    input_unit: str
    output_unit: str
    integrated: ClassVar[bool]
    exact_lure: ClassVar[bool]

    @property
    def order(self) -> int:
        """State dimension n."""

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """RK4 substeps per agent sample of ``dt`` seconds (0 for a plant stepped exactly).

        Raises ``ValueError`` naming ``dt`` when the plant cannot be sampled at ``dt`` (too
        stiff for ``max_substeps``, or not a divisor of the plant's own loop rate).
        """

    def linear_part(self) -> LureSystem:
        """The linear part ``(A, B, C, D)`` as a nonlinearity-free Lur'e system."""

    def continuous_lure(self) -> LureSystem:
        """The continuous Lur'e form ``ẋ = A x + B u + E ζ(y)`` (exact or approximate).

        Its basis is the model basis an identification uses by default; MPC and
        feedback-linearising agents read ``E`` and the basis from it.
        """

    def describe(self) -> dict:
        """JSON-ready description for records and leaderboards.

        Holds ``type``, ``name``, ``order`` and the numbers that define the plant.
        """

    def replace(self, **changes):
        """A copy with fields replaced (validated)."""


PLANT_MEMBERS = ("A", "B", "C", "D", "name", "input_unit", "output_unit", "integrated",
                 "exact_lure", "order", "substeps", "linear_part", "continuous_lure",
                 "describe", "replace")
"""The members :func:`check_plant` requires (those of :class:`Plant`)."""

_METHODS = ("substeps", "linear_part", "continuous_lure", "describe", "replace")


def missing_members(plant) -> list[str]:
    """The :class:`Plant` members ``plant`` lacks (methods that are not callable count)."""
    missing = [m for m in PLANT_MEMBERS if not hasattr(plant, m)]
    return missing + [m for m in _METHODS
                      if m not in missing and not callable(getattr(plant, m))]


def check_plant(plant, name: str = "plant"):
    """Return ``plant`` if it implements :class:`Plant`, else raise a ``TypeError``.

    The message names the argument and every missing member.
    """
    missing = missing_members(plant)
    if missing:
        raise TypeError(f"{name} must be a LureSystem or a BeamPlant, or implement "
                        f"fblin_gym.systems.Plant; got {type(plant).__name__} without "
                        f"{missing}")
    return plant


def same_plant(a, b) -> bool:
    """Whether two plants are the same: same type, linear part and description."""
    return (type(a) is type(b) and a.describe() == b.describe()
            and all(np.array_equal(getattr(a, m), getattr(b, m)) for m in ("A", "B", "C", "D")))
